"""Phase-screen generators: the FFT method with subharmonics (Schmidt 2010, listings 9.2-9.3) and the aperiodic
"add row" screen (Assemat, Wilson & Gendron 2006).

Part of :mod:`plant.turbulence`; units and conventions as stated there.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.fft
import scipy.linalg

from plant.turbulence.spectra import (
    _rng,
    _shape,
    _subharmonic_frequencies,
    grid_coordinates,
    von_karman_covariance,
    von_karman_psd,
)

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
    amp = _amplitude(ny, nx, float(delta), float(r0), float(L0), float(l0), int(aliases))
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


_AMPLITUDE_CACHE_MAX_CELLS = 1 << 21
"""Amplitude arrays up to this many cells (16 MiB of float64) are kept for the next screen of the same grid."""


@functools.lru_cache(maxsize=8)
def _cached_amplitude(ny: int, nx: int, delta: float, r0: float, L0: float, l0: float, aliases: int) -> np.ndarray:
    amp = _amplitude_of(ny, nx, delta, r0, L0, l0, aliases)
    amp.setflags(write=False)
    return amp


def _amplitude(ny: int, nx: int, delta: float, r0: float, L0: float, l0: float, aliases: int) -> np.ndarray:
    """sqrt(Phi(f_k) df_x df_y) on the FFT grid (zero at f = 0), the same array for every screen of these
    parameters: a rig's layers and a sweep's runs share their grid and r0, and with aliases the PSD is
    (2 aliases + 1)^2 evaluations of the spectrum over the grid, more than the screen's own FFT costs."""
    if ny * nx > _AMPLITUDE_CACHE_MAX_CELLS:
        return _amplitude_of(ny, nx, delta, r0, L0, l0, aliases)
    return _cached_amplitude(ny, nx, delta, r0, L0, l0, aliases)


def _amplitude_of(ny: int, nx: int, delta: float, r0: float, L0: float, l0: float, aliases: int) -> np.ndarray:
    fx = np.fft.fftfreq(nx, delta)
    fy = np.fft.fftfreq(ny, delta)
    psd = np.zeros((ny, nx))
    for ay in range(-aliases, aliases + 1):
        for ax in range(-aliases, aliases + 1):
            psd += von_karman_psd(np.hypot(fx[None, :] + ax / delta, fy[:, None] + ay / delta), r0, L0, l0)
    psd[0, 0] = 0.0
    return np.sqrt(psd / (nx * delta * ny * delta))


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
