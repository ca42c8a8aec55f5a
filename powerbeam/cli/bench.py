"""``powerbeam bench ...``: latency, plant, controller and recorder benchmarks (docs/benchmarks.md)."""

from __future__ import annotations

import json

import click

from powerbeam.cli.options import Link, make_wait, transport_options, wait_options, zenoh_threads_option
from protocol.session import WaitConfig, ZenohThreads


def _progress(quiet: bool):
    return (lambda msg: None) if quiet else (lambda msg: click.echo(f"[bench] {msg}", err=True))


@click.group("bench")
def bench_group() -> None:
    """Benchmarks, each against its physical floor measured in the same run."""


@bench_group.command("latency")
@click.option("--duration", type=click.FloatRange(min=0.2), default=10.0, show_default=True,
              help="seconds per case (the lockstep cases split over --rounds)")
@click.option("--rounds", type=click.IntRange(min=1), default=3, show_default=True,
              help="interleave the lockstep cases in this many rounds (raw, null, SPGD, raw, ...), pooled")
@click.option("--budget-us", type=click.FloatRange(min=0, min_open=True), default=500.0, show_default=True)
@click.option("--freerun-rate", type=click.FloatRange(min=1), default=500.0, show_default=True,
              help="free-run frame rate, Hz")
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False), default=None,
              help="write RTT histograms (log scale) to this PNG")
@click.option("--spin-us", type=click.FloatRange(min=0), default=0.0, show_default=True,
              help="every process (ping, pong, plant, controller) spins on try_recv this long before blocking")
@click.option("--pin", is_flag=True, help="pin the responder (pong, plant) to CPU 0 and the initiator (ping, "
              "controller) to CPU 1")
@zenoh_threads_option("every process (ping, pong, plant, controller)")
@click.option("--breakdown", is_flag=True,
              help="also print where each lockstep exchange's time goes (controller, plant and transport stages)")
@click.option("--json", "as_json", is_flag=True)
@click.option("--quiet", is_flag=True, help="no progress messages")
def latency_command(plot_path: str | None, spin_us: float, pin: bool, zenoh_threads: str, breakdown: bool,
                    as_json: bool, quiet: bool, **case) -> None:
    """Raw Zenoh ping-pong vs the plant<->controller loop (none, SPGD), plus free-run command age."""
    from powerbeam.bench import bench_latency, plot_latency

    wait = make_wait(spin_us, (0, 1) if pin else ())
    result = bench_latency(case["duration"], case["budget_us"], case["freerun_rate"], progress=_progress(quiet),
                           keep_samples=plot_path is not None, rounds=case["rounds"], wait=wait,
                           threads=ZenohThreads(zenoh_threads))
    if plot_path:
        plot_latency(result, plot_path)
        result.pop("samples_us")
        result["plot"] = plot_path
    click.echo(json.dumps(result, indent=2) if as_json else format_latency(result, breakdown))


def format_breakdown(r: dict) -> list[str]:
    """The breakdown table of each loop case: mean us per stage."""
    lines = ["where a lockstep exchange's time goes (mean us per exchange, median over the rounds):"]
    for name in ("loop_null", "loop_spgd"):
        b = r["cases"][name].get("breakdown")
        if b is None:
            lines.append(f"  {name}: no stage times (a service that does not report them)")
            continue
        lines.append(f"  {name}: exchange {b['exchange_us']:.0f} = RTT {b['rtt_mean_us']:.0f} + controller before "
                     f"its put {b['exchange_us'] - b['rtt_mean_us']:.0f}")
        for side in ("controller", "plant"):
            parts = "  ".join(f"{k} {v:.1f}" for k, v in b[f"{side}_us"].items())
            lines.append(f"    {side:10s} {parts}  (sum {sum(b[f'{side}_us'].values()):.1f})")
        lines.append(f"    {'transport':10s} {b['transport_us']:.1f}  (RTT - controller put - plant; raw ping-pong "
                     f"RTT mean {r['cases']['raw']['rtt_mean_us']:.0f})")
        hot = r["cases"][name].get("hot")
        if hot:
            for side in ("controller", "plant"):
                parts = "  ".join(f"{k} {v:.1f}" for k, v in hot[f"{side}_us"].items())
                lines.append(f"    {side + ' hot':10s} {parts}  (sum {sum(hot[f'{side}_us'].values()):.1f}; the same "
                             f"calls in one process, no transport)")
    hot, goal = r["cases"]["loop_spgd"].get("hot"), r["goals"]["p50"]
    if hot:
        lines.append(f"  the p50 goal ({goal:g}x) leaves {(goal - 1) * r['cases']['raw']['rtt_p50_us']:.0f} us "
                     f"({goal - 1:g} x raw p50) for the plant's decode, compute and encode, which take "
                     f"{sum(hot['plant_us'].values()):.0f} us hot in one process")
    return lines


def format_latency(r: dict, breakdown: bool = False) -> str:
    head = f"{'case':10s} {'p50':>7s} {'p90':>7s} {'p99':>7s} {'p99.9':>7s} {'max':>8s} {'mean':>7s} {'jitter':>7s} " \
           f"{'exch/s':>7s} {'overruns':>8s}"
    lines = [f"RTT in us, {r['duration_s']:g} s per case in {r['rounds']} interleaved rounds, payloads "
             f"{r['payload_bytes']['command']} B / "
             f"{r['payload_bytes']['frame']} B; every process waits: {r['wait']['strategy']}, Zenoh threads: "
             f"{r['zenoh_threads']}", head]
    for name, c in list(r["cases"].items()) + [("freerun", r["freerun"])]:
        lines.append(f"{name:10s} {c['rtt_p50_us']:7.0f} {c['rtt_p90_us']:7.0f} {c['rtt_p99_us']:7.0f} "
                     f"{c['rtt_p999_us']:7.0f} {c['rtt_max_us']:8.0f} {c['rtt_mean_us']:7.0f} {c['jitter_us']:7.0f} "
                     f"{c['exchanges_per_s']:7.0f} {'n/a' if c['overruns'] is None else c['overruns']:>8}")
    for name in ("loop_null", "loop_spgd"):
        c = r["cases"][name]
        if c.get("plant_compute_p50_us") is not None:
            lines.append(f"{name}: plant compute p50 {c['plant_compute_p50_us']:.0f} us (command in -> frame encoded), "
                         f"controller compute p50 {c['compute_p50_us']:.0f} us (frame in -> command encoded), "
                         f"raw transport p50 {r['cases']['raw']['rtt_p50_us']:.0f} us")
    ra, goals, met = r["ratios"], r["goals"], r["goals_met"]
    lines.append(f"loop_spgd / raw: p50 {ra['p50']:.2f}x (goal <= {goals['p50']}) {'ok' if met['p50'] else 'MISSED'}, "
                 f"p99 {ra['p99']:.2f}x (goal <= {goals['p99']}) {'ok' if met['p99'] else 'MISSED'}, "
                 f"rate {ra['rate']:.2f}x (goal >= {goals['rate']}) {'ok' if met['rate'] else 'MISSED'}")
    f = r["freerun"]
    if f.get("command_age_p50_us") is not None:
        lines.append(f"freerun at {f['frame_rate_hz']:g} Hz: command age p50 {f['command_age_p50_us']:.0f} us, "
                     f"p99 {f['command_age_p99_us']:.0f} us, mean {f['command_age_mean_frames']:.2f} frames; "
                     f"{100 * f['answered_in_budget_fraction']:.1f}% of frames answered within "
                     f"{r['budget_us']:g} us")
    if breakdown:
        lines += format_breakdown(r)
    return "\n".join(lines)


@bench_group.command("plant")
@click.option("--preset", "presets", multiple=True, type=click.Choice(["fast", "paper"]),
              help="beam presets to measure (default: fast and paper)")
@click.option("--backend", "backends", multiple=True, type=click.Choice(["fftw", "torch", "torch-cuda"]),
              help="FFT backends (default: fftw and torch)")
@click.option("--repeats", type=click.IntRange(min=1), default=5, show_default=True,
              help="rounds of the interleaved floor/propagation timing (best of)")
@click.option("--frames", type=click.IntRange(min=1), default=20, show_default=True,
              help="full measure() calls timed for frames/s")
@click.option("--passes", is_flag=True, help="also time each pass inside a propagation (FFTs, products)")
@click.option("--json", "as_json", is_flag=True)
def plant_bench_command(presets, backends, repeats, frames, passes, as_json):
    """One propagation per preset and backend against the bare FFTs it needs (same run), and frames/s."""
    from plant.bench import bench_plant, format_report

    r = bench_plant(tuple(presets) or ("fast", "paper"), tuple(backends) or ("fftw", "torch"), repeats, frames,
                    passes)
    click.echo(json.dumps(r, indent=2) if as_json else format_report(r))


@bench_group.command("recorder")
@click.option("--duration", type=click.FloatRange(min=0.2), default=3.0, show_default=True,
              help="seconds per case")
@click.option("--compression", "compressions", multiple=True, type=click.Choice(["zstd", "lz4", "none"]),
              help="compression settings to measure (default: all)")
@click.option("--json", "as_json", is_flag=True)
@click.option("--quiet", is_flag=True)
def recorder_bench_command(duration, compressions, as_json, quiet):
    """Sustained recorder throughput with zero loss vs the raw MCAP writer, per message size and compression."""
    from recorder.bench import bench_recorder

    r = bench_recorder(duration, tuple(compressions) or ("zstd", "lz4", "none"), progress=_progress(quiet))
    if as_json:
        click.echo(json.dumps(r, indent=2))
        return
    click.echo(f"{'case':16s} {'bytes':>8s} {'raw msg/s':>10s} {'raw MB/s':>9s} {'rec msg/s':>10s} {'rec MB/s':>9s} "
               f"{'ratio':>6s} {'zero loss':>9s}")
    for name, c in r["cases"].items():
        click.echo(f"{name:16s} {c['payload_bytes']:8d} {c['raw']['messages_per_s']:10.0f} {c['raw']['mb_per_s']:9.0f} "
                   f"{c['recorder']['messages_per_s']:10.0f} {c['recorder']['mb_per_s']:9.0f} {c['ratio']:6.2f} "
                   f"{str(c['recorder']['zero_loss']):>9s}")


@bench_group.command("controller")
@click.option("--duration", type=click.FloatRange(min=0.1), default=1.0, show_default=True)
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option("--repeats", type=click.IntRange(min=1), default=200, show_default=True,
              help="AI: timed calls per figure (after a tenth as many warm-up calls, at least 10)")
@click.option("--k", type=click.IntRange(min=1), default=57, show_default=True, help="channels K")
@click.option("--image", type=(click.IntRange(min=8), click.IntRange(min=8)), default=(256, 256), show_default=True,
              help="image height and width, pixels")
@click.option("--preset", "presets", multiple=True, help="AI topology presets (default: paper and compact)")
@click.option("--threads", type=click.IntRange(min=1), default=None, help="torch threads for the AI (default: torch's)")
@click.option("--json", "as_json", is_flag=True)
def controller_bench_command(duration, device, repeats, k, image, presets, threads, as_json):
    """SPGD step cost and, when available, AI inference and training-update cost per topology preset."""
    from powerbeam.bench import bench_spgd

    r = {"spgd": bench_spgd(k=k, image=tuple(image), seconds=duration)}
    try:
        from controller.ai.bench import bench_ai
    except ImportError:
        bench_ai = None
    if bench_ai is not None:
        r["ai"] = bench_ai(tuple(presets) or ("paper", "compact"), device=device, k=k, image=tuple(image),
                           repeats=repeats, threads=threads)
    if as_json:
        click.echo(json.dumps(r, indent=2))
        return
    s = r["spgd"]
    click.echo(f"SPGD K={s['k']}: step {s['step_us']:.1f} us, with the frame decoded from its payload "
               f"{s['step_with_frame_decode_us']:.1f} us, from its head {s['step_with_head_decode_us']:.1f} us, "
               f"command encode {s['command_encode_us']:.1f} us")
    if "ai" in r:
        click.echo(json.dumps(r["ai"], indent=2))


@bench_group.command("lab")
@click.option("--frames", type=click.IntRange(min=10), default=500, show_default=True,
              help="triggered frames per side")
@click.option("--writes", type=click.IntRange(min=10), default=1000, show_default=True, help="SCPI writes per side")
@click.option("--exchanges", type=click.IntRange(min=10), default=1000, show_default=True,
              help="lockstep SPGD exchanges per rig")
@click.option("--channels", type=click.IntRange(min=1), default=57, show_default=True, help="K")
@click.option("--freerun-s", type=click.FloatRange(min=0.5), default=3.0, show_default=True)
@click.option("--json", "as_json", is_flag=True)
def lab_bench_command(frames, writes, exchanges, channels, freerun_s, as_json):
    """The LabRig over its fakes (GigE Vision camera, SCPI instrument) against each stage's floor (same run)."""
    from powerbeam.lab_bench import bench_lab, format_lab

    r = bench_lab(frames, writes, exchanges, channels, freerun_s)
    click.echo(json.dumps(r, indent=2) if as_json else format_lab(r))


@bench_group.command("view")
@click.option("--rounds", type=click.IntRange(min=1), default=5, show_default=True,
              help="interleaved rounds of the three arms (off, reader, stalled)")
@click.option("--exchanges", type=click.IntRange(min=100), default=5000, show_default=True,
              help="lockstep exchanges per run (the view starts with the others and serves most of them)")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--record/--no-record", default=True, show_default=True,
              help="with the recorder, as powerbeam run has it (its disk writes make the rounds noisier)")
@click.option("--alternate", is_flag=True,
              help="instead: one run whose client watches in every other window (watched against not, same run)")
@click.option("--duration", type=click.FloatRange(min=10), default=96.0, show_default=True,
              help="--alternate: the run's seconds of loop")
@click.option("--window", type=click.FloatRange(min=2), default=6.0, show_default=True,
              help="--alternate: seconds per window")
@click.option("--json", "as_json", is_flag=True)
@click.option("--quiet", is_flag=True, help="no progress messages")
def view_bench_command(rounds, exchanges, seed, record, alternate, duration, window, as_json, quiet):
    """powerbeam run's exchanges/s with the live view and a reading or stalled client, against without."""
    from powerbeam.view_bench import bench_view, bench_view_alternating, format_alternating, format_view

    if alternate:
        r = bench_view_alternating(duration, window, seed, record)
        click.echo(json.dumps(r, indent=2) if as_json else format_alternating(r))
        return
    r = bench_view(rounds, exchanges, seed, record, progress=_progress(quiet))
    click.echo(json.dumps(r, indent=2) if as_json else format_view(r))


@bench_group.command("watchdog")
@click.option("--frame-rate", type=click.FloatRange(min=1), default=1000.0, show_default=True,
              help="free-run frame rate, Hz")
@click.option("--watchdog-ms", type=click.FloatRange(min=0, min_open=True), default=5.0, show_default=True,
              help="the plant's watchdog time")
@click.option("--trials", type=click.IntRange(min=1), default=5, show_default=True)
@click.option("--json", "as_json", is_flag=True)
@click.option("--quiet", is_flag=True, help="no progress messages")
def watchdog_bench_command(frame_rate, watchdog_ms, trials, as_json, quiet):
    """kill -9 of the controller in free run: time and frames to the plant's safe state (docs/reliability.md)."""
    from powerbeam.watchdog_bench import bench_watchdog, format_watchdog

    r = bench_watchdog(frame_rate, watchdog_ms, trials, progress=_progress(quiet))
    click.echo(json.dumps(r, indent=2) if as_json else format_watchdog(r))


@bench_group.command("pong", hidden=True)
@transport_options()
@wait_options
@click.option("--bytes", "reply_bytes", type=int, required=True)
@click.option("--head-bytes", type=int, default=0, help="attach this many bytes to each reply, as a frame's head")
def pong_command(link: Link, wait: WaitConfig, reply_bytes: int, head_bytes: int) -> None:
    """Raw ping-pong responder (used by bench latency)."""
    from protocol.pingpong import run_pong

    run_pong(link.rig, link.transport, reply_bytes, wait, head_bytes=head_bytes)


@bench_group.command("ping", hidden=True)
@transport_options()
@wait_options
@click.option("--bytes", "ping_bytes", type=int, required=True)
@click.option("--duration", type=float, required=True)
@click.option("--out", type=click.Path(dir_okay=False), required=True)
def ping_command(link: Link, wait: WaitConfig, ping_bytes: int, duration: float, out: str) -> None:
    """Raw ping-pong initiator (used by bench latency)."""
    from protocol.pingpong import run_ping

    run_ping(link.rig, link.transport, ping_bytes, duration, out=out, wait=wait)
