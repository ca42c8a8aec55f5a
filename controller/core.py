"""The controller's per-frame logic, free of I/O: frame in, numbered command out; frame accounting.

The Zenoh controller service and the in-process loop both step a controller
through this object, so they issue the same commands for the same frames.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from controller.base import Action, Controller
from controller.stats import RunStats
from protocol.messages import Command, CommandKind, Frame, FrameFlag, RigDescription

_PROBE = int(FrameFlag.PROBE)  # int arithmetic: IntFlag's operators are Python code, run every exchange
_SAFE = int(FrameFlag.SAFE_STATE)


class ControllerCore:
    """Command numbering, matching of frames to commands, and run statistics."""

    def __init__(self, controller: Controller, description: RigDescription) -> None:
        self.controller = controller
        self.description = description
        controller.reset(description)
        self.command_seq = 0
        self.last_kind = CommandKind.APPLY
        self.last_command: Command | None = None
        self.stats = RunStats()
        self.stale_frames = 0
        self.safe_frames = 0
        """Frames that answered the last command but were measured in the plant's safe state (free run)."""

    def replace_controller(self, controller: Controller) -> None:
        """Swap in another controller (e.g. a loaded network); the command stream goes on unbroken."""
        controller.reset(self.description)
        controller.start()  # its first action is superseded: it answers the frame now in flight
        self.controller = controller

    def _command(self, action: Action, frame_seq: int, clock) -> Command:
        self.command_seq += 1
        self.last_kind = action.kind
        self.last_command = Command(
            seq=self.command_seq,
            frame_seq=frame_seq,
            control=action.control,
            kind=action.kind,
            publish_time_ns=clock(),
        )
        return self.last_command

    def start(self, *, clock=time.time_ns) -> Command:
        """The first command of the run."""
        return self._command(self.controller.start(), 0, clock)

    def answers_last_command(self, frame: Frame) -> bool:
        """True if ``frame`` measured the command we sent last (older ones are stale)."""
        return frame.command_seq == self.command_seq

    def on_frame(self, frame: Frame, *, clock=time.time_ns) -> Command | None:
        """Step the controller on a frame; None (and counted) if the frame does not answer our last command.

        A frame flagged ``SAFE_STATE`` answers it but did not measure it: a free-running plant whose watchdog
        tripped (no command for its watchdog time) applies its safe command, or holds the last one, and
        stays there until a new command comes (docs/protocol.md, "Watchdog and safe state"). The controller
        is not stepped on such a frame (its metric is not J of the controller's control, and an SPGD pair
        built from it is a false gradient); the last command goes out again under a new number instead,
        which takes the plant out of its safe state.
        """
        if not self.answers_last_command(frame):
            self.stale_frames += 1
            return None
        if frame.flags & _SAFE:
            self.safe_frames += 1
            last = self.last_command
            return self._command(Action(last.control, last.kind), frame.seq, clock)
        probe = bool(frame.flags & _PROBE) or self.last_kind is CommandKind.MEASURE
        self.stats.add_frame(self.controller.phase, frame.metric, probe)
        return self._command(self.controller.step(frame), frame.seq, clock)


@dataclass
class FrameAccounting:
    """What the plant's frame numbering and stamps say about the link (docs/protocol.md, "Frames").

    A plant numbers its frames 1, 2, 3, ... and stamps each with its publish time. Seen from the
    controller: a jump forward is frames lost in transport (``missed``), less those the controller
    itself skipped as stale in free run; the same number again is the plant re-sending its last frame
    for a repeated command (``duplicates``); a smaller number is a new plant (``restarts``); a frame
    older than the loop budget when it arrives is ``late``.
    """

    last_seq: int = 0
    missed: int = 0
    duplicates: int = 0
    restarts: int = 0
    late: int = 0

    def observe(self, seq: int, publish_time_ns: int, now_ns: int, budget_ns: int, skipped: int = 0) -> None:
        """Account one decoded frame; ``skipped`` frames before it were received but dropped as stale."""
        if self.last_seq and seq > self.last_seq + 1:
            self.missed += max(seq - self.last_seq - 1 - skipped, 0)
        elif seq == self.last_seq:
            self.duplicates += 1
        elif seq < self.last_seq:
            self.restarts += 1
        self.last_seq = seq
        if now_ns - publish_time_ns > budget_ns:
            self.late += 1
