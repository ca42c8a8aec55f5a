"""The conformance suite (protocol/conformance/): emulated rigs and the example driver pass, a broken plant fails."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest
import zenoh
from click.testing import CliRunner

from plant.core import PlantCore
from powerbeam.cli.conformance import conformance_command
from protocol import codec, keys
from protocol.codec import encode_frame, encode_rig_description, encode_status
from protocol.conformance import format_results, run_conformance
from protocol.messages import ChannelSpec, Frame, ImageSpec, RigDescription, Status, TimingMode
from protocol.session import FRAME_QOS, TransportConfig, loopback
from tests.helpers import ServedMopa, descendants, service

pytestmark = pytest.mark.hil  # services as processes / Zenoh sessions (`-m "not hil"` skips)

SMALL = ("--set", "grid=64")
QUIET_S = 0.15
"""How long the in-process runs watch for a frame that must not come (the CLI's default, 0.5 s, is run by the
CLI test): on loopback one comes within milliseconds."""
DEFECT_TIMEOUT_S = 1.0
"""How long the defect runs wait for a reply or a counter that never comes (the suite's default is 5 s)."""


def _failures(results) -> list[str]:
    return [f"{r.name}: {r.detail}" for r in results if not r.passed]


def test_tracking_rig_lockstep_passes_through_the_cli(tmp_path, free_port) -> None:
    plant = service("plant", tmp_path, "plant", "--listen", loopback(free_port), "--rig", "conf", *SMALL)
    try:
        out = CliRunner().invoke(conformance_command, ["--rig", "conf", "--connect", loopback(free_port)])
    finally:
        plant.stop()
    assert out.exit_code == 0, out.output
    assert "FAIL" not in out.output and "19/19 checks passed" in out.output
    assert plant.poll() == 0, (tmp_path / "plant.log").read_text()
    assert not descendants()


def test_tracking_rig_freerun_passes(tmp_path, free_port) -> None:
    plant = service("plant", tmp_path, "plant", "--listen", loopback(free_port), "--rig", "conf", "--mode", "freerun",
                    "--frame-rate", "100", *SMALL)
    try:
        results = run_conformance("conf", TransportConfig(connect=(loopback(free_port),)), quiet_s=QUIET_S)
    finally:
        plant.stop()
    assert not _failures(results), format_results(results)
    names = {r.name for r in results}
    assert {"watchdog", "timing mode", "clamping", "reject malformed", "new stream"} <= names
    assert not descendants()


@pytest.mark.parametrize("mode", [TimingMode.LOCKSTEP, TimingMode.FREERUN])
def test_example_mopa_driver_passes_behind_the_plant_service(free_port, mode) -> None:
    plant = ServedMopa("mopa", free_port, mode=mode, frame_rate_hz=100.0)
    try:
        results = run_conformance("mopa", TransportConfig(connect=(loopback(free_port),)), quiet_s=QUIET_S)
    finally:
        plant.close()
    rig = plant.rig
    assert not _failures(results), format_results(results)
    info = next(r for r in results if r.name == "info")
    assert "example_mopa: K = 7 (piston_00...)" in info.detail
    assert rig.state.value == "finalized" and not rig.card.output_enabled  # shut down with the laser off


class BrokenPlant:
    """A lockstep plant written with plain Zenoh that answers every command with a bad frame."""

    def __init__(self, rig: str, port: int, breakage: str) -> None:
        self.rig, self.breakage = rig, breakage
        self.desc = RigDescription(rig=rig, scenario="broken", channels=(ChannelSpec("u1", "1", -1.0, 1.0),
                                                                          ChannelSpec("u2", "1", -1.0, 1.0)),
                                   image=ImageSpec(8, 8, 0.1, 0.0, 0.0), time_step_s=0.1,
                                   timing_mode=TimingMode.LOCKSTEP, state="waiting")
        self.session = TransportConfig(listen=(loopback(port),)).open()
        self.stop = threading.Event()
        self.frames = self.session.declare_publisher(keys.frame(rig), **FRAME_QOS)
        self.commands = self.session.declare_subscriber(keys.command(rig), zenoh.handlers.FifoChannel(256))
        self.queryables = [
            self.session.declare_queryable(keys.info(rig), lambda q: q.reply(
                keys.info(rig), encode_rig_description(self.desc))),
            self.session.declare_queryable(keys.status(rig, "plant"), lambda q: q.reply(
                keys.status(rig, "plant"), encode_status(Status(node="plant", role="plant", state="waiting", counters={
                    c: 0 for c in ("frames_published", "commands_accepted", "commands_clamped", "commands_rejected",
                                   "commands_duplicate", "commands_stale")})))),
        ]
        self.token = self.session.liveliness().declare_token(keys.alive(rig, "plant"))
        self.thread = threading.Thread(target=self._serve, name="broken-plant")
        self.thread.start()

    def _serve(self) -> None:
        seq = 0
        while not self.stop.is_set():
            if self.commands.try_recv() is None:
                time.sleep(0.005)
                continue
            seq += 1
            image = np.zeros((4, 4) if self.breakage == "image" else (8, 8), np.float32)
            frame = Frame(seq=seq, command_seq=seq, sim_time_s=0.0, metric=0.5, image=image, control=np.zeros(2),
                          pixel_pitch_m=0.1, publish_time_ns=time.time_ns(),
                          version=2 if self.breakage == "version" else 1)
            self.frames.put(encode_frame(frame))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.token.undeclare()
        for q in self.queryables:
            q.undeclare()
        self.session.close()


@pytest.mark.parametrize(("breakage", "why"), [("version", "protocol version 2"), ("image", "image is 4x4")])
def test_the_suite_detects_a_broken_plant(free_port, breakage, why) -> None:
    broken = BrokenPlant("broken", free_port, breakage)
    try:
        results = run_conformance("broken", TransportConfig(connect=(loopback(free_port),)), timeout_s=3.0,
                                  quiet_s=0.2)
    finally:
        broken.close()
    by_name = {r.name: r for r in results}
    assert by_name["liveliness"].passed and by_name["info"].passed and by_name["status"].passed
    assert not by_name["frame fields"].passed and why in by_name["frame fields"].detail
    text = format_results(results, "broken")
    assert "FAIL  frame fields" in text and "FAILED" in text


def test_results_are_plain_data() -> None:
    r = run_conformance("nobody", TransportConfig(listen=(), connect=()), timeout_s=0.5)
    assert [x.name for x in r] == ["liveliness", "remaining checks"] and not r[0].passed
    assert dataclasses.asdict(r[0])["passed"] is False


def _accept_non_finite(values, name, expected):
    control = np.fromiter(values, dtype=np.float64, count=len(values))
    if expected is not None and control.shape[0] != expected:
        return _control_vector(values, name, expected)
    return control


def _echo_next(self, flags, clock=time.time_ns):
    frame = _measure(self, flags, clock)
    return dataclasses.replace(frame, command_seq=frame.command_seq + 1)


def _head_with_another_metric(frame):
    payload, _ = _encode_frame_parts(frame)
    return payload, _encode_frame_parts(dataclasses.replace(frame, metric=frame.metric + 0.25))[1]


def _unclamped(self, control):
    self._last = np.array(control)
    return np.array(control), 0


# One defect each, planted in the real plant service (in this process) in front of the example MOPA driver, which
# passes every check without them (test above). Each must fail its named check, and only a few others.
DEFECTS = {
    "no clamping": ("plant.safety.CommandGuard.admit", _unclamped, "clamping"),
    "NaN accepted": ("protocol.codec._control_vector", _accept_non_finite, "reject non_finite"),
    "duplicates re-applied": ("plant.core.PlantCore.classify", lambda self, command: "fresh", "duplicate command"),
    "wrong sequence echo": ("plant.core.PlantCore.measure", _echo_next, "frame fields"),
    "head disagrees with its payload": ("plant.service.encode_frame_parts", _head_with_another_metric,
                                        "frame fields"),
    "no watchdog": (None, None, "watchdog"),
}
_control_vector = codec._control_vector
_measure = PlantCore.measure
_encode_frame_parts = codec.encode_frame_parts


@pytest.mark.parametrize(("defect", "mode"), [(d, TimingMode.LOCKSTEP) for d in DEFECTS]
                         + [("no watchdog", TimingMode.FREERUN)])
def test_a_plant_with_one_defect_fails_that_check(free_port, monkeypatch, defect, mode) -> None:
    target, replacement, check = DEFECTS[defect]
    if target is not None:
        monkeypatch.setattr(target, replacement)
    watchdog = 1e6 if defect == "no watchdog" else None
    plant = ServedMopa("mopa", free_port, mode=mode, frame_rate_hz=100.0, watchdog_s=watchdog)
    try:
        # A defect is seen in milliseconds on loopback; the waits that expire here (a counter that never moves, a
        # reply that never comes) are this test's cost, so they are shorter than the CLI's defaults.
        results = run_conformance("mopa", TransportConfig(connect=(loopback(free_port),)), timeout_s=DEFECT_TIMEOUT_S,
                                  quiet_s=QUIET_S)
    finally:
        plant.close(expect_errors=True)  # an unclamped or NaN command makes the driver refuse and the service fail
    failed = {r.name for r in results if not r.passed}
    assert check in failed, format_results(results)
