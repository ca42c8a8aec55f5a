"""The tracking rig's spot (paper section 3.1, equation (I)) drawn in one compiled call, with numpy's bits.

The spot exp(-[(x - x(t) + u1)^2 + (y - y(t) + u2)^2] / beta1^2) is separable: a frame is the outer
product of two profiles, one along x and one along y, each 256 values on the default grid. With numpy
ufuncs a frame was some twenty calls (the profiles, their cut, the spot's window and its outer
product) at 1.5-3 us each on this machine kind, most of the plant's work per lockstep exchange; here
it is one call of a numba kernel that writes the profiles and every pixel of the frame.

The kernel reproduces the numpy code it replaced **bit for bit**: each profile value is
exp(((a - x) + u)^2 / -beta1^2) in float64, in that order of operations, with libm's ``exp`` as numba's
(numpy's float64 ``exp`` is libm's on CPUs without AVX-512; on CPUs with it numpy uses its own SIMD exp,
an ulp apart at some arguments), set to zero below the 1.1e-19 cut (a NaN stays NaN), and each
pixel is the float32 product of the two profiles rounded to float32. tests/test_tracking.py checks
the frame against the formula; the seeded frames were hashed against the numpy code (docs/benchmarks.md).

numba compiles the kernel once per machine (about 1 s, cached in ``__pycache__``); :func:`warm_up`
loads it when a rig is built (about 0.3 s), not at its first frame.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["UNDERFLOW", "draw_spot", "spot_profiles", "support", "warm_up"]

UNDERFLOW = 1.1e-19
"""sqrt(FLT_MIN), rounded up: profile values below it are set to zero. Their products would be float32
denormals, ~10x slower to multiply, and carry no signal (the image is exact to 1e-19 of its peak)."""


@numba.njit(nogil=True, cache=True, boundscheck=False)
def support(centre: float, reach: float, half_width: float, pitch: float, grid: int) -> tuple[int, int]:
    """Pixel range [i0, i1) holding every nonzero value of a profile centred at ``centre``, with a pixel to
    spare on each side; values are nonzero where (x - centre)^2 <= reach^2 = -beta1^2 ln(1.1e-19).
    (0, 0) when the profile misses the grid or ``centre`` is not finite."""
    lo = (centre - reach + half_width) / pitch - 0.5
    hi = (centre + reach + half_width) / pitch - 0.5
    if not (hi >= -1 and lo <= grid):
        return 0, 0
    return max(math.floor(lo) - 1, 0), min(math.ceil(hi) + 2, grid)


@numba.njit(nogil=True, cache=True, boundscheck=False)
def _profile(axis: np.ndarray, centre: float, control: float, neg_beta1_sq: float, out: np.ndarray) -> None:
    for i in range(axis.shape[0]):
        d = (axis[i] - centre) + control
        v = math.exp((d * d) / neg_beta1_sq)
        # ``not v < cut`` keeps a NaN, as numpy's putmask(g, g < cut, 0) does
        out[i] = v if not v < UNDERFLOW else 0.0


@numba.njit(nogil=True, cache=True, boundscheck=False)
def spot_profiles(
    axis: np.ndarray, x_t: float, y_t: float, u1: float, u2: float, neg_beta1_sq: float, out: np.ndarray
) -> None:
    """The spot's separable factors into ``out`` (2, n) float64: row 0 along x (centre x_t - u1), row 1 along
    y (centre y_t - u2), both cut below :data:`UNDERFLOW`. ``neg_beta1_sq`` is -beta1^2."""
    _profile(axis, x_t, u1, neg_beta1_sq, out[0])
    _profile(axis, y_t, u2, neg_beta1_sq, out[1])


@numba.njit(nogil=True, cache=True, boundscheck=False)
def draw_spot(
    axis: np.ndarray,
    x_t: float,
    y_t: float,
    u1: float,
    u2: float,
    neg_beta1_sq: float,
    reach: float,
    half_width: float,
    pitch: float,
    profiles: np.ndarray,
    image: np.ndarray,
) -> None:
    """The profiles (see :func:`spot_profiles`) into ``profiles`` and the frame into ``image`` (n, n) float32,
    every pixel written: float32(gy[r]) * float32(gx[c]) inside the spot's window (rows and columns of
    :func:`support`), zero outside it. ``image`` may hold anything before."""
    n = axis.shape[0]
    spot_profiles(axis, x_t, y_t, u1, u2, neg_beta1_sq, profiles)
    c0, c1 = support(x_t - u1, reach, half_width, pitch, n)
    r0, r1 = support(y_t - u2, reach, half_width, pitch, n)
    if not (c0 < c1 and r0 < r1):
        r0 = r1 = c0 = c1 = 0
    image[:r0, :] = 0.0
    image[r1:, :] = 0.0
    width = c1 - c0
    gx = np.empty(width, np.float32)
    for c in range(width):
        gx[c] = np.float32(profiles[0, c0 + c])
    for r in range(r0, r1):
        row = image[r]
        row[:c0] = 0.0
        row[c1:] = 0.0
        gy = np.float32(profiles[1, r])
        window = row[c0:c1]
        for c in range(width):
            window[c] = gy * gx[c]


def warm_up() -> None:
    """Load (or compile, the first time on a machine) the kernel for float64 axes and float32 frames."""
    axis = np.linspace(-1.0, 1.0, 8)
    draw_spot(axis, 0.0, 0.0, 0.0, 0.0, -0.25, 1.6, 1.0, 0.25, np.empty((2, 8)), np.empty((8, 8), np.float32))
