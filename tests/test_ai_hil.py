"""The AI controllers through the Zenoh services: phases, save/load, runtime control."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest

from controller.ai import AIController
from controller.registry import build_controller
from plant.scenarios import make_rig
from powerbeam.config import parse_run_config
from powerbeam.launcher import launch
from powerbeam.loop import run_inprocess
from protocol.control import ask
from protocol.session import TransportConfig, loopback
from tests.helpers import ENTRY as POWERBEAM
from tests.helpers import descendants, service

pytestmark = pytest.mark.hil  # services as processes / Zenoh sessions (`-m "not hil"` skips)



def test_ai_train_save_then_load_and_infer_over_zenoh(tmp_path) -> None:
    """Over Zenoh: training then inference phases, ``--save``, and ``--load`` of that network for an
    inference-only run whose every exchange equals the same saved network run in process.

    That the network learns is tested in process (tests/test_ai.py); that an AI run over Zenoh is the
    in-process run bit for bit, on the beam, by tests/test_run_config.py."""
    net = tmp_path / "net.pt"
    out = subprocess.run(POWERBEAM + ["run", "--controller", "ai", "--train-exchanges", "200", "--exchanges",
                                      "300", "--seed", "1", "--no-record", "--save", str(net), "--json"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    phases = {p["name"]: p for p in s["phases"]}
    assert phases["train"]["exchanges"] == 200 and phases["inference"]["exchanges"] == 100
    assert s["frames_from_head"] == 0  # the network reads pixels: every frame from its payload
    assert s["updates"] > 0 and net.stat().st_size > 1000
    again = launch(parse_run_config({"seed": 1, "recorder": {"enabled": False}, "controller": {
        "name": "ai", "exchanges": 300, "train_exchanges": 0, "load": str(net)}}), workdir=str(tmp_path / "again"))
    assert [p["name"] for p in again["phases"]] == ["inference"] and again["updates"] == 0
    rig = make_rig("tracking", seed=1)
    ref = run_inprocess(rig, AIController.load(net, train_exchanges=0, threads=1), 300).summary
    assert (again["mean_metric"], again["final_metric"]) == (ref["mean_metric"], ref["final_metric"])
    assert not descendants()


def test_ai_on_the_beam_plant(tmp_path) -> None:
    """Over Zenoh, with the diagnostics in the summary: the image-conditioned network's output responds to the
    image from the first frames, and its features are alive."""
    s = launch(parse_run_config({
        "seed": 2, "timeout_s": 600, "plant": {"scenario": "beam", "preset": "fast"}, "recorder": {"enabled": False},
        "controller": {"name": "ai", "exchanges": 300, "train_exchanges": 200,
                       "settings": {"space": "zernike", "diagnostics_every": 10}}}), workdir=str(tmp_path))
    assert [p["name"] for p in s["phases"]] == ["train", "inference"]
    assert s["phases"][0]["exchanges"] == 200 and s["updates"] > 0
    d = s["diagnostics"]
    assert d["reference_tilt_gain"] > 0 and d["train"]["samples"] + d["inference"]["samples"] >= 20
    assert d["train"]["image_sensitivity"] > 1e-3 and d["train"]["dead_features"] < 0.02 * d["train"]["features"]
    # The metric against an independent reference on the same seed: the focus held (the AI's starting point)
    # gives 0.054 and no compensation 0.011 over these 300 exchanges (Cn2 1e-15); the AI measured 0.063.
    rig = make_rig("beam", preset="fast", seed=2)
    focus = run_inprocess(rig, build_controller("none", rig.describe(), {"control": "focus"}), 300)
    assert s["mean_metric"] > 0.8 * focus.summary["mean_metric"], (s["mean_metric"], focus.summary["mean_metric"])


def _status_when(transport: TransportConfig, ready, log: Path, timeout_s: float = 60.0):
    """The running controller's status once ``ready(status)`` holds (asked every 0.3 s; its log on a timeout)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            status = ask("sim", "controller", transport, "status", timeout_s=1.0)
            if ready(status):
                return status
        except Exception:
            pass
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.3)


def test_runtime_control_of_a_running_controller(tmp_path, free_ports) -> None:
    plant_port, ctrl_port = free_ports(2)
    plant = service("plant", tmp_path, "plant", "--listen", f"tcp/127.0.0.1:{plant_port}")
    ctrl = service("controller", tmp_path, "controller", "--listen", f"tcp/127.0.0.1:{ctrl_port}", "--connect",
                   f"tcp/127.0.0.1:{plant_port}", "--controller", "ai", "--exchanges", "0", "--quiet")
    transport = TransportConfig(connect=(loopback(ctrl_port),))
    try:
        status = _status_when(transport, lambda s: s.ok, tmp_path / "controller.log")
        assert status.controller == "ai" and status.phase == "train" and status.training
        off = ask("sim", "controller", transport, "train", training=False)
        assert off.ok and not off.training
        time.sleep(0.5)
        assert ask("sim", "controller", transport, "status").phase == "inference"
        path = tmp_path / "live.pt"
        assert ask("sim", "controller", transport, "save", path=str(path)).ok and path.stat().st_size > 1000
        loaded = ask("sim", "controller", transport, "load", path=str(path))
        assert loaded.ok, loaded.message
        bad = ask("sim", "controller", transport, "load", path=str(tmp_path / "missing.pt"))
        assert not bad.ok and "no saved controller" in bad.message
        cli = subprocess.run(POWERBEAM + ["control", "--connect", loopback(ctrl_port), "train", "on"],
                             capture_output=True, text=True, timeout=60)
        assert cli.returncode == 0 and "training on" in cli.stdout
        assert ctrl.poll() is None
    finally:
        ctrl.stop()
        plant.stop()
    assert not descendants()


def test_a_network_loaded_into_a_running_spgd_controller_reads_pixels(tmp_path, free_ports) -> None:
    """SPGD reads frames from their heads (no pixels); a network loaded in its place at runtime gets every frame
    with its image from then on, the one in flight when the request is served included."""
    desc = make_rig("tracking").describe()
    net = build_controller("ai", desc, {"threads": 1})
    net.reset(desc)
    net.save(tmp_path / "net.pt")
    plant_port, ctrl_port = free_ports(2)
    plant = service("plant", tmp_path, "plant", "--listen", f"tcp/127.0.0.1:{plant_port}")
    ctrl = service("controller", tmp_path, "controller", "--listen", f"tcp/127.0.0.1:{ctrl_port}", "--connect",
                   f"tcp/127.0.0.1:{plant_port}", "--controller", "spgd", "--exchanges", "0",
                   "--summary", str(tmp_path / "summary.json"), "--quiet")
    transport = TransportConfig(connect=(loopback(ctrl_port),))
    try:
        _status_when(transport, lambda s: s.ok and s.values.get("updates", 0) > 50, tmp_path / "controller.log")
        # the controller process imports torch for the load: seconds on a busy machine
        loaded = ask("sim", "controller", transport, "load", path=str(tmp_path / "net.pt"), timeout_s=60.0)
        assert loaded.ok and loaded.controller == "ai", loaded.message
        before = ask("sim", "controller", transport, "status", timeout_s=30.0).values["updates"]
        deadline = time.monotonic() + 60
        while ask("sim", "controller", transport, "status", timeout_s=30.0).values["updates"] < before + 20:
            assert ctrl.poll() is None and time.monotonic() < deadline, (tmp_path / "controller.log").read_text()
            time.sleep(0.3)
    finally:
        ctrl.stop()
        plant.stop()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert ctrl.poll() == 0 and summary["protocol_errors"] == 0, (tmp_path / "controller.log").read_text()
    assert 50 < summary["frames_from_head"] < summary["exchanges"]
    assert not descendants()


def test_control_of_a_controller_that_does_not_learn(tmp_path, free_ports) -> None:
    plant_port, ctrl_port = free_ports(2)
    plant = service("plant", tmp_path, "plant", "--listen", f"tcp/127.0.0.1:{plant_port}")
    ctrl = service("controller", tmp_path, "controller", "--listen", f"tcp/127.0.0.1:{ctrl_port}", "--connect",
                   f"tcp/127.0.0.1:{plant_port}", "--controller", "spgd", "--exchanges", "0", "--quiet")
    try:
        deadline = time.monotonic() + 60
        while True:
            out = subprocess.run(POWERBEAM + ["control", "--connect", loopback(ctrl_port), "--timeout", "1",
                                              "train", "off"], capture_output=True, text=True, timeout=60)
            if "does not" in out.stdout + out.stderr or "no weights" in out.stdout:
                break
            assert time.monotonic() < deadline, out.stdout + out.stderr
            time.sleep(0.3)
        assert out.returncode == 1 and "Traceback" not in out.stderr
    finally:
        ctrl.stop()
        plant.stop()
