"""A fake GigE Vision camera: Aravis's own ``GvFakeCamera`` hosted in a small process, for tests and demos.

It serves real GVCP (UDP 3956) and GVSP on ``address`` (an address of one of this host's interfaces,
127.0.0.1 for loopback), so the driver (plant/drivers/genicam.py) talks to it exactly as to a camera.
Run it as ``powerbeam fake camera`` (powerbeam/cli/fake.py); it prints ``ready <address>`` once it serves and
runs until SIGTERM / Ctrl-C.

Its software-trigger poll rate is raised (``--trigger-hz``; Aravis's default 25 Hz makes a triggered
frame wait 19 ms p50). Its pixels are a deterministic function of x, y and the frame id
(:func:`pattern`), so a test can check every frame exactly; ``--lost-ratio`` drops that fraction of
GVSP packets (Aravis's fake does not resend: a lost packet is an incomplete frame). On Aravis 0.8.26 a
Python fill-pattern callback is never called, so the fake cannot carry the emulator's physics: it tests
the protocol and the plumbing, not the optics (../shared/reference/hardware.md).
"""

from __future__ import annotations

import math
import signal
import threading

import numpy as np

from protocol.errors import UserError

SERIAL = "PB-FAKE-0"


class FakeError(UserError, RuntimeError):
    """A fake cannot start (its library is missing, its address is not this host's)."""


def pattern(width: int, height: int, frame_id: int, pixel_format: str = "Mono16", exposure_us: float = 1e4,
            gain: float = 0.0) -> np.ndarray:
    """The fake's image of frame ``frame_id`` (Aravis 0.8 ``arv_fake_camera`` diagonal ramp).

    Mono8: ((x + y + id) % 255) s; Mono16: (256 (x + y + id) % 65535) s, with the scale
    s = 1 + gain + log10(exposure_us / 1e4), x and y counted in the region of interest; an exposure
    below 10 ms gives s < 1, which the fake clamps to an all-zero frame.
    """
    scale = 1.0 + gain + math.log10(exposure_us / 1e4)
    y, x = np.mgrid[0:height, 0:width].astype(np.int64)
    if pixel_format == "Mono8":
        ramp, dtype = (x + y + frame_id) % 255, np.uint8
    elif pixel_format == "Mono16":
        ramp, dtype = (256 * (x + y + frame_id)) % 65535, np.uint16
    else:
        raise ValueError(f"the fake camera has no pattern for {pixel_format}")
    if scale < 1.0:
        return np.zeros((height, width), dtype)
    return (ramp * scale).astype(dtype)


def serve(address: str, trigger_hz: float, lost_ratio: float, serial: str = SERIAL) -> None:
    """Serve a fake camera on ``address`` until SIGTERM or SIGINT."""
    try:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as exc:
        raise FakeError(f"the fake camera needs Aravis 0.8 and PyGObject ({exc}): run scripts/install.sh --test") \
            from None
    fake = Aravis.GvFakeCamera.new(address, serial)
    if not fake.is_running():
        raise FakeError(f"the fake camera cannot serve on {address!r}: not an address of this host, or UDP 3956 "
                        f"there is taken")
    fake.get_fake_camera().set_trigger_frequency(trigger_hz)
    fake.set_property("gvsp-lost-ratio", lost_ratio)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(f"ready {address}", flush=True)
    stop.wait()
    del fake
