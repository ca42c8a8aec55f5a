"""LabRig (plant/drivers/lab.py) over the fakes: Aravis's fake GigE Vision camera and the fake SCPI
instrument, both on loopback. Lockstep exchanges checked pixel by pixel and volt by volt, the safety
order on activation, on deactivation and on every fault, the conformance suite, SPGD over Zenoh through
both fakes, and a 500 Hz free-run camera through the plant service."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from click.testing import CliRunner

from plant.drivers import load_driver
from plant.drivers.calibration import LabCalibration, PvaCalibration, PvaMetric
from plant.rig import RigError, RigState
from powerbeam.cli.conformance import conformance_command
from powerbeam.fakes.camera import pattern
from powerbeam.fakes.instrument import FakeInstrument, Fault
from protocol.codec import decode_frame
from protocol.conformance import format_results, run_conformance
from protocol.messages import TimingMode
from protocol.session import TransportConfig, loopback
from tests.helpers import ServedRig, Tap, descendants, service
from tests.lab_fakes import (
    CHANNELS,
    SAFE_VOLTS,
    assert_safe_order,
    fake_camera,
    fault_index,
    lab_settings,
    needs_aravis,
    order_after,
    write_calibration,
)

DRIVER = "plant.drivers.lab:LabRig"
GAIN = np.array([0.5, -0.25, 2.0, 3.0])
OFFSET = np.array([1.0, 0.0, -0.5, 0.0])
INVERSE_256 = pow(256, -1, 65535)


def frame_id_of(image: np.ndarray) -> int:
    """The fake's frame id, read back from its Mono16 pattern: pixel (0, 0) is 256 id mod 65535."""
    return int(image[0, 0]) * INVERSE_256 % 65535


@pytest.fixture
def instrument():
    with FakeInstrument(CHANNELS) as fake:
        yield fake


@pytest.fixture
def fast_profile(tmp_path):
    path = tmp_path / "fast.toml"
    path.write_text("[connection]\ntimeout_s = 0.3\n")
    return str(path)


def _rig(instrument, tmp_path, profile=None, **calibration):
    settings = lab_settings(instrument.resource, write_calibration(tmp_path / "lab.toml", **calibration))
    if profile:
        settings.update(actuator_profile=profile, laser_profile=profile)
    return load_driver(DRIVER, rig_name="lab", settings=settings)


# --- the calibration file and the metric, no hardware ---------------------------------------------------------


@pytest.mark.parametrize(("extra", "message"), [
    ("dark = 0\ncolour = 1\n", "pva.colour: Extra inputs"),
])
def test_a_bad_calibration_file_is_one_line(tmp_path, extra, message) -> None:
    path = write_calibration(tmp_path / "lab.toml", extra=extra)
    with pytest.raises(RigError, match=message) as err:
        LabCalibration.from_file(path)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(("old", "new", "message"), [
    ("region = [16, 8, 32, 32]", "region = [40, 8, 32, 32]", "not inside the 64x48 image"),
    ("gain_v_per_unit = 3.0", "gain_v_per_unit = 30.0", "tilt_y_00.*outside the instrument's -10.0..10.0 V"),
    ("safe = 0.5", "safe = 5", "min <= safe <= max"),
    ('name = "piston_01"', 'name = "piston_00"', "channel names must be unique"),
])
def test_a_calibration_that_cannot_be_right_is_refused(tmp_path, old, new, message) -> None:
    path = write_calibration(tmp_path / "lab.toml")
    path.write_text(path.read_text().replace(old, new))
    with pytest.raises(RigError, match=message):
        LabCalibration.from_file(path)


def test_the_metric_is_the_pva_weighting_of_the_region() -> None:
    """Closed form: one bright pixel at distance r from the region's centre weighs exp(-r^2 / beta^2)."""
    metric = PvaMetric(PvaCalibration(region=(2, 1, 5, 5), pixel_pitch_m=1e-3, beta_m=2e-3, reference=4.0,
                                      dark=1.0))
    image = np.ones((8, 10))
    image[3, 4] = 9.0  # the region's centre pixel (x 2 + 2, y 1 + 2)
    assert metric(image) == pytest.approx(8.0 / 4.0)
    image[3, 4], image[1, 6] = 1.0, 9.0  # the region's corner pixel: r^2 = 2 (2 mm)^2
    assert metric(image) == pytest.approx(8.0 * math.exp(-8e-6 / 4e-6) / 4.0)
    image[0, 0] = 1e9  # outside the region: ignored
    assert metric(image) == pytest.approx(8.0 * math.exp(-2.0) / 4.0)


# --- the rig over both fakes ------------------------------------------------------------------------------


class TestOverTheFakes:
    pytestmark = [pytest.mark.hil, *needs_aravis]

    def test_lockstep_frames_and_volts_are_exact_and_activation_is_in_order(self, instrument, tmp_path) -> None:
        with fake_camera():
            rig = _rig(instrument, tmp_path)
            rig.configure()
            assert order_after(instrument.snapshot(), 0) == [("emission", False)]  # a laser left on goes off
            start = len(instrument.snapshot())
            rig.activate()
            assert order_after(instrument.snapshot(), start) == [
                ("volts", pytest.approx(SAFE_VOLTS, abs=1e-6)), ("output", True), ("emission", True)]
            rng = np.random.default_rng(7)
            ids, region = [], (slice(8, 40), slice(16, 48))
            y, x = np.mgrid[0:32, 0:32]
            weight = np.exp(-(((x - 15.5) * 1e-3) ** 2 + ((y - 15.5) * 1e-3) ** 2) / 1e-4)
            for _ in range(30):
                u = rng.uniform([-3, -3, -1, -1], [3, 3, 1, 1])
                rig.apply_command(u)
                m = rig.read()
                np.testing.assert_allclose(instrument.volts, GAIN * u + OFFSET, rtol=0, atol=1e-6)
                np.testing.assert_allclose(m.control, u, rtol=0, atol=2e-6)  # what the instrument read back
                fid = frame_id_of(m.image)
                np.testing.assert_array_equal(m.image, pattern(64, 48, fid).astype(np.float32))
                assert m.metric == pytest.approx(float((m.image[region] * weight).sum()) / 1e6, rel=1e-12)
                ids.append(fid)
            assert np.all(np.diff(ids) == 1)  # one triggered frame per command
            # One frame more: activation checks that the camera delivers before the laser goes on.
            assert rig.counters()["camera_frames"] == 31 and rig.counters()["actuator_readbacks"] == 31
            start = len(instrument.snapshot())
            rig.deactivate()
            assert_safe_order(instrument.snapshot(), start)
            rig.shutdown()
        assert not instrument.emission and not instrument.output

    @pytest.mark.parametrize("fault", [Fault.WRONG_READBACK, Fault.ERROR, Fault.DROP, Fault.STALL])
    def test_an_instrument_fault_stops_the_laser_first(self, instrument, tmp_path, fast_profile, fault) -> None:
        with fake_camera():
            rig = _rig(instrument, tmp_path, profile=fast_profile)
            rig.configure()
            rig.activate()
            rig.apply_command(np.zeros(CHANNELS))
            rig.read()
            instrument.inject(fault)
            with pytest.raises(RigError) as err:
                rig.apply_command(np.full(CHANNELS, 0.25))
            events = instrument.snapshot()
            assert rig.state is RigState.FAULT and "\n" not in str(err.value)
            assert not instrument.emission and not instrument.output
            assert_safe_order(events, fault_index(events), written=tuple(GAIN * 0.25 + OFFSET))
            assert rig.fault_log[0] == "emission off" and rig.fault_log[-1] == "output off"
            rig.shutdown()  # after the fault: nothing raised, nothing switched on again
        assert order_after(instrument.snapshot(), len(events)) == []
        expected = {Fault.WRONG_READBACK: "read-back of piston_00 is 1.225000 V, 1.125000 V written",
                    Fault.ERROR: "-300 Device-specific error; injected", Fault.DROP: "failed",
                    Fault.STALL: "Timeout"}[fault]
        assert expected in str(err.value)

    @pytest.mark.parametrize(("acquisition", "message"), [
        ("freerun", "no frame within 300 ms"),  # the frame timeout
        ("triggered", "TriggerSoftware.*timeout"),  # the trigger's own GVCP write times out first (2.5 s)
    ])
    def test_a_camera_that_dies_is_a_fault_within_its_timeout(self, instrument, tmp_path, acquisition,
                                                              message) -> None:
        with fake_camera() as camera:
            rig = _rig(instrument, tmp_path, frame_timeout_s=0.3, acquisition=acquisition, frame_rate_hz=200)
            rig.configure()
            rig.activate()
            rig.apply_command(np.zeros(CHANNELS))
            rig.read()
            camera.process.kill()
            camera.process.wait(10)
            rig.apply_command(np.full(CHANNELS, 0.1))
            start = len(instrument.snapshot())
            t0 = time.monotonic()
            with pytest.raises(RigError, match=message):
                while True:  # free-run: frames already in flight may still come
                    rig.read()
            elapsed = time.monotonic() - t0
            assert rig.state is RigState.FAULT
            assert_safe_order(instrument.snapshot(), start)
            rig.shutdown()
        # Not a speed check: the fault comes from a timeout (0.3 s, or GVCP's 2.5 s), not from a hang.
        assert elapsed < 2.5 + 5.0

    def test_the_conformance_suite_passes_through_the_cli(self, instrument, tmp_path, free_port) -> None:
        cal = write_calibration(tmp_path / "lab.toml")
        with fake_camera():
            plant = service("plant", tmp_path, "plant", "--listen", loopback(free_port), "--rig", "lab",
                            "--driver", DRIVER, "--set", "camera=127.0.0.1",
                            "--set", f"actuator={instrument.resource}", "--set", f"laser={instrument.resource}",
                            "--set", f"calibration={cal}")
            try:
                out = CliRunner().invoke(conformance_command, ["--rig", "lab", "--connect", loopback(free_port)])
            finally:
                plant.stop()
        assert out.exit_code == 0, out.output + (tmp_path / "plant.log").read_text()
        assert "FAIL" not in out.output and "checks passed" in out.output
        assert plant.poll() == 0, (tmp_path / "plant.log").read_text()
        assert not instrument.emission and not instrument.output  # the plant's exit switched everything off
        assert not descendants()

    def test_freerun_conformance_in_process(self, instrument, tmp_path, free_port) -> None:
        with fake_camera():
            rig = _rig(instrument, tmp_path, acquisition="freerun", frame_rate_hz=200)
            served = ServedRig(rig, "lab", free_port, mode=TimingMode.FREERUN, frame_rate_hz=200.0)
            try:
                results = run_conformance("lab", TransportConfig(connect=(loopback(free_port),)), quiet_s=0.15)
            finally:
                served.close()
        assert all(r.passed for r in results), format_results(results)

    def test_spgd_closes_its_loop_over_zenoh_through_both_fakes(self, instrument, tmp_path, free_ports) -> None:
        plant_port, ctrl_port = free_ports(2)
        cal = write_calibration(tmp_path / "lab.toml")
        with fake_camera():
            plant = service("plant", tmp_path, "plant", "--listen", loopback(plant_port), "--rig", "lab",
                            "--driver", DRIVER, "--set", "camera=127.0.0.1",
                            "--set", f"actuator={instrument.resource}", "--set", "laser=none",
                            "--set", f"calibration={cal}")
            try:
                ctrl = service("controller", tmp_path, "controller", "--rig", "lab", "--connect",
                               loopback(plant_port), "--listen", loopback(ctrl_port), "--exchanges", "300",
                               "--summary", str(tmp_path / "summary.json"), "--quiet")
                assert ctrl.process.wait(120) == 0, (tmp_path / "controller.log").read_text()
            finally:
                plant.stop()
        summary = json.loads((tmp_path / "summary.json").read_text())
        assert summary["exchanges"] == 300
        assert instrument.writes >= 301  # the safe command, then one write per SPGD command (plus probes)
        assert plant.poll() == 0, (tmp_path / "plant.log").read_text()

    def test_a_500_hz_freerun_camera_through_the_plant_publishes_no_frame_twice(self, instrument, tmp_path,
                                                                              free_port) -> None:
        summary = tmp_path / "plant.json"
        with fake_camera(lost_ratio=0.002):
            rig = _rig(instrument, tmp_path, acquisition="freerun", frame_rate_hz=500)
            served = ServedRig(rig, "lab", free_port, mode=TimingMode.FREERUN, frame_rate_hz=500.0,
                             summary_path=str(summary))
            tap = Tap("lab", [free_port])
            try:
                deadline = time.monotonic() + 30
                while len(tap.frames) < 600 and time.monotonic() < deadline:
                    time.sleep(0.05)
            finally:
                tap.close()
                served.close()
        frames = [decode_frame(b) for b in list(tap.frames)]
        assert len(frames) >= 600
        ids = [frame_id_of(f.image) for f in frames]
        assert len(set(ids)) == len(ids)  # no camera frame published twice
        for f, fid in zip(frames[::25], ids[::25], strict=True):
            np.testing.assert_array_equal(f.image, pattern(64, 48, fid).astype(np.float32))
        counters = json.loads(summary.read_text())["counters"]
        assert counters["camera_frames"] >= len(frames)
        assert {"camera_lost", "camera_incomplete", "camera_overwritten"} <= set(counters)
        assert counters["frames_published"] >= len(frames)
