"""A GigE Vision / GenICam camera through Aravis 0.8: the PVA camera of a lab (plant/drivers/lab.py).

Only GenICam standard features are used: Width/Height/OffsetX/OffsetY (the region of interest),
PixelFormat (Mono8, Mono12, Mono16), ExposureTime, AcquisitionFrameRate, TriggerMode/TriggerSource =
Software/TriggerSoftware, GevSCPSPacketSize; Aravis's ``ArvCamera`` maps each to the camera's node
(ExposureTimeAbs on older cameras, for instance). Two acquisitions:

- ``triggered``: TriggerMode On, TriggerSource Software; one frame per :meth:`GenICamCamera.trigger`
  (the plant's lockstep: one frame per command);
- ``freerun``: the camera streams at ``frame_rate_hz``; :meth:`GenICamCamera.next_frame` returns each
  frame once, the newest, and counts those it never returned (``overwritten``).

Aravis objects are not thread-safe except a stream's buffer queue, so one acquisition thread owns the
stream's pop/push, a pool of ``buffers`` pushed buffers, and the caller's thread owns the camera (its
features and triggers). Every incomplete buffer is counted by its status and never returned as a frame;
a gap in the frame ids (a frame whose every packet was lost) is counted as ``lost``.

Settings that matter on loopback and on a real link (../shared/reference/hardware.md, measured here):
the packet socket is disabled over loopback (with it on, 0 frames or ~7x the latency), a 4 MiB fixed
socket buffer and 8000-byte packets (the 208 KiB default lost packets of 256x256 Mono16 under load).
"""

from __future__ import annotations

import enum
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from plant.rig import RigError

INSTALL_HINT = "scripts/install.sh --test (Aravis 0.8, its typelib and PyGObject < 3.51)"
_POP_TIMEOUT_US = 50_000  # how often the acquisition thread looks at its stop flag
_FRAME_ID_WRAP = 65535  # GigE Vision 1.x block ids are 16-bit and skip 0


class CameraError(RigError):
    """The camera refused a setting, stopped delivering frames or lost its control channel."""


class PixelFormat(enum.StrEnum):
    MONO8 = "Mono8"
    MONO12 = "Mono12"
    MONO16 = "Mono16"


class Acquisition(enum.StrEnum):
    TRIGGERED = "triggered"
    """One frame per software trigger (lockstep)."""
    FREERUN = "freerun"
    """The camera streams at ``frame_rate_hz``."""


class CameraSettings(BaseModel):
    """The camera's configuration (the ``[camera]`` table of a lab's calibration file)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width: int = Field(256, ge=1)
    height: int = Field(256, ge=1)
    offset_x: int = Field(0, ge=0)
    offset_y: int = Field(0, ge=0)
    pixel_format: PixelFormat = PixelFormat.MONO16
    exposure_us: float = Field(10_000.0, gt=0)
    acquisition: Acquisition = Acquisition.TRIGGERED
    frame_rate_hz: float = Field(500.0, gt=0, description="free-run frame rate (AcquisitionFrameRate)")
    packet_size: int = Field(8000, ge=576, le=9000, description="GevSCPSPacketSize, bytes")
    socket_buffer_bytes: int = Field(4 * 1024 * 1024, ge=65536)
    buffers: int = Field(16, ge=2, le=1024, description="buffers pushed to the stream")
    packet_socket: bool | None = Field(None, description="Aravis's packet socket: None = off on loopback, on "
                                                          "otherwise (over loopback it gets no frames)")
    frame_timeout_s: float = Field(0.5, gt=0, description="no frame for this long is a CameraError")


@dataclass(frozen=True)
class CameraFrame:
    """One complete frame: the camera's frame id and timestamp, the host's arrival time and the pixels."""

    frame_id: int
    timestamp_ns: int
    """The camera's clock (GVSP leader)."""
    system_timestamp_ns: int
    """The host's clock when the frame's first packet arrived."""
    image: np.ndarray
    """uint8 (Mono8) or uint16 (Mono12, Mono16), shape (height, width), a copy owned by the caller."""


@dataclass
class CameraCounters:
    """Frames delivered and lost since the acquisition started."""

    completed: int = 0
    overwritten: int = 0
    """Free-run: complete frames replaced by a newer one before anyone took them."""
    lost: int = 0
    """Frame ids that never arrived at all (a gap)."""
    incomplete: dict[str, int] = field(default_factory=dict)
    """Buffers that arrived with a status other than SUCCESS (missing packets, timeout, ...), by status."""

    def as_dict(self) -> dict[str, int]:
        out = {"camera_frames": self.completed, "camera_overwritten": self.overwritten, "camera_lost": self.lost,
               "camera_incomplete": sum(self.incomplete.values())}
        out.update({f"camera_incomplete.{k}": v for k, v in self.incomplete.items()})
        return out


def _aravis():
    try:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis, GLib
    except (ImportError, ValueError) as exc:
        raise CameraError(f"the GenICam camera driver needs Aravis 0.8 ({exc}): run {INSTALL_HINT}") from None
    return Aravis, GLib


class GenICamCamera:
    """One GigE Vision camera at ``address`` (an IP address or an Aravis device id)."""

    def __init__(self, address: str, settings: CameraSettings | None = None) -> None:
        self.address = address
        self.settings = settings or CameraSettings()
        self.counters = CameraCounters()
        self.identity = ""
        self._camera = None
        self._glib_error: type[Exception] | tuple = ()  # GLib.Error once open() has imported Aravis; () catches none
        self._lost_handler: int | None = None
        self._stream = None
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._ready = threading.Condition()
        self._latest: CameraFrame | None = None
        self._delivered = 0  # complete frames published to the slot
        self._taken = 0  # the slot's count when the caller last took a frame
        self._last_id: int | None = None
        self._control_lost = False
        self._unreachable = False  # a control write timed out: talking to it again would only wait again
        self._thread_error: BaseException | None = None
        self._dtype = np.uint8 if self.settings.pixel_format is PixelFormat.MONO8 else np.uint16

    # --- lifecycle ------------------------------------------------------------------------

    def open(self) -> str:
        """Connect and write every setting, reading each back; returns "vendor model serial"."""
        aravis, glib = _aravis()
        self._glib_error = glib.Error  # kept: _call() runs on every trigger, the import check once
        s = self.settings
        try:
            camera = aravis.Camera.new(self.address)
        except glib.Error as exc:
            raise CameraError(f"camera {self.address}: cannot open: {exc.message}") from None
        self._camera = camera
        self.identity = f"{camera.get_vendor_name()} {camera.get_model_name()} {camera.get_device_serial_number()}"
        # The handler is disconnected in close(): connected, it makes a cycle (camera -> device -> handler -> this)
        # that the garbage collector frees at some later time, and a device finalized then writes to whatever
        # camera answers at its address by then.
        self._lost_handler = camera.get_device().connect("control-lost", self._on_control_lost)
        self._call("AcquisitionStop", camera.stop_acquisition)
        self._call("OffsetX/OffsetY/Width/Height", camera.set_region, s.offset_x, s.offset_y, s.width, s.height)
        region = tuple(self._call("Width/Height", camera.get_region))
        if region != (s.offset_x, s.offset_y, s.width, s.height):
            raise CameraError(f"camera {self.address}: region {region} set, asked ({s.offset_x}, {s.offset_y}, "
                              f"{s.width}, {s.height})")
        try:
            self._call("PixelFormat", camera.set_pixel_format_from_string, s.pixel_format.value)
        except CameraError:
            formats = self._call("PixelFormat", camera.dup_available_pixel_formats_as_strings)
            raise CameraError(f"camera {self.address}: pixel format {s.pixel_format.value} not offered "
                              f"(the camera has {', '.join(formats)})") from None
        self._call("ExposureTime", camera.set_exposure_time, s.exposure_us)
        if s.acquisition is Acquisition.TRIGGERED:
            self._call("TriggerMode/TriggerSource", camera.set_trigger, "Software")
        else:
            self._call("TriggerMode", camera.clear_triggers)
            self._call("AcquisitionFrameRate", camera.set_frame_rate, s.frame_rate_hz)
        if camera.is_gv_device():
            self._call("GevSCPSPacketSize", camera.gv_set_packet_size, s.packet_size)
            # Over loopback the packet socket gets no frames at all (../shared/reference/hardware.md);
            # on a real link it saves the receive thread a copy per packet.
            packet_socket = s.packet_socket
            if packet_socket is None:
                packet_socket = not camera.get_device().get_device_address().get_address().get_is_loopback()
            if not packet_socket:
                camera.gv_set_stream_options(aravis.GvStreamOption.PACKET_SOCKET_DISABLED)
        return self.identity

    def new_stream(self):
        """A stream of the open camera with the socket settings above and the pool of ``buffers`` pushed.

        :meth:`start` pops it in its acquisition thread; ``powerbeam bench lab``'s floor pops one itself."""
        aravis, _ = _aravis()
        camera, s = self._camera, self.settings
        if camera is None:
            raise CameraError(f"camera {self.address}: not open")
        stream = self._call("stream", camera.create_stream, None, None)
        if camera.is_gv_device():
            stream.set_property("socket-buffer", aravis.GvStreamSocketBuffer.FIXED)
            stream.set_property("socket-buffer-size", s.socket_buffer_bytes)
            stream.set_property("packet-resend", aravis.GvStreamPacketResend.NEVER)
        payload = self._call("PayloadSize", camera.get_payload)
        expected = s.width * s.height * np.dtype(self._dtype).itemsize
        if payload < expected:
            raise CameraError(f"camera {self.address}: payload {payload} bytes, less than a {s.width}x{s.height} "
                              f"{s.pixel_format.value} image ({expected})")
        for _ in range(s.buffers):
            stream.push_buffer(aravis.Buffer.new_allocate(payload))
        return stream

    def start(self) -> None:
        """Create the stream and its buffer pool, start the acquisition thread and the acquisition."""
        aravis, _ = _aravis()
        self._stream = self.new_stream()
        camera = self._camera
        self.counters = CameraCounters()
        self._latest, self._delivered, self._taken, self._last_id = None, 0, 0, None
        self._running.set()
        self._thread = threading.Thread(target=self._acquire, args=(aravis,), name=f"camera-{self.address}",
                                        daemon=True)
        self._thread.start()
        self._call("AcquisitionStart", camera.start_acquisition)

    def check_delivers(self, attempts: int = 3) -> CameraFrame:
        """One complete frame (triggered, or the stream's next), trying up to ``attempts`` times.

        For start-up only, before anything depends on the frames: the first buffer after the acquisition
        starts can come back incomplete (seen with Aravis's fake: status timeout), and is counted as such.
        """
        error: CameraError | None = None
        for _ in range(attempts):
            before = self.delivered
            if self.settings.acquisition is Acquisition.TRIGGERED:
                self.trigger()
            try:
                return self.next_frame(after=before)
            except CameraError as exc:
                error = exc
                if self._control_lost or self._thread_error is not None:
                    break
                self._unreachable = False  # a frame that did not come, not yet a camera that is gone
        raise CameraError(f"camera {self.address}: no complete frame in {attempts} tries at start ({error})")

    def stop(self) -> None:
        """Stop the acquisition and its thread (idempotent)."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(5)
            self._thread = None
        if self._camera is not None and self._stream is not None and not self._unreachable:
            try:
                self._camera.stop_acquisition()
            except Exception:  # noqa: S110 - a camera that is gone has stopped
                pass
        if self._unreachable:
            self._release_later()
        self._stream = None

    def close(self) -> None:
        if self._camera is not None and self._lost_handler is not None:
            self._camera.get_device().disconnect(self._lost_handler)
            self._lost_handler = None
        self.stop()
        if self._unreachable:
            self._release_later()
        self._camera = None

    def _release_later(self) -> None:
        """Drop the Aravis objects of an unreachable camera in a daemon thread: finalizing them writes to the
        camera (stream channel, control release), and each write would wait its 2.5 s GVCP timeout here."""
        stream, camera = self._stream, self._camera
        self._stream = self._camera = None

        def release() -> None:
            nonlocal stream, camera
            try:
                if camera is not None and stream is not None:
                    camera.stop_acquisition()  # a camera that is alive after all stops streaming
            except Exception:  # noqa: S110 - unreachable, as expected
                pass
            stream = camera = None

        threading.Thread(target=release, name=f"release-{self.address}", daemon=True).start()

    # --- frames ---------------------------------------------------------------------------

    def trigger(self) -> None:
        """One software trigger (TriggerSoftware): the next frame."""
        self._check_alive()
        self._call("TriggerSoftware", self._camera.software_trigger)

    def counter_snapshot(self) -> dict[str, int]:
        """:attr:`counters` as a dict, taken under the acquisition thread's lock."""
        with self._ready:
            return self.counters.as_dict()

    @property
    def delivered(self) -> int:
        """Complete frames delivered so far: pass it to :meth:`next_frame` to wait for a newer one."""
        with self._ready:
            return self._delivered

    def next_frame(self, after: int | None = None, timeout_s: float | None = None) -> CameraFrame:
        """The newest complete frame delivered after count ``after`` (default: after the last one taken).

        Never returns the same frame twice. No such frame within ``timeout_s`` (default the settings'
        ``frame_timeout_s``) is a :class:`CameraError`.
        """
        timeout = self.settings.frame_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        with self._ready:
            floor = max(self._taken if after is None else after, self._taken)
            while self._delivered <= floor:
                self._check_alive()
                left = deadline - time.monotonic()
                if left <= 0:
                    self._unreachable = True  # stop() must not wait on it
                    c = self.counters
                    raise CameraError(f"camera {self.address}: no frame within {timeout * 1e3:.0f} ms ({c.completed} "
                                      f"complete so far, {sum(c.incomplete.values())} incomplete, {c.lost} lost)")
                self._ready.wait(min(left, 0.05))
            self.counters.overwritten += self._delivered - floor - 1
            self._taken = self._delivered
            return self._latest

    # --- the acquisition thread -------------------------------------------------------------

    def _acquire(self, aravis) -> None:
        success = aravis.BufferStatus.SUCCESS
        s, stream, shape = self.settings, self._stream, (self.settings.height, self.settings.width)
        count = s.width * s.height
        try:
            while self._running.is_set():
                buffer = stream.timeout_pop_buffer(_POP_TIMEOUT_US)
                if buffer is None:
                    continue
                try:
                    status = buffer.get_status()
                    if status != success:
                        name = status.value_nick if hasattr(status, "value_nick") else str(int(status))
                        with self._ready:
                            self.counters.incomplete[name] = self.counters.incomplete.get(name, 0) + 1
                        continue
                    image = np.frombuffer(buffer.get_data(), dtype=self._dtype, count=count).reshape(shape).copy()
                    frame = CameraFrame(int(buffer.get_frame_id()), int(buffer.get_timestamp()),
                                        int(buffer.get_system_timestamp()), image)
                finally:
                    stream.push_buffer(buffer)
                with self._ready:
                    self._count_gap(frame.frame_id)
                    self.counters.completed += 1
                    self._latest = frame
                    self._delivered += 1
                    self._ready.notify_all()
        except BaseException as exc:  # reported by the next next_frame(), not lost in the thread
            self._thread_error = exc

    def _count_gap(self, frame_id: int) -> None:
        last, self._last_id = self._last_id, frame_id
        if last is not None:
            # 16-bit block ids wrap from 65535 to 1 (0 is reserved).
            step = frame_id - last if frame_id > last else frame_id + _FRAME_ID_WRAP - last
            self.counters.lost += max(step - 1, 0)

    # --- helpers ---------------------------------------------------------------------------

    def _on_control_lost(self, *_args) -> None:
        self._control_lost = True
        with self._ready:
            self._ready.notify_all()

    def _check_alive(self) -> None:
        if self._control_lost:
            raise CameraError(f"camera {self.address}: control channel lost (no heartbeat answer)")
        if self._thread_error is not None:
            raise CameraError(f"camera {self.address}: acquisition thread failed: {self._thread_error!r}")

    def _call(self, feature: str, fn, *args):
        try:
            return fn(*args)
        except self._glib_error as exc:
            if "timeout" in exc.message.lower():
                self._unreachable = True
            raise CameraError(f"camera {self.address}: {feature}: {exc.message}") from None
