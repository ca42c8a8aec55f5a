"""``powerbeam conformance``: run the protocol conformance suite against a live plant (protocol/conformance/)."""

from __future__ import annotations

import dataclasses
import json

import click

from powerbeam.cli.options import Link, transport_options
from protocol.conformance import format_results, run_conformance


@click.command("conformance")
@transport_options(default_connect=("tcp/127.0.0.1:7447",))
@click.option("--timeout", type=click.FloatRange(min=0.1), default=5.0, show_default=True,
              help="seconds to wait for each reply or frame")
@click.option("--quiet-ms", type=click.FloatRange(min=1), default=500.0, show_default=True,
              help="how long to watch for frames that must not come, milliseconds")
@click.option("--watchdog-ms", type=click.FloatRange(min=0, min_open=True), default=None,
              help="the plant's watchdog (default: 1000 in lockstep, 5 frame periods in free-run)")
@click.option("--json", "as_json", is_flag=True, help="print the results as JSON")
def conformance_command(link: Link, timeout: float, quiet_ms: float, watchdog_ms: float | None,
                        as_json: bool) -> None:
    """Check a live plant against docs/protocol.md; exit 1 if any check fails.

    The suite acts as a controller: the plant must be idle (no other controller),
    and where access control is on, use the controller's identity. It ends by
    sending the safe command.
    """
    rig = link.rig
    results = run_conformance(rig, link.transport, timeout_s=timeout,
                              quiet_s=quiet_ms / 1e3, watchdog_s=watchdog_ms / 1e3 if watchdog_ms else None)
    if as_json:
        click.echo(json.dumps([dataclasses.asdict(r) for r in results], indent=2))
    else:
        click.echo(format_results(results, rig))
    if not all(r.passed for r in results):
        raise SystemExit(1)

