"""``powerbeam recover``: a truncated recording rewritten into a valid, indexed MCAP file."""

from __future__ import annotations

import json

import click


@click.command("recover")
@click.argument("broken", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="the repaired file to write")
@click.option("--json", "as_json", is_flag=True)
def recover_command(broken: str, output: str, as_json: bool) -> None:
    """Rewrite a truncated recording (e.g. after kill -9) into a valid, indexed MCAP file."""
    from recorder.recover import recover

    r = recover(broken, output)
    if as_json:
        click.echo(json.dumps(r, indent=2))
        return
    state = "complete" if r["source_complete"] else f"truncated at byte {r['stopped_at_byte']} ({r['stop_reason']})"
    click.echo(f"recovered {r['messages']} messages and {r['metadata_records']} metadata records into "
               f"{r['output']}; source {state}, {r['lost_bytes']} bytes unreadable")
    for topic, n in sorted(r["channels"].items()):
        click.echo(f"  {topic:40s} {n:>9d}")
