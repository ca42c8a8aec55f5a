"""Screens moved by a transverse wind (paper section 3.2): a periodic screen in frozen flow and an infinite
screen extruded as the wind blows, sampled on the propagation grid at time t.

Part of :mod:`plant.turbulence`; units and conventions as stated there.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.fft
import scipy.linalg

from plant.turbulence.screens import InfiniteScreen, phase_screen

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
