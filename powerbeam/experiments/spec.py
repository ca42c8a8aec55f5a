"""One configured run of an experiment (paper section 3): rig, controller, seed and schedule.

A :class:`RunSpec` is plain data (JSON-able): the runner builds the rig with
``plant.scenarios.make_rig`` and the controller with ``controller.registry.build_controller``
from it, so a spec is all a worker process needs. Durations are counted in the rig's
time steps (5e-5 s for the beam, 0.1 s for the tracking rig): a two-step controller
(SPGD, ``ai`` in training) spends two command/frame exchanges per step (APPLY, then the
MEASURE probe at t + 1/2), every other step is one APPLY (sections 2.1, 2.3).
"""

from __future__ import annotations

import enum
import json
from dataclasses import asdict, dataclass, field

from controller.registry import controller_info
from protocol.errors import UserError


class ExperimentError(UserError, ValueError):
    """Unknown experiment or preset, or an invalid experiment option (one line, user-facing)."""


class Role(enum.StrEnum):
    """What a run is in its experiment's comparison: the analysis and the figures find runs by their role (and
    group), never by their names."""

    OPEN = "open"
    """No compensation (the safe command)."""
    FOCUS = "focus"
    """The geometric focus held: no compensation beyond it."""
    SPGD = "spgd"
    """SPGD, the paper's baseline (iterating, then held where it has a training window); the clone's teacher."""
    CENTROID = "centroid"
    """The classical law: the focus plus a centroid-tilt integrator."""
    CLONE = "clone"
    """The AI's network fitted to imitate an SPGD run, then pure inference: a reference, not a bound."""
    LEARNER = "learner"
    """The paper's self-learning AI controller."""
    COMBINED = "combined"
    """SPGD on w plus the AI's v (section 2.4): not pure inference."""
    GRADIENT = "gradient"
    """The probe-regression learner (beyond the paper)."""

    @property
    def key(self) -> str:
        """The prefix of this role's numbers in an experiment's summary (``none_train``, ``ai_inference``, ...)."""
        return ROLE_KEYS[self]


ROLE_KEYS = {Role.OPEN: "none", Role.FOCUS: "focus", Role.SPGD: "spgd", Role.CENTROID: "centroid",
             Role.CLONE: "clone", Role.LEARNER: "ai", Role.COMBINED: "ai_spgd", Role.GRADIENT: "gradient"}


@dataclass(frozen=True)
class RunSpec:
    """A run of one controller on one rig for ``steps`` time steps, iterating/training for ``train_steps``."""

    experiment: str
    name: str
    """Unique within the experiment and preset: the run's directory name."""
    label: str
    """Legend text in the figures."""
    scenario: str
    controller: str
    role: Role
    """What the run is in the comparison (the analysis finds runs by role and group)."""
    seed: int
    steps: int
    """Time steps in total (APPLY frames)."""
    train_steps: int | None = None
    """Steps with SPGD iterations or AI training on, then SPGD holds / the AI infers (None: all steps)."""
    preset: str | None = None
    """The scenario's preset (beam: ``fast`` | ``paper``)."""
    plant: dict = field(default_factory=dict)
    """Rig settings over the preset (plant.beam.BeamConfig / plant.tracking.TrackingConfig fields)."""
    settings: dict = field(default_factory=dict)
    """Controller settings (controller.registry.build_controller overrides)."""
    group: str = ""
    """Condition key shared by the runs compared with each other (the sweep's Cn2/wind point)."""
    teacher: str | None = None
    """Name of a run of the same experiment whose recording trains this run's network by supervised backprop
    before it runs in inference (the SPGD clone, controller.ai.supervised); it runs after its teacher."""
    network_from: str | None = None
    """Name of a learning run of the same experiment whose trained network (``network.pt``, saved when it ended)
    this run loads, then runs in pure inference (``train_steps`` 0; the transfer experiment); it runs after it."""
    fit: dict = field(default_factory=dict)
    """Settings of the supervised fit (controller.ai.supervised.supervised_fit keywords) for a run with a teacher."""
    record_every: int = 1
    """Record every frame (1) or every n-th (by sequence number; the first and each phase's first too): the
    paper preset's 256 x 256 frames are 256 KiB each, 20 GB for figure 8 alone. Commands are always all recorded."""

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ExperimentError(f"run {self.name}: steps must be >= 1, got {self.steps}")
        if self.train_steps is not None and not 0 <= self.train_steps <= self.steps:
            raise ExperimentError(f"run {self.name}: train_steps {self.train_steps} outside 0..{self.steps}")
        if self.teacher is not None and not controller_info(self.controller).learns:
            raise ExperimentError(f"run {self.name}: only an AI controller can be fitted to a teacher")
        if self.network_from is not None:
            if not controller_info(self.controller).learns:
                raise ExperimentError(f"run {self.name}: only a learning controller can load a trained network")
            if self.teacher is not None or self.train_steps != 0:
                raise ExperimentError(f"run {self.name}: a run that loads {self.network_from}'s network runs in "
                                      f"inference only (train_steps 0, no teacher)")
        if self.record_every < 1:
            raise ExperimentError(f"run {self.name}: record_every must be >= 1, got {self.record_every}")

    @property
    def depends_on(self) -> str | None:
        """The run this one needs finished before it starts: its teacher, or the run whose network it loads."""
        return self.teacher if self.teacher is not None else self.network_from

    @property
    def iterating_steps(self) -> int:
        """Steps with SPGD iterations / AI training on."""
        return self.steps if self.train_steps is None else self.train_steps

    @property
    def two_step(self) -> bool:
        """Whether an iterating step takes two exchanges (APPLY + MEASURE)."""
        return controller_info(self.controller).exchanges_per_step == 2

    @property
    def probes_after_training(self) -> bool:
        """The combined SPGD + AI keeps SPGD (and its probes) on w after training (section 2.4's listing)."""
        keeps_probing = controller_info(self.controller).keeps_probing
        return keeps_probing is not None and keeps_probing(self.settings)

    @property
    def exchanges(self) -> int:
        """Command/frame exchanges of the whole run (what ``run_inprocess`` iterates)."""
        if not self.two_step:
            return self.steps
        if self.probes_after_training:
            return 2 * self.steps
        return 2 * self.iterating_steps + (self.steps - self.iterating_steps)

    @property
    def train_exchanges(self) -> int:
        """Exchanges until iterations/training switch off (the AI's ``train_exchanges``)."""
        return (2 if self.two_step else 1) * self.iterating_steps

    def to_json(self) -> dict:
        """The spec as JSON values (tuples become lists), as stored in the run's summary."""
        return json.loads(json.dumps(asdict(self)))
