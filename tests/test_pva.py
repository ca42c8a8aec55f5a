"""The smooth-Strehl integral of eq. (J) against its closed form for Gaussian spots (plant/pva.py).

For I = exp(-a |r - r0|^2) and the weight exp(-b |r|^2) (a = 2 / w^2, b = 1 / beta^2), the integral over
the square PVA of side D factorizes into 1-D Gaussian integrals:

    centred:   (pi / (a + b)) erf(sqrt(a + b) D / 2)^2
    off-axis:  the centred value times exp(-a b x0^2 / (a + b)) (no truncation when the spot is well inside)

These are independent of the code's weight array, so a wrong exponent, beta or pixel area fails here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.beam import make_beam_rig
from plant.pva import PhotovoltaicArray

GRID, EXTENT = 256, 0.8  # the fast preset's target plane: 3.125 mm pixels, a 64 x 64 PVA


def _pva(beta: float | None = None) -> PhotovoltaicArray:
    return PhotovoltaicArray(GRID, EXTENT / GRID, beta=beta)


def _gaussian(pva: PhotovoltaicArray, w: float, x0: float = 0.0, y0: float = 0.0) -> np.ndarray:
    x = (np.arange(pva.native_pixels) - (pva.native_pixels - 1) / 2.0) * pva.delta
    return np.exp(-2.0 * ((x[None, :] - x0) ** 2 + (x[:, None] - y0) ** 2) / w**2)


def _centred(a: float, b: float, side: float) -> float:
    c = a + b
    return math.pi / c * math.erf(math.sqrt(c) * side / 2) ** 2


def test_default_beta_is_a_quarter_of_the_airy_diameter():
    assert _pva().beta == pytest.approx(0.010, rel=1e-12)  # d_a / 4 = 40 mm / 4 (section 3.2)
    rig = make_beam_rig("fast", grid_size=128, grid_extent_m=0.64, turbulence=False)
    assert rig.pva.beta == pytest.approx(0.010, rel=1e-12) and rig.pva.side == pytest.approx(0.2)


@pytest.mark.parametrize("w", [0.01, 0.02, 0.05])
def test_centred_gaussian_matches_closed_form(w):
    pva = _pva()
    got = float(pva.metric_integral(_gaussian(pva, w)))
    assert got == pytest.approx(_centred(2 / w**2, 1 / pva.beta**2, pva.side), rel=1e-6)


def test_pva_truncation_is_in_the_closed_form():
    """A spot wider than the PVA (w = 0.2 m, beta = 0.1 m): the erf factor is 0.91 and must be there."""
    pva = _pva(beta=0.1)
    a, b = 2 / 0.2**2, 1 / 0.1**2
    expected = _centred(a, b, pva.side)
    assert math.erf(math.sqrt(a + b) * pva.side / 2) ** 2 < 0.9  # the truncation is a visible effect
    # The midpoint sum of a function cut at the edges converges as pixel^2: 1e-4 here.
    assert float(pva.metric_integral(_gaussian(pva, 0.2))) == pytest.approx(expected, rel=1e-4)


@pytest.mark.parametrize("x0,y0", [(0.015, 0.0), (0.0, -0.01), (0.02, 0.012)])
def test_off_axis_gaussian_scales_by_the_closed_form(x0, y0):
    pva, w = _pva(), 0.02
    a, b = 2 / w**2, 1 / pva.beta**2
    ratio = float(pva.metric_integral(_gaussian(pva, w, x0, y0))) / float(pva.metric_integral(_gaussian(pva, w)))
    assert ratio == pytest.approx(math.exp(-a * b * (x0**2 + y0**2) / (a + b)), rel=1e-6)
