"""The paper's tracking test system (section 3.1, equations (I) and (M)).

A Gaussian spot I_t(x, y; u) = exp(-[(x - x(t) + u1)^2 + (y - y(t) + u2)^2] / beta1^2)
moves along a trajectory rho(t) on a square grid; the controller must catch it and
hold it at the origin. The metric (M),

    J = (1/pi) (1/beta1^2 + 1/beta2^2) * integral I_t exp(-(x^2 + y^2)/beta2^2) dx dy,

equals 1 when the spot is centred (analytically J = exp(-|rho - u|^2 / (beta1^2 + beta2^2))),
so no control on the unit circle gives exp(-1/1.16) = 0.42.

The scene is dimensionless; its unit of length is reported as one metre in the
rig description (pixel pitch 10/256 "m" for the default grid).
"""

from __future__ import annotations

import json
import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from plant import spot
from plant.rig import EmulatedRig
from plant.trajectories import CircularTrajectory, GaussianTrajectory, Trajectory
from protocol.messages import ChannelSpec, ImageSpec, RigDescription, TimingMode


class TrackingConfig(BaseModel):
    """Parameters of the tracking rig; defaults are the paper's (section 3.1)."""

    model_config = ConfigDict(extra="forbid")

    rig_name: str = Field("sim", description="the rig's name (keys powerbeam/<rig>/...)")
    grid: int = Field(256, ge=8, le=4096, description="pixels per side")
    half_width: float = Field(5.0, gt=0, description="the grid spans [-half_width, half_width]^2")
    beta1: float = Field(0.4, gt=0, description="spot radius beta_1 of equation (I)")
    beta2: float = Field(1.0, gt=0, description="metric tolerance beta_2 of equation (M)")
    time_step_s: float = Field(0.1, gt=0, description="simulated time of one APPLY step")
    trajectory: Literal["circle", "gauss"] = "circle"
    radius: float = Field(1.0, ge=0, description="circle radius")
    period_s: float = Field(300.0, gt=0, description="circle: one revolution per period")
    sigma: float = Field(1.0, ge=0, description="gauss: stationary std of each component")
    correlation_time_s: float = Field(30.0, gt=0, description="gauss: correlation time of each component")
    control_limit: float = Field(10.0, gt=0, description="actuator limit |u_k| <= control_limit")
    seed: int = Field(0, ge=0, description="seed of the random trajectory")

    @model_validator(mode="after")
    def _spot_is_sampled(self) -> TrackingConfig:
        pitch = 2 * self.half_width / self.grid
        if self.beta1 < 2 * pitch:
            raise ValueError(f"beta1 = {self.beta1} is under two pixels ({pitch:.4g} each): the spot is not sampled")
        return self


class TrackingRig(EmulatedRig):
    """Emulated tracking system of section 3.1: K = 2, a 2-D Gaussian spot on a grid, metric (M)."""

    scenario = "tracking"

    config_model = TrackingConfig

    def __init__(self, config: TrackingConfig | None = None) -> None:
        self.config = config or TrackingConfig()
        super().__init__(self.config.time_step_s)
        self.rig_name = self.config.rig_name
        c = self.config
        self.pixel_pitch = 2 * c.half_width / c.grid
        # Pixel centres: x_i = -half_width + (i + 1/2) pitch, the same along y (rows).
        self.axis = -c.half_width + (np.arange(c.grid) + 0.5) * self.pixel_pitch
        self._reach = c.beta1 * math.sqrt(-math.log(spot.UNDERFLOW))
        # -(beta1^2), the sign in the divisor: IEEE division is sign-symmetric, so the same bits as negating
        self._neg_beta1_sq = -(c.beta1**2)
        self._metric_window = np.exp(-self.axis**2 / c.beta2**2)
        self._metric_norm = (1 / np.pi) * (1 / c.beta1**2 + 1 / c.beta2**2) * self.pixel_pitch**2
        self.trajectory: Trajectory = (
            CircularTrajectory(c.radius, c.period_s)
            if c.trajectory == "circle"
            else GaussianTrajectory(c.sigma, c.correlation_time_s, c.time_step_s / 2, c.seed)
        )
        self._description = RigDescription(
            rig=self.rig_name,
            scenario=self.scenario,
            channels=(
                ChannelSpec("u1", "1", -c.control_limit, c.control_limit, 0.0),
                ChannelSpec("u2", "1", -c.control_limit, c.control_limit, 0.0),
            ),
            image=ImageSpec(c.grid, c.grid, self.pixel_pitch, float(self.axis[0]), float(self.axis[0])),
            time_step_s=c.time_step_s,
            timing_mode=TimingMode.LOCKSTEP,
            metric="tracking_metric_M",
            config_json=json.dumps(c.model_dump()),
            seed=c.seed,
        )

    def describe(self) -> RigDescription:
        return self._description

    def _on_configure(self) -> None:
        spot.warm_up()  # the kernel is loaded (or compiled) now, not at the first frame

    def spot_profiles(self, control: np.ndarray, t: float) -> np.ndarray:
        """The separable factors of the spot of equation (I): row 0 along x, row 1 along y, (2, grid) float64.

        Values below sqrt(FLT_MIN) ~ 1.1e-19 are set to zero (:data:`plant.spot.UNDERFLOW`).
        """
        x_t, y_t = self.trajectory.position(t)
        out = np.empty((2, self.config.grid))
        spot.spot_profiles(self.axis, x_t, y_t, float(control[0]), float(control[1]), self._neg_beta1_sq, out)
        return out

    def measure(self, control: np.ndarray, t: float) -> tuple[float, np.ndarray]:
        """Spot image (I) and metric (M) by grid quadrature; both separable, so O(N) + one outer product.

        The profiles and every pixel come from one compiled call (:func:`plant.spot.draw_spot`); only the
        rows and columns the spot reaches are multiplied, the rest of the frame is zero.
        """
        c = self.config
        x_t, y_t = self.trajectory.position(t)
        g = np.empty((2, c.grid))
        image = np.empty((c.grid, c.grid), dtype=np.float32)
        spot.draw_spot(self.axis, x_t, y_t, float(control[0]), float(control[1]), self._neg_beta1_sq,
                       self._reach, c.half_width, self.pixel_pitch, g, image)
        metric = float(self._metric_norm * (g[0] @ self._metric_window) * (g[1] @ self._metric_window))
        return metric, image

    def analytic_metric(self, control: np.ndarray, t: float) -> float:
        """Closed form of (M) on the infinite plane, for validation."""
        x_t, y_t = self.trajectory.position(t)
        c = self.config
        d2 = (x_t - control[0]) ** 2 + (y_t - control[1]) ** 2
        return float(np.exp(-d2 / (c.beta1**2 + c.beta2**2)))
