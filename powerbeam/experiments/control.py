"""The controller as an experiment drives it: its first command kept, its iterations switched off on schedule.

Figure 10 (section 3.2) turns SPGD off after 1200 ms: "SPGD off" holds the last
control SPGD applied (every later step is one APPLY of it), which is what a
hardware SPGD controller frozen at that moment does. The AI controllers switch
themselves with ``train_iterations``; for them (and ``none``) this wrapper only
forwards. It also keeps the controller's first action, which
``powerbeam.loop.run_inprocess`` sends without passing it to its frame callback,
so the recording holds every command.
"""

from __future__ import annotations

import time

from controller.base import Action, Controller
from protocol.messages import CommandKind, Frame, RigDescription


class ExperimentController(Controller):
    """Forwards to ``inner``; after ``off_after`` exchanges (at the next APPLY) holds that control."""

    def __init__(self, inner: Controller, off_after: int | None = None) -> None:
        super().__init__()
        self.inner = inner
        self.name = inner.name
        self.learns = inner.learns
        self.off_after = off_after
        self.first_action: Action | None = None
        self.first_action_ns = 0
        self.held: Action | None = None
        self.exchanges = 0

    def reset(self, description: RigDescription) -> None:
        super().reset(description)
        self.inner.reset(description)
        self.held = None
        self.exchanges = 0

    def start(self) -> Action:
        self.first_action = self.inner.start()
        self.first_action_ns = time.time_ns()
        if self.off_after == 0:
            self.held = Action(self.first_action.control.copy(), CommandKind.APPLY)
        return self.first_action

    def step(self, frame: Frame) -> Action:
        if self.held is not None:
            return self.held
        self.exchanges += 1
        action = self.inner.step(frame)
        self.updates = self.inner.updates
        # Switch at a step boundary: a pending probe (MEASURE) is still answered first.
        if self.off_after is not None and self.exchanges >= self.off_after and action.kind is CommandKind.APPLY:
            self.held = Action(action.control.copy(), CommandKind.APPLY)
        return action

    @property
    def phase(self) -> str:
        if self.off_after is None:
            return self.inner.phase
        return "hold" if self.held is not None else "iterate"

    @property
    def training(self) -> bool:
        return self.inner.training

    def set_training(self, on: bool) -> None:
        self.inner.set_training(on)

    def status(self) -> dict[str, float]:
        return self.inner.status()

    def save(self, path) -> None:
        self.inner.save(path)
