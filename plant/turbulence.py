"""Atmospheric turbulence: thin phase screens, their statistics, and the path's r0.

The paper (section 3.2) models the 5 km path by 5-10 equidistant thin phase
screens moved by a transverse wind, either periodic or "infinitely long in one
direction". This module makes those screens:

- :func:`phase_screen`: the FFT method with the von Karman / modified von Karman
  phase PSD and Lane et al. (1992) subharmonics (Schmidt 2010, ch. 9).
- :func:`expected_structure_function`: the exact expected structure function of
  that discrete generator, and :func:`structure_function_theory`: the continuous
  von Karman result (the generator's bias is the ratio of the two).
- :class:`InfiniteScreen`: the aperiodic "add row" screen of Assemat, Wilson &
  Gendron, Opt. Express 14:988 (2006).
- :class:`FrozenFlowScreen` and :class:`ExtrudedScreen`: a periodic or an
  infinite screen moved by a wind, sampled on the propagation grid at time t.
- Path helpers: per-screen r0, plane/spherical r0, Rytov variances
  (Andrews & Phillips, "Laser Beam Propagation through Random Media").

Units: lengths in metres, spatial frequency f in cycles/m, phase in radians.
Arrays are indexed [y, x]; grid coordinates are cell-centred,
x_j = (j - (n - 1)/2) * delta.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.fft
import scipy.linalg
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


# --- screen generators ----------------------------------------------------------------------


def phase_screen(
    n: int | tuple[int, int],
    delta: float,
    r0: float,
    L0: float = math.inf,
    l0: float = 0.0,
    subharmonics: int = 3,
    rng: np.random.Generator | int | None = None,
    aliases: int = 0,
) -> np.ndarray:
    """A random phase screen (radians, float64, shape n x n or (ny, nx)) by the FFT method.

    Fourier coefficients c_k = (a + i b) sqrt(Phi(f_k) df_x df_y) with a, b standard
    normal; the screen is Re(sum_k c_k exp(2 pi i f_k . x)) (Schmidt 2010, listing 9.2),
    periodic over the grid. ``subharmonics`` levels p = 1.. of Lane et al. (1992) add the
    missing low-order power (3x3 frequencies of spacing 1/(3^p G), centre excluded) and
    their mean is removed (Schmidt listing 9.3); the result is then no longer periodic.

    ``aliases`` > 0 folds the PSD beyond the Nyquist band back in, Phi(f) -> sum_m Phi(f + m / delta)
    over |m_x|, |m_y| <= aliases: the screen then has the statistics of *point samples* of the
    continuous process (D(1 px) about 10% higher than the band-limited default), which is
    what the covariance-based :class:`InfiniteScreen` extrudes.
    """
    ny, nx = _shape(n)
    gen = _rng(rng)
    fx = np.fft.fftfreq(nx, delta)
    fy = np.fft.fftfreq(ny, delta)
    psd = np.zeros((ny, nx))
    for ay in range(-aliases, aliases + 1):
        for ax in range(-aliases, aliases + 1):
            psd += von_karman_psd(np.hypot(fx[None, :] + ax / delta, fy[:, None] + ay / delta), r0, L0, l0)
    psd[0, 0] = 0.0
    amp = np.sqrt(psd / (nx * delta * ny * delta))
    coeff = gen.standard_normal((ny, nx)) + 1j * gen.standard_normal((ny, nx))
    coeff *= amp
    screen = scipy.fft.ifft2(coeff, norm="forward", workers=-1, overwrite_x=True).real
    if subharmonics > 0:
        x = grid_coordinates(nx, delta)
        y = grid_coordinates(ny, delta)
        low = np.zeros((ny, nx))
        for fys, fxs, area in _subharmonic_frequencies(ny, nx, delta, subharmonics):
            sy, sx = np.meshgrid(fys, fxs, indexing="ij")
            psd_s = von_karman_psd(np.hypot(sx, sy), r0, L0, l0)
            psd_s[1, 1] = 0.0
            c = (gen.standard_normal((3, 3)) + 1j * gen.standard_normal((3, 3))) * np.sqrt(psd_s * area)
            ey = np.exp(2j * math.pi * np.outer(y, fys))
            ex = np.exp(2j * math.pi * np.outer(fxs, x))
            low += (ey @ c @ ex).real
        screen += low - low.mean()
    return screen


# --- infinite ("add row") screens -----------------------------------------------------------


@dataclass(frozen=True)
class _AddRowOperator:
    """A and B of X = A Z + B b for unit r0 (A is independent of r0, B scales as r0^-5/6)."""

    A: np.ndarray
    B: np.ndarray
    stencil_rows: np.ndarray  # rows back from the new one (1 = the last row), per stencil point
    stencil_cols: np.ndarray


_OPERATOR_CACHE: dict[tuple, _AddRowOperator] = {}


def _add_row_operator(
    n: int, delta: float, L0: float, stencil_rows: int, far_rows: tuple[int, ...], far_stride: int
) -> _AddRowOperator:
    key = (n, float(delta), float(L0), stencil_rows, tuple(far_rows), far_stride)
    op = _OPERATOR_CACHE.get(key)
    if op is not None:
        return op
    cols = np.arange(n)
    z_rows, z_cols = [], []
    for back in range(1, stencil_rows + 1):
        z_rows.append(np.full(n, back))
        z_cols.append(cols)
    far_cols = np.unique(np.concatenate([np.arange(0, n, far_stride), [n - 1]]))
    for back in far_rows:
        if back <= stencil_rows:
            continue
        z_rows.append(np.full(far_cols.size, back))
        z_cols.append(far_cols)
    zr = np.concatenate(z_rows)
    zc = np.concatenate(z_cols)
    max_back = int(zr.max())
    # The covariance depends only on the (row, column) offset: tabulate it once.
    dr = np.arange(max_back + 1)
    dc = np.arange(n)
    table = von_karman_covariance(delta * np.hypot(dr[:, None], dc[None, :]), 1.0, L0)
    czz = table[np.abs(zr[:, None] - zr[None, :]), np.abs(zc[:, None] - zc[None, :])]
    cxz = table[zr[None, :], np.abs(cols[:, None] - zc[None, :])]
    cxx = table[0, np.abs(cols[:, None] - cols[None, :])]
    # Cov_ZZ is nearly singular (phase differences are tiny next to the variance for large
    # L0/delta): a relative jitter far below the smallest structure-function value keeps
    # Cholesky stable without changing the statistics; fall back to a pseudo-inverse.
    jitter = 1e-12 * table[0, 0]
    try:
        factor = scipy.linalg.cho_factor(czz + jitter * np.eye(czz.shape[0]), lower=True)
        A = scipy.linalg.cho_solve(factor, cxz.T).T
    except np.linalg.LinAlgError:
        A = cxz @ scipy.linalg.pinvh(czz)
    bbt = cxx - A @ cxz.T
    bbt = 0.5 * (bbt + bbt.T)
    w, v = np.linalg.eigh(bbt)
    B = v * np.sqrt(np.clip(w, 0.0, None))[None, :]
    op = _AddRowOperator(A=A, B=B, stencil_rows=zr, stencil_cols=zc)
    _OPERATOR_CACHE[key] = op
    return op


class InfiniteScreen:
    """An aperiodic phase screen extruded row by row (Assemat, Wilson & Gendron 2006).

    Each new row is X = A Z + B b: Z are stencil values of earlier rows (the last
    ``stencil_rows`` rows in full, plus every ``far_stride``-th column of the rows
    ``far_rows`` back, which carry the low-order content), b is white noise,
    A = Cov_XZ Cov_ZZ^-1 and B B^T = Cov_XX - A Cov_ZX from the von Karman phase
    covariance, in float64. The start is an FFT screen with subharmonics, so the
    low orders are right from the first row (an FFT-only start is not stationary), and
    with the PSD folded over the Nyquist band (``initial_aliases``) so that its small
    scales are those of point samples, like the extruded rows.

    ``phase`` is the current n x n window; row n-1 is the newest, and ``add_row``
    drops row 0. The operator is shared between screens of the same grid and L0.
    """

    def __init__(
        self,
        n: int,
        delta: float,
        r0: float,
        L0: float,
        rng: np.random.Generator | int | None = None,
        stencil_rows: int = 2,
        far_rows: tuple[int, ...] | None = None,
        far_stride: int | None = None,
        subharmonics: int = 3,
        initial_aliases: int = 4,
    ) -> None:
        if not math.isfinite(L0):
            raise ValueError("an infinite screen needs a finite outer scale L0 (its covariance diverges otherwise)")
        if far_rows is None:
            far_rows = tuple(b for b in (4, 8, 16, 32, 64, 128, 256, 512) if b < n)
        if far_stride is None:
            far_stride = max(4, n // 64)
        if any(b >= n for b in far_rows) or stencil_rows >= n:
            raise ValueError(f"stencil reaches {max((*far_rows, stencil_rows))} rows back, the screen has only {n}")
        self.n = int(n)
        self.delta = float(delta)
        self.r0 = float(r0)
        self.L0 = float(L0)
        self._rng = _rng(rng)
        self._op = _add_row_operator(self.n, self.delta, self.L0, stencil_rows, tuple(far_rows), far_stride)
        self._scale = self.r0 ** (-5.0 / 6.0)
        self._hist = np.empty((2 * self.n, self.n))
        # Point-sampled statistics (aliased PSD) match the covariance the rows are extruded with;
        # a band-limited start leaves a seam (its D(1 px) is ~10% low).
        self._hist[: self.n] = phase_screen(
            self.n, self.delta, self.r0, self.L0, 0.0, subharmonics, self._rng, aliases=initial_aliases
        )
        self._head = self.n
        self.rows_added = 0

    @property
    def phase(self) -> np.ndarray:
        """The current n x n window (a view; row n - 1 is the newest)."""
        return self._hist[self._head - self.n : self._head]

    def new_row(self) -> np.ndarray:
        """The next row, computed from the stencil, without changing the window."""
        op = self._op
        z = self.phase[self.n - op.stencil_rows, op.stencil_cols]
        b = self._rng.standard_normal(self.n)
        return op.A @ z + self._scale * (op.B @ b)

    def add_row(self) -> np.ndarray:
        """Extrude one row: the window moves by one row, and the new row is returned."""
        row = self.new_row()
        if self._head == self._hist.shape[0]:
            # History ring of 2n rows: one n-row copy per n rows keeps add_row O(n) amortized.
            self._hist[: self.n] = self._hist[self._head - self.n : self._head]
            self._head = self.n
        self._hist[self._head] = row
        self._head += 1
        self.rows_added += 1
        return row

    def advance(self, rows: int) -> np.ndarray:
        """Extrude ``rows`` rows; returns them (rows x n) in extrusion order."""
        out = np.empty((int(rows), self.n))
        for i in range(int(rows)):
            out[i] = self.add_row()
        return out


# --- wind motion ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Wind:
    """A constant transverse wind: speed in m/s, direction in degrees from +x towards +y.

    Frozen flow (Taylor): phi(x, t) = phi_screen(x - v t). The offset v t / delta is
    split into an integer part, applied by moving the window over the stored screen
    (exact), and a fraction in [0, 1) pixel, which the propagator applies as an exact
    Fourier shift of the field relative to the screen (plant/propagation.py). Bilinear
    interpolation of the screen would low-pass it (~20% of D(1 px) lost).
    """

    speed: float
    direction_deg: float = 0.0

    @property
    def velocity(self) -> tuple[float, float]:
        """(v_y, v_x) in m/s."""
        a = math.radians(self.direction_deg)
        vy, vx = self.speed * math.sin(a), self.speed * math.cos(a)
        # Exact zeros for axis-aligned winds (sin(pi) is 1.2e-16, not 0).
        return (0.0 if abs(vy) < 1e-12 * self.speed else vy), (0.0 if abs(vx) < 1e-12 * self.speed else vx)

    def offset_px(self, t: float, delta: float) -> tuple[float, float]:
        """Displacement (y, x) of the screen at time t, in pixels."""
        vy, vx = self.velocity
        return vy * t / delta, vx * t / delta


def split_offset(s: float) -> tuple[int, float]:
    """Integer part (floor) and fraction in [0, 1) of a pixel offset."""
    m = math.floor(s)
    return int(m), float(s - m)


class MovingScreen:
    """A screen moved by a wind: ``window(t)`` gives exp(i phi) on the grid and the sub-pixel shift."""

    n: int
    wind: Wind

    def window(self, t: float) -> tuple[Any, tuple[float, float]]:
        """(exp(i phi) over the n x n grid for the integer offset at t, fractional (y, x) offset in px)."""
        raise NotImplementedError


class FrozenFlowScreen(MovingScreen):
    """A periodic FFT screen of shape (My, Mx) >= the grid, moved by a wind and sampled at t.

    The complex factor exp(i phi) is stored once (complex64, wrapped by n cells along
    moving axes so every window is a contiguous slice); sampling costs nothing.
    The FFT part repeats after M cells; choose M >= n + |v| T / delta to avoid
    repeats within a run of length T (:func:`periodic_screen_shape`). Subharmonics
    are not periodic: a wrap, if the run outlasts T, shows a low-order seam.
    """

    def __init__(
        self,
        shape: tuple[int, int],
        n: int,
        delta: float,
        r0: float,
        wind: Wind,
        L0: float = math.inf,
        l0: float = 0.0,
        subharmonics: int = 3,
        rng: np.random.Generator | int | None = None,
        asarray: Callable[[np.ndarray], Any] = np.asarray,
    ) -> None:
        my, mx = shape
        if my < n or mx < n:
            raise ValueError(f"screen {shape} is smaller than the grid {n}")
        self.n, self.delta, self.wind, self.shape = n, float(delta), wind, (my, mx)
        phase = phase_screen((my, mx), delta, r0, L0, l0, subharmonics, rng)
        vy, vx = wind.velocity
        pad_y = n if (vy != 0.0 or my > n) else 0
        pad_x = n if (vx != 0.0 or mx > n) else 0
        phase = np.pad(phase, ((0, pad_y), (0, pad_x)), mode="wrap")
        self.phase_rms = float(phase.std())
        self._factor = asarray(np.exp(1j * phase).astype(np.complex64))

    def window(self, t: float):
        sy, sx = self.wind.offset_px(t, self.delta)
        my, fy = split_offset(sy)
        mx, fx = split_offset(sx)
        # Lab pixel p sees screen cell p - m (mod M).
        y0 = (-my) % self.shape[0]
        x0 = (-mx) % self.shape[1]
        n = self.n
        return self._factor[y0 : y0 + n, x0 : x0 + n], (fy, fx)


def periodic_screen_shape(n: int, delta: float, wind: Wind, duration_s: float, good_size=None) -> tuple[int, int]:
    """Screen shape (My, Mx) that does not repeat within ``duration_s``: n + |v| T / delta per axis."""
    vy, vx = wind.velocity
    good = good_size or (lambda m: scipy.fft.next_fast_len(m))

    def axis(v: float) -> int:
        if v == 0.0:
            return n
        return int(good(n + math.ceil(abs(v) * duration_s / delta) + 1))

    return axis(vy), axis(vx)


class ExtrudedScreen(MovingScreen):
    """An :class:`InfiniteScreen` moved by a wind along a grid axis, sampled at time t.

    Rows are extruded deterministically as t grows (the screen is a pure function of
    t): new rows enter from the upwind edge. exp(i phi) of the rows is kept in a
    lab-oriented complex64 buffer, with ``retain`` rows behind the current window so
    that t may step back (a MEASURE probe half a step before an APPLY).
    """

    def __init__(
        self,
        n: int,
        delta: float,
        r0: float,
        wind: Wind,
        L0: float,
        rng: np.random.Generator | int | None = None,
        retain: int = 4,
        asarray: Callable[[np.ndarray], Any] = np.asarray,
        backend_copy: Callable[[Any, np.ndarray], None] | None = None,
        **screen_kw,
    ) -> None:
        vy, vx = wind.velocity
        if vy != 0.0 and vx != 0.0:
            raise ValueError(
                f"infinite screens extrude along one grid axis: wind direction must be a multiple of 90 deg, "
                f"got {wind.direction_deg}"
            )
        self.n, self.delta, self.wind = n, float(delta), wind
        self.axis = 0 if vy != 0.0 else 1
        v = vy if self.axis == 0 else vx
        self._sign = 1 if v >= 0 else -1
        self.screen = InfiniteScreen(n, delta, r0, L0, rng=rng, **screen_kw)
        self.retain = int(retain)
        self._cap = 2 * n + self.retain + 64
        buf = np.ones((self._cap, n), dtype=np.complex64)
        self._asarray = asarray
        self._buf = asarray(buf if self.axis == 0 else np.ascontiguousarray(buf.T))
        self._copy = backend_copy or (lambda dst, src: dst.__setitem__(slice(None), src))
        # Extrusion row e (0..n-1: the initial screen, n..: new rows) sits at buffer slot
        # (e - base) for sign < 0 and cap - 1 - (e - base) for sign > 0.
        self._base = 0
        self._e_hi = 0
        self._write_rows(self._initial_rows())

    def _initial_rows(self) -> np.ndarray:
        # Extrusion order: row n-1 of the InfiniteScreen window is the newest, at the upwind edge.
        return self.screen.phase.copy()

    def _slot(self, e: int) -> int:
        return e - self._base if self._sign < 0 else self._cap - 1 - (e - self._base)

    def _lab(self, s0: int, s1: int):
        return self._buf[s0:s1] if self.axis == 0 else self._buf[:, s0:s1]

    def _write_rows(self, rows: np.ndarray) -> None:
        """Append rows (k x n) in extrusion order."""
        k = rows.shape[0]
        if self._e_hi + k - self._base > self._cap:
            raise RuntimeError("extrusion buffer overflow (internal)")
        factor = np.exp(1j * rows).astype(np.complex64)
        e0 = self._e_hi
        if self._sign < 0:
            s0 = self._slot(e0)
            block = factor
        else:
            s0 = self._slot(e0 + k - 1)
            block = factor[::-1]
        block = block if self.axis == 0 else np.ascontiguousarray(block.T)
        self._copy(self._lab(s0, s0 + k), block)
        self._e_hi += k

    def _compact(self, e_keep: int) -> None:
        """Drop extrusion rows below e_keep, moving the kept ones to the start of the buffer."""
        kept = self._e_hi - e_keep
        if self._sign < 0:
            src = self._lab(self._slot(e_keep), self._slot(e_keep) + kept)
            dst0 = 0
        else:
            s_hi = self._slot(self._e_hi - 1)
            src = self._lab(s_hi, s_hi + kept)
            dst0 = self._cap - kept
        data = self._to_numpy(src).copy()
        self._base = e_keep
        self._copy(self._lab(dst0, dst0 + kept), data)

    def _to_numpy(self, a) -> np.ndarray:
        if isinstance(a, np.ndarray):
            return a
        return a.detach().cpu().numpy()

    def _e_range(self, t: float) -> tuple[int, int, float, float]:
        sy, sx = self.wind.offset_px(t, self.delta)
        my, fy = split_offset(sy)
        mx, fx = split_offset(sx)
        m = my if self.axis == 0 else mx
        # Lab pixel p sees screen cell q = p - m. For sign > 0 cell q is extrusion row
        # e = n - 1 - q (rows enter at low q); for sign < 0, e = q.
        if self._sign > 0:
            e_lo, e_hi = m, m + self.n  # q in [-m, n - m)
        else:
            e_lo, e_hi = -m, -m + self.n
        return e_lo, e_hi, fy, fx

    def window(self, t: float):
        e_lo, e_hi, fy, fx = self._e_range(t)
        if e_lo < self._base:
            raise ValueError(
                f"infinite screen asked for t = {t:.6g} s, before the {self.retain} retained rows "
                f"(time may step back by at most half a step)"
            )
        while self._e_hi < e_hi:
            room = self._cap - (self._e_hi - self._base)
            if room == 0:
                self._compact(max(self._base, min(e_lo, self._e_hi) - self.retain))
                room = self._cap - (self._e_hi - self._base)
            k = min(e_hi - self._e_hi, room)
            self._write_rows(self.screen.advance(k))
        if self._sign > 0:
            s0 = self._slot(e_hi - 1)
        else:
            s0 = self._slot(e_lo)
        return self._lab(s0, s0 + self.n), (fy, fx)


# --- path integrals ---------------------------------------------------------------------


def wavenumber(wavelength: float) -> float:
    """k = 2 pi / lambda, 1/m."""
    return 2.0 * math.pi / wavelength


def r0_plane(cn2: float, wavelength: float, distance: float) -> float:
    """Plane-wave Fried parameter of a uniform path, (0.423 k^2 Cn2 L)^-3/5, metres."""
    return (0.423 * wavenumber(wavelength) ** 2 * cn2 * distance) ** (-3.0 / 5.0)


def r0_spherical(cn2: float, wavelength: float, distance: float) -> float:
    """Spherical-wave Fried parameter of a uniform path: int (z/L)^5/3 dz = 3L/8; 1.80 x plane."""
    return (0.423 * wavenumber(wavelength) ** 2 * cn2 * distance * 3.0 / 8.0) ** (-3.0 / 5.0)


def rytov_variance_plane(cn2: float, wavelength: float, distance: float) -> float:
    """Plane-wave Rytov variance sigma_R^2 = 1.23 Cn2 k^7/6 L^11/6."""
    return 1.23 * cn2 * wavenumber(wavelength) ** (7.0 / 6.0) * distance ** (11.0 / 6.0)


def rytov_variance_spherical(cn2: float, wavelength: float, distance: float) -> float:
    """Spherical-wave Rytov parameter beta_0^2 = 0.50 Cn2 k^7/6 L^11/6."""
    return 0.50 * cn2 * wavenumber(wavelength) ** (7.0 / 6.0) * distance ** (11.0 / 6.0)


def screen_r0(cn2: float, wavelength: float, thickness: np.ndarray | float) -> np.ndarray:
    """r0 of thin screens standing for slabs of the given thickness: (0.423 k^2 Cn2 dz_i)^-3/5.

    With equal slabs, sum_i r0_i^-5/3 = r0_plane^-5/3 of the whole path.
    """
    dz = np.asarray(thickness, dtype=np.float64)
    return (0.423 * wavenumber(wavelength) ** 2 * cn2 * dz) ** (-3.0 / 5.0)


def screen_layout(distance: float, num_screens: int, placement: str = "midpoint") -> tuple[np.ndarray, np.ndarray]:
    """Positions z_i and slab thicknesses dz_i of equidistant screens over [0, L].

    ``midpoint``: each screen at the centre of its slab, z_i = (i + 1/2) L / n (second-order
    accurate in the split-step sense); ``start``: at the slab's start, z_i = i L / n.
    """
    dz = distance / num_screens
    i = np.arange(num_screens)
    if placement == "midpoint":
        z = (i + 0.5) * dz
    elif placement == "start":
        z = i * dz
    else:
        raise ValueError(f"unknown screen placement {placement!r}")
    return z, np.full(num_screens, dz)
