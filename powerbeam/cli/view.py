"""``powerbeam view``: a rig's live traffic served to Foxglove (the shell around powerbeam.view.ViewBridge)."""

from __future__ import annotations

import json

import click

from powerbeam.cli.options import Link, config_option, node_option, service_model, summary_options, transport_options
from powerbeam.view import ViewBridge, ViewConfig, exposure_warning, lower_priority, parse_address


@click.command("view")
@transport_options(default_connect=("tcp/127.0.0.1:7447",), listen_flag="--zenoh-listen")
@click.option("--listen", "address", default="127.0.0.1:8765", show_default=True, metavar="HOST:PORT",
              help="WebSocket address for Foxglove (loopback unless you mean it: the WebSocket has no "
                   "authentication; port 0: any free port)")
@click.option("--image-rate", type=click.FloatRange(min=0, min_open=True), default=30.0, show_default=True,
              help="at most this many PVA images per second (newest frame wins)")
@click.option("--every-frame", is_flag=True,
              help="subscribe to every frame (J at the loop's rate; the view then receives every frame in full, "
                   "which costs the loop CPU) instead of asking the plant for its latest frame per image period")
@click.option("--backlog", type=click.IntRange(min=1), default=1024, show_default=True,
              help="messages buffered per client before its oldest are dropped (bounds a stalled client's memory)")
@click.option("--nice", type=click.IntRange(0, 19), default=19, show_default=True,
              help="the bridge's CPU niceness: at 19 it runs in what the loop's processes leave")
@node_option("view")
@summary_options("the bridge's summary", quiet="print only the ready line")
@config_option("view (powerbeam.view.ViewConfig)")
@click.pass_context
def view_command(ctx: click.Context, link: Link, config_path: str | None, as_json: bool, quiet: bool,
                 **flags) -> None:
    """Serve powerbeam/<rig>/** live to Foxglove (Open connection > Foxglove WebSocket) until stopped (Ctrl-C)."""
    if config_path:
        config = service_model(ctx, ViewConfig, config_path)
    else:
        host, port = parse_address(flags["address"])
        config = ViewConfig(rig=link.rig, node=flags["node"], host=host, port=port, image_rate_hz=flags["image_rate"],
                            every_frame=flags["every_frame"], backlog=flags["backlog"], nice=flags["nice"],
                            summary_path=flags["summary_path"], transport=link.transport)
    warning = exposure_warning(config.host)
    if warning:
        click.echo(warning, err=True)
    lower_priority(config.nice)  # before the session and the server start their threads: they inherit it

    def ready(url: str) -> None:
        lower_priority(config.nice)  # any thread a library started from a thread of its own
        click.echo(f"ready {url}")

    summary = ViewBridge(config, on_ready=ready).serve(link.parent_pid)
    if not quiet:
        click.echo(json.dumps(summary, indent=2) if as_json else
                   f"view served {summary.get('frames', 0)} frames, {summary.get('images', 0)} images on "
                   f"{summary['url']}")
