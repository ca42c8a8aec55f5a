"""Protocol conformance suite: checks any live plant against docs/protocol.md.

The suite joins the network as a controller (it needs the controller's identity where
access control is on, docs/security.md) and exercises one plant: the rig description
(section 3.3), frames and their units (3.1), sequence numbers, duplicates, stale
commands and new command streams (3, 4), validation and rejection with the status
counters (3.4, 5), clamping (5), the watchdog (4, free-run safe state or lockstep
``waiting``), liveliness (2) and the timing mode (4). It works on the emulator, on a
hardware driver behind ``powerbeam plant``, or on a plant written in another language.

Run it against an idle plant: no other controller may command it meanwhile. It ends by
sending the safe command, so the plant is left as a fresh controller would find it.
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
from protocol.codec import decode_frame, decode_rig_description, decode_status, encode_command
from protocol.errors import ProtocolError
from protocol.messages import Command, CommandKind, FrameFlag, RigDescription, Status, TimingMode
from protocol.session import COMMAND_QOS, TransportConfig

PLANT_STATES = ("running", "waiting", "safe", "fault")
STATUS_STATES = ("starting", "waiting", "running", "safe", "fault", "stopped")
PLANT_COUNTERS = ("frames_published", "commands_accepted", "commands_clamped", "commands_rejected",
                  "commands_duplicate", "commands_stale")
CLOCK_TOLERANCE_S = 300.0
"""A frame's publish time must be within this of our clock (hosts are assumed roughly synchronized)."""
CONTROL_TOLERANCE = 1e-3
"""Applied control may differ from the command by this fraction of the channel range (DAC quantization)."""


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
            f = decode_frame(payload, channels=d.num_channels, image_shape=(d.image.height, d.image.width))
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


class _Suite:
    """The checks, in order; results accumulate in ``results``."""

    def __init__(self, probe: _Probe, rig: str, quiet_s: float, watchdog_s: float | None) -> None:
        self.p = probe
        self.rig = rig
        self.quiet_s = quiet_s
        self.watchdog_s = watchdog_s
        self.results: list[CheckResult] = []
        self.desc: RigDescription | None = None
        self.seq = 0
        self.last_command: bytes = b""
        self.expected_frames = 0
        self.step = 0
        self.sent_at = time.monotonic()
        """When the last decodable command was sent (what the plant's watchdog counts from)."""
        self.last_safe = False
        self.safe_last = True
        """Whether the last command the plant may have applied is the safe command (nothing sent counts as safe)."""

    def record(self, name: str, passed: bool, detail: str) -> bool:
        self.results.append(CheckResult(name, passed, detail))
        if not passed and self.desc is not None and not self.p.present():
            # A plant that died on a check (e.g. its driver refused a NaN it let through) fails every later
            # check by timeout: say so once instead of waiting out each of them.
            self.results.append(CheckResult("plant present", False, f"the plant left the network after {name!r}"))
            raise _Abort()
        return passed

    # --- helpers -------------------------------------------------------------------------

    @property
    def freerun(self) -> bool:
        return self.desc.timing_mode is TimingMode.FREERUN

    @property
    def last_frame_seq(self) -> int:
        good = [f.seq for f in self.p.since(0) if f.error is None]
        return good[-1] if good else 0

    def nominal(self) -> np.ndarray:
        """A valid control near the safe command, different at every call, that needs no clamping or slew limiting."""
        d = self.desc
        lo, hi, safe = d.lower_limits, d.upper_limits, d.safe_command
        step = 0.05 * (hi - lo)
        slew = np.array([c.max_slew for c in d.channels])
        step = np.where(slew > 0, np.minimum(step, 0.2 * slew), step)
        self.step += 1
        sign = np.where((np.arange(d.num_channels) + self.step) % 2 == 0, 1.0, -1.0)
        return np.clip(safe + sign * step * (1 + (self.step % 3)) / 3, lo, hi)

    def close_to(self, applied: np.ndarray, wanted: np.ndarray) -> bool:
        span = np.maximum(self.desc.upper_limits - self.desc.lower_limits, 1e-12)
        return applied.shape == wanted.shape and bool(np.all(np.abs(applied - wanted) <= CONTROL_TOLERANCE * span))

    def command(self, control: np.ndarray, *, kind: CommandKind = CommandKind.APPLY,
                new_stream: bool = False) -> Command:
        self.seq = 1 if new_stream else self.seq + 1
        return Command(seq=self.seq, frame_seq=0 if new_stream else self.last_frame_seq, control=control, kind=kind,
                       publish_time_ns=time.time_ns())

    def send(self, cmd: Command) -> int:
        mark = self.p.mark()
        self.last_command = encode_command(cmd)
        self.last_safe = bool(np.array_equal(cmd.control, self.desc.safe_command))
        self.put_valid(self.last_command)
        return mark

    def put_valid(self, payload: bytes) -> None:
        self.p.put(payload)
        self.sent_at = time.monotonic()
        self.safe_last = payload == self.last_command and self.last_safe

    def leave_safe(self) -> None:
        """After a run cut short: if our last command was not the safe one, send it (best effort, unchecked)."""
        if self.desc is not None and self.seq and not self.safe_last:
            self.p.put(encode_command(Command(seq=self.seq + 1, frame_seq=self.last_frame_seq,
                                              control=self.desc.safe_command, publish_time_ns=time.time_ns())))

    def answer(self, cmd: Command) -> SeenFrame | None:
        """Send a command and return the frame that measured it (lockstep: the next frame)."""
        mark = self.send(cmd)
        self.expected_frames += 1
        if not self.freerun:
            return self.p.wait(mark, lambda f: True)
        # Free-run: the frame measuring a command names it and, being the first to, has no HELD flag
        # (an older frame may name the same seq: the last command of a previous controller).
        f = self.p.wait(mark, lambda f: f.error is not None or (f.command_seq == cmd.seq
                                                                 and not f.flags & FrameFlag.HELD))
        return f or next((g for g in self.p.since(mark) if g.command_seq == cmd.seq), None)

    def quiet_frames(self, mark: int) -> list[SeenFrame]:
        time.sleep(self.quiet_s)
        return self.p.since(mark)

    def frame_problems(self, f: SeenFrame) -> list[str]:
        """What is wrong with a frame's fields and units (beyond what the decoder already rejected)."""
        d = self.desc
        out = []
        if f.error:
            return [f.error]
        if not math.isclose(f.pixel_pitch_m, d.image.pixel_pitch_m, rel_tol=1e-9):
            out.append(f"pixel pitch {f.pixel_pitch_m} m, description says {d.image.pixel_pitch_m} m")
        if not math.isfinite(f.sim_time_s) or f.sim_time_s < 0:
            out.append(f"sim_time_s {f.sim_time_s} is not a finite time >= 0")
        skew = abs(f.publish_time_ns - time.time_ns()) / 1e9
        if skew > CLOCK_TOLERANCE_S:
            out.append(f"publish_time_ns is {skew:.0f} s away from this host's clock")
        if np.any(f.control < d.lower_limits) or np.any(f.control > d.upper_limits):
            out.append("applied control outside the channel limits")
        return out

    # --- checks common to both modes ---------------------------------------------------

    def check_liveliness(self) -> None:
        found = self.p.alive()
        want = keys.alive(self.rig, "plant")
        if want not in found:
            self.record("liveliness", False, f"no liveliness token {want} within {self.p.timeout_s:g} s")
            raise _Abort
        self.record("liveliness", True, f"token {want} present")

    def check_info(self) -> None:
        payload, why = self.p.info()
        if payload is None:
            self.record("info", False, f"no reply on {keys.info(self.rig)}: {why}")
            raise _Abort
        try:
            d = decode_rig_description(payload)
        except ProtocolError as exc:
            self.record("info", False, str(exc))
            raise _Abort from None
        problems = []
        names = [c.name for c in d.channels]
        if d.rig != self.rig:
            problems.append(f"rig name {d.rig!r}, queried {self.rig!r}")
        if any(not n for n in names) or len(set(names)) != len(names):
            problems.append("channel names must be non-empty and unique")
        if any(not (math.isfinite(c.max_slew) and c.max_slew >= 0) for c in d.channels):
            problems.append("max_slew must be finite and >= 0")
        im = d.image
        if not (math.isfinite(im.pixel_pitch_m) and im.pixel_pitch_m > 0):
            problems.append(f"image pixel pitch {im.pixel_pitch_m}")
        if not (math.isfinite(im.origin_x_m) and math.isfinite(im.origin_y_m)):
            problems.append("image origin is not finite")
        if not (math.isfinite(d.time_step_s) and d.time_step_s > 0):
            problems.append(f"time_step_s {d.time_step_s} must be > 0")
        if d.timing_mode is TimingMode.FREERUN and not (math.isfinite(d.frame_period_s) and d.frame_period_s > 0):
            problems.append(f"free-run frame_period_s {d.frame_period_s} must be > 0")
        if d.timing_mode is TimingMode.LOCKSTEP and d.frame_period_s != 0:
            problems.append(f"lockstep frame_period_s {d.frame_period_s} must be 0")
        if d.state not in PLANT_STATES:
            problems.append(f"unknown state {d.state!r}")
        elif d.state == "fault":
            problems.append("the plant reports state fault")
        g = d.geometry
        if g.controls_per_subaperture and len(g.subaperture_x_m) * g.controls_per_subaperture != d.num_channels:
            problems.append(f"geometry: {len(g.subaperture_x_m)} subapertures x {g.controls_per_subaperture} "
                            f"controls != K = {d.num_channels}")
        if problems:
            self.record("info", False, "; ".join(problems))
            raise _Abort
        self.desc = d
        self.record("info", True, f"{d.scenario}: K = {d.num_channels} ({names[0]}...), image "
                                  f"{im.height}x{im.width}, {d.timing_mode.value}, state {d.state}")

    def check_status(self) -> None:
        st = self.p.status()
        if st is None:
            self.record("status", False, f"no valid reply on {keys.status(self.rig, 'plant')}")
            raise _Abort
        problems = []
        if st.role != "plant" or st.node != "plant":
            problems.append(f"node {st.node!r} role {st.role!r}, expected plant/plant")
        if st.state not in STATUS_STATES:
            problems.append(f"unknown state {st.state!r}")
        missing = [c for c in PLANT_COUNTERS if c not in st.counters]
        if missing:
            problems.append(f"missing counters {', '.join(missing)}")
        if problems:
            self.record("status", False, "; ".join(problems))
            raise _Abort
        self.record("status", True, f"state {st.state}, {len(st.counters)} counters")
        self.p.subscribe(self.desc)
        if not self.p.ready():
            self.record("subscription", False, "the plant stopped answering status queries")
            raise _Abort

    def check_probe(self) -> None:
        cmd = self.command(self.nominal(), kind=CommandKind.MEASURE)
        f = self.answer(cmd)
        ok = f is not None and f.error is None and f.command_seq == cmd.seq and bool(f.flags & FrameFlag.PROBE)
        self.record("probe", ok, "MEASURE command measured with flag PROBE" if ok
                    else f"frame for MEASURE command {cmd.seq}: {self._describe(f)}")

    def check_rejections(self, expect_no_frames: Callable[[int], str | None]) -> None:
        """Each invalid command: no frame, the applied control unchanged, and its counter (docs/protocol.md 5)."""
        d = self.desc
        k = d.num_channels
        s, fs = self.seq + 1, self.last_frame_seq
        good = self.nominal()
        nan, inf = good.copy(), good.copy()
        nan[0], inf[-1] = math.nan, math.inf
        valid = encode_command(Command(seq=s, frame_seq=fs, control=good))
        cases = {
            "version": [encode_command(Command(seq=s, frame_seq=fs, control=good, version=2)),
                        encode_command(Command(seq=s, frame_seq=fs, control=good, version=0))],
            "channels": [encode_command(Command(seq=s, frame_seq=fs, control=np.append(good, good[0]))),
                         encode_command(Command(seq=s, frame_seq=fs, control=good[: k - 1]))],
            "non_finite": [encode_command(Command(seq=s, frame_seq=fs, control=nan)),
                           encode_command(Command(seq=s, frame_seq=fs, control=inf))],
            "malformed": [b"\x0a\xff", valid[:-3]],
            "invalid": [encode_command(Command(seq=0, frame_seq=fs, control=good)),
                        encode_command(Command(seq=s, frame_seq=fs, control=good, flags=1)),
                        encode_command(Command(seq=s, frame_seq=fs, control=good, kind=7))],
        }
        for reason, payloads in cases.items():
            before = self.p.counters()
            mark = self.p.mark()
            for payload in payloads:
                self.p.put(payload)
            trouble = expect_no_frames(mark)
            counter, n = f"commands_rejected.{reason}", len(payloads)
            after = self._counters_until(lambda c, b=before, key=counter, n=n: _delta(b, c, key) >= n)
            total, this = _delta(before, after, "commands_rejected"), _delta(before, after, counter)
            problems = [trouble] if trouble else []
            if total != len(payloads) or this != len(payloads):
                problems.append(f"counters: commands_rejected +{total}, commands_rejected.{reason} +{this}, "
                                f"expected +{len(payloads)}")
            if _delta(before, after, "commands_accepted"):
                problems.append("commands_accepted increased")
            self.record(f"reject {reason}", not problems, "; ".join(problems) if problems else
                        f"{len(payloads)} commands rejected and counted, nothing applied")

    def check_clamping(self) -> None:
        d = self.desc
        control = self.nominal()
        lo, hi = d.lower_limits, d.upper_limits
        over = hi[0] + max(1.0, abs(hi[0])) * 0.25
        if not math.isfinite(over):
            self.record("clamping", True, "not tested: channel 0 has no finite value above its maximum")
            return
        control[0] = over
        if d.num_channels > 1:
            control[1] = lo[1] - max(1.0, abs(lo[1])) * 0.25
        before = self.p.counters()
        cmd = self.command(control)
        f = self.answer(cmd)
        problems = []
        if f is None or f.error or f.command_seq != cmd.seq:
            problems.append(f"frame for the command: {self._describe(f)}")
        else:
            if not f.flags & FrameFlag.CLAMPED:
                problems.append(f"flag CLAMPED not set (flags {f.flags:#x})")
            if np.any(f.control < lo) or np.any(f.control > hi):
                problems.append("applied control outside the limits")
            no_slew = all(c.max_slew == 0 for c in d.channels)
            if no_slew and not self.close_to(f.control, np.clip(control, lo, hi)):
                problems.append("applied control is not the command clamped to the limits")
        after = self._counters_until(lambda c: _delta(before, c, "commands_clamped") >= 1)
        if _delta(before, after, "commands_clamped") != 1:
            problems.append(f"commands_clamped +{_delta(before, after, 'commands_clamped')}, expected +1")
        self.record("clamping", not problems, "; ".join(problems) if problems
                    else "out-of-range values clamped to the limits, flag CLAMPED, counted")

    def finish_safe(self) -> None:
        """Leave the plant as a new controller finds it: send the safe command (repeatedly if slew-limited)."""
        safe = self.desc.safe_command
        f = None
        for _ in range(1000):
            f = self.answer(self.command(safe))
            if f is None or f.error or self.close_to(f.control, safe) or not f.flags & FrameFlag.SLEW_LIMITED:
                break
        ok = f is not None and f.error is None and self.close_to(f.control, safe)
        self.record("safe command", ok, "the safe command was applied last" if ok
                    else f"after the safe command: {self._describe(f)}")

    def _counters_until(self, pred: Callable[[dict[str, int]], bool]) -> dict[str, int]:
        deadline = time.monotonic() + self.p.timeout_s
        while True:
            c = self.p.counters()
            if pred(c) or time.monotonic() > deadline:
                return c
            time.sleep(0.05)

    @staticmethod
    def _describe(f: SeenFrame | None) -> str:
        if f is None:
            return "none arrived"
        if f.error:
            return f"rejected: {f.error}"
        return f"seq {f.seq}, command_seq {f.command_seq}, flags {f.flags:#x}"

    # --- lockstep ------------------------------------------------------------------------

    def run_lockstep(self) -> None:
        mark = self.p.mark()
        extra = self.quiet_frames(mark)
        if extra:
            self.record("exclusive", False, f"{len(extra)} frames without any command of ours: "
                                            "another controller drives this plant; stop it first")
            raise _Abort
        self.record("exclusive", True, f"no frame in {self.quiet_s:g} s without a command")

        first = self.command(self.desc.safe_command, new_stream=True)
        f = self.answer(first)
        problems = self.frame_problems(f) if f is not None else [f"no frame within {self.p.timeout_s:g} s"]
        if f is not None and not problems:
            if f.command_seq != first.seq:
                problems.append(f"command_seq {f.command_seq}, expected {first.seq}")
            if f.flags & (FrameFlag.SAFE_STATE | FrameFlag.HELD | FrameFlag.PROBE):
                problems.append(f"flags {f.flags:#x} on a lockstep APPLY frame")
        if problems:
            self.record("frame fields", False, "; ".join(problems))
            raise _Abort
        self.record("frame fields", True, f"version 1, image {self.desc.image.height}x{self.desc.image.width} 32FC1, "
                                          f"K = {self.desc.num_channels}, metric {f.metric:.4g}, flags {f.flags:#x}")

        problems, prev, times = [], f, [f.sim_time_s]
        for _ in range(5):
            cmd = self.command(self.nominal())
            g = self.answer(cmd)
            if g is None or g.error:
                problems.append(f"command {cmd.seq}: {self._describe(g)}")
                break
            if g.seq != prev.seq + 1:
                problems.append(f"frame seq {g.seq} after {prev.seq}")
            if g.command_seq != cmd.seq:
                problems.append(f"command_seq {g.command_seq}, expected {cmd.seq}")
            if not self.close_to(g.control, cmd.control):
                problems.append(f"frame {g.seq}: applied control differs from command {cmd.seq}")
            problems += self.frame_problems(g)
            prev = g
            times.append(g.sim_time_s)
        if np.any(np.diff(times) < 0):
            problems.append("sim_time_s decreases between APPLY frames")
        self.record("sequence", not problems, "; ".join(problems) if problems
                    else "frame seq +1 per frame, command_seq echoes each command, control applied")

        self.check_probe()

        before = self.p.counters()
        last = self.p.since(0)[-1]
        mark = self.p.mark()
        self.put_valid(self.last_command)
        self.expected_frames += 1
        dup = self.p.wait(mark, lambda f: True)
        after = self._counters_until(lambda c: _delta(before, c, "commands_duplicate") >= 1)
        problems = []
        if dup is None or not dup.same_as(last):
            problems.append(f"the repeated command was not answered by the last frame unchanged "
                            f"({self._describe(dup)})")
        if _delta(before, after, "commands_duplicate") != 1:
            problems.append(f"commands_duplicate +{_delta(before, after, 'commands_duplicate')}, expected +1")
        self.record("duplicate command", not problems, "; ".join(problems) if problems
                    else f"command {self.seq} repeated: frame {last.seq} republished unchanged, counted")

        before = self.p.counters()
        stale = Command(seq=self.seq - 1, frame_seq=self.last_frame_seq, control=self.nominal())
        mark = self.p.mark()
        self.put_valid(encode_command(stale))
        got = self.quiet_frames(mark)
        after = self._counters_until(lambda c: _delta(before, c, "commands_stale") >= 1)
        problems = [f"{len(got)} frame(s) for a stale command"] if got else []
        if _delta(before, after, "commands_stale") != 1:
            problems.append(f"commands_stale +{_delta(before, after, 'commands_stale')}, expected +1")
        self.record("stale command", not problems, "; ".join(problems) if problems
                    else f"command {stale.seq} after {self.seq}: ignored, counted")

        def no_frames(mark: int) -> str | None:
            got = self.quiet_frames(mark)
            return f"{len(got)} frame(s) published for invalid commands" if got else None

        self.check_rejections(no_frames)
        self.check_clamping()

        mark = self.p.mark()
        extra = self.quiet_frames(mark)
        received = len(self.p.since(0))
        ok = not extra and received == self.expected_frames
        self.record("timing mode", ok, f"lockstep: {received} frames for {self.expected_frames} answered commands, "
                                       f"none without a command" if ok else
                    f"lockstep: {received} frames for {self.expected_frames} answered commands, "
                    f"{len(extra)} in {self.quiet_s:g} s without a command")

        self.check_watchdog_lockstep()

        cmd = self.command(self.nominal(), new_stream=True)
        prev = self.last_frame_seq
        g = self.answer(cmd)
        ok = g is not None and g.error is None and g.command_seq == 1 and g.seq == prev + 1
        self.record("new stream", ok, "seq 1 / frame_seq 0 accepted as a new command stream" if ok
                    else f"command seq 1 frame_seq 0 after {prev} frames: {self._describe(g)}")
        self.finish_safe()

    def check_watchdog_lockstep(self) -> None:
        """Lockstep: after the watchdog time without commands the plant reports ``waiting``."""
        wait = self.watchdog_s if self.watchdog_s is not None else 1.0
        deadline = self.sent_at + wait + max(2.0, wait)
        state = "?"
        while time.monotonic() < deadline:
            st = self.p.status()
            state = st.state if st is not None else "no reply"
            if state == "waiting":
                break
            time.sleep(0.1)
        waited = time.monotonic() - self.sent_at
        info_state = "?"
        payload, _ = self.p.info()
        if payload is not None:
            info_state = decode_rig_description(payload).state
        ok = state == "waiting" and info_state == "waiting"
        self.record("watchdog", ok, f"lockstep: state waiting {waited:.1f} s after the last command" if ok
                    else f"lockstep: status state {state!r}, info state {info_state!r} after {waited:.1f} s "
                         f"without commands (watchdog {wait:g} s)")

    # --- free-run ------------------------------------------------------------------------

    def run_freerun(self) -> None:
        d = self.desc
        period = d.frame_period_s
        watchdog = self.watchdog_s if self.watchdog_s is not None else 5 * period
        n = max(10, min(200, int(1.0 / period)))
        window = n * period * 3 + self.p.timeout_s
        mark = self.p.mark()
        idle = self.p.wait_count(mark, n, window)
        if not idle:
            self.record("exclusive", False, f"no frame within {window:.1f} s in free-run")
            raise _Abort
        if not all(f.error is None and f.flags & FrameFlag.SAFE_STATE for f in idle[-3:]):
            # A controller that just stopped leaves the plant running until its watchdog trips.
            time.sleep(watchdog + 10 * period)
            idle = self.p.wait_count(self.p.mark(), n, window)
            if not idle or not all(f.error is None and f.flags & FrameFlag.SAFE_STATE for f in idle[-3:]):
                self.record("exclusive", False, "frames without SAFE_STATE although we sent no command: "
                                                "another controller drives this plant; stop it first")
                raise _Abort
        self.record("exclusive", True, "idle plant in its safe state (SAFE_STATE frames) before our first command")

        problems = []
        for f in idle:
            problems += self.frame_problems(f)
            if f.error is None and not f.flags & FrameFlag.HELD:
                problems.append(f"frame {f.seq}: no HELD flag although no command arrived")
        if problems:
            self.record("frame fields", False, "; ".join(sorted(set(problems))[:5]))
            raise _Abort
        last = idle[-1]
        self.record("frame fields", True, f"version 1, image {d.image.height}x{d.image.width} 32FC1, "
                                          f"K = {d.num_channels}, metric {last.metric:.4g}, flags {last.flags:#x}")

        seqs = [f.seq for f in idle]
        gaps = [(a, b) for a, b in zip(seqs, seqs[1:], strict=False) if b != a + 1]
        measured = (idle[-1].publish_time_ns - idle[0].publish_time_ns) / 1e9 / max(len(idle) - 1, 1)
        ok = not gaps and 0.5 * period <= measured <= 2.0 * period
        self.record("timing mode", ok, f"free-run: {len(idle)} frames without commands, period {measured * 1e3:.2f} ms "
                                       f"(nominal {period * 1e3:.2f} ms), seq +1 per frame" if ok else
                    f"free-run: period {measured * 1e3:.2f} ms vs nominal {period * 1e3:.2f} ms, "
                    f"sequence gaps {gaps[:3]}")

        problems = []
        for i in range(3):
            cmd = self.command(self.nominal(), new_stream=(i == 0))
            f = self.answer(cmd)
            if f is None or f.error:
                problems.append(f"command {cmd.seq}: {self._describe(f)}")
                break
            if f.flags & (FrameFlag.SAFE_STATE | FrameFlag.HELD):
                problems.append(f"frame {f.seq} measuring command {cmd.seq} has flags {f.flags:#x}")
            if not self.close_to(f.control, cmd.control):
                problems.append(f"frame {f.seq}: applied control differs from command {cmd.seq}")
            nxt = self.p.wait(self.p.frames.index(f) + 1, lambda g: True)
            if nxt is not None and nxt.error is None and (nxt.command_seq != cmd.seq or not nxt.flags & FrameFlag.HELD):
                problems.append(f"frame {nxt.seq} after command {cmd.seq}: command_seq {nxt.command_seq}, "
                                f"flags {nxt.flags:#x} (expected the command held, flag HELD)")
        self.record("sequence", not problems, "; ".join(problems) if problems else
                    "first command as a new stream, command_seq echoes each command, then held with flag HELD")

        self.check_probe()

        def only_held(mark: int) -> str | None:
            time.sleep(max(self.quiet_s, 5 * period))
            bad = [f for f in self.p.since(mark)
                   if f.error or f.command_seq != self.seq or not f.flags & FrameFlag.HELD]
            return f"frame {bad[0].seq} took a new command ({self._describe(bad[0])})" if bad else None

        before = self.p.counters()
        mark = self.p.mark()
        self.put_valid(self.last_command)
        trouble = only_held(mark)
        after = self._counters_until(lambda c: _delta(before, c, "commands_duplicate")
                                     + _delta(before, c, "commands_stale") >= 1)
        counted = _delta(before, after, "commands_duplicate") + _delta(before, after, "commands_stale")
        problems = [trouble] if trouble else []
        if counted != 1:
            problems.append(f"commands_duplicate + commands_stale +{counted}, expected +1")
        self.record("duplicate command", not problems, "; ".join(problems) if problems
                    else f"command {self.seq} repeated: not applied again, counted")

        before = self.p.counters()
        mark = self.p.mark()
        self.put_valid(encode_command(Command(seq=self.seq - 1, frame_seq=self.last_frame_seq, control=self.nominal())))
        trouble = only_held(mark)
        after = self._counters_until(lambda c: _delta(before, c, "commands_stale") >= 1)
        problems = [trouble] if trouble else []
        if _delta(before, after, "commands_stale") != 1:
            problems.append(f"commands_stale +{_delta(before, after, 'commands_stale')}, expected +1")
        self.record("stale command", not problems, "; ".join(problems) if problems
                    else f"command {self.seq - 1} after {self.seq}: ignored, counted")

        self.check_rejections(only_held)
        self.check_clamping()
        self.check_watchdog_freerun(watchdog)

        cmd = self.command(self.nominal(), new_stream=True)
        f = self.answer(cmd)
        ok = f is not None and f.error is None and self.close_to(f.control, cmd.control) \
            and not f.flags & FrameFlag.SAFE_STATE
        self.record("new stream", ok, "seq 1 / frame_seq 0 accepted as a new command stream, safe state left" if ok
                    else f"command seq 1 frame_seq 0: {self._describe(f)}")
        self.finish_safe()

    def check_watchdog_freerun(self, watchdog: float) -> None:
        """Free-run: without commands for the watchdog time the plant enters its safe state."""
        period = self.desc.frame_period_s
        cmd = self.command(self.nominal())
        f = self.answer(cmd)
        if f is None or f.error or f.flags & FrameFlag.SAFE_STATE:
            self.record("watchdog", False, f"frame measuring command {cmd.seq}: {self._describe(f)}")
            return
        margin = max(1.0, 20 * period)
        safe = self.p.wait(self.p.frames.index(f) + 1,
                           lambda g: g.error is None and bool(g.flags & FrameFlag.SAFE_STATE), watchdog + margin)
        if safe is None:
            self.record("watchdog", False, f"no SAFE_STATE frame within {watchdog + margin:.2f} s without commands "
                                           f"(watchdog {watchdog * 1e3:.0f} ms)")
            return
        delay = (safe.publish_time_ns - f.publish_time_ns) / 1e9
        st = self.p.status()
        state = st.state if st is not None else "no reply"
        applied = "the safe command" if self.close_to(safe.control, self.desc.safe_command) else "the last command held"
        ok = state == "safe"
        self.record("watchdog", ok, f"free-run: SAFE_STATE {delay * 1e3:.0f} ms after the last command "
                                    f"(watchdog {watchdog * 1e3:.0f} ms), applying {applied}; status state {state}")


def run_conformance(rig: str, transport: TransportConfig, *, timeout_s: float = 5.0, quiet_s: float = 0.5,
                    watchdog_s: float | None = None) -> list[CheckResult]:
    """Run the conformance suite against the live plant of ``rig``; one :class:`CheckResult` per check.

    ``timeout_s`` bounds every wait for a reply or frame; ``quiet_s`` is how long "no frame"
    is watched for; ``watchdog_s`` is the plant's watchdog time (default: 1 s in lockstep,
    5 frame periods in free-run, the plant service's defaults). A failure that makes the
    remaining checks meaningless (no plant, undecodable frames) ends the run early.
    """
    keys.check_name("rig", rig)
    try:
        probe = _Probe(rig, transport, timeout_s)
    except Exception as exc:  # a transport the suite cannot open is a failed run, reported like the others
        return [CheckResult("session", False, str(exc))]
    suite = _Suite(probe, rig, quiet_s, watchdog_s)
    try:
        suite.check_liveliness()
        suite.check_info()
        suite.check_status()
        if suite.freerun:
            suite.run_freerun()
        else:
            suite.run_lockstep()
    except _Abort:
        suite.results.append(CheckResult("remaining checks", False, "not run: a check above failed"))
    except Exception as exc:  # a plant that breaks the suite itself fails it, with the reason
        suite.results.append(CheckResult("suite", False, f"stopped by {type(exc).__name__}: {exc}"))
    finally:
        try:
            suite.leave_safe()
        finally:
            probe.close()
    return suite.results


def format_results(results: list[CheckResult], rig: str | None = None) -> str:
    """One line per check, PASS or FAIL, then the tally."""
    lines = [f"conformance of rig {rig!r}:"] if rig else []
    width = max((len(r.name) for r in results), default=0)
    for r in results:
        lines.append(f"  {'PASS' if r.passed else 'FAIL'}  {r.name:{width}s}  {r.detail}")
    failed = sum(not r.passed for r in results)
    lines.append(f"{len(results) - failed}/{len(results)} checks passed" + (f", {failed} FAILED" if failed else ""))
    return "\n".join(lines)
