"""Stochastic parallel gradient descent (SPGD), paper sections 1.3 and 2.1.

Two-step iteration t (section 2.1, steps 1-5), mapped onto lockstep commands:

1. APPLY u_t, read J_t;
2. draw du_t, uniform zero-mean with amplitude sigma_t = a_sigma (1 - J_t)^mu + b_sigma
   per channel (times the channel scale s_k), or Bernoulli +-sigma_t s_k;
3. MEASURE u_t + du_t, read J_{t+1/2};
4. dJ_t = J_{t+1/2} - J_t, gamma_t = a_gamma (1 - J_t) + b_gamma;
5. u_{t+1} = u_t + gamma_t dJ_t du_t (the 1/sigma of equation (06) is folded into gamma,
   as in the paper's algorithm).

So one SPGD update (iteration t) takes two command/frame exchanges.
``sigma`` is an amplitude (the paper calls it a variance; its schedule treats it
as the perturbation strength): uniform perturbations lie in [-sigma s_k, sigma s_k].
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from controller.base import Action, Controller
from controller.perturbation import PerturbationSchedule, perturbation_rng
from controller.space import ControlSpace, aperture_scale
from controller.zernike import TiltScaling, ZernikeBasis
from protocol.messages import CommandKind, Frame, RigDescription


class SPGDConfig(BaseModel):
    """Schedules and perturbation statistics of SPGD (section 2.1)."""

    model_config = ConfigDict(extra="forbid")

    a_sigma: float = Field(0.1, ge=0, description="perturbation amplitude gain a_sigma")
    b_sigma: float = Field(0.01, ge=0, description="perturbation amplitude floor b_sigma")
    mu: float = Field(1.0, ge=0, description="exponent of (1 - J) in the amplitude schedule")
    a_gamma: float = Field(20.0, ge=0, description="gain a_gamma of (1 - J)")
    b_gamma: float = Field(5.0, ge=0, description="gain floor b_gamma")
    perturbation: Literal["uniform", "bernoulli"] = "uniform"
    channel_scale: list[float] | None = Field(None, description="per-channel scaling du^k (length K); default 1")
    offset: Literal["safe", "focus"] = Field(
        "safe", description="u_0: the rig's safe command (u_0 = 0 of section 2.1, a collimated beam) or the "
        "geometric focus on the target (controller.zernike.focus_command)")
    tilt_scale: Literal["aperture", "none"] = Field(
        "aperture", description="scale rad/m channels by 2/d (d: subaperture diameter), so a tilt perturbation "
        "moves the subaperture edge's phase as much as a piston perturbation moves it")
    seed: int = Field(0, ge=0)


SCENARIO_DEFAULTS: dict[str, dict] = {
    # Tracking (section 3.1): controls in scene units; the spot radius is 0.4.
    "tracking": dict(a_sigma=0.1, b_sigma=0.05, mu=1.0, a_gamma=20.0, b_gamma=50.0),
    # Fiber array (section 3.2): phases in radians, tilts in rad/m scaled by 2/d (tilt_scale); tuned on the
    # fast preset from u = 0 (collimated): 4000 exchanges reach J ~ 0.4 (none: 0.007).
    "beam": dict(a_sigma=0.2, b_sigma=0.05, mu=1.0, a_gamma=50.0, b_gamma=20.0),
}

ZERNIKE_DEFAULTS: dict[str, dict] = {
    # Q = 14 Zernike coefficients (rad RMS) from the focus, tuned on the fast beam of figure 8 (seed 101,
    # 200 ms): mean J 0.78; the channels' gains (50, 20) give 0.10 there (a coefficient moves the
    # whole aperture's phase, a channel one subaperture's).
    "beam": dict(a_sigma=0.2, b_sigma=0.03, mu=1.0, a_gamma=1.0, b_gamma=0.5),
}


class SPGD(Controller):
    """Two-step SPGD on the rig's K channels; all buffers preallocated at reset.

    The schedules and draws are the shared :class:`~controller.perturbation.PerturbationSchedule`.
    """

    name = "spgd"
    uses_image = False  # J alone (section 2.1)

    def __init__(self, config: SPGDConfig | None = None) -> None:
        super().__init__()
        self.config = config or SPGDConfig()
        self._rng = perturbation_rng(self.config.seed)

    def reset(self, description: RigDescription) -> None:
        super().reset(description)
        k = description.num_channels
        c = self.config
        if c.channel_scale is not None and len(c.channel_scale) != k:
            raise ValueError(f"channel_scale has {len(c.channel_scale)} values, the rig has K = {k}")
        self.scale = np.ones(k) if c.channel_scale is None else np.asarray(c.channel_scale, dtype=np.float64)
        if c.tilt_scale == "aperture":
            self.scale = self.scale * aperture_scale(description)
        self.schedule = PerturbationSchedule(a_sigma=c.a_sigma, b_sigma=c.b_sigma, mu=c.mu, a_gamma=c.a_gamma,
                                             b_gamma=c.b_gamma, distribution=c.perturbation, dimension=k,
                                             rng=self._rng, scale=self.scale)
        self.u = self.start_control(description)
        self._probe = np.zeros(k)
        self.metric = 0.0
        self.gamma = 0.0
        self._awaiting_probe = False

    @property
    def du(self) -> np.ndarray:
        """The last perturbation du_t."""
        return self.schedule.du

    @property
    def sigma(self) -> float:
        """The last perturbation amplitude sigma_t."""
        return self.schedule.sigma if hasattr(self, "schedule") else 0.0

    def start_control(self, description: RigDescription) -> np.ndarray:
        """u_0: the safe command or the geometric focus (``offset``)."""
        if self.config.offset == "focus":
            from controller.zernike import focus_command

            return focus_command(description)
        return description.safe_command.copy()

    def start(self) -> Action:
        self._awaiting_probe = False
        return Action(self.u.copy(), CommandKind.APPLY)

    def step(self, frame: Frame) -> Action:
        if not self._awaiting_probe:
            self.metric = frame.metric
            du = self.schedule.draw_at(self.metric)
            np.add(self.u, du, out=self._probe)
            self._awaiting_probe = True
            return Action(self._probe.copy(), CommandKind.MEASURE)
        d_metric = frame.metric - self.metric
        self.gamma = self.schedule.gain(self.metric)
        self.u += self.gamma * d_metric * self.du
        self.updates += 1
        self._awaiting_probe = False
        return Action(self.u.copy(), CommandKind.APPLY)

    def status(self) -> dict[str, float]:
        return {"sigma": self.sigma, "gamma": self.gamma, "updates": float(self.updates)}


class ZernikeSPGD(SPGD):
    """SPGD (section 2.1) on Zernike coefficients u_Z, emitting u = u_0 + u_Z R (section 2.6).

    The schedules, perturbations and ``channel_scale`` (length Q here) act on the Q coefficients;
    the commands sent to the rig are in its K channels, through the same
    :class:`~controller.space.ControlSpace` the AI controller works in (u_0: ``offset``).
    """

    name = "spgd"

    def __init__(
        self, config: SPGDConfig | None = None, zernike_order: int = 4, tilt_scaling: TiltScaling = "least_squares"
    ) -> None:
        super().__init__(config)
        self.zernike_order = zernike_order
        self.tilt_scaling: TiltScaling = tilt_scaling
        self.space: ControlSpace | None = None

    @property
    def basis(self):
        """The Zernike basis R of the space."""
        return self.space.basis if self.space is not None else None

    def reset(self, description: RigDescription) -> None:
        self.space = ControlSpace(description, "zernike", zernike_order=self.zernike_order,
                                  tilt_scaling=self.tilt_scaling, offset=self.config.offset)
        super().reset(self.space.description)
        self.description = description

    def start_control(self, description: RigDescription) -> np.ndarray:
        """The coefficients start at 0; ``offset`` is the rig command they are added to."""
        return np.zeros(description.num_channels)

    def _to_rig(self, action: Action) -> Action:
        return Action(self.space.to_rig(action.control), action.kind)

    def start(self) -> Action:
        return self._to_rig(super().start())

    def step(self, frame: Frame) -> Action:
        return self._to_rig(super().step(frame))


def zernike_spgd(description: RigDescription, config: SPGDConfig, zernike_order: int = 4) -> Controller:
    """SPGD in Zernike space for a rig; raises :class:`GeometryError` when the rig has no geometry."""
    ZernikeBasis.from_description(description, zernike_order)
    return ZernikeSPGD(config, zernike_order)
