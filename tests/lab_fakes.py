"""The lab's fakes for the tests: the fake GigE Vision camera as a process, a calibration file, the order checks.

Only one fake camera can serve 127.0.0.1:3956 at a time (Aravis binds that GVCP port with address
reuse, so a second one would share it silently), hence every test that starts one is in the xdist
group ``gige``: pytest-xdist runs them one after another on one worker.
"""

from __future__ import annotations

import tempfile
import textwrap
import threading
from contextlib import contextmanager
from pathlib import Path

import psutil
import pytest

from powerbeam.fakes.instrument import Event
from powerbeam.processes import ProcessGroup

try:
    import gi

    gi.require_version("Aravis", "0.8")
    from gi.repository import Aravis  # noqa: F401

    HAVE_ARAVIS = True
except (ImportError, ValueError):
    HAVE_ARAVIS = False

needs_aravis = [
    pytest.mark.skipif(not HAVE_ARAVIS, reason="Aravis 0.8 + PyGObject missing: scripts/install.sh --test"),
    pytest.mark.xdist_group("gige"),
]

CAMERA = "127.0.0.1"
GVCP_PORT = 3956


@contextmanager
def fake_camera(lost_ratio: float = 0.0, trigger_hz: float = 2000.0):
    """A fake camera process on 127.0.0.1 until the block ends (or the test kills it: ``.process.kill()``)."""
    taken = [c.pid for c in psutil.net_connections(kind="udp4") if c.laddr and c.laddr.port == GVCP_PORT]
    assert not taken, f"another process (pid {taken}) serves GVCP on port {GVCP_PORT}: stop it, it would answer too"
    with tempfile.TemporaryDirectory() as tmp, ProcessGroup(tmp) as group:
        camera = group.powerbeam("fake-camera", "fake", "camera", "--address", CAMERA, "--lost-ratio",
                                 str(lost_ratio), "--trigger-hz", str(trigger_hz))
        group.wait_ready(camera)
        try:
            yield camera
        finally:
            # A camera given up on is released in a daemon thread (GenICamCamera._release_later): let it finish
            # on this fake, or its AcquisitionStop would reach the next test's fake on the same address.
            for thread in threading.enumerate():
                if thread.name.startswith("release-"):
                    thread.join(15)


CHANNELS = 4
"""Channels of the test lab: gains of both signs, offsets, a safe value off zero."""


def write_calibration(path: Path, *, acquisition: str = "triggered", frame_rate_hz: float = 500.0,
                      width: int = 64, height: int = 48, frame_timeout_s: float = 0.5, verify_every: int = 1,
                      extra: str = "") -> Path:
    path.write_text(textwrap.dedent(f"""\
        [camera]
        width = {width}
        height = {height}
        pixel_format = "Mono16"
        exposure_us = 10000
        acquisition = "{acquisition}"
        frame_rate_hz = {frame_rate_hz}
        frame_timeout_s = {frame_timeout_s}

        [actuator]
        tolerance_v = 1e-3
        verify_every = {verify_every}
        [[actuator.channels]]
        name = "piston_00"
        gain_v_per_unit = 0.5
        offset_v = 1.0
        min = -3.0
        max = 3.0
        [[actuator.channels]]
        name = "piston_01"
        gain_v_per_unit = -0.25
        min = -3.0
        max = 3.0
        safe = 0.5
        [[actuator.channels]]
        name = "tilt_x_00"
        unit = "rad/m"
        gain_v_per_unit = 2.0
        offset_v = -0.5
        min = -1.0
        max = 1.0
        [[actuator.channels]]
        name = "tilt_y_00"
        unit = "rad/m"
        gain_v_per_unit = 3.0
        min = -1.0
        max = 1.0

        [pva]
        region = [16, 8, 32, 32]
        pixel_pitch_m = 1e-3
        beta_m = 0.01
        reference = 1e6
        {extra}"""))
    return path


SAFE_VOLTS = (1.0, -0.125, -0.5, 0.0)
"""The safe command (0, 0.5, 0, 0) through the calibration above, worked out by hand."""


def lab_settings(instrument_resource: str, calibration: Path, laser: bool = True) -> dict:
    return {"camera": CAMERA, "actuator": instrument_resource, "laser": instrument_resource if laser else "none",
            "calibration": str(calibration)}


def order_after(events: list[Event], start: int) -> list[tuple[str, object]]:
    """What the instrument did from event ``start`` on: emission, volts and output changes."""
    return [(e.kind, e.value) for e in events[start:] if e.kind in ("emission", "volts", "output")]


def assert_safe_order(events: list[Event], start: int, written: tuple | None = None) -> None:
    """From event ``start`` on: emission off first, then the safe volts, then output off, nothing else between
    (but the faulty write ``written`` itself, which the instrument applied before its read-back went wrong)."""
    done = order_after(events, start)
    if written is not None and done and done[0][0] == "volts" and done[0][1] == pytest.approx(written, abs=1e-6):
        done = done[1:]
    assert done and done[0] == ("emission", False), done
    safe = next((i for i, (k, v) in enumerate(done) if k == "volts" and v == pytest.approx(SAFE_VOLTS, abs=1e-6)),
                None)
    assert safe == 1 and done[2:] == [("output", False)], done


def fault_index(events: list[Event]) -> int:
    """The index just after the instrument's (last) injected fault."""
    return max(e.index for e in events if e.kind == "fault") + 1
