"""SPGD switched off on schedule: after a number of exchanges it holds its last applied control.

Figure 10 (section 3.2) turns SPGD off after 1200 ms: "SPGD off" holds the last control SPGD
applied (every later step is one APPLY of it), which is what a hardware SPGD controller frozen at
that moment does. The registry wraps a controller in :class:`HoldAfter` for the ``hold_after``
setting (``--set controller.hold_after=N``), so the same schedule runs in process and over Zenoh.
"""

from __future__ import annotations

from controller.base import Action, Controller
from protocol.messages import CommandKind, Frame, RigDescription


class HoldAfter(Controller):
    """Forwards to ``inner``; after ``exchanges`` exchanges (at its next APPLY) holds that control.

    Phases: ``iterate``, then ``hold``. A pending probe (MEASURE) is still answered first, so the
    switch falls on a step boundary.
    """

    def __init__(self, inner: Controller, exchanges: int) -> None:
        super().__init__()
        if exchanges < 0:
            raise ValueError(f"hold_after must be >= 0, got {exchanges}")
        self.inner = inner
        self.name = inner.name
        self.uses_image = inner.uses_image
        self.after = exchanges
        self.held: Action | None = None
        self.exchanges = 0

    def reset(self, description: RigDescription) -> None:
        super().reset(description)
        self.inner.reset(description)
        self.held = None
        self.exchanges = 0

    def start(self) -> Action:
        action = self.inner.start()
        if self.after == 0:
            self.held = Action(action.control.copy(), CommandKind.APPLY)
        return action

    def step(self, frame: Frame) -> Action:
        if self.held is not None:
            return Action(self.held.control.copy(), CommandKind.APPLY)
        self.exchanges += 1
        action = self.inner.step(frame)
        self.updates = self.inner.updates
        if self.exchanges >= self.after and action.kind is CommandKind.APPLY:
            self.held = Action(action.control.copy(), CommandKind.APPLY)
        return action

    @property
    def phase(self) -> str:
        return "hold" if self.held is not None else "iterate"

    def status(self) -> dict[str, float]:
        return self.inner.status()
