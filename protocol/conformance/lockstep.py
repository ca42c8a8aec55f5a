"""The lockstep checks: one frame per command, sequence echo, duplicates, stale commands, new command streams,
the lockstep watchdog (docs/protocol.md section 4).

Part of :mod:`protocol.conformance`.
"""

from __future__ import annotations

import time

import numpy as np

from protocol.codec import decode_rig_description, encode_command
from protocol.conformance.probe import (
    _Abort,
    _delta,
)
from protocol.conformance.suite import SuiteBase
from protocol.messages import Command, FrameFlag


class LockstepChecks(SuiteBase):
    """The lockstep part of the suite."""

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
