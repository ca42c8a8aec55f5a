"""``powerbeam bench watchdog``: how fast a free-running plant reaches its safe state when the controller dies.

docs/reliability.md's figure (free run 1 kHz, watchdog 5 ms) is produced by this command. Each trial starts
a plant in free run and an SPGD controller as separate processes, waits until the loop runs, kills the
controller with SIGKILL and watches the frames from a third Zenoh session. It reports, per trial:

- ``reaction_ms``: from the kill to the first ``SAFE_STATE`` frame seen by the observer (wall clock, so it
  includes Zenoh delivery and scheduling on this machine);
- ``frames_after_last_command``: frames (by the plant's sequence numbers) from the first frame the observer
  saw carry the controller's last command to the first safe one, compared with the bound
  ``watchdog / period + 2``
  (docs/reliability.md: the watchdog counts from the last valid command, which came up to one loop
  period before the kill).
"""

from __future__ import annotations

import signal
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from powerbeam.processes import ProcessGroup, free_ports
from protocol import FrameFlag, decode_frame, keys
from protocol.session import TransportConfig


class _Observer:
    """A Zenoh session of its own that stamps every frame of the rig on arrival."""

    def __init__(self, rig: str, plant_endpoint: str) -> None:
        self.session = TransportConfig(connect=(plant_endpoint,)).open()
        self.stamps: list[tuple[float, int, int, int]] = []  # (monotonic s, flags, command_seq, seq)
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(keys.frame(rig), self._on_frame)

    def _on_frame(self, sample) -> None:
        f = decode_frame(sample.payload.to_bytes())
        with self._lock:
            self.stamps.append((time.monotonic(), f.flags, f.command_seq, f.seq))

    def snapshot(self) -> list[tuple[float, int, int, int]]:
        with self._lock:
            return list(self.stamps)

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def _trial(tmp: Path, index: int, frame_rate_hz: float, watchdog_ms: float, run_s: float) -> dict:
    rig = f"wd{index}"
    plant_ep, ctrl_ep = (f"tcp/127.0.0.1:{port}" for port in free_ports(2))
    common = ["--rig", rig]
    observer = None
    with ProcessGroup(tmp / f"trial{index}", stop_order=("controller", "plant")) as group:
        try:
            group.powerbeam("plant", "plant", *common, "--listen", plant_ep, "--mode", "freerun",
                                    "--frame-rate", str(frame_rate_hz), "--watchdog-ms", str(watchdog_ms))
            observer = _Observer(rig, plant_ep)
            controller = group.powerbeam("controller", "controller", *common, "--listen", ctrl_ep,
                                         "--connect", plant_ep, "--controller", "spgd", "--exchanges", "0", "--quiet",
                                         optional=True)  # killed on purpose: the waits below watch the plant

            def looping() -> bool:
                recent = observer.snapshot()[-20:]
                return len(recent) == 20 and not any(s[1] & FrameFlag.SAFE_STATE for s in recent)

            group.wait_until(looping, 30, "the loop did not start (frames stayed in the safe state)")
            time.sleep(run_s)
            t_kill = time.monotonic()
            controller.process.send_signal(signal.SIGKILL)
            controller.process.wait()

            def safe_after_kill() -> bool:
                return any(s[0] > t_kill and s[1] & FrameFlag.SAFE_STATE for s in observer.snapshot())

            group.wait_until(safe_after_kill, max(2.0, 100 * watchdog_ms / 1e3), "no SAFE_STATE frame after the kill")
            stamps = observer.snapshot()
        finally:
            if observer is not None:
                observer.close()
    first_safe = next(s for s in stamps if s[0] > t_kill and s[1] & FrameFlag.SAFE_STATE)
    last_command = max(s[2] for s in stamps if s[3] < first_safe[3])
    applied = min(s[3] for s in stamps if s[2] == last_command)  # the frame that applied it
    return {
        "reaction_ms": 1e3 * (first_safe[0] - t_kill),
        "frames_after_last_command": first_safe[3] - applied,
        "frames_seen": len(stamps),
    }


def bench_watchdog(frame_rate_hz: float = 1000.0, watchdog_ms: float = 5.0, trials: int = 5, run_s: float = 1.0,
                   progress: Callable[[str], None] | None = None) -> dict:
    """Run ``trials`` kill -9 trials and return each trial's figures and their summary."""
    say = progress or (lambda _msg: None)
    period_ms = 1e3 / frame_rate_hz
    bound_frames = int(np.ceil(watchdog_ms / period_ms)) + 2
    results = []
    with tempfile.TemporaryDirectory(prefix="powerbeam-watchdog-") as tmpdir:
        for i in range(trials):
            say(f"trial {i + 1}/{trials}: free run {frame_rate_hz:g} Hz, watchdog {watchdog_ms:g} ms, kill -9")
            results.append(_trial(Path(tmpdir), i, frame_rate_hz, watchdog_ms, run_s))
    reactions = np.array([r["reaction_ms"] for r in results])
    frames = np.array([r["frames_after_last_command"] for r in results])
    return {
        "frame_rate_hz": frame_rate_hz,
        "watchdog_ms": watchdog_ms,
        "trials": results,
        "reaction_ms": {"min": float(reactions.min()), "median": float(np.median(reactions)),
                        "max": float(reactions.max())},
        "frames_after_last_command_max": int(frames.max()),
        "bound_frames": bound_frames,
        "within_bound": bool((frames <= bound_frames).all()),
    }


def format_watchdog(r: dict) -> str:
    lines = [f"free run {r['frame_rate_hz']:g} Hz, watchdog {r['watchdog_ms']:g} ms, kill -9 of the controller, "
             f"{len(r['trials'])} trials",
             "trial  reaction (ms, kill -> first SAFE_STATE frame)  frames after the last applied command"]
    for i, t in enumerate(r["trials"], 1):
        lines.append(f"{i:5d}  {t['reaction_ms']:10.1f}  {t['frames_after_last_command']:10d}")
    rm = r["reaction_ms"]
    lines.append(f"reaction: min {rm['min']:.1f} ms, median {rm['median']:.1f} ms, max {rm['max']:.1f} ms; "
                 f"frames after the last command: max {r['frames_after_last_command_max']} "
                 f"(bound watchdog/period + 2 = {r['bound_frames']}: {'ok' if r['within_bound'] else 'EXCEEDED'})")
    return "\n".join(lines)
