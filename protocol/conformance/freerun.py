"""The free-run checks: fixed-rate frames, HELD frames, the latest command applied, the free-run watchdog and
safe state (docs/protocol.md section 4).

Part of :mod:`protocol.conformance`.
"""

from __future__ import annotations

import time

from protocol.codec import encode_command
from protocol.conformance.probe import (
    _Abort,
    _delta,
)
from protocol.conformance.suite import SuiteBase
from protocol.messages import Command, FrameFlag


class FreerunChecks(SuiteBase):
    """The free-run part of the suite."""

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
