"""The controller interface: a pure object stepped by a loop, no I/O inside.

A controller is reset with the rig description, proposes a first action, and
then answers every frame that measured its previous action with the next one.
Loops (the in-process loop, the Zenoh controller service) do the numbering,
transport and timing around it.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from protocol.messages import CommandKind, Frame, RigDescription


@dataclass(frozen=True)
class Action:
    """What the controller asks the plant to do next: a control vector and the command kind."""

    control: np.ndarray
    kind: CommandKind = CommandKind.APPLY


class Controller(abc.ABC):
    """Base class of SPGD, the AI controllers and the ``none`` baseline."""

    name: str = "controller"
    learns: bool = False
    """True for controllers with trainable weights (they implement set_training, save, load)."""
    uses_image: bool = True
    """False for controllers whose steps read no pixels (SPGD, ``none``): the controller service then reads a
    frame's head, not its payload (docs/protocol.md, section 3.1), and their frames' ``image`` is None."""

    def __init__(self) -> None:
        self.description: RigDescription | None = None
        self.updates = 0
        """Number of control (or weight) updates so far."""

    @property
    def phase(self) -> str:
        """Name of the current phase, for per-phase statistics (``run``, ``train``, ``inference``)."""
        return "run"

    def reset(self, description: RigDescription) -> None:
        """Prepare for a rig: allocate buffers sized by K, reset state."""
        self.description = description
        self.updates = 0

    @abc.abstractmethod
    def start(self) -> Action:
        """The first action, before any frame has been seen."""

    @abc.abstractmethod
    def step(self, frame: Frame) -> Action:
        """The next action, given the frame that measured the previous one."""

    def status(self) -> dict[str, float]:
        """Controller-specific gauges for status messages and summaries."""
        return {}

    @property
    def training(self) -> bool:
        return False

    def set_training(self, on: bool) -> None:
        """Switch weight training on or off (learning controllers only)."""
        raise NotImplementedError(f"controller {self.name} has no weights to train")

    def save(self, path) -> None:
        """Save the learned state (learning controllers only)."""
        raise NotImplementedError(f"controller {self.name} has no learned state to save")

    def on_loop_broken(self) -> None:  # noqa: B027 - optional hook
        """The loop is broken (plant gone, frames missing): learning controllers pause their training."""

    def on_loop_restored(self) -> None:  # noqa: B027 - optional hook
        """Frames answer commands again after a break."""


class NullController(Controller):
    """No compensation: a constant command (the rig's safe command unless given), always APPLY."""

    name = "none"
    uses_image = False

    def __init__(self, control: np.ndarray | None = None) -> None:
        super().__init__()
        self._fixed = control
        self._control: np.ndarray | None = None

    def reset(self, description: RigDescription) -> None:
        super().reset(description)
        if self._fixed is not None:
            control = np.asarray(self._fixed, dtype=np.float64)
            if control.shape != (description.num_channels,):
                raise ValueError(f"constant control has {control.shape[0]} values, the rig has K = "
                                 f"{description.num_channels}")
        else:
            control = description.safe_command
        self._control = control
        self._action = Action(control, CommandKind.APPLY)

    def start(self) -> Action:
        return self._action

    def step(self, frame: Frame) -> Action:
        return self._action
