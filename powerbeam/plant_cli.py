"""``powerbeam plant``: run an emulated rig behind the protocol (the shell around PlantService)."""

from __future__ import annotations

import click

from plant.scenarios import SCENARIOS, make_rig, parse_overrides
from plant.service import PlantService, PlantServiceConfig
from protocol.messages import TimingMode
from protocol.session import TransportConfig


def transport_options(default_listen: tuple[str, ...] = (), default_connect: tuple[str, ...] = ()):
    """Click options shared by every service: Zenoh endpoints, mode, config file."""

    def decorate(fn):
        fn = click.option("--parent-pid", type=int, default=None, hidden=True)(fn)
        fn = click.option("--zenoh-mode", type=click.Choice(["peer", "client", "router"]), default="peer",
                          show_default=True, help="Zenoh session mode")(fn)
        fn = click.option("--zenoh-config", type=click.Path(exists=True, dir_okay=False), default=None,
                          help="Zenoh JSON5 config file (endpoints, TLS, access control); flags below override it")(fn)
        fn = click.option("--connect", "connect", multiple=True, default=default_connect, show_default=True,
                          help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")(fn)
        fn = click.option("--listen", "listen", multiple=True, default=default_listen, show_default=True,
                          help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")(fn)
        fn = click.option("--rig", default="sim", show_default=True, help="rig name: keys are powerbeam/<rig>/...")(fn)
        return fn

    return decorate


def make_transport(listen, connect, zenoh_config, zenoh_mode) -> TransportConfig:
    return TransportConfig(mode=zenoh_mode, listen=tuple(listen), connect=tuple(connect), config_file=zenoh_config)


@click.command("plant")
@transport_options(default_listen=("tcp/127.0.0.1:7447",))
@click.option("--scenario", type=click.Choice(sorted(SCENARIOS)), default="tracking", show_default=True)
@click.option("--preset", default=None, help="scenario preset (beam: fast | paper)")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--mode", type=click.Choice([m.value for m in TimingMode]), default="lockstep", show_default=True,
              help="lockstep: one frame per command; freerun: fixed frame rate")
@click.option("--frame-rate", type=click.FloatRange(min=0, min_open=True), default=1000.0, show_default=True,
              help="free-run frame rate, Hz")
@click.option("--node", default="plant", show_default=True, help="node name (liveliness and status keys)")
@click.option("--set", "settings", multiple=True, metavar="KEY=VALUE", help="scenario setting (repeatable)")
@click.option("--budget-us", type=click.FloatRange(min=0, min_open=True), default=500.0, show_default=True,
              help="free-run: a frame is answered in time if its command arrives within this many microseconds")
@click.option("--summary", "summary_path", type=click.Path(dir_okay=False), default=None,
              help="write the plant's summary (counters, free-run command age) as JSON on exit")
@click.option("--watchdog-ms", type=click.FloatRange(min=0, min_open=True), default=None,
              help="free-run: safe state after this long without a valid command (default 5 frame periods, >= 20 ms)")
@click.option("--safe-action", type=click.Choice(["safe", "hold"]), default="safe", show_default=True,
              help="safe state: apply the rig's safe command, or hold the last valid one")
@click.option("--driver", default=None, metavar="MODULE:CLASS",
              help="run a hardware driver (a plant.rig.Rig subclass) instead of an emulated scenario; "
                   "--set KEY=VALUE go to its constructor (docs/hardware.md)")
def plant_command(rig, listen, connect, zenoh_config, zenoh_mode, parent_pid, scenario, preset, seed, mode,
                  frame_rate, node, settings, budget_us, summary_path, watchdog_ms, safe_action, driver):
    """Run an emulated rig (tracking or beam) or a hardware driver as a plant service until stopped (Ctrl-C)."""
    if driver:
        from plant.drivers import load_driver

        device = load_driver(driver, rig_name=rig, settings=parse_overrides(settings))
    else:
        device = make_rig(scenario, preset=preset, overrides=parse_overrides(settings), rig_name=rig, seed=seed)
    service = PlantService(
        device,
        PlantServiceConfig(rig=rig, node=node, mode=TimingMode(mode), frame_rate_hz=frame_rate, budget_us=budget_us,
                           summary_path=summary_path, safe_action=safe_action,
                           watchdog_s=watchdog_ms / 1e3 if watchdog_ms else None,
                           transport=make_transport(listen, connect, zenoh_config, zenoh_mode)),
    )
    service.parent_pid = parent_pid
    service.install_signal_handlers()
    service.run_until_stopped(service.run)
