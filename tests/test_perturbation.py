"""controller.perturbation.PerturbationSchedule against the closed forms of section 2.1: sigma(J) and
gamma(J) by their formulas, and the draws' moments against the uniform and Bernoulli distributions' own
(mean 0, variance sigma^2 s^2 / 3 or sigma^2 s^2, channels uncorrelated; modal draws with covariance
sigma^2 B^T B / 3)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.perturbation import PerturbationSchedule

N = 40_000


def schedule(distribution: str, dimension: int = 4, **kw) -> PerturbationSchedule:
    return PerturbationSchedule(a_sigma=0.4, b_sigma=0.05, mu=2.0, a_gamma=3.0, b_gamma=0.5,
                                distribution=distribution, dimension=dimension, rng=np.random.default_rng(11), **kw)


def draws(p: PerturbationSchedule, sigma: float) -> np.ndarray:
    return np.array([p.draw(sigma).copy() for _ in range(N)])


def test_amplitude_and_gain_are_the_formulas_of_section_2_1() -> None:
    p = schedule("uniform")
    for j in (0.0, 0.3, 0.9, 1.0):
        assert p.amplitude(j) == pytest.approx(0.4 * (1 - j) ** 2 + 0.05, rel=1e-15)
        assert p.gain(j) == pytest.approx(3.0 * (1 - j) + 0.5, rel=1e-15)
    # Quadrature may give J a hair above 1: 1 - J is clipped at 0, not raised to a power as a negative number.
    assert p.amplitude(1 + 1e-12) == 0.05 and p.gain(1 + 1e-12) == 0.5
    p.draw_at(0.3)
    assert p.sigma == pytest.approx(0.4 * 0.7**2 + 0.05)


@pytest.mark.parametrize("distribution, variance", [("uniform", 1 / 3), ("bernoulli", 1.0)])
def test_draws_have_their_distributions_moments(distribution: str, variance: float) -> None:
    scale = np.array([1.0, 0.5, 2.0, 0.1])
    sigma = 0.2
    du = draws(schedule(distribution, scale=scale), sigma)
    bound = sigma * scale
    assert np.all(np.abs(du) <= bound * (1 + 1e-12))
    if distribution == "bernoulli":
        np.testing.assert_allclose(np.abs(du), np.broadcast_to(bound, du.shape), rtol=1e-12)
    # Standard errors over N draws: the mean's sigma s sqrt(var / N), the variance's about 2 %.
    np.testing.assert_allclose(du.mean(axis=0) / bound, 0.0, atol=5 * np.sqrt(variance / N))
    np.testing.assert_allclose(du.var(axis=0) / bound**2, variance, rtol=0.03)
    correlation = np.corrcoef(du.T) - np.eye(4)
    assert np.abs(correlation).max() < 5 / np.sqrt(N), "channels must be drawn independently"


def test_modal_draws_have_the_covariance_of_their_basis() -> None:
    basis = np.array([[1.0, 1.0, 0.0, 0.0, 1.0], [0.0, 1.0, -1.0, 2.0, 0.0]])  # 2 modes over 5 channels
    sigma = 0.3
    du = draws(schedule("uniform", dimension=5, basis=basis), sigma)
    want = sigma**2 / 3 * basis.T @ basis
    np.testing.assert_allclose(np.cov(du.T), want, atol=0.04 * np.abs(want).max())
    # Every draw lies in the span of the modes.
    residual = du - du @ np.linalg.pinv(basis) @ basis
    assert np.abs(residual).max() < 1e-12
