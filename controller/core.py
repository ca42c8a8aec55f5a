"""The controller's per-frame logic, free of I/O: frame in, numbered command out.

The Zenoh controller service and the in-process loop both step a controller
through this object, so they issue the same commands for the same frames.
"""

from __future__ import annotations

import time

from controller.base import Action, Controller
from controller.stats import RunStats
from protocol.messages import Command, CommandKind, Frame, FrameFlag, RigDescription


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
        """Step the controller on a frame; None (and counted) if the frame does not answer our last command."""
        if not self.answers_last_command(frame):
            self.stale_frames += 1
            return None
        probe = bool(frame.flags & FrameFlag.PROBE) or self.last_kind is CommandKind.MEASURE
        self.stats.add_frame(self.controller.phase, frame.metric, probe)
        return self._command(self.controller.step(frame), frame.seq, clock)
