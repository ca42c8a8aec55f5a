"""``powerbeam control``: runtime requests to a running controller."""

from __future__ import annotations

import json

import click

from powerbeam.cli.options import Link, transport_options


@click.command("control")
@transport_options(default_connect=("tcp/127.0.0.1:7447",))
@click.argument("action", type=click.Choice(["status", "train", "save", "load"]))
@click.argument("value", required=False)
@click.option("--node", default="controller", show_default=True, help="the controller node to ask")
@click.option("--timeout", type=click.FloatRange(min=0.1), default=5.0, show_default=True)
@click.option("--json", "as_json", is_flag=True)
def control_command(link: Link, action: str, value: str | None, node: str, timeout: float, as_json: bool) -> None:
    """Runtime requests to a controller: status | train on|off | save PATH | load PATH."""
    from protocol.control import ask

    if action == "train" and value not in ("on", "off"):
        raise click.BadParameter("train needs on or off", param_hint="VALUE")
    if action in ("save", "load") and not value:
        raise click.BadParameter(f"{action} needs a PATH (on the controller's host)", param_hint="VALUE")
    reply = ask(link.rig, node, link.transport, action, training=value == "on",
                path=value if action in ("save", "load") else "", timeout_s=timeout)
    if as_json:
        click.echo(json.dumps(reply.__dict__, indent=2))
    else:
        click.echo(f"{node}: {reply.message} (controller {reply.controller}, phase {reply.phase}, training "
                   f"{'on' if reply.training else 'off'})")
    if not reply.ok:
        raise SystemExit(1)
