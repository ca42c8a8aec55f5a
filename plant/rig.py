"""The ``Rig`` interface: what a plant service drives, emulated or real.

A rig describes itself, accepts a control vector, and produces a measurement.
It has a lifecycle like the hardware interfaces of robotics control frameworks:

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE
    ACTIVE --deactivate()--> INACTIVE --shutdown()--> FINALIZED
    any --(error)--> FAULT

What is legal in each state (in the manner of ros2_control's ``SystemInterface``):

============  ===========================================================================
state         legal calls (the other lifecycle and control calls raise :class:`RigError`)
============  ===========================================================================
UNCONFIGURED  ``configure()``; ``describe()`` if the rig knows itself without its devices
              (emulators do; a driver whose limits come from the hardware raises);
              ``shutdown()`` (runs the shutdown hook only)
INACTIVE      ``describe()``, ``activate()``, ``shutdown()``; ``deactivate()`` is a no-op
ACTIVE        ``describe()``, ``apply_command()``, ``read()``, ``deactivate()`` (safe state,
              laser off), ``shutdown()`` (deactivates first)
FAULT         ``describe()``, ``shutdown()`` (still runs the deactivate hook: laser off; an
              error there is raised after finalizing)
FINALIZED     ``shutdown()`` again is a no-op; every lifecycle and control call raises
============  ===========================================================================

``deactivate()`` outside ACTIVE is a no-op. A hook that raises puts the rig in FAULT and runs the
``_on_fault()`` hook at once (for hardware: the safe sequence);
the error propagates as :class:`RigError` (never swallowed) and the service reports
it and goes to its fault state. The service shell (plant/service.py) does not know
whether it drives an emulator or hardware. Nothing is opened or allocated before
``configure()``.

One constructor convention: a rig is built from one pydantic configuration object that carries
its ``rig_name`` (``TrackingRig(TrackingConfig(...))``, ``BeamRig(BeamConfig(...))``,
``ExampleMopaRig(MopaConfig(...))``); its class names that model in ``config_model``, which is
how the scenarios and ``plant.drivers.load_driver`` build one from ``--set`` settings.
"""

from __future__ import annotations

import abc
import enum
from dataclasses import dataclass

import numpy as np

from protocol.errors import UserError
from protocol.messages import CommandKind, RigDescription


class RigError(UserError, RuntimeError):
    """A rig failed or was used out of its lifecycle order."""


class RigState(enum.StrEnum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"
    FAULT = "fault"


@dataclass(frozen=True)
class Measurement:
    """One measurement of the rig: the content of a frame, without transport fields."""

    sim_time_s: float
    metric: float
    image: np.ndarray
    """Sensor image, float32, shape (height, width), row 0 at the description's origin_y."""
    control: np.ndarray
    """The control vector that was applied, float64, length K."""


class Rig(abc.ABC):
    """Base class of emulated and hardware rigs; subclasses implement the ``_on_*`` hooks."""

    config_model: type | None = None
    """The pydantic model a rig is built from (``Rig(config_model(rig_name=..., **settings))``)."""

    def __init__(self) -> None:
        self._state = RigState.UNCONFIGURED

    # --- lifecycle -----------------------------------------------------------------

    @property
    def state(self) -> RigState:
        return self._state

    def configure(self) -> None:
        """Do the expensive set-up once (plans, transfer functions, calibration, opening devices)."""
        self._require(RigState.UNCONFIGURED, "configure")
        self._guarded(self._on_configure)
        self._state = RigState.INACTIVE

    def activate(self) -> None:
        """Start measuring and accept commands (for hardware: enable the output)."""
        self._require(RigState.INACTIVE, "activate")
        self._guarded(self._on_activate)
        self._state = RigState.ACTIVE

    def deactivate(self) -> None:
        """Stop accepting commands and go to the safe state (for hardware: disable the laser)."""
        if self._state is not RigState.ACTIVE:
            return
        self._guarded(self._on_deactivate)
        self._state = RigState.INACTIVE

    def shutdown(self) -> None:
        """Release everything; the rig cannot be used afterwards.

        After a fault the deactivate hook still runs (for hardware: the laser is switched
        off); an error there is raised after the rig is finalized, never swallowed.
        """
        error: Exception | None = None
        if self._state is RigState.ACTIVE:
            self.deactivate()
        elif self._state is RigState.FAULT:
            try:
                self._on_deactivate()
            except Exception as exc:
                error = exc
        if self._state is not RigState.FINALIZED:
            self._on_shutdown()
            self._state = RigState.FINALIZED
        if error is not None:
            raise RigError(f"{type(self).__name__}: deactivation after a fault failed: {error}") from error

    def __enter__(self) -> Rig:
        if self._state is RigState.UNCONFIGURED:
            self.configure()
        if self._state is RigState.INACTIVE:
            self.activate()
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()

    # --- the control interface ---------------------------------------------------

    @abc.abstractmethod
    def describe(self) -> RigDescription:
        """The rig description (channels, limits, image, geometry, time step)."""

    def apply_command(self, control: np.ndarray, kind: CommandKind = CommandKind.APPLY) -> None:
        """Apply a validated, clamped control vector of length K."""
        self._require(RigState.ACTIVE, "apply_command")
        self._guarded(self._on_apply, control, kind)

    def read(self) -> Measurement:
        """Measure with the control last applied."""
        self._require(RigState.ACTIVE, "read")
        return self._guarded(self._on_read)

    def counters(self) -> dict[str, int]:
        """The rig's own counters (frames lost, writes verified, ...), merged into the plant's status."""
        return {}

    # --- hooks ---------------------------------------------------------------------

    def _on_configure(self) -> None:  # noqa: B027 - optional hook
        pass

    def _on_activate(self) -> None:  # noqa: B027
        pass

    def _on_deactivate(self) -> None:  # noqa: B027
        pass

    def _on_shutdown(self) -> None:  # noqa: B027
        pass

    def _on_fault(self) -> None:  # noqa: B027
        """Runs at once when a hook raised, before its error propagates: for hardware, the safe sequence (laser
        off first), not left for shutdown(). It must not raise: the hook's error is the one reported."""

    @abc.abstractmethod
    def _on_apply(self, control: np.ndarray, kind: CommandKind) -> None: ...

    @abc.abstractmethod
    def _on_read(self) -> Measurement: ...

    # --- helpers ---------------------------------------------------------------------

    def _require(self, state: RigState, action: str) -> None:
        if self._state is not state:
            raise RigError(f"{type(self).__name__}.{action}() needs state {state.value}, rig is {self._state.value}")

    def _guarded(self, fn, *args):
        try:
            return fn(*args)
        except Exception as exc:
            self._state = RigState.FAULT
            self._on_fault()
            if isinstance(exc, RigError):
                raise
            raise RigError(f"{type(self).__name__}: {type(exc).__name__}: {exc}") from exc


class EmulatedRig(Rig):
    """A rig whose physics is computed: simulated time follows the lockstep rule.

    Simulated time (docs/protocol.md, "Timing modes"): the n-th APPLY (n = 0, 1, ...)
    is measured at t = n * time_step; a MEASURE command is measured half a step
    after the last APPLY, t = (n - 1/2) * time_step, without advancing. This is the
    paper's J_t / J_{t+1/2} pair of the two-step SPGD iteration (section 2.1).
    """

    def __init__(self, time_step_s: float) -> None:
        super().__init__()
        if not time_step_s > 0:
            raise ValueError(f"time step must be > 0, got {time_step_s}")
        self.time_step_s = float(time_step_s)
        self._applies = 0
        self._time = 0.0
        self._control: np.ndarray | None = None

    @property
    def sim_time_s(self) -> float:
        """Simulated time of the next measurement."""
        return self._time

    def _on_apply(self, control: np.ndarray, kind: CommandKind) -> None:
        if kind is CommandKind.APPLY:
            self._time = self._applies * self.time_step_s
            self._applies += 1
        else:
            self._time = max(self._applies - 0.5, 0.0) * self.time_step_s
        self._control = np.array(control, dtype=np.float64, copy=True)

    def _on_read(self) -> Measurement:
        if self._control is None:
            self._control = self.describe().safe_command
        metric, image = self.measure(self._control, self._time)
        return Measurement(self._time, metric, image, self._control)

    @abc.abstractmethod
    def measure(self, control: np.ndarray, t: float) -> tuple[float, np.ndarray]:
        """Pure physics: (metric J, float32 image) for a control vector at simulated time t."""
