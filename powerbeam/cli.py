"""The ``powerbeam`` console command.

The root group, ``controller`` and ``run`` are here; the other verbs are in
powerbeam/*_cli.py (plant, record/replay/report/recover, bench, conformance,
router, security) and powerbeam/experiments/cli.py. User errors print one line
and exit non-zero; tracebacks are for bugs only.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import click
from click.core import ParameterSource

from controller.registry import CONTROLLERS
from controller.service import ControllerService, ControllerServiceConfig
from plant.scenarios import SCENARIOS, parse_overrides
from powerbeam.bench_cli import bench_group
from powerbeam.config import RunConfig, apply_overrides, load_run_config, route_settings
from powerbeam.conformance_cli import conformance_command
from powerbeam.experiments.cli import experiment_command
from powerbeam.fakes.cli import fake_group
from powerbeam.launcher import launch
from powerbeam.options import (
    config_option,
    make_transport,
    make_wait,
    service_model,
    train_exchanges_option,
    transport_options,
    wait_options,
    zenoh_threads_option,
)
from powerbeam.plant_cli import plant_command
from powerbeam.recorder_cli import record_command, recover_command, replay_command, report_command
from powerbeam.router_cli import router_command
from powerbeam.security_cli import security_group
from protocol.errors import UserError


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="powerbeam")
def cli() -> None:
    """powerbeam: hardware-in-the-loop adaptive laser power beaming over Zenoh.

    Run `powerbeam run` for the default scenario (plant and SPGD controller as
    separate processes on loopback), or start `powerbeam plant` and
    `powerbeam controller` yourself, on one machine or several.
    """


cli.add_command(plant_command)
for command in (record_command, replay_command, report_command, recover_command, bench_group, conformance_command,
                router_command, security_group, experiment_command, fake_group):
    cli.add_command(command)


@cli.command("controller")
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
@click.option("--node", default="controller", show_default=True, help="node name (liveliness and status keys)")
@click.option("--set", "settings", multiple=True, metavar="KEY=VALUE", help="controller setting (repeatable)")
@click.option("--summary", "summary_path", type=click.Path(dir_okay=False), default=None,
              help="write the run summary as JSON to this file")
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")
@click.option("--quiet", is_flag=True, help="print nothing (use with --summary)")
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
def controller_command(ctx, rig, listen, connect, zenoh_config, zenoh_mode, zenoh_threads,
                       parent_pid, name, exchanges, seed,
                       budget_us, wait_for, wait_timeout, node, settings, summary_path, as_json, quiet, duration,
                       warmup, samples_path, train_exchanges, load_path, save_path, spin_us, cpus, config_path):
    """Run a controller against a live plant until it has done --exchanges."""
    if config_path:
        config = service_model(ctx, ControllerServiceConfig, config_path)
    else:
        overrides = parse_overrides(settings)
        if train_exchanges is not None:
            overrides["train_exchanges"] = train_exchanges
        config = ControllerServiceConfig(
            rig=rig, node=node, controller=name, overrides=overrides, seed=seed, load_path=load_path,
            save_path=save_path, exchanges=exchanges or None, budget_us=budget_us, wait_for=tuple(wait_for),
            wait_timeout_s=wait_timeout, summary_path=summary_path, duration_s=duration,
            warmup_exchanges=warmup, samples_path=samples_path,
            transport=make_transport(listen, connect, zenoh_config, zenoh_mode, zenoh_threads),
            wait=make_wait(spin_us, cpus))
    summary = ControllerService(config).serve(parent_pid)
    if not quiet:
        click.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))


@cli.command("status")
@transport_options(default_connect=("tcp/127.0.0.1:7447",))
@click.option("--timeout", type=click.FloatRange(min=0.1), default=2.0, show_default=True,
              help="seconds to look for nodes")
@click.option("--json", "as_json", is_flag=True)
def status_command(rig, listen, connect, zenoh_config, zenoh_mode, zenoh_threads, parent_pid, timeout, as_json):
    """Live nodes of a rig: state, rates and counters."""
    from protocol.status import format_status, rig_status

    entries = rig_status(rig, make_transport(listen, connect, zenoh_config, zenoh_mode, zenoh_threads), timeout)
    click.echo(json.dumps(entries, indent=2) if as_json else format_status(rig, entries))


@cli.command("soak")
@click.option("--duration", type=click.FloatRange(min=1), default=600.0, show_default=True, help="seconds")
@click.option("--out", "-o", default="soak.mcap", show_default=True, help="recording (rotated every GB)")
@click.option("--grid", type=click.IntRange(min=8), default=64, show_default=True,
              help="tracking grid (pixels per side): 64 keeps a 10-minute recording near 10 GB")
@click.option("--compression", type=click.Choice(["zstd", "lz4", "none"]), default="zstd", show_default=True)
@click.option("--warmup", type=click.FloatRange(min=0), default=None,
              help="seconds before memory is first measured [default: a quarter of the run, 5 s to half of it]")
@click.option("--keep", is_flag=True, help="keep the recording after the audit")
@click.option("--json", "as_json", is_flag=True)
def soak_command(duration, out, grid, compression, warmup, keep, as_json):
    """Long run at full rate with the recorder; then audit sequence numbers and memory growth."""
    from powerbeam.soak import format_soak, soak

    if warmup is not None and warmup >= duration:
        raise click.UsageError(f"--warmup {warmup:g} s leaves nothing of a {duration:g} s soak to measure")
    r = soak(duration, out=out, grid=grid, compression=compression, warmup_s=warmup, keep=keep,
             progress=lambda m: click.echo(f"[soak] {m}", err=True))
    click.echo(json.dumps(r, indent=2) if as_json else format_soak(r))
    if not r["passed"]:
        raise SystemExit(1)


@cli.command("control")
@transport_options(default_connect=("tcp/127.0.0.1:7447",))
@click.argument("action", type=click.Choice(["status", "train", "save", "load"]))
@click.argument("value", required=False)
@click.option("--node", default="controller", show_default=True, help="the controller node to ask")
@click.option("--timeout", type=click.FloatRange(min=0.1), default=5.0, show_default=True)
@click.option("--json", "as_json", is_flag=True)
def control_command(rig, listen, connect, zenoh_config, zenoh_mode, zenoh_threads,
                    parent_pid, action, value, node, timeout,
                    as_json):
    """Runtime requests to a controller: status | train on|off | save PATH | load PATH."""
    from protocol.control import ask

    if action == "train" and value not in ("on", "off"):
        raise click.BadParameter("train needs on or off", param_hint="VALUE")
    if action in ("save", "load") and not value:
        raise click.BadParameter(f"{action} needs a PATH (on the controller's host)", param_hint="VALUE")
    reply = ask(rig, node, make_transport(listen, connect, zenoh_config, zenoh_mode, zenoh_threads), action,
                training=value == "on", path=value if action in ("save", "load") else "", timeout_s=timeout)
    if as_json:
        click.echo(json.dumps(reply.__dict__, indent=2))
    else:
        click.echo(f"{node}: {reply.message} (controller {reply.controller}, phase {reply.phase}, training "
                   f"{'on' if reply.training else 'off'})")
    if not reply.ok:
        raise SystemExit(1)


RUN_FLAGS = {
    "scenario": "plant.scenario", "preset": "plant.preset", "mode": "plant.mode", "frame_rate": "plant.frame_rate_hz",
    "name": "controller.name", "exchanges": "controller.exchanges", "budget_us": "controller.budget_us",
    "train_exchanges": "controller.train_exchanges", "duration": "controller.duration_s",
    "load_path": "controller.load", "save_path": "controller.save",
    "seed": "seed", "rig": "rig", "zenoh_config": "zenoh_config",
    "zenoh_threads": "zenoh_threads", "timeout": "timeout_s",
    "out": "recorder.out", "compression": "recorder.compression",
}
"""``powerbeam run`` flag -> the RunConfig field it sets (given on the command line, it overrides --config)."""


@cli.command("run")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="a RunConfig as TOML or JSON (docs/api.md, powerbeam.config; every experiment run directory has "
                   "one); flags and --set given here override it")
@click.option("--scenario", type=click.Choice(sorted(SCENARIOS)), default="tracking", show_default=True)
@click.option("--preset", default=None, help="scenario preset (beam: fast | paper)")
@click.option("--controller", "name", type=click.Choice(sorted(CONTROLLERS)), default="spgd", show_default=True)
@click.option("--exchanges", "--iterations", "exchanges", type=click.IntRange(min=1), default=3000,
              show_default=True, help="command/frame exchanges (one SPGD update takes two; --iterations: the old name)")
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
@train_exchanges_option
@click.option("--load", "load_path", type=click.Path(dir_okay=False, exists=True), default=None,
              help="AI controllers: start from a saved network")
@click.option("--save", "save_path", type=click.Path(dir_okay=False), default=None,
              help="AI controllers: save the network when the run ends")
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")
@click.pass_context
def run_command(ctx, config_path, settings, no_record, as_json, **flags):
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
    config.check()
    summary = launch(config)
    click.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))


def _fmt(value: float, digits: int = 3) -> str:
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def format_summary(s: dict) -> str:
    """The human run summary."""
    lines = [
        f"powerbeam run: scenario {s.get('scenario')} ({s.get('mode')}), controller {s.get('controller')}, "
        f"seed {s.get('seed')}",
        f"  exchanges    {s['exchanges']} ({s.get('updates', 0)} updates) in {s.get('wall_s', 0):.2f} s "
        f"= {s.get('exchanges_per_s', 0):.0f} /s",
        f"  metric J     mean {_fmt(s['mean_metric'])}, final {_fmt(s['final_metric'])}, "
        f"second half {_fmt(s.get('mean_metric_second_half'))}",
    ]
    for p in s.get("phases", []):
        lines.append(f"  phase        {p['name']}: {p['exchanges']} exchanges, mean J {_fmt(p['mean_metric'])}")
    lines.append(
        f"  loop RTT     p50 {_fmt(s.get('rtt_p50_us'), 0)} us, p99 {_fmt(s.get('rtt_p99_us'), 0)} us, "
        f"max {_fmt(s.get('rtt_max_us'), 0)} us, jitter {_fmt(s.get('jitter_us'), 0)} us"
    )
    lines.append(
        f"  compute      p50 {_fmt(s.get('compute_p50_us'), 0)} us, p99 {_fmt(s.get('compute_p99_us'), 0)} us; "
        f"overruns {s.get('overruns', 0)} (budget {_fmt(s.get('budget_us'), 0)} us)"
    )
    diag = s.get("diagnostics") or {}
    for phase in ("train", "inference"):
        d = diag.get(phase)
        if d:
            unit = "rad RMS/px" if s.get("scenario") == "beam" else "units/px"
            lines.append(
                f"  AI {phase:9}  image sensitivity {_fmt(d['image_sensitivity'], 4)} {unit} (tilt gain "
                f"{_fmt(d['tilt_gain_ratio'], 2)} x {_fmt(diag.get('reference_tilt_gain'), 3)}), image share "
                f"{_fmt(d['image_share'], 2)}, dead features {_fmt(d['dead_features'], 1)} of {d['features']}"
                + (f", bias share {_fmt(d['bias_share'], 2)}" if "bias_share" in d else ""))
    extra = {k: s[k] for k in ("stale_frames", "safe_frames", "protocol_errors", "resends") if s.get(k)}
    if extra:
        lines.append("  anomalies    " + ", ".join(f"{k} {v}" for k, v in extra.items()))
    rec = s.get("recording")
    if rec:
        counts = ", ".join(f"{t.rsplit('/', 1)[-1] if '/status/' not in t else t.split('/', 2)[-1]} {c['messages']}"
                           for t, c in sorted(rec["channels"].items()))
        lines.append(f"  recording    {', '.join(rec['files'])}: {rec['messages']} messages ({counts})")
        if rec["dropped"]:
            lines.append(f"  WARNING      recorder dropped {rec['dropped']} messages: " + ", ".join(
                f"{t} {c['dropped']}" for t, c in rec["channels"].items() if c["dropped"]))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Console entry point: click parsing plus one-line reports of user errors."""
    try:
        cli.main(args=argv, prog_name="powerbeam", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("powerbeam: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except UserError as exc:  # every package's user-facing errors (protocol.errors.UserError)
        click.echo(f"powerbeam: error: {exc}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        click.echo("powerbeam: interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
