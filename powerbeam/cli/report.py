"""``powerbeam report``: figures and a text summary of a recording."""

from __future__ import annotations

import json

import click


@click.command("report")
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("-o", "--out-dir", type=click.Path(file_okay=False), default=None,
              help="folder for the figures (default: <file>_report/)")
@click.option("--channels", default=None, help="control channels to plot, e.g. 0,1,19 (default: first 6)")
@click.option("--json", "as_json", is_flag=True)
def report_command(file: str, out_dir: str | None, channels: str | None, as_json: bool) -> None:
    """Figures (metric, controls, PVA snapshots, latency) and a text summary of a recording."""
    from recorder.report import format_report, report

    chosen = None
    if channels:
        try:
            chosen = [int(c) for c in channels.split(",")]
        except ValueError:
            raise click.BadParameter(f"{channels!r} is not a comma-separated list of integers",
                                     param_hint="--channels") from None
    s = report(file, out_dir, chosen)
    click.echo(json.dumps(s, indent=2) if as_json else format_report(s))
