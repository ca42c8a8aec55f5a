"""``powerbeam run``: plant, controller and recorder as separate processes over Zenoh, then a summary."""

from __future__ import annotations

import json
from pathlib import Path

import click
from click.core import ParameterSource

from controller.registry import CONTROLLERS
from plant.scenarios import SCENARIOS
from powerbeam.cli.options import train_exchanges_option, zenoh_threads_option
from powerbeam.cli.summary import format_summary
from powerbeam.config import RunConfig, apply_overrides, load_run_config, route_settings
from powerbeam.launcher import launch
from powerbeam.view import exposure_warning, parse_address

RUN_FLAGS = {
    "scenario": "plant.scenario", "preset": "plant.preset", "driver": "plant.driver", "mode": "plant.mode",
    "frame_rate": "plant.frame_rate_hz",
    "name": "controller.name", "exchanges": "controller.exchanges", "budget_us": "controller.budget_us",
    "train_exchanges": "controller.train_exchanges", "duration": "controller.duration_s",
    "load_path": "controller.load", "save_path": "controller.save",
    "seed": "seed", "rig": "rig", "zenoh_config": "zenoh_config",
    "zenoh_threads": "zenoh_threads", "timeout": "timeout_s",
    "out": "recorder.path", "compression": "recorder.writer.compression",
    "view": "view.enabled", "view_listen": "view.listen", "view_image_rate": "view.image_rate_hz",
    "view_every_frame": "view.every_frame",
}
"""``powerbeam run`` flag -> the RunConfig field it sets (given on the command line, it overrides --config)."""


@click.command("run")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="a RunConfig as TOML or JSON (docs/api.md, powerbeam.config; every experiment run directory has "
                   "one); flags and --set given here override it")
@click.option("--scenario", type=click.Choice(sorted(SCENARIOS)), default="tracking", show_default=True)
@click.option("--preset", default=None, help="scenario preset (beam: fast | paper)")
@click.option("--driver", default=None, metavar="MODULE:CLASS",
              help="a hardware driver's plant (a plant.rig.Rig subclass) instead of the scenario; --set plant.KEY=V "
                   "go to its constructor (docs/hardware.md)")
@click.option("--controller", "name", type=click.Choice(sorted(CONTROLLERS)), default="spgd", show_default=True)
@click.option("--exchanges", "--iterations", "exchanges", type=click.IntRange(min=0), default=3000,
              show_default=True, help="command/frame exchanges (one SPGD update takes two; 0: until --duration; "
                                      "--iterations: the old name)")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--mode", type=click.Choice(["lockstep", "freerun"]), default="lockstep", show_default=True)
@click.option("--frame-rate", type=click.FloatRange(min=0, min_open=True), default=1000.0, show_default=True,
              help="free-run frame rate, Hz")
@click.option("--budget-us", type=click.FloatRange(min=0, min_open=True), default=None,
              help="controller compute budget per exchange, microseconds [default: 500, 2500 for AI]")
@click.option("--rig", default="sim", show_default=True, help="rig name")
@click.option("--set", "settings", multiple=True, metavar="plant.KEY=V|controller.KEY=V",
              help="scenario or controller setting (repeatable), e.g. plant.trajectory=gauss")
@click.option("--zenoh-config", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Zenoh config file passed to every process")
@zenoh_threads_option("every process")
@click.option("--timeout", type=click.FloatRange(min=1), default=600.0, show_default=True,
              help="give up after this many seconds")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), default=None,
              help="stop after this many seconds of loop (whichever comes first with --exchanges)")
@click.option("--out", "-o", default="run.mcap", show_default=True, help="MCAP recording of the run")
@click.option("--no-record", is_flag=True, help="do not start the recorder")
@click.option("--compression", type=click.Choice(["none", "lz4", "zstd"]), default="none", show_default=True,
              help="recording compression (none keeps up with the fastest loop)")
@click.option("--view", is_flag=True, help="serve the run live to Foxglove (powerbeam view beside the others)")
@click.option("--view-listen", default="127.0.0.1:8765", show_default=True, metavar="HOST:PORT",
              help="the live view's WebSocket address (ws://HOST:PORT in Foxglove)")
@click.option("--view-image-rate", type=click.FloatRange(min=0, min_open=True), default=30.0, show_default=True,
              help="the live view's PVA images per second, at most")
@click.option("--view-every-frame", is_flag=True,
              help="the live view takes every frame (J at the loop's rate; costs the loop CPU)")
@train_exchanges_option
@click.option("--load", "load_path", type=click.Path(dir_okay=False, exists=True), default=None,
              help="AI controllers: start from a saved network")
@click.option("--save", "save_path", type=click.Path(dir_okay=False), default=None,
              help="AI controllers: save the network when the run ends")
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")
@click.pass_context
def run_command(ctx: click.Context, config_path: str | None, settings: tuple[str, ...], no_record: bool,
                as_json: bool, **flags) -> None:
    """Run plant and controller as separate processes over Zenoh on loopback, then print a summary."""
    config = load_run_config(config_path) if config_path else RunConfig()
    given = {RUN_FLAGS[k]: v for k, v in flags.items()
             if ctx.get_parameter_source(k) is ParameterSource.COMMANDLINE}
    if no_record:
        given["recorder.enabled"] = False
    for key in ("controller.load", "controller.save"):
        if given.get(key):
            given[key] = str(Path(given[key]).resolve())
    config = apply_overrides(config, given, route_settings(settings))
    if not config.controller.exchanges and not config.controller.duration_s:
        raise click.UsageError("--exchanges 0 runs until --duration: give one")
    config.check()
    if config.view.enabled:
        warning = exposure_warning(parse_address(config.view.listen)[0])
        if warning:
            click.echo(warning, err=True)
    summary = launch(config, on_start=lambda _children: click.echo(
        f"live view: ws://{config.view.listen} (Foxglove: Open connection > Foxglove WebSocket)", err=True)
        if config.view.enabled else None)
    click.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))
