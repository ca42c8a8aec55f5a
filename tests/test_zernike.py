"""Zernike decoupling of the fiber-array channels (paper section 2.6) and SPGD in Zernike space."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.spgd import SPGDConfig, ZernikeSPGD
from controller.zernike import (
    GeometryError,
    ZernikeBasis,
    mode_count,
    noll_to_nm,
    zernike,
    zernike_matrix,
)
from plant.scenarios import make_rig
from protocol.messages import CommandKind
from tests.helpers import SUBAPERTURE_D as D
from tests.helpers import hex_description


def test_noll_ordering() -> None:
    expected = [(0, 0), (1, 1), (1, -1), (2, 0), (2, -2), (2, 2), (3, -1), (3, 1), (3, -3), (3, 3),
                (4, 0), (4, 2), (4, -2), (4, 4), (4, -4)]
    assert [noll_to_nm(j) for j in range(1, 16)] == expected
    assert mode_count(4) == 14 and mode_count(2) == 5 and mode_count(1) == 2


def test_polynomials_are_orthonormal_on_the_disc() -> None:
    # Independent quadrature: midpoint rule in r (with the Jacobian) x uniform angles.
    n_r, n_t = 400, 256
    r = (np.arange(n_r) + 0.5) / n_r
    theta = 2 * np.pi * np.arange(n_t) / n_t
    rr, tt = np.meshgrid(r, theta, indexing="ij")
    weight = (rr / n_r) * (2 * np.pi / n_t) / np.pi  # mean over the unit disc
    modes = np.stack([zernike(j, rr, tt) for j in range(1, 16)])
    gram = np.einsum("iab,jab,ab->ij", modes, modes, weight)
    np.testing.assert_allclose(gram, np.eye(15), atol=2e-4)


def test_tilt_maps_to_the_same_tilt_on_every_subaperture() -> None:
    desc = hex_description()
    basis = ZernikeBasis.from_description(desc, 4)
    radius = desc.geometry.aperture_diameter_m / 2
    x = np.asarray(desc.geometry.subaperture_x_m)
    y = np.asarray(desc.geometry.subaperture_y_m)
    assert basis.matrix.shape == (14, 57) and basis.names[:3] == ("tilt_x", "tilt_y", "defocus")
    # Z_2 = 2 x / R: pistons are its subaperture means, the slope is 2 / R rad/m everywhere.
    u = basis.to_channels(np.eye(14)[0])
    np.testing.assert_allclose(u[:19], 2 * x / radius, atol=1e-12)
    np.testing.assert_allclose(u[19:38], 2 / radius, atol=1e-12)
    np.testing.assert_allclose(u[38:], 0.0, atol=1e-12)
    u = basis.to_channels(np.eye(14)[1])
    np.testing.assert_allclose(u[:19], 2 * y / radius, atol=1e-12)
    np.testing.assert_allclose(u[19:38], 0.0, atol=1e-12)
    np.testing.assert_allclose(u[38:], 2 / radius, atol=1e-12)


def test_defocus_pattern_and_the_papers_literal_tilt_scaling() -> None:
    desc = hex_description()
    radius = desc.geometry.aperture_diameter_m / 2
    x = np.asarray(desc.geometry.subaperture_x_m)
    y = np.asarray(desc.geometry.subaperture_y_m)
    r = zernike_matrix(desc, 4)
    # Z_4 = sqrt(3) (2 rho^2 - 1): mean of x^2 + y^2 over a disc of radius d/2 is |r_k|^2 + d^2/8,
    # and the least-squares slope of a quadratic is its gradient at the centre.
    np.testing.assert_allclose(r[2, :19], math.sqrt(3) * (2 * (x**2 + y**2 + D**2 / 8) / radius**2 - 1), atol=1e-12)
    np.testing.assert_allclose(r[2, 19:38], 4 * math.sqrt(3) * x / radius**2, atol=1e-12)
    np.testing.assert_allclose(r[2, 38:], 4 * math.sqrt(3) * y / radius**2, atol=1e-12)
    literal = zernike_matrix(desc, 4, tilt_scaling="paper")
    np.testing.assert_allclose(literal[:, :19], r[:, :19])
    np.testing.assert_allclose(literal[:, 19:], r[:, 19:] * D**2 / 16, atol=1e-14)


def test_piston_only_rig_and_the_least_squares_fit() -> None:
    basis = ZernikeBasis.from_description(hex_description(1), 2)
    assert basis.matrix.shape == (5, 19)
    full = ZernikeBasis.from_description(hex_description(), 4)
    coefficients = np.linspace(-1, 1, 14)
    np.testing.assert_allclose(full.fit(full.to_channels(coefficients)), coefficients, atol=1e-9)


def test_a_rig_without_geometry_is_refused() -> None:
    tracking = make_rig("tracking").describe()
    with pytest.raises(GeometryError, match="no transmitter geometry"):
        zernike_matrix(tracking, 4)


def test_zernike_spgd_perturbs_coefficients_and_sends_channels() -> None:
    desc = hex_description()
    spgd = ZernikeSPGD(SPGDConfig(a_sigma=0.2, b_sigma=0.1, a_gamma=3.0, b_gamma=1.0, seed=3), zernike_order=4)
    spgd.reset(desc)
    basis = spgd.basis

    class F:
        def __init__(self, metric: float) -> None:
            self.metric = metric

    first = spgd.start()
    assert first.kind is CommandKind.APPLY and np.array_equal(first.control, np.zeros(57))
    probe = spgd.step(F(0.5))
    assert probe.kind is CommandKind.MEASURE
    du = spgd.du.copy()
    assert du.shape == (14,)
    np.testing.assert_allclose(probe.control, basis.to_channels(du), atol=1e-12)
    nxt = spgd.step(F(0.6))
    gamma = 3.0 * 0.5 + 1.0
    np.testing.assert_allclose(nxt.control, basis.to_channels(gamma * 0.1 * du), atol=1e-12)
    assert spgd.description is desc
