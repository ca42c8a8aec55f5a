"""Command validation before anything touches the rig.

The codec has already rejected malformed payloads, wrong versions, wrong K and
NaN/Inf. The guard enforces the rig's actuator limits (clamping, with a flag
and a counter) and the optional per-channel slew-rate limit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol.messages import FrameFlag, RigDescription

_CLAMPED, _SLEW_LIMITED = int(FrameFlag.CLAMPED), int(FrameFlag.SLEW_LIMITED)


@dataclass
class GuardCounters:
    accepted: int = 0
    clamped: int = 0
    slew_limited: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def as_dict(self) -> dict[str, int]:
        out = {"commands_accepted": self.accepted, "commands_clamped": self.clamped,
               "commands_slew_limited": self.slew_limited}
        out.update({f"commands_rejected.{k}": v for k, v in self.rejected.items()})
        out["commands_rejected"] = sum(self.rejected.values())
        return out


class CommandGuard:
    """Clamps controls to [min, max] of each channel and limits the change per frame."""

    def __init__(self, description: RigDescription) -> None:
        self.lower = description.lower_limits
        self.upper = description.upper_limits
        slew = np.array([c.max_slew for c in description.channels], dtype=np.float64)
        self.slew = np.where(slew > 0, slew, np.inf)
        self._has_slew = bool(np.isfinite(self.slew).any())
        self.counters = GuardCounters()
        self._last = description.safe_command

    def admit(self, control: np.ndarray) -> tuple[np.ndarray, int]:
        """The control to apply and the frame flags it earns (CLAMPED, SLEW_LIMITED)."""
        flags = 0  # ints, not FrameFlag: IntFlag's operators are Python code, run every exchange
        # minimum(maximum()) is np.clip's result for the finite controls the codec admits, at half its cost.
        applied = np.minimum(np.maximum(control, self.lower), self.upper)
        if (applied != control).any():
            flags |= _CLAMPED
            self.counters.clamped += 1
        if self._has_slew:
            limited = np.minimum(np.maximum(applied, self._last - self.slew), self._last + self.slew)
            if (limited != applied).any():
                flags |= _SLEW_LIMITED
                self.counters.slew_limited += 1
            applied = limited
        self._last = applied
        self.counters.accepted += 1
        return applied, flags

    def settle(self, applied: np.ndarray) -> None:
        """The rig now holds ``applied`` without a command (the safe command in the safe state): the next
        command's slew is limited from there, not from the last command admitted before it."""
        self._last = np.array(applied, dtype=np.float64)
