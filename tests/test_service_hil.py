"""Plant and controller as separate processes over Zenoh on loopback."""

from __future__ import annotations

import json

import numpy as np
import pytest

from controller.registry import build_controller
from plant.scenarios import make_rig
from powerbeam.loop import run_inprocess
from protocol import decode_command, decode_frame
from tests.helpers import Tap, descendants, service, wait_exit

pytestmark = pytest.mark.hil  # services as processes / Zenoh sessions (`-m "not hil"` skips)


def frame_key(f):
    """Everything of a frame except the wall-clock publish time."""
    return (f.seq, f.command_seq, f.sim_time_s, f.metric, f.flags, f.image.tobytes(), f.control.tobytes())


def run_two_process(tmp_path, ports, controller: str, iterations: int, seed: int, *plant_args: str):
    plant_port, ctrl_port, tap_port = ports(3)
    plant = service("plant", tmp_path, "plant", "--listen", f"tcp/127.0.0.1:{plant_port}", "--seed", str(seed),
                    *plant_args)
    tap = Tap("sim", connect=[plant_port], listen=tap_port)
    tap.ready("sim")
    try:
        ctrl = service("controller", tmp_path, "controller", "--listen", f"tcp/127.0.0.1:{ctrl_port}",
                       "--connect", f"tcp/127.0.0.1:{plant_port}", "--connect", f"tcp/127.0.0.1:{tap_port}",
                       "--controller", controller, "--exchanges", str(iterations), "--seed", str(seed),
                       "--wait-for", "tap", "--summary", str(tmp_path / "summary.json"), "--quiet")
        assert wait_exit(ctrl) == 0, (tmp_path / "controller.log").read_text()
        tap.wait_frames(iterations)
    finally:
        tap.close()
        plant.stop()
    assert plant.poll() == 0, (tmp_path / "plant.log").read_text()
    summary = json.loads((tmp_path / "summary.json").read_text())
    return summary, [decode_frame(b) for b in tap.frames], [decode_command(b) for b in tap.commands]


def test_two_process_lockstep_equals_in_process(tmp_path, free_ports) -> None:
    iterations, seed = 300, 7
    summary, frames, commands = run_two_process(tmp_path, free_ports, "spgd", iterations, seed,
                                                "--set", "trajectory=\"gauss\"")
    rig = make_rig("tracking", seed=seed, overrides={"trajectory": "gauss"})
    ref = run_inprocess(rig, build_controller("spgd", rig.describe(), seed=seed), iterations, keep_frames=True)
    assert len(frames) == iterations
    assert [frame_key(f) for f in frames] == [frame_key(f) for f in ref.frames]
    assert len(commands) == iterations
    assert all(np.array_equal(a.control, b.control) and a.kind == b.kind and a.seq == b.seq
               for a, b in zip(commands, ref.commands, strict=True))
    assert summary["exchanges"] == iterations
    assert summary["mean_metric"] == pytest.approx(ref.summary["mean_metric"], abs=0)
    # SPGD reads no pixels: every frame came from its head (the sample's attachment), and the loop is still
    # the in-process one bit for bit
    assert summary["frames_from_head"] == iterations
    assert not descendants()


def test_lockstep_is_deterministic_across_runs(tmp_path, free_ports) -> None:
    a = run_two_process(tmp_path / "a", free_ports, "spgd", 100, 3)[1]
    b = run_two_process(tmp_path / "b", free_ports, "spgd", 100, 3)[1]
    assert [frame_key(f) for f in a] == [frame_key(f) for f in b]


def test_freerun_loop_closes(tmp_path, free_ports) -> None:
    # 500 Hz leaves the controller 2 ms per frame: at 2000 Hz a loaded machine skipped most frames (sim time
    # ran on without commands) and the second half fell to 0.50; at 500 Hz 0.99 with four busy loops beside.
    summary, frames, _ = run_two_process(tmp_path, free_ports, "spgd", 400, 2, "--mode", "freerun",
                                         "--frame-rate", "500")
    assert summary["mode"] == "freerun"
    assert summary["exchanges"] == 400
    assert summary["frames_from_head"] >= 400  # the newest frame's head each time, stale ones included
    # In free run the plant keeps publishing: frames held without a fresh command are flagged HELD.
    assert len(frames) >= 400
    # No control keeps J = exp(-1/1.16) = 0.422 on the unit circle: the loop must have closed by the second half.
    assert summary["mean_metric_second_half"] > 0.7, summary["mean_metric_second_half"]
