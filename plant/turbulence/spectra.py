"""Phase spectra and structure functions: the von Karman PSD, covariance and structure function, and the exact
expectation of the discrete FFT generator (Schmidt 2010, ch. 9).

Part of :mod:`plant.turbulence`; units and conventions as stated there.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import gamma, kv

_KOLMOGOROV = 2.0 * (24.0 / 5.0 * gamma(6.0 / 5.0)) ** (5.0 / 6.0)  # 6.88
_PSD_COEFF = 0.023  # 0.023 r0^-5/3 f^-11/3 in cycles/m (0.49 r0^-5/3 kappa^-11/3 in rad/m)


def _rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _shape(n: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(n, int | np.integer):
        return int(n), int(n)
    ny, nx = n
    return int(ny), int(nx)


def grid_coordinates(n: int, delta: float) -> np.ndarray:
    """Cell-centred coordinates of an n-point axis of pitch delta: (j - (n-1)/2) delta."""
    return (np.arange(n) - (n - 1) / 2.0) * delta


# --- spectra and structure functions --------------------------------------------------------


def von_karman_psd(f: np.ndarray, r0: float, L0: float = math.inf, l0: float = 0.0) -> np.ndarray:
    """Modified von Karman phase PSD (Schmidt 2010, eq. 9.52), f in cycles/m, rad^2 m^2.

    Phi(f) = 0.023 r0^-5/3 (f^2 + 1/L0^2)^-11/6 exp(-(f/fm)^2), fm = 5.92 / (2 pi l0).
    L0 = inf and l0 = 0 give the Kolmogorov spectrum (singular at f = 0).
    """
    f = np.asarray(f, dtype=np.float64)
    f0sq = 0.0 if math.isinf(L0) else 1.0 / L0**2
    with np.errstate(divide="ignore"):
        psd = _PSD_COEFF * r0 ** (-5.0 / 3.0) * (f * f + f0sq) ** (-11.0 / 6.0)
    if l0 > 0:
        fm = 5.92 / (2.0 * math.pi * l0)
        psd = psd * np.exp(-((f / fm) ** 2))
    return psd


def von_karman_covariance(r: np.ndarray, r0: float, L0: float) -> np.ndarray:
    """von Karman phase covariance B(r) (Assemat et al. 2006, eq. 5), rad^2; needs finite L0.

    B(r) = (L0/r0)^5/3 Gamma(11/6) / (2^5/6 pi^8/3) [(24/5) Gamma(6/5)]^5/6 (2 pi r/L0)^5/6 K_5/6(2 pi r/L0).
    """
    if not math.isfinite(L0):
        raise ValueError("the von Karman covariance needs a finite outer scale L0")
    r = np.asarray(r, dtype=np.float64)
    c = (L0 / r0) ** (5.0 / 3.0) * gamma(11.0 / 6.0) / (2 ** (5.0 / 6.0) * math.pi ** (8.0 / 3.0))
    c *= (24.0 / 5.0 * gamma(6.0 / 5.0)) ** (5.0 / 6.0)
    x = 2.0 * math.pi * r / L0
    # x^nu K_nu(x) -> 2^(nu-1) Gamma(nu) as x -> 0.
    limit = 2 ** (5.0 / 6.0 - 1.0) * gamma(5.0 / 6.0)
    with np.errstate(invalid="ignore"):
        xk = np.where(x > 0, x ** (5.0 / 6.0) * kv(5.0 / 6.0, np.maximum(x, 1e-300)), limit)
    return c * xk


def structure_function_theory(r: np.ndarray, r0: float, L0: float = math.inf, l0: float = 0.0) -> np.ndarray:
    """Continuous phase structure function D(r) of the (modified) von Karman PSD, rad^2.

    Kolmogorov 6.88 (r/r0)^5/3 for L0 = inf, l0 = 0; the closed von Karman form
    2 [B(0) - B(r)] for finite L0 and l0 = 0; otherwise the Hankel integral
    D(r) = 2 int Phi(f) [1 - J0(2 pi f r)] 2 pi f df, evaluated numerically.
    """
    r = np.asarray(r, dtype=np.float64)
    if l0 == 0.0:
        if math.isinf(L0):
            return _KOLMOGOROV * (r / r0) ** (5.0 / 3.0)
        return 2.0 * (von_karman_covariance(0.0, r0, L0) - von_karman_covariance(r, r0, L0))
    from scipy.integrate import quad
    from scipy.special import j0

    def one(rr: float) -> float:
        def integrand(lf: float) -> float:
            f = math.exp(lf)
            return 2.0 * float(von_karman_psd(f, r0, L0, l0)) * (1.0 - j0(2 * math.pi * f * rr)) * 2 * math.pi * f * f

        fm = 5.92 / (2.0 * math.pi * l0)
        val, _ = quad(integrand, math.log(1e-6 / max(rr, 1e-12)), math.log(20 * fm), limit=400)
        return val

    return np.vectorize(one)(r)


def _subharmonic_frequencies(ny: int, nx: int, delta: float, levels: int):
    """Lane et al. subharmonic grid: per level p, 3x3 points of spacing 1/(3^p G), centre excluded."""
    out = []
    for p in range(1, levels + 1):
        dfx = 1.0 / (3**p * nx * delta)
        dfy = 1.0 / (3**p * ny * delta)
        fx = np.array([-1.0, 0.0, 1.0]) * dfx
        fy = np.array([-1.0, 0.0, 1.0]) * dfy
        out.append((fy, fx, dfy * dfx))
    return out


def expected_structure_function(
    r: np.ndarray,
    n: int | tuple[int, int],
    delta: float,
    r0: float,
    L0: float = math.inf,
    l0: float = 0.0,
    subharmonics: int = 3,
    direction: tuple[float, float] = (0.0, 1.0),
    aliases: int = 0,
) -> np.ndarray:
    """Exact expected structure function of :func:`phase_screen`'s discrete generator, rad^2.

    E[D(r)] = sum_k 2 Phi(f_k) df^2 (1 - cos(2 pi f_k . r)) over the FFT grid (f = 0 excluded)
    plus the same sum over the subharmonic frequencies with their cell areas. Removing
    the screen mean does not change differences, so this is exact. ``r`` are separations
    in metres along the unit ``direction`` (dy, dx); ``aliases`` folds the PSD as
    :func:`phase_screen` does (exact at whole-pixel ``r``, where the folded copies' phases agree).
    """
    ny, nx = _shape(n)
    r = np.atleast_1d(np.asarray(r, dtype=np.float64))
    dy, dx = direction
    fx = np.fft.fftfreq(nx, delta)
    fy = np.fft.fftfreq(ny, delta)
    fyy, fxx = np.meshgrid(fy, fx, indexing="ij")
    psd = np.zeros((ny, nx))
    for ay in range(-aliases, aliases + 1):
        for ax in range(-aliases, aliases + 1):
            psd += von_karman_psd(np.hypot(fxx + ax / delta, fyy + ay / delta), r0, L0, l0)
    psd[0, 0] = 0.0
    w = 2.0 * psd / (nx * delta * ny * delta)
    proj = fxx * dx + fyy * dy
    out = np.array([np.sum(w * (1.0 - np.cos(2 * math.pi * proj * rr))) for rr in r])
    for fys, fxs, area in _subharmonic_frequencies(ny, nx, delta, subharmonics):
        sy, sx = np.meshgrid(fys, fxs, indexing="ij")
        psd_s = von_karman_psd(np.hypot(sx, sy), r0, L0, l0)
        psd_s[1, 1] = 0.0
        proj_s = sx * dx + sy * dy
        out = out + np.array([np.sum(2.0 * psd_s * area * (1.0 - np.cos(2 * math.pi * proj_s * rr))) for rr in r])
    return out
