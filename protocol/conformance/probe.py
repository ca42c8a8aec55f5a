"""The suite's view of the plant: a Zenoh session that queries it, subscribes to its frames and sends commands;
the check results and the tolerances.

Part of :mod:`protocol.conformance`.
"""

from __future__ import annotations

import hashlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from protocol import keys
from protocol import powerbeam_pb2 as pb
from protocol.codec import decode_frame, decode_frame_head, decode_status
from protocol.errors import ProtocolError
from protocol.messages import Frame, RigDescription, Status, TimingMode
from protocol.session import COMMAND_QOS, TransportConfig

PLANT_STATES = ("running", "waiting", "safe", "fault")
STATUS_STATES = ("starting", "waiting", "running", "safe", "fault", "stopped")
PLANT_COUNTERS = ("frames_published", "commands_accepted", "commands_clamped", "commands_rejected",
                  "commands_duplicate", "commands_stale")
CLOCK_TOLERANCE_S = 300.0
"""A frame's publish time must be within this of our clock (hosts are assumed roughly synchronized)."""
CONTROL_TOLERANCE = 1e-3
"""Applied control may differ from the command by this fraction of the channel range (DAC quantization)."""


HEAD_FIELDS = tuple(f.name for f in pb.Frame.DESCRIPTOR.fields if f.name != "image")
"""The fields a frame's head repeats: every field of the schema's Frame but ``image`` (docs/protocol.md, 3.1;
``Frame``'s attributes carry the same names)."""


def head_problem(head: bytes, frame: Frame, channels: int | None) -> str | None:
    """What is wrong with a frame sample's head (its attachment) against the frame in its payload, or None:
    a receiver that reads no pixels acts on the head alone, so it must say what the payload says."""
    try:
        h = decode_frame_head(head, channels=channels)
    except ProtocolError as exc:
        return f"the head of frame {frame.seq} (the sample's attachment) is refused: {exc}"
    differ = [n for n in HEAD_FIELDS
              if not np.array_equal(getattr(h, n), getattr(frame, n), equal_nan=n in ("sim_time_s", "control"))]
    if differ:
        return f"the head of frame {frame.seq} (the sample's attachment) differs from its payload: {', '.join(differ)}"
    return None


@dataclass(frozen=True)
class CheckResult:
    """The outcome of one conformance check."""

    name: str
    passed: bool
    detail: str


@dataclass(frozen=True, eq=False)
class SeenFrame:
    """A received frame, reduced to what the checks compare (images are not kept); compares by identity."""

    seq: int
    command_seq: int
    flags: int
    control: np.ndarray
    metric: float
    sim_time_s: float
    publish_time_ns: int
    pixel_pitch_m: float
    received_s: float
    digest: bytes
    """Hash of the whole payload but the publish time (lockstep only: duplicates compare by it)."""
    error: str | None = None

    def same_as(self, other: SeenFrame) -> bool:
        return (self.seq, self.command_seq, self.flags, self.metric, self.sim_time_s, self.digest) == (
            other.seq, other.command_seq, other.flags, other.metric, other.sim_time_s, other.digest
        ) and np.array_equal(self.control, other.control)


class _Abort(Exception):
    """A check failed in a way that makes the following ones meaningless."""


class _Probe:
    """The suite's network side: one session, the frame subscriber, the command publisher, queries."""

    def __init__(self, rig: str, transport: TransportConfig, timeout_s: float) -> None:
        self.rig = rig
        self.timeout_s = timeout_s
        self.session = transport.open()
        self.frames: list[SeenFrame] = []
        self._cond = threading.Condition()
        self._desc: RigDescription | None = None
        self._sub = None
        self._pub = self.session.declare_publisher(keys.command(rig), **COMMAND_QOS)

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
        self._pub.undeclare()
        self.session.close()

    # --- queries -----------------------------------------------------------------------

    def alive(self) -> list[str]:
        """Keys of the plant's liveliness tokens (waits up to the timeout for the first)."""
        deadline = time.monotonic() + self.timeout_s
        while True:
            found = [str(r.ok.key_expr) for r in self.session.liveliness().get(keys.alive(self.rig, "plant"),
                                                                                timeout=1.0) if r.ok is not None]
            if found or time.monotonic() > deadline:
                return found
            time.sleep(0.1)

    def present(self) -> bool:
        """Whether the plant's liveliness token is still there (one query, no waiting for it to appear)."""
        return any(r.ok is not None for r in self.session.liveliness().get(keys.alive(self.rig, "plant"),
                                                                          timeout=1.0))

    def info(self) -> tuple[bytes | None, str]:
        last = "no reply"
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            for reply in self.session.get(keys.info(self.rig), timeout=min(2.0, self.timeout_s)):
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes(), ""
                if reply.err is not None:
                    last = f"error reply: {reply.err.payload.to_string()}"
            time.sleep(0.1)
        return None, last

    def status(self) -> Status | None:
        """The plant's current status (its status queryable), or None if it does not answer."""
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            for reply in self.session.get(keys.status(self.rig, "plant"), timeout=min(2.0, self.timeout_s)):
                if reply.ok is not None:
                    try:
                        return decode_status(reply.ok.payload.to_bytes())
                    except ProtocolError:
                        return None
            time.sleep(0.05)
        return None

    def counters(self) -> dict[str, int]:
        st = self.status()
        return dict(st.counters) if st is not None else {}

    # --- frames and commands -------------------------------------------------------------

    def subscribe(self, desc: RigDescription) -> None:
        self._desc = desc
        self._digests = desc.timing_mode is TimingMode.LOCKSTEP
        self._sub = self.session.declare_subscriber(keys.frame(self.rig), self._on_frame)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        now = time.monotonic()
        d = self._desc
        try:
            f = decode_frame(payload, channels=d.num_channels, image_shape=d.image_shape)
            head = sample.attachment
            problem = None if head is None else head_problem(head.to_bytes(), f, d.num_channels)
            if problem is not None:
                raise ProtocolError("Frame", problem)
            digest = b""
            if self._digests:
                h = hashlib.blake2b(digest_size=16)
                h.update(f.image.tobytes())
                h.update(f.control.tobytes())
                digest = h.digest()
            seen = SeenFrame(f.seq, f.command_seq, f.flags, f.control.copy(), f.metric, f.sim_time_s,
                             f.publish_time_ns, f.pixel_pitch_m, now, digest)
        except ProtocolError as exc:
            seen = SeenFrame(0, 0, 0, np.zeros(0), math.nan, math.nan, 0, math.nan, now, b"", str(exc))
        with self._cond:
            self.frames.append(seen)
            self._cond.notify_all()

    def mark(self) -> int:
        with self._cond:
            return len(self.frames)

    def since(self, mark: int) -> list[SeenFrame]:
        with self._cond:
            return self.frames[mark:]

    def wait(self, mark: int, pred: Callable[[SeenFrame], bool], timeout_s: float | None = None) -> SeenFrame | None:
        """The first frame after ``mark`` satisfying ``pred``, waiting up to the timeout."""
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        with self._cond:
            i = mark
            while True:
                while i < len(self.frames):
                    if pred(self.frames[i]):
                        return self.frames[i]
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def wait_count(self, mark: int, n: int, timeout_s: float) -> list[SeenFrame]:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while len(self.frames) - mark < n and (left := deadline - time.monotonic()) > 0:
                self._cond.wait(left)
            return self.frames[mark:]

    def put(self, payload: bytes) -> None:
        self._pub.put(payload)

    def ready(self) -> bool:
        """Zenoh keeps a link's order: a status reply proves the plant has registered our subscription."""
        return self.status() is not None


def _delta(before: dict[str, int], after: dict[str, int], name: str) -> int:
    return after.get(name, 0) - before.get(name, 0)
