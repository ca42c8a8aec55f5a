"""``powerbeam status``: the live nodes of a rig."""

from __future__ import annotations

import json

import click

from powerbeam.cli.options import Link, transport_options


@click.command("status")
@transport_options(default_connect=("tcp/127.0.0.1:7447",))
@click.option("--timeout", type=click.FloatRange(min=0.1), default=2.0, show_default=True,
              help="seconds to look for nodes")
@click.option("--json", "as_json", is_flag=True)
def status_command(link: Link, timeout: float, as_json: bool) -> None:
    """Live nodes of a rig: state, rates and counters."""
    from protocol.status import format_status, rig_status

    entries = rig_status(link.rig, link.transport, timeout)
    click.echo(json.dumps(entries, indent=2) if as_json else format_status(link.rig, entries))
