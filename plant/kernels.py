"""Fused element-wise passes of the split-step propagation on numpy arrays, compiled by numba.

Between its FFTs a propagation step multiplies the field by the absorbing window and a
phase screen, and the spectrum by a transfer function that carries a sub-pixel Fourier
shift (plant/propagation.py, paper section 3.2). With numpy ufuncs those are two passes
over the field (absorber, then screen), and an outer product written to a buffer before
the product with the spectrum; the kernels here do each in one pass, which on the
paper's 1024 x 1024 grid takes a third to a half less time (docs/benchmarks.md).

Each kernel reproduces numpy's two-pass result **bit for bit**, so fusing changes no
seeded figure: every complex64 product is computed as numpy's loops compute it,
x * y = (fma(xr, yr, -(xi yi)), fma(xr, yi, xi yr)) with one rounding per fused
multiply-add, and a real factor w multiplies as the complex w + 0i, as numpy's type
promotion casts it (the zero's products decide the sign of zeros). tests/test_kernels.py
checks them against numpy's own products, zeros, signed zeros and infinities included.
torch computes complex products with a rounding after every product and sum, so the
torch backend keeps its own ops (plant/fft.py).

Each kernel asks the CPU for the rows it will read a few rows ahead (software prefetch):
a propagation's working set (field, spectrum, screens, transfer functions: ~5 MB on the
fast grid, ~70 MB on the paper grid) does not stay in this machine kind's caches between
passes (measured: a pass over arrays last touched before 8 MB of other data runs at
memory speed), and rows of a moving screen's window are short streams the hardware
prefetcher is slow to pick up. Prefetching changes no value, only when lines arrive.

The kernels take float32 views of the complex64 arrays (real and imaginary parts
interleaved): fields C-contiguous as (B, N, 2N), screens (N, 2N) with contiguous rows
(a window of a larger moving screen). They release the GIL, so a backend may run row
blocks on several threads. numba compiles them once per machine (about 2 s, cached in
``__pycache__``); :func:`warm_up` loads them at the backend's construction (about 0.3 s),
not at the first turbulent frame.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

__all__ = ["absorb_screen", "fits", "multiply_outer", "warm_up"]

AHEAD_ROWS = 2
"""How many rows ahead of the one it computes a kernel prefetches (fast and paper grids alike: 4 and
16 rows measured no better than 2 on the fast grid)."""


@intrinsic
def _fma(typingctx, a, b, c):
    """a * b + c with one rounding (LLVM's llvm.fma, the CPU's vfmadd)."""
    sig = a(a, a, a)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


@intrinsic
def _prefetch(typingctx, address):
    """Ask the CPU to fetch the cache line at ``address`` (an integer) for reading, into every cache level
    (LLVM's llvm.prefetch, x86's prefetcht0); a hint only: it never faults and changes no value."""
    sig = types.void(types.intp)

    def codegen(context, builder, signature, args):
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        fn = builder.module.declare_intrinsic("llvm.prefetch", [i8p], fnty)
        # read (0), keep in all levels (locality 3), data cache (1)
        builder.call(fn, [builder.inttoptr(args[0], i8p), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()

    return sig, codegen


@numba.njit(nogil=True, cache=True, boundscheck=False)
def _prefetch_row(a, i):
    """Prefetch row ``i`` of the 2-D array ``a`` (contiguous rows), line by line."""
    base = a.ctypes.data + i * a.strides[0]
    for offset in range(0, a.shape[1] * a.itemsize, 64):
        _prefetch(base + offset)


@numba.njit(nogil=True, cache=True, boundscheck=False)
def _cmul(xr, xi, yr, yi):
    return _fma(xr, yr, -(xi * yi)), _fma(xr, yi, xi * yr)


@numba.njit(nogil=True, cache=True, boundscheck=False)
def _absorb_screen(u, w, s, r0, r1):
    zero = np.float32(0.0)
    n = w.shape[1]
    for b in range(u.shape[0]):
        ub = u[b]
        for i in range(r0, r1):
            if i + AHEAD_ROWS < r1:
                _prefetch_row(ub, i + AHEAD_ROWS)
                _prefetch_row(w, i + AHEAD_ROWS)
                _prefetch_row(s, i + AHEAD_ROWS)
            for j in range(n):
                xr, xi = _cmul(ub[i, 2 * j], ub[i, 2 * j + 1], w[i, j], zero)
                ub[i, 2 * j], ub[i, 2 * j + 1] = _cmul(xr, xi, s[i, 2 * j], s[i, 2 * j + 1])


@numba.njit(nogil=True, cache=True, boundscheck=False)
def _multiply_outer(u, col, row, r0, r1):
    n = row.shape[0] // 2
    for b in range(u.shape[0]):
        ub = u[b]
        for i in range(r0, r1):
            if i + AHEAD_ROWS < r1:
                _prefetch_row(ub, i + AHEAD_ROWS)
            cr, ci = col[2 * i], col[2 * i + 1]
            for j in range(n):
                kr, ki = _cmul(cr, ci, row[2 * j], row[2 * j + 1])
                ub[i, 2 * j], ub[i, 2 * j + 1] = _cmul(ub[i, 2 * j], ub[i, 2 * j + 1], kr, ki)


def _fields(a: np.ndarray) -> np.ndarray:
    """A C-contiguous complex64 (N, N) or (B, N, N) array as its (B, N, 2N) float32 view (no copy)."""
    if a.dtype != np.complex64 or a.ndim not in (2, 3) or not a.flags.c_contiguous:
        raise TypeError(f"expected a C-contiguous complex64 (N, N) or (B, N, N) array, got {a.dtype} {a.shape}")
    return a.reshape((-1,) + a.shape[-2:]).view(np.float32)


def _plane(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """A complex64 array of ``shape`` whose rows are contiguous as its float32 view (no copy)."""
    if a.dtype != np.complex64 or a.shape != shape or a.strides[-1] != a.itemsize:
        raise TypeError(f"expected a complex64 {shape} array with contiguous rows, got {a.dtype} {a.shape}")
    return a.view(np.float32)


def _rows(u: np.ndarray, rows: tuple[int, int] | None) -> tuple[int, int]:
    r0, r1 = rows if rows is not None else (0, u.shape[-2])
    if not 0 <= r0 <= r1 <= u.shape[-2]:
        raise ValueError(f"rows {rows} outside 0..{u.shape[-2]}")
    return r0, r1


def _absorb_arrays(u: np.ndarray, window: np.ndarray, screen: np.ndarray) -> tuple[np.ndarray, ...]:
    """The float32 views :func:`_absorb_screen` takes; TypeError for arrays it cannot take as they are."""
    n = u.shape[-2:]
    if window.dtype != np.float32 or window.shape != n or not window.flags.c_contiguous:
        raise TypeError(f"expected a C-contiguous float32 {n} window, got {window.dtype} {window.shape}")
    return _fields(u), window, _plane(screen, n)


def fits(u: np.ndarray, window: np.ndarray, screen: np.ndarray) -> bool:
    """Whether :func:`absorb_screen` takes these arrays (dtypes, shapes and layouts) as they are."""
    try:
        _absorb_arrays(u, window, screen)
    except TypeError:
        return False
    return True


def absorb_screen(u: np.ndarray, window: np.ndarray, screen: np.ndarray, rows: tuple[int, int] | None = None) -> None:
    """u <- (u * window) * screen in place, as numpy's two products round it.

    u complex64 (N, N) or (B, N, N); window float32 (N, N); screen complex64 (N, N) with contiguous
    rows; ``rows`` (r0, r1) restricts the pass to those rows of every field (for threads).
    """
    _absorb_screen(*_absorb_arrays(u, window, screen), *_rows(u, rows))


def multiply_outer(u: np.ndarray, col: np.ndarray, row: np.ndarray, rows: tuple[int, int] | None = None) -> None:
    """u <- u * (col[:, None] * row[None, :]) in place, the outer product rounded to complex64 first,
    as numpy computes it into a buffer and multiplies it in; col and row complex64 (N,)."""
    m = u.shape[-2]
    col = _plane(col, (m,))
    row = _plane(row, (u.shape[-1],))
    _multiply_outer(_fields(u), col, row, *_rows(u, rows))


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel for the array layouts a propagation passes, so the
    first turbulent frame does not pay for it: a backend calls this at construction (plant set-up)."""
    u = np.zeros((2, 4), np.complex64)
    window = np.ones((2, 4), np.float32)
    wide = np.ones((2, 6), np.complex64)
    for screen in (wide[:, :4], wide[:, 2:]):  # a moving screen's window (strided rows) ...
        absorb_screen(u, window, screen)
    absorb_screen(u, window, np.ones((2, 4), np.complex64))  # ... and a contiguous screen
    multiply_outer(u, np.ones(2, np.complex64), np.ones(4, np.complex64))
