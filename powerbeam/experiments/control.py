"""The controller as an experiment drives it: its first command kept for the recording.

``powerbeam.loop.run_inprocess`` sends a controller's first action without passing it to its
frame callback; this wrapper keeps it (and when it was made), so the run's recording holds every
command. It changes nothing else: SPGD's "off after 1200 ms" of figure 10 is the controller's own
``hold_after`` setting (controller.hold), the AI switches itself with ``train_exchanges``.
"""

from __future__ import annotations

import time

from controller.base import Action, Controller
from protocol.messages import Frame, RigDescription


class ExperimentController(Controller):
    """Forwards to ``inner``; keeps its first action."""

    def __init__(self, inner: Controller) -> None:
        super().__init__()
        self.inner = inner
        self.name = inner.name
        self.learns = inner.learns
        self.first_action: Action | None = None
        self.first_action_ns = 0

    def reset(self, description: RigDescription) -> None:
        super().reset(description)
        self.inner.reset(description)

    def start(self) -> Action:
        self.first_action = self.inner.start()
        self.first_action_ns = time.time_ns()
        return self.first_action

    def step(self, frame: Frame) -> Action:
        action = self.inner.step(frame)
        self.updates = self.inner.updates
        return action

    @property
    def phase(self) -> str:
        return self.inner.phase

    @property
    def training(self) -> bool:
        return self.inner.training

    def set_training(self, on: bool) -> None:
        self.inner.set_training(on)

    def status(self) -> dict[str, float]:
        return self.inner.status()

    def save(self, path) -> None:
        self.inner.save(path)
