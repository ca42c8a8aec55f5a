"""``powerbeam soak``: the loop at full rate with the recorder for a long time, then the audit.

Checks afterwards: every frame and command sequence number is in the MCAP
exactly once (nothing lost, nothing duplicated), the recorder dropped nothing,
and the resident memory of each process grew by less than ``max_growth``
between the end of the warm-up and the end of the run.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import psutil

from powerbeam.config import parse_run_config
from powerbeam.launcher import launch
from recorder.reading import RecordingScan
from recorder.report import SequenceCheck


def _sample_memory(children, stop: threading.Event, samples: dict) -> None:
    """RSS of every child twice a second while the whole run is alive."""
    procs = {c.name: psutil.Process(c.process.pid) for c in children}
    t0 = time.monotonic()
    while not stop.wait(0.5):
        if any(c.poll() is not None for c in children):
            return  # shutting down: exiting processes do not show steady-state memory
        for name, p in procs.items():
            try:
                rss = p.memory_info().rss
            except psutil.Error:
                continue
            samples.setdefault(name, []).append((time.monotonic() - t0, rss))


def memory_growth(samples: list[tuple[float, int]], warmup_s: float, window_s: float) -> dict | None:
    """Peak RSS just after the warm-up against peak RSS at the end (peaks absorb the queues' ebb and flow)."""
    if not samples:
        return None
    end_t = samples[-1][0]
    warm = [rss for t, rss in samples if warmup_s <= t <= warmup_s + window_s]
    last = [rss for t, rss in samples if t >= end_t - window_s]
    if not warm or not last or end_t - window_s <= warmup_s + window_s:
        return None
    return {"warm_bytes": max(warm), "end_bytes": max(last), "growth": max(last) / max(warm) - 1}


def soak(duration_s: float = 600.0, *, out: str = "soak.mcap", scenario: str = "tracking",
         controller: str = "spgd", grid: int = 64, compression: str = "zstd", warmup_s: float | None = None,
         max_growth: float = 0.05, keep: bool = False, progress: Callable[[str], None] | None = None) -> dict:
    """Run and audit; returns the figures and ``passed``.

    The tracking grid defaults to 64 x 64 (16 KiB frames): at full rate a 256 x 256
    soak would record about 150 GB in ten minutes. The recording is rotated every
    GB and deleted after the audit unless ``keep``.
    """
    say = progress or (lambda _m: None)
    warmup = warmup_s if warmup_s is not None else min(max(duration_s * 0.25, 5.0), duration_s / 2)
    memory: dict[str, list] = {}
    stop = threading.Event()

    def on_start(children) -> None:
        threading.Thread(target=_sample_memory, args=(children, stop, memory), daemon=True).start()

    say(f"soak: {scenario} with {controller} for {duration_s:g} s (warm-up {warmup:g} s), recording to {out}")
    config = parse_run_config({
        "timeout_s": duration_s + 120,
        "plant": {"scenario": scenario, "settings": {"grid": grid} if scenario == "tracking" else {}},
        "controller": {"name": controller, "exchanges": 0, "duration_s": duration_s},
        "recorder": {"path": out, "writer": {"compression": compression, "rotate_bytes": 1_000_000_000}},
    })
    try:
        summary = launch(config, on_start=on_start)
    finally:
        stop.set()
    recording = summary["recording"]
    say(f"auditing {', '.join(recording['files'])}")
    frames, commands = SequenceCheck(), SequenceCheck()
    complete = True
    for path in recording["files"]:
        scan = RecordingScan(path)
        for msg in scan.messages(["*/frame", "*/command"]):
            (frames if msg.topic.endswith("/frame") else commands).add(msg.sequence)
        complete &= scan.complete
        if not keep:
            Path(path).unlink()
    window = max(2.0, 0.1 * duration_s)
    growth = {name: g for name, m in memory.items() if (g := memory_growth(m, warmup, window)) is not None}
    f, c = frames.summary(), commands.summary()
    checks = {
        # Lockstep: one frame per command, both numbered 1, 2, ... without gaps or repeats.
        "frames_exactly_once": f["missing"] == 0 and f["duplicates"] == 0 and f["first"] == 1
        and f["count"] >= summary["exchanges"],
        "commands_exactly_once": c["missing"] == 0 and c["duplicates"] == 0 and c["first"] == 1
        and c["count"] == f["count"],
        "recorder_dropped_nothing": recording["dropped"] == 0,
        "recording_complete": complete,
        "memory_growth_below_limit": bool(growth) and all(g["growth"] < max_growth for g in growth.values()),
    }
    return {
        "duration_s": duration_s,
        "warmup_s": warmup,
        "exchanges": summary["exchanges"],
        "exchanges_per_s": summary["exchanges_per_s"],
        "rtt_p50_us": summary["rtt_p50_us"],
        "rtt_p99_us": summary["rtt_p99_us"],
        "overruns": summary["overruns"],
        "frames": f,
        "commands": c,
        "recording": {"files": recording["files"], "messages": recording["messages"],
                      "bytes": recording["bytes"], "dropped": recording["dropped"]},
        "memory": growth,
        "max_growth": max_growth,
        "checks": checks,
        "passed": all(checks.values()),
        "out": str(Path(out)),
    }


def format_soak(r: dict) -> str:
    lines = [f"soak {r['duration_s']:g} s: {r['exchanges']} exchanges at {r['exchanges_per_s']:.0f}/s, "
             f"RTT p50 {r['rtt_p50_us']:.0f} us, p99 {r['rtt_p99_us']:.0f} us, overruns {r['overruns']}",
             f"  recording: {r['recording']['messages']} messages, {r['recording']['bytes'] / 1e9:.2f} GB, "
             f"dropped {r['recording']['dropped']}",
             f"  frames seq {r['frames']['first']}..{r['frames']['last']}: {r['frames']['missing']} missing, "
             f"{r['frames']['duplicates']} duplicates; commands: {r['commands']['missing']} missing, "
             f"{r['commands']['duplicates']} duplicates"]
    for name, m in sorted(r["memory"].items()):
        lines.append(f"  {name:10s} RSS {m['warm_bytes'] / 1e6:.1f} MB after warm-up -> {m['end_bytes'] / 1e6:.1f} MB "
                     f"({100 * m['growth']:+.2f}%)")
    for name, ok in r["checks"].items():
        lines.append(f"  {'PASS' if ok else 'FAIL'} {name}")
    return "\n".join(lines)
