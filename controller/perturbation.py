"""The perturbation schedule shared by SPGD and every AI algorithm (paper section 2.1).

- amplitude sigma_t = a_sigma (1 - J_t)^mu + b_sigma (1 - J clipped at 0: quadrature can give
  J = 1 + 1e-16);
- gain gamma_t = a_gamma (1 - J_t) + b_gamma;
- draws du_t, zero-mean and uncorrelated per channel: uniform in [-sigma s_k, sigma s_k] or
  Bernoulli +-sigma s_k (s_k the per-channel scale); or, with a ``basis`` B (M x D), modal
  draws du_t = sigma xi B with xi uniform or Bernoulli on M modes (the AI's
  ``probe_basis = "zernike"``: Zernike-mode probes of a channel-space controller).

``sigma`` is an amplitude (the paper calls it a variance; its schedule treats it as the
perturbation strength). The draw buffer is allocated once; :meth:`PerturbationSchedule.draw`
fills it in place and returns it.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

Distribution = Literal["uniform", "bernoulli"]


def perturbation_rng(seed: int) -> np.random.Generator:
    """The generator of a controller's perturbations for ``seed`` (SPGD's and the AI's draws alike)."""
    return np.random.default_rng(np.random.SeedSequence([seed, 0x5B6D]))


class PerturbationSchedule:
    """sigma(J), gamma(J) and the draws du of section 2.1, on ``dimension`` channels."""

    def __init__(self, *, a_sigma: float, b_sigma: float, mu: float, a_gamma: float, b_gamma: float,
                 distribution: Distribution, dimension: int, rng: np.random.Generator,
                 scale: np.ndarray | None = None, basis: np.ndarray | None = None) -> None:
        if distribution not in ("uniform", "bernoulli"):
            raise ValueError(f"perturbation {distribution!r}: uniform or bernoulli")
        self.a_sigma, self.b_sigma, self.mu = a_sigma, b_sigma, mu
        self.a_gamma, self.b_gamma = a_gamma, b_gamma
        self.distribution = distribution
        self.rng = rng
        self.scale = np.ones(dimension) if scale is None else np.asarray(scale, dtype=np.float64)
        if self.scale.shape != (dimension,):
            raise ValueError(f"scale has {self.scale.size} values for {dimension} channels")
        self.basis = None if basis is None else np.asarray(basis, dtype=np.float64)
        if self.basis is not None and (self.basis.ndim != 2 or self.basis.shape[1] != dimension):
            raise ValueError(f"basis of shape {self.basis.shape} for {dimension} channels: (modes, {dimension})")
        self.du = np.zeros(dimension)
        """The last draw (overwritten by the next)."""
        self.sigma = 0.0
        """The amplitude of the last draw."""
        self._draw = np.zeros(dimension if self.basis is None else self.basis.shape[0])

    def amplitude(self, metric: float) -> float:
        """sigma_t = a_sigma (1 - J_t)^mu + b_sigma."""
        return self.a_sigma * max(1.0 - metric, 0.0) ** self.mu + self.b_sigma

    def gain(self, metric: float) -> float:
        """gamma_t = a_gamma (1 - J_t) + b_gamma."""
        return self.a_gamma * max(1.0 - metric, 0.0) + self.b_gamma

    def draw(self, sigma: float) -> np.ndarray:
        """du_t with amplitude ``sigma`` (times s_k, or over the basis' modes), into :attr:`du`; :attr:`sigma`
        becomes ``sigma``."""
        self.rng.random(out=self._draw)
        if self.distribution == "uniform":
            np.multiply(self._draw, 2.0, out=self._draw)
            np.subtract(self._draw, 1.0, out=self._draw)
        else:
            np.sign(self._draw - 0.5, out=self._draw)
        if self.basis is None:
            np.multiply(self._draw, sigma * self.scale, out=self.du)
        else:
            np.matmul(self._draw, self.basis, out=self.du)
            np.multiply(self.du, sigma, out=self.du)
        self.sigma = sigma
        return self.du

    def draw_at(self, metric: float) -> np.ndarray:
        """du_t drawn at the amplitude the schedule gives for J_t = ``metric``."""
        return self.draw(self.amplitude(metric))
