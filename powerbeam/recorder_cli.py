"""``powerbeam record``, ``replay``, ``report`` and ``recover``."""

from __future__ import annotations

import json

import click

from powerbeam.options import config_option, make_transport, service_model, transport_options
from recorder.service import RecorderService, RecorderServiceConfig
from recorder.writer import COMPRESSIONS, Compression, WriterConfig


@click.command("record")
@transport_options(default_connect=("tcp/127.0.0.1:7447",))
@click.option("--out", "-o", "path", default="run.mcap", show_default=True,
              help="MCAP file to write (an existing file is never overwritten: run.1.mcap, ...)")
@click.option("--compression", type=click.Choice(sorted(COMPRESSIONS)), default="none", show_default=True,
              help="chunk compression: none keeps up with the fastest loop; zstd halves tracking files "
                   "(PVA speckle barely compresses) at ~1000 frames/s")
@click.option("--chunk-interval", type=click.FloatRange(min=0, min_open=True), default=1.0, show_default=True,
              help="close a chunk at least this often, seconds (crash-safety horizon)")
@click.option("--preview-hz", type=click.FloatRange(min=0), default=10.0, show_default=True,
              help="rate of foxglove.RawImage previews of the PVA frames (0 = none)")
@click.option("--rotate-s", type=click.FloatRange(min=0, min_open=True), default=None,
              help="start a new file after this many seconds")
@click.option("--rotate-mb", type=click.FloatRange(min=0, min_open=True), default=None,
              help="start a new file after this many MB")
@click.option("--node", default="recorder", show_default=True, help="node name")
@click.option("--expect", multiple=True, metavar="NODE",
              help="announce only once this node has registered the recording subscription (repeatable)")
@click.option("--summary", "summary_path", type=click.Path(dir_okay=False), default=None,
              help="write the recording summary as JSON to this file")
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")
@click.option("--quiet", is_flag=True, help="print nothing (use with --summary)")
@config_option("recorder (recorder.service.RecorderServiceConfig)")
@click.pass_context
def record_command(ctx, rig, listen, connect, zenoh_config, zenoh_mode, zenoh_threads,
                   parent_pid, path, compression, chunk_interval,
                   preview_hz, rotate_s, rotate_mb, node, expect, summary_path, as_json, quiet, config_path):
    """Record everything under powerbeam/<rig>/** to MCAP until stopped (Ctrl-C)."""
    if config_path:
        config = service_model(ctx, RecorderServiceConfig, config_path)
    else:
        writer = WriterConfig(compression=Compression(compression), chunk_interval_s=chunk_interval,
                              preview_hz=preview_hz, rotate_s=rotate_s,
                              rotate_bytes=int(rotate_mb * 1e6) if rotate_mb else None)
        config = RecorderServiceConfig(
            rig=rig, node=node, path=path, writer=writer, expect=tuple(expect), summary_path=summary_path,
            transport=make_transport(listen, connect, zenoh_config, zenoh_mode, zenoh_threads))
    summary = RecorderService(config).serve(parent_pid)
    if not quiet:
        click.echo(json.dumps(summary, indent=2) if as_json else format_recording(summary))


def format_recording(s: dict) -> str:
    lines = [f"recorded {s['messages']} messages ({s['bytes'] / 1e6:.1f} MB) to {', '.join(s['files'])}"]
    for topic, c in sorted(s["channels"].items()):
        drop = f", {c['dropped']} DROPPED" if c["dropped"] else ""
        lines.append(f"  {topic:40s} {c['messages']:>9d}{drop}")
    if s["dropped"]:
        lines.append(f"  WARNING: {s['dropped']} messages dropped")
    for e in s.get("errors", []):
        lines.append(f"  error: {e}")
    return "\n".join(lines)


@click.command("recover")
@click.argument("broken", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="the repaired file to write")
@click.option("--json", "as_json", is_flag=True)
def recover_command(broken, output, as_json):
    """Rewrite a truncated recording (e.g. after kill -9) into a valid, indexed MCAP file."""
    from recorder.recover import recover

    r = recover(broken, output)
    if as_json:
        click.echo(json.dumps(r, indent=2))
        return
    state = "complete" if r["source_complete"] else f"truncated at byte {r['stopped_at_byte']} ({r['stop_reason']})"
    click.echo(f"recovered {r['messages']} messages and {r['metadata_records']} metadata records into "
               f"{r['output']}; source {state}, {r['lost_bytes']} bytes unreadable")
    for topic, n in sorted(r["channels"].items()):
        click.echo(f"  {topic:40s} {n:>9d}")


@click.command("replay")
@transport_options(default_listen=("tcp/127.0.0.1:7448",))
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--speed", default="1", show_default=True, help="time scale (2 = twice as fast) or 'max'")
@click.option("--loop", is_flag=True, help="replay again and again until Ctrl-C")
@click.option("--topic", "topics", multiple=True, metavar="GLOB", help="only topics matching (repeatable)")
@click.option("--rename-rig", default=None, help="publish under powerbeam/<NAME>/... instead")
@click.option("--wait-for", multiple=True, metavar="NODE",
              help="start only when this node of the target rig is alive (repeatable)")
@click.option("--controller", "controller", default=None,
              help="instead of publishing: re-run this controller open loop on the recorded frames")
@click.option("--seed", type=click.IntRange(min=0), default=None, help="controller seed (default: the run's)")
@click.option("--set", "settings", multiple=True, metavar="KEY=VALUE", help="controller setting (repeatable)")
@click.option("--fail-above", type=float, default=None,
              help="with --controller: exit 1 if any command differs by more than this")
@click.option("--json", "as_json", is_flag=True)
def replay_command(rig, listen, connect, zenoh_config, zenoh_mode, zenoh_threads, parent_pid, file, speed, loop, topics,
                   rename_rig, wait_for, controller, seed, settings, fail_above, as_json):
    """Republish a recording onto Zenoh with its timing, or re-evaluate a controller on it (--controller)."""
    from plant.scenarios import parse_overrides
    from powerbeam.reevaluate import reevaluate
    from recorder.reading import RecordingError
    from recorder.replay import republish

    if controller:
        r = reevaluate(file, controller, seed=seed, overrides=parse_overrides(settings))
        if as_json:
            click.echo(json.dumps(r, indent=2))
        else:
            verdict = "reproduced exactly" if r["exact"] else f"max |diff| {r['max_abs_diff_all']:.3g}"
            click.echo(f"{controller} (seed {r['seed']}) on {file}: {r['commands_compared']} of "
                       f"{r['commands_recorded']} recorded commands compared, {verdict}, "
                       f"{r['kind_mismatches']} kind mismatches")
            worst = sorted(zip(r["max_abs_diff"], r["channels"], strict=True), reverse=True)[:5]
            if not r["exact"]:
                click.echo("  largest per channel: " + ", ".join(f"{n} {d:.3g}" for d, n in worst))
        if fail_above is not None and r["max_abs_diff_all"] > fail_above:
            raise SystemExit(1)
        return
    try:
        scale = None if speed == "max" else float(speed)
    except ValueError:
        raise click.BadParameter(f"{speed!r} is not a number or 'max'", param_hint="--speed") from None
    if scale is not None and scale <= 0:
        raise RecordingError(f"speed must be > 0 (or max), got {speed}")
    stop = {"now": False}

    import signal

    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("now", True))
    try:
        transport = make_transport(listen, connect, zenoh_config, zenoh_mode, zenoh_threads)
        r = republish(file, transport, speed=scale, loop=loop,
                      topics=list(topics) or None, rig=rename_rig, stop=lambda: stop["now"],
                      wait_for=tuple(wait_for))
    except KeyboardInterrupt:
        click.echo("replay: interrupted", err=True)
        raise SystemExit(130) from None
    if as_json:
        click.echo(json.dumps(r, indent=2))
    else:
        total = sum(r["published"].values())
        click.echo(f"replayed {total} messages from {file} ({r['passes']} pass(es))")
        for topic, n in sorted(r["published"].items()):
            click.echo(f"  {topic:40s} {n:>9d}")


@click.command("report")
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("-o", "--out-dir", type=click.Path(file_okay=False), default=None,
              help="folder for the figures (default: <file>_report/)")
@click.option("--channels", default=None, help="control channels to plot, e.g. 0,1,19 (default: first 6)")
@click.option("--json", "as_json", is_flag=True)
def report_command(file, out_dir, channels, as_json):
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
