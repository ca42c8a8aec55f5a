"""Spot trajectories rho(t) of the tracking system (paper section 3.1)."""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np


class Trajectory(Protocol):
    def position(self, t: float) -> tuple[float, float]:
        """Spot position (x(t), y(t)) at simulated time t >= 0."""
        ...


class CircularTrajectory:
    """rho(t) = r (sin wt, cos wt): one revolution per ``period_s`` (the paper: about 5 minutes)."""

    def __init__(self, radius: float = 1.0, period_s: float = 300.0) -> None:
        self.radius = radius
        self.omega = 2 * math.pi / period_s

    def position(self, t: float) -> tuple[float, float]:
        return self.radius * math.sin(self.omega * t), self.radius * math.cos(self.omega * t)


class GaussianTrajectory:
    """A Gaussian random two-component process with uncorrelated components (section 3.1).

    Each component is a stationary Ornstein-Uhlenbeck process (std ``sigma``,
    correlation time ``tau``), sampled exactly on a grid of spacing ``dt_sample``
    (half the rig's time step, so the SPGD half steps fall on samples) and
    extended lazily. ``position(t)`` is a pure function of t for a given seed,
    whatever order the times are asked in.
    """

    def __init__(self, sigma: float, tau: float, dt_sample: float, seed: int, block: int = 4096) -> None:
        self.sigma = sigma
        self.dt = dt_sample
        self._decay = math.exp(-dt_sample / tau)
        self._kick = sigma * math.sqrt(1 - self._decay**2)
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7A1]))
        self._block = block
        self._samples = self._rng.standard_normal((1, 2)) * sigma

    def _extend(self, upto: int) -> None:
        while self._samples.shape[0] <= upto:
            noise = self._rng.standard_normal((self._block, 2)) * self._kick
            out = np.empty((self._block, 2))
            prev = self._samples[-1]
            for i in range(self._block):
                prev = self._decay * prev + noise[i]
                out[i] = prev
            self._samples = np.concatenate([self._samples, out])

    def position(self, t: float) -> tuple[float, float]:
        index = int(round(t / self.dt))
        self._extend(index)
        x, y = self._samples[index]
        return float(x), float(y)
