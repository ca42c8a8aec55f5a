"""The plant's safety behaviour in free run (docs/reliability.md), with the example MOPA driver behind the real
plant service on loopback: SAFE_STATE frames carry the rig's safe command, an invalid command while safe keeps it
safe, the slew limit holds (also when leaving the safe state), the watchdog reacts within the watchdog time plus
two frame periods, and ``safe_action = hold`` holds the last control instead."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh

from protocol import keys
from protocol.codec import decode_frame, encode_command
from protocol.messages import Command, FrameFlag, TimingMode
from protocol.session import COMMAND_QOS, TransportConfig, loopback
from tests.helpers import ServedMopa

pytestmark = pytest.mark.hil  # services as processes / Zenoh sessions (`-m "not hil"` skips)

RATE_HZ, WATCHDOG_S, SLEW = 200.0, 0.05, 0.1
DAC = 1e-3  # the driver reports the phase its DAC produced: within ~2e-4 rad of the command


def _near(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.allclose(a, b, rtol=0, atol=DAC))


class FreeRunPlant:
    """The MOPA stand-in behind PlantService in a thread; a client session that sends commands, keeps frames."""

    def __init__(self, port: int, safe_action: str = "safe") -> None:
        self.plant = ServedMopa("safety", port, settings={"max_slew_rad": SLEW}, mode=TimingMode.FREERUN,
                                frame_rate_hz=RATE_HZ, watchdog_s=WATCHDOG_S, safe_action=safe_action)
        self.service = self.plant.service
        self.session = TransportConfig(connect=(loopback(port),)).open()
        self.frames: list = []
        self.lock = threading.Lock()
        self.sub = self.session.declare_subscriber(keys.frame("safety"), self._on_frame)
        self.pub = self.session.declare_publisher(keys.command("safety"), **COMMAND_QOS)
        self.seq = 0
        self.wait(lambda f: True, 10.0)
        self.desc = self.service.description

    def _on_frame(self, sample: zenoh.Sample) -> None:
        frame = decode_frame(sample.payload.to_bytes())
        with self.lock:
            self.frames.append(frame)

    def since(self, n: int) -> list:
        with self.lock:
            return self.frames[n:]

    def wait(self, predicate, timeout_s: float, start: int = 0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for f in self.since(start):
                if predicate(f):
                    return f
            time.sleep(0.005)
        raise AssertionError(f"no such frame within {timeout_s} s")

    def send(self, control: np.ndarray) -> int:
        self.seq += 1
        last = self.since(0)[-1].seq if self.frames else 0
        self.pub.put(encode_command(Command(seq=self.seq, frame_seq=last, control=control,
                                            publish_time_ns=time.time_ns())))
        return time.time_ns()

    def close(self) -> None:
        self.sub.undeclare()
        self.pub.undeclare()
        self.session.close()
        self.plant.close()


@pytest.fixture
def plant(free_port):
    p = FreeRunPlant(free_port)
    yield p
    p.close()


def test_safe_state_slew_watchdog_and_invalid_commands(plant: FreeRunPlant) -> None:
    safe = plant.desc.safe_command
    idle = plant.since(0)
    assert idle and all(f.flags & FrameFlag.SAFE_STATE and _near(f.control, safe) for f in idle)

    # A target 1 rad away on every channel: each frame moves at most SLEW towards it, flagged SLEW_LIMITED.
    # Sent at the frame rate for at least 0.4 s and until a frame reaches the target. A loaded machine may pause
    # this sender past the watchdog: the plant then goes safe and starts over from the safe command, so each
    # frame's step is measured from the frame before it, the safe command after a SAFE_STATE frame.
    target = np.clip(safe + 1.0, plant.desc.lower_limits, plant.desc.upper_limits)
    start = len(plant.since(0))
    t_min, t_max = time.monotonic() + 0.4, time.monotonic() + 10.0
    while time.monotonic() < t_min or not any(
            _near(f.control, target) and not f.flags & FrameFlag.SAFE_STATE for f in plant.since(start)[-3:]):
        assert time.monotonic() < t_max, "the plant never reached the target"
        plant.send(target)
        time.sleep(1.0 / RATE_HZ)
    t_last = plant.send(target)
    frames = plant.since(start)
    assert [f.seq for f in frames] == list(range(frames[0].seq, frames[0].seq + len(frames)))  # none lost
    running = [f for f in frames if not f.flags & FrameFlag.SAFE_STATE]
    assert running and any(f.flags & FrameFlag.SLEW_LIMITED for f in running)
    previous, steps = safe, []
    for f in frames:
        if f.flags & FrameFlag.SAFE_STATE:
            assert _near(f.control, safe)
            previous = safe
        else:
            steps.append(np.abs(f.control - previous).max())
            previous = f.control
    assert max(steps) <= SLEW + DAC, max(steps)
    assert _near(running[-1].control, target)

    # No command: SAFE_STATE with the safe command, within the watchdog plus two frame periods of the frame that
    # applied the last command. Counted in the plant's own frames, so a loaded machine (late ticks, which the
    # plant does not catch up) cannot fail it, while a watchdog of 5x the time would.
    last_seq = plant.seq
    applied = plant.wait(lambda f: f.command_seq == last_seq, 2.0, start=start)
    first_safe = plant.wait(lambda f: f.flags & FrameFlag.SAFE_STATE and f.seq > applied.seq, 2.0, start=start)
    assert first_safe.seq - applied.seq <= round(WATCHDOG_S * RATE_HZ) + 2, (first_safe.seq, applied.seq)
    assert (first_safe.publish_time_ns - t_last) / 1e9 >= WATCHDOG_S  # and not before the watchdog time
    assert _near(first_safe.control, safe)
    assert plant.service.status_snapshot()[0]["watchdog_trips"] >= 1

    # An invalid command while safe: rejected and counted, still safe.
    bad = target.copy()
    bad[0] = np.nan
    rejected = plant.service.status_snapshot()[0].get("commands_rejected", 0)
    n = len(plant.since(0))
    plant.send(bad)
    time.sleep(0.1)
    after = plant.since(n)
    assert after and all(f.flags & FrameFlag.SAFE_STATE and _near(f.control, safe) for f in after)
    assert plant.service.status_snapshot()[0]["commands_rejected"] == rejected + 1

    # Leaving the safe state: the first control is one slew step from the safe command, not from the target.
    n = len(plant.since(0))
    plant.send(target)
    resumed = plant.wait(lambda f: not f.flags & FrameFlag.SAFE_STATE, 2.0, start=n)
    assert np.abs(resumed.control - safe).max() <= SLEW + DAC, resumed.control - safe


def test_safe_action_hold_keeps_the_last_control(free_port) -> None:
    plant = FreeRunPlant(free_port, safe_action="hold")
    try:
        safe = plant.desc.safe_command
        target = np.clip(safe + 0.05, plant.desc.lower_limits, plant.desc.upper_limits)  # within one slew step
        for _ in range(10):
            plant.send(target)
            time.sleep(1.0 / RATE_HZ)
        n = len(plant.since(0))
        held = plant.wait(lambda f: f.flags & FrameFlag.SAFE_STATE, 2.0, start=max(n - 3, 0))
        assert _near(held.control, target) and not _near(target, safe)
    finally:
        plant.close()
