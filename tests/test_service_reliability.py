"""Reliability: live bad input, clamping, watchdog, kill -9 and restart, soak (fuzzing: tests/test_codec_fuzz.py)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from protocol import (
    Command,
    FrameFlag,
    decode_frame,
    encode_command,
    keys,
)
from protocol.latency import LatencyHistogram
from protocol.session import COMMAND_QOS, TransportConfig, loopback
from protocol.status import rig_status
from tests.helpers import Tap, descendants, service, wait_answering


def test_latency_histogram_matches_exact_percentiles() -> None:
    rng = np.random.default_rng(0)
    samples = rng.lognormal(np.log(300e3), 0.5, 50_000)
    h = LatencyHistogram()
    for x in samples:
        h.add(float(x))
    for q in (50, 90, 99, 99.9):
        assert h.percentile(q) == pytest.approx(np.percentile(samples, q), rel=0.012)
    assert h.max == samples.max() and h.total / h.count == pytest.approx(samples.mean())


def _status(rig: str, port: int, node: str) -> dict:
    entries = {e["node"]: e for e in rig_status(rig, TransportConfig(connect=(loopback(port),)), timeout_s=3.0)}
    return entries[node]


@pytest.mark.hil
def test_live_bad_input_never_reaches_the_rig(tmp_path, free_ports) -> None:
    plant_port, = free_ports(1)
    plant = service("plant", tmp_path, "plant", "--listen", f"tcp/127.0.0.1:{plant_port}", "--rig", "bad")
    tap = Tap("bad", connect=[plant_port])
    session = TransportConfig(connect=(loopback(plant_port),)).open()
    try:
        tap.ready("bad")
        wait_answering(session, "bad")  # the commands' own session knows the plant's subscriber: no put dropped
        pub = session.declare_publisher(keys.command("bad"), **COMMAND_QOS)
        rng = np.random.default_rng(1)
        good = Command(seq=1, frame_seq=0, control=np.array([0.25, -0.5]))
        pub.put(encode_command(good))
        tap.wait_frames(1)
        valid = encode_command(Command(seq=2, frame_seq=1, control=np.array([1.0, 1.0])))
        attacks = {
            "malformed": [rng.bytes(int(rng.integers(1, 300))) for _ in range(1000)],
            "truncated": [valid[: int(rng.integers(1, len(valid)))] for _ in range(1000)],
            "version": [encode_command(Command(seq=5, frame_seq=1, control=np.ones(2), version=2))] * 1000,
            "channels": [encode_command(Command(seq=6, frame_seq=1, control=np.ones(3)))] * 1000,
            "non_finite": [encode_command(Command(seq=7, frame_seq=1, control=np.array([np.nan, 0.0])))] * 500
            + [encode_command(Command(seq=8, frame_seq=1, control=np.array([0.0, np.inf])))] * 500,
        }
        for payloads in attacks.values():
            for p in payloads:
                pub.put(p)
        pub.put(encode_command(Command(seq=2, frame_seq=1, control=np.array([0.75, 0.5]))))
        tap.wait_frames(2)
        time.sleep(0.5)
        frames = [decode_frame(b) for b in tap.frames]
        assert [f.command_seq for f in frames] == [1, 2]  # no frame for any bad command
        assert np.array_equal(frames[0].control, good.control) and np.array_equal(frames[1].control, [0.75, 0.5])
        st_ = _status("bad", plant_port, "plant")
        counters = st_["counters"]
        assert counters["commands_accepted"] == 2
        total = sum(len(v) for v in attacks.values())
        assert counters["commands_rejected"] == total, counters
        # Random and truncated bytes land in several reasons (most are malformed); the rest are exact.
        assert counters["commands_rejected.version"] >= 1000 and counters["commands_rejected.channels"] >= 1000
        assert counters["commands_rejected.non_finite"] == 1000 and counters["commands_rejected.malformed"] > 1000
        assert plant.poll() is None  # still up
    finally:
        session.close()
        tap.close()
        plant.stop()
    assert plant.poll() == 0


@pytest.mark.hil
def test_clamped_commands_are_flagged(tmp_path, free_ports) -> None:
    plant_port, = free_ports(1)
    plant = service("plant", tmp_path, "plant", "--listen", f"tcp/127.0.0.1:{plant_port}", "--rig", "clamp")
    tap = Tap("clamp", connect=[plant_port])
    session = TransportConfig(connect=(loopback(plant_port),)).open()
    try:
        tap.ready("clamp")
        wait_answering(session, "clamp")
        pub = session.declare_publisher(keys.command("clamp"), **COMMAND_QOS)
        pub.put(encode_command(Command(seq=1, frame_seq=0, control=np.array([50.0, -3.0]))))
        tap.wait_frames(1)
        f = decode_frame(tap.frames[0])
        assert f.flags & FrameFlag.CLAMPED and np.array_equal(f.control, [10.0, -3.0])
        assert _status("clamp", plant_port, "plant")["counters"]["commands_clamped"] == 1
    finally:
        session.close()
        tap.close()
        plant.stop()


@pytest.mark.hil
def test_watchdog_safe_state_and_recovery(tmp_path, free_ports) -> None:
    """kill -9 of the controller in free-run: safe state within the watchdog time; restart resumes."""
    plant_port, ctrl_port, ctrl2_port = free_ports(3)
    plant = service("plant", tmp_path, "plant", "--listen", f"tcp/127.0.0.1:{plant_port}", "--mode", "freerun",
                    "--frame-rate", "200", "--watchdog-ms", "50")
    tap = Tap("sim", connect=[plant_port])
    stamps: list[tuple[float, int, int]] = []  # arrival time, flags, command_seq

    def on_frame(sample: zenoh.Sample) -> None:
        frame = decode_frame(sample.payload.to_bytes())
        stamps.append((time.monotonic(), frame.flags, frame.command_seq))

    extra = tap.session.declare_subscriber(keys.frame("sim"), on_frame)
    args = ["controller", "--connect", f"tcp/127.0.0.1:{plant_port}", "--exchanges", "0", "--quiet"]
    ctrl = service("controller", tmp_path, *args, "--listen", f"tcp/127.0.0.1:{ctrl_port}")
    ctrl2 = None
    try:
        deadline = time.monotonic() + 30
        while not any(not f & FrameFlag.SAFE_STATE for _, f, _ in stamps[-5:]):
            assert time.monotonic() < deadline, "loop never left the waiting safe state"
            time.sleep(0.05)
        time.sleep(1.0)
        t_kill = time.monotonic()
        ctrl.process.send_signal(signal.SIGKILL)
        ctrl.process.wait()
        time.sleep(1.0)
        frames = list(stamps)
        after = [frame for frame in frames if frame[0] > t_kill]
        assert after and after[-1][1] & FrameFlag.SAFE_STATE, "plant never entered the safe state"
        # On a loaded host a command the controller sent before its kill can reach the plant after a
        # trip (its receive thread starved past the 50 ms watchdog): the plant rightly runs it. So the
        # reaction counts to the last entry into the safe state, and every exit from it on the way
        # must carry a command newer than any frame before it: the plant never leaves safe on its own.
        last_run = max((i for i, (_, f, _) in enumerate(after) if not f & FrameFlag.SAFE_STATE), default=-1)
        reaction = after[last_run + 1][0] - t_kill
        assert reaction < 0.050 + 0.2  # watchdog 50 ms + frame period + scheduling slack
        newest = max((s for t, _, s in frames if t <= t_kill), default=-1)
        was_safe = False
        for _, f, s in after:
            if was_safe and not f & FrameFlag.SAFE_STATE:
                assert s > newest, "the plant left the safe state without a new command"
            was_safe = bool(f & FrameFlag.SAFE_STATE)
            newest = max(newest, s)
        status = _status("sim", plant_port, "plant")
        assert status["state"] == "safe" and status["counters"]["watchdog_trips"] >= 1
        ctrl2 = service("controller2", tmp_path, *args, "--listen", f"tcp/127.0.0.1:{ctrl2_port}")
        t_restart = time.monotonic()
        deadline = t_restart + 30
        while not [t for t, f, _ in stamps if t > t_restart and not f & FrameFlag.SAFE_STATE]:
            assert time.monotonic() < deadline, "loop did not resume after the controller restarted"
            time.sleep(0.05)
        (tmp_path / "reaction.json").write_text(json.dumps({"watchdog_reaction_s": reaction}))
    finally:
        extra.undeclare()
        tap.close()
        for c in (ctrl2, ctrl, plant):
            if c is not None:
                c.stop()
    assert not descendants()


@pytest.mark.hil
def test_plant_kill_and_restart_resumes_the_loop(tmp_path, free_ports) -> None:
    plant_port, ctrl_port = free_ports(2)
    plant_args = ["plant", "--listen", f"tcp/127.0.0.1:{plant_port}"]
    plant = service("plant", tmp_path, *plant_args)
    ctrl = service("controller", tmp_path, "controller", "--listen", f"tcp/127.0.0.1:{ctrl_port}", "--connect",
                   f"tcp/127.0.0.1:{plant_port}", "--exchanges", "0", "--quiet")
    plant2 = None
    try:
        deadline = time.monotonic() + 30
        while _iterations(ctrl_port) < 200:
            assert time.monotonic() < deadline
            time.sleep(0.2)
        plant.process.send_signal(signal.SIGKILL)
        plant.process.wait()
        time.sleep(1.5)
        st_ = _status("sim", ctrl_port, "controller")
        assert st_["state"] == "waiting" and st_["counters"]["loop_breaks"] >= 1
        before = st_["counters"]["exchanges"]
        plant2 = service("plant2", tmp_path, *plant_args)
        deadline = time.monotonic() + 30
        while _iterations(ctrl_port) < before + 200:
            assert time.monotonic() < deadline, "controller did not resume with the restarted plant"
            time.sleep(0.2)
        after = _status("sim", ctrl_port, "controller")
        assert after["state"] == "running" and after["counters"]["plant_restarts"] == 1
        assert ctrl.poll() is None
    finally:
        for c in (ctrl, plant2, plant):
            if c is not None:
                c.stop()
    assert not descendants()


def _iterations(port: int) -> int:
    try:
        return _status("sim", port, "controller")["counters"].get("exchanges", 0)
    except KeyError:
        return 0


@pytest.mark.hil
def test_soak_short(tmp_path) -> None:
    out = subprocess.run([sys.executable, "-m", "powerbeam.cli", "soak", "--duration", "7", "--warmup", "2",
                          "--out", str(tmp_path / "soak.mcap"), "--json"], capture_output=True, text=True,
                          timeout=300)
    r = json.loads(out.stdout)
    checks = r["checks"]
    # 7 s is too short for allocator arenas to plateau: memory growth is asserted by the 10-minute soak. It is
    # still measured (2 s warm-up, 2 s windows: RSS peaks at 2-4 s against 5-7 s).
    assert all(ok for name, ok in checks.items() if name != "memory_growth_below_limit"), checks
    assert r["exchanges"] > 1000 and r["warmup_s"] == 2 and set(r["memory"]) == {"plant", "controller", "recorder"}
    assert all(0 < m["warm_bytes"] and 0 < m["end_bytes"] for m in r["memory"].values())
    assert not list(tmp_path.glob("soak*.mcap"))  # audited and deleted
    assert not descendants()


@pytest.mark.slow
@pytest.mark.hil
def test_soak_ten_minutes(tmp_path) -> None:
    out = subprocess.run([sys.executable, "-m", "powerbeam.cli", "soak", "--duration", "600", "--out",
                          str(tmp_path / "soak.mcap"), "--json"], capture_output=True, text=True, timeout=1200)
    assert out.returncode == 0, out.stdout[-3000:]
    assert json.loads(out.stdout)["passed"]
