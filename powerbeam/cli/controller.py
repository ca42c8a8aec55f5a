"""``powerbeam controller``: run a controller against a live plant (the shell around ControllerService)."""

from __future__ import annotations

import json

import click

from controller.registry import CONTROLLERS
from controller.service import ControllerService, ControllerServiceConfig
from plant.scenarios import parse_overrides
from powerbeam.cli.options import (
    Link,
    config_option,
    node_option,
    service_model,
    summary_options,
    train_exchanges_option,
    transport_options,
    wait_options,
)
from powerbeam.cli.summary import format_summary
from protocol.session import WaitConfig

FIELDS = {"name": "name", "seed": "seed", "budget_us": "budget_us", "wait_timeout": "wait_timeout_s",
          "node": "node", "summary_path": "summary_path", "duration": "duration_s", "warmup": "warmup_exchanges",
          "samples_path": "samples_path", "load_path": "load", "save_path": "save",
          "train_exchanges": "train_exchanges"}
"""Flags that set a ControllerServiceConfig field one to one (flag -> field)."""


@click.command("controller")
@transport_options(default_connect=("tcp/127.0.0.1:7447",))
@click.option("--controller", "name", type=click.Choice(sorted(CONTROLLERS)), default="spgd", show_default=True)
@click.option("--exchanges", "--iterations", "exchanges", type=click.IntRange(min=0), default=1000,
              show_default=True, help="command/frame exchanges (--iterations: the old name); 0 = until stopped")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--budget-us", type=click.FloatRange(min=0, min_open=True), default=None,
              help="compute budget per exchange (frame in -> command out), microseconds "
                   "[default: 500, 2500 for AI controllers]")
@click.option("--wait-for", multiple=True, metavar="NODE", help="also wait for this node to be alive (repeatable)")
@click.option("--wait-timeout", type=click.FloatRange(min=0), default=30.0, show_default=True,
              help="seconds to wait for the plant and --wait-for nodes")
@node_option("controller")
@click.option("--set", "settings", multiple=True, metavar="KEY=VALUE", help="controller setting (repeatable)")
@summary_options("the run summary")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), default=None,
              help="stop after this many seconds of loop")
@click.option("--warmup", type=click.IntRange(min=0), default=0, show_default=True,
              help="exchanges left out of the latency statistics")
@click.option("--samples", "samples_path", type=click.Path(dir_okay=False), default=None, hidden=True)
@train_exchanges_option
@click.option("--load", "load_path", type=click.Path(dir_okay=False, exists=True), default=None,
              help="start from a saved AI controller (its config and weights)")
@click.option("--save", "save_path", type=click.Path(dir_okay=False), default=None,
              help="save the AI controller (weights + config) when the run ends")
@wait_options
@config_option("controller (controller.service.ControllerServiceConfig)")
@click.pass_context
def controller_command(ctx: click.Context, link: Link, wait: WaitConfig, config_path: str | None, as_json: bool,
                       quiet: bool, **flags) -> None:
    """Run a controller against a live plant until it has done --exchanges."""
    if config_path:
        config = service_model(ctx, ControllerServiceConfig, config_path)
    else:
        config = ControllerServiceConfig(
            rig=link.rig, settings=parse_overrides(flags["settings"]), exchanges=flags["exchanges"] or None,
            wait_for=tuple(flags["wait_for"]),
            transport=link.transport, wait=wait, **{field: flags[flag] for flag, field in FIELDS.items()})
    summary = ControllerService(config).serve(link.parent_pid)
    if not quiet:
        click.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))
