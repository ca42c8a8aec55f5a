"""The GenICam camera driver (plant/drivers/genicam.py) against Aravis's fake GigE Vision camera on loopback:
real GVCP/GVSP, every frame checked pixel by pixel against the fake's pattern."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

from plant.drivers.genicam import Acquisition, CameraError, CameraSettings, GenICamCamera, PixelFormat
from powerbeam.fakes.camera import pattern
from tests.lab_fakes import CAMERA, fake_camera, needs_aravis

pytestmark = [pytest.mark.hil, *needs_aravis]


def _camera(**settings) -> GenICamCamera:
    camera = GenICamCamera(CAMERA, CameraSettings(**settings))
    camera.open()
    camera.start()
    return camera


@pytest.mark.parametrize(("fmt", "width", "height", "offset_x"), [
    (PixelFormat.MONO16, 64, 48, 0), (PixelFormat.MONO8, 40, 24, 16)])
def test_each_trigger_gives_one_frame_equal_to_the_fakes_pattern(fmt, width, height, offset_x) -> None:
    with fake_camera():
        camera = _camera(width=width, height=height, offset_x=offset_x, pixel_format=fmt)
        try:
            assert camera.identity.startswith("Aravis Fake")
            ids = []
            for _ in range(40):
                before = camera.delivered
                camera.trigger()
                frame = camera.next_frame(after=before)
                assert frame.image.shape == (height, width)
                assert frame.image.dtype == (np.uint8 if fmt is PixelFormat.MONO8 else np.uint16)
                np.testing.assert_array_equal(frame.image, pattern(width, height, frame.frame_id, fmt.value))
                ids.append(frame.frame_id)
            assert np.all(np.diff(ids) == 1)  # one frame per trigger, none skipped, none twice
            assert camera.counter_snapshot() == {"camera_frames": 40, "camera_overwritten": 0, "camera_lost": 0,
                                                 "camera_incomplete": 0}
            with pytest.raises(CameraError, match="no frame within 100 ms"):
                camera.next_frame(timeout_s=0.1)  # no trigger, no frame
        finally:
            camera.close()


def test_the_pattern_helper_is_the_fakes_documented_ramp() -> None:
    """Independent of the fake: the Mono16 ramp of the Aravis 0.8 fake, worked out by hand."""
    img = pattern(3, 2, 65401)
    assert img[0, 0] == (256 * 65401) % 65535 == 31231
    assert img[1, 2] == (256 * 65404) % 65535
    assert pattern(3, 2, 5, exposure_us=9999).max() == 0  # below 10 ms the fake's frames are black


def _open_error(address: str, **settings) -> str:
    """The CameraError of opening ``address``, in a fresh process: after a failed open, Aravis 0.8 keeps
    process-wide state that stops the stream of the next camera opened in the same process after ~80 frames
    (seen here; a plant whose camera fails to open exits, so only a test process opens another after it)."""
    code = ("import sys; from plant.drivers.genicam import CameraError, CameraSettings, GenICamCamera\n"
            f"camera = GenICamCamera({address!r}, CameraSettings(**{settings!r}))\n"
            "try:\n    camera.open()\nexcept CameraError as exc:\n    print(exc); sys.exit(3)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 3, out.stdout + out.stderr
    return out.stdout.strip()


def test_a_pixel_format_the_camera_lacks_is_a_clear_error() -> None:
    with fake_camera():
        message = _open_error(CAMERA, pixel_format="Mono12")
    assert re.search("pixel format Mono12 not offered .*Mono16", message) and "\n" not in message


def test_no_camera_at_the_address_is_one_line() -> None:
    message = _open_error(CAMERA)
    assert "cannot open" in message and "\n" not in message


def test_freerun_returns_each_frame_once() -> None:
    with fake_camera():
        camera = _camera(width=64, height=64, acquisition=Acquisition.FREERUN, frame_rate_hz=500)
        try:
            camera.check_delivers()  # the stream is up (its first buffer can come back incomplete)
            frames = [camera.next_frame(timeout_s=2) for _ in range(100)]
        finally:
            camera.close()
    ids = [f.frame_id for f in frames]
    assert np.all(np.diff(ids) >= 1)  # strictly newer every time: never the same frame twice
    for f in frames:
        np.testing.assert_array_equal(f.image, pattern(64, 64, f.frame_id))
    c = camera.counters
    assert c.completed >= 100 and c.lost == 0 and not c.incomplete
    # Every frame was taken or counted as not taken (a few may arrive between the last take and the close).
    assert c.overwritten >= (ids[-1] - ids[0] + 1) - 100
    assert 0 <= c.completed - c.overwritten - 101 <= 3  # 101 taken: check_delivers' frame too


def test_lost_packets_are_counted_and_never_published() -> None:
    with fake_camera(lost_ratio=0.02):
        camera = _camera(width=256, height=256, acquisition=Acquisition.FREERUN, frame_rate_hz=200)
        try:
            frames = [camera.next_frame(timeout_s=2) for _ in range(60)]
            counts = camera.counter_snapshot()
        finally:
            camera.close()
    assert counts["camera_incomplete"] > 0, counts  # 2 % of ~18 packets per frame: most frames lose one
    for f in frames:  # only complete frames come out, and each is exactly the fake's
        np.testing.assert_array_equal(f.image, pattern(256, 256, f.frame_id))


@pytest.mark.parametrize(("ids", "lost"), [([1, 2, 3], 0), ([1, 3, 6], 3), ([65534, 65535, 1, 2], 0),
                                           ([65535, 2], 1), ([10, 9], 65533)])
def test_frame_id_gaps_are_lost_frames(ids, lost) -> None:
    camera = GenICamCamera(CAMERA)
    for i in ids:
        camera._count_gap(i)
    assert camera.counters.lost == lost
