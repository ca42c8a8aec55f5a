"""``powerbeam plant``: run an emulated rig behind the protocol (the shell around PlantService)."""

from __future__ import annotations

import click

from plant.scenarios import SCENARIOS, Scenario, parse_overrides
from plant.service import PlantConfig, PlantService, PlantServiceConfig, SafeAction
from powerbeam.cli.options import (
    Link,
    config_option,
    node_option,
    service_model,
    transport_options,
    wait_options,
)
from protocol.messages import TimingMode
from protocol.session import WaitConfig


@click.command("plant")
@transport_options(default_listen=("tcp/127.0.0.1:7447",))
@click.option("--scenario", type=click.Choice(sorted(SCENARIOS)), default="tracking", show_default=True)
@click.option("--preset", default=None, help="scenario preset (beam: fast | paper)")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--mode", type=click.Choice([m.value for m in TimingMode]), default="lockstep", show_default=True,
              help="lockstep: one frame per command; freerun: fixed frame rate")
@click.option("--frame-rate", type=click.FloatRange(min=0, min_open=True), default=1000.0, show_default=True,
              help="free-run frame rate, Hz")
@node_option("plant")
@click.option("--set", "settings", multiple=True, metavar="KEY=VALUE", help="scenario setting (repeatable)")
@click.option("--budget-us", type=click.FloatRange(min=0, min_open=True), default=500.0, show_default=True,
              help="free-run: a frame is answered in time if its command arrives within this many microseconds")
@click.option("--summary", "summary_path", type=click.Path(dir_okay=False), default=None,
              help="write the plant's summary (counters, free-run command age) as JSON on exit")
@click.option("--watchdog-ms", type=click.FloatRange(min=0, min_open=True), default=None,
              help="free-run: safe state after this long without a valid command (default 5 frame periods, >= 20 ms)")
@click.option("--safe-action", type=click.Choice(["safe", "hold"]), default="safe", show_default=True,
              help="safe state: apply the rig's safe command, or hold the last valid one")
@wait_options
@config_option("plant (plant.service.PlantConfig)")
@click.option("--driver", default=None, metavar="MODULE:CLASS",
              help="run a hardware driver (a plant.rig.Rig subclass) instead of an emulated scenario; "
                   "--set KEY=VALUE go to its constructor (docs/hardware.md)")
@click.pass_context
def plant_command(ctx: click.Context, link: Link, wait: WaitConfig, config_path: str | None, **flags) -> None:
    """Run an emulated rig (tracking or beam) or a hardware driver as a plant service until stopped (Ctrl-C)."""
    if config_path:
        config = service_model(ctx, PlantConfig, config_path)
    else:
        f = flags
        service = PlantServiceConfig(rig=link.rig, node=f["node"], mode=TimingMode(f["mode"]),
                                     frame_rate_hz=f["frame_rate"], budget_us=f["budget_us"],
                                     summary_path=f["summary_path"], safe_action=SafeAction(f["safe_action"]),
                                     watchdog_s=f["watchdog_ms"] / 1e3 if f["watchdog_ms"] else None,
                                     transport=link.transport, wait=wait)
        config = PlantConfig(scenario=Scenario(f["scenario"]), preset=f["preset"], seed=f["seed"],
                             settings=parse_overrides(f["settings"]), driver=f["driver"], service=service)
    PlantService(config.build_rig(), config.service).serve(link.parent_pid)
