"""The checks common to both timing modes (liveliness, rig description, status, probe commands, rejections,
clamping, the final safe command) and the helpers they share.

Part of :mod:`protocol.conformance`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from protocol import keys
from protocol.codec import decode_rig_description, encode_command
from protocol.conformance.probe import (
    CLOCK_TOLERANCE_S,
    CONTROL_TOLERANCE,
    PLANT_COUNTERS,
    PLANT_STATES,
    STATUS_STATES,
    CheckResult,
    SeenFrame,
    _Abort,
    _delta,
    _Probe,
)
from protocol.errors import ProtocolError
from protocol.messages import Command, CommandKind, FrameFlag, RigDescription, TimingMode


class SuiteBase:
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
