"""The plant's per-command logic, free of I/O: validated command in, frame out.

Both the Zenoh plant service and the in-process loop drive a rig through this
object, which is why a lockstep two-process run and an in-process run with the
same seed produce the same frame stream bit for bit.
"""

from __future__ import annotations

import enum
import time

import numpy as np

from plant.rig import Rig
from plant.safety import CommandGuard
from protocol.messages import Command, CommandKind, Frame, FrameFlag, RigDescription

_PROBE = int(FrameFlag.PROBE)  # int arithmetic: IntFlag's operators are Python code, run every exchange


class CommandVerdict(enum.StrEnum):
    """What a command's sequence number says (docs/protocol.md, section 4)."""

    FRESH = "fresh"
    """The next command: applied."""
    DUPLICATE = "duplicate"
    """The last accepted one again (a controller resending after a timeout): answered with the last frame."""
    STALE = "stale"
    """Older than the last accepted one: ignored."""


class PlantCore:
    """Sequence numbering, command admission and measurement for one rig."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.description: RigDescription = rig.describe()
        self.guard = CommandGuard(self.description)
        self.frame_seq = 0
        self.last_command_seq = 0
        self.last_frame: Frame | None = None
        self.duplicates = 0
        self.stale = 0

    @property
    def num_channels(self) -> int:
        return self.description.num_channels

    def handle(self, command: Command, *, clock=time.time_ns) -> Frame | None:
        """Apply a decoded command and measure (lockstep). Returns the frame to publish.

        A repeated sequence number (a controller resending after a timeout) gets the
        last frame again, unchanged; an older one is ignored (None): neither touches the rig.
        Command 1 answering no frame (frame_seq 0) starts a new command stream: a new or
        restarted controller is accepted whatever came before.
        """
        verdict = self.classify(command)
        if verdict is CommandVerdict.DUPLICATE:
            return self.last_frame
        if verdict is CommandVerdict.STALE:
            return None
        control, flags = self.guard.admit(command.control)
        self.rig.apply_command(control, command.kind)
        self.last_command_seq = command.seq
        if command.kind is CommandKind.MEASURE:
            flags |= _PROBE
        return self.measure(flags, clock)

    def classify(self, command: Command) -> CommandVerdict:
        """The command's :class:`CommandVerdict` (duplicates and stale ones counted).

        Command 1 answering no frame starts a new stream (a new or restarted controller) and
        is fresh whatever came before (docs/protocol.md, section 4).
        """
        if command.seq == self.last_command_seq and self.frame_seq:
            self.duplicates += 1
            return CommandVerdict.DUPLICATE
        if command.seq == 1 and command.frame_seq == 0:
            self.last_command_seq = 0
        elif command.seq < self.last_command_seq:
            self.stale += 1
            return CommandVerdict.STALE
        return CommandVerdict.FRESH

    def hold(self, control: np.ndarray, flags: int, *, clock=time.time_ns) -> Frame:
        """Free-run tick: apply ``control`` (already admitted) as the next step and measure."""
        self.rig.apply_command(control, CommandKind.APPLY)
        return self.measure(flags, clock)

    def measure(self, flags: int, clock=time.time_ns) -> Frame:
        m = self.rig.read()
        self.frame_seq += 1
        frame = Frame(
            seq=self.frame_seq,
            command_seq=self.last_command_seq,
            sim_time_s=m.sim_time_s,
            metric=m.metric,
            image=m.image,
            control=m.control,
            pixel_pitch_m=self.description.image.pixel_pitch_m,
            publish_time_ns=clock(),
            flags=int(flags),
        )
        self.last_frame = frame
        return frame
