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

__all__ = ["absorb_screen", "absorb_screen_views", "absorb_views", "multiply_outer", "warm_up"]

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


@intrinsic
def _float32_pointer(typingctx, address):
    """The integer ``address`` as a float32 pointer, for ``numba.carray`` to view as an array."""
    ptr = types.CPointer(types.float32)
    sig = ptr(types.intp)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(ptr))

    return sig, codegen


@numba.njit(nogil=True, cache=True, boundscheck=False)
def _flat(a):
    """A 2-D float32 array with contiguous rows (in order) as a flat C-contiguous view from its first element
    to its last, gaps between rows included, and its row stride in elements."""
    stride = a.strides[0] // a.itemsize
    size = (a.shape[0] - 1) * stride + a.shape[1] if a.shape[0] > 0 else 0
    return numba.carray(_float32_pointer(a.ctypes.data), (size,)), stride


@numba.njit(nogil=True, cache=True, boundscheck=False)
def _prefetch_span(a, start, count):
    """Prefetch ``count`` elements of the 1-D array ``a`` from index ``start``, line by line."""
    base = a.ctypes.data + np.intp(start) * a.itemsize
    for offset in range(0, np.intp(count) * a.itemsize, 64):
        _prefetch(base + offset)


@numba.njit(nogil=True, cache=True, boundscheck=False)
def _cmul(xr, xi, yr, yi):
    return _fma(xr, yr, -(xi * yi)), _fma(xr, yi, xi * yr)


# The kernels index flat (1-D, C-contiguous) float32 views with unsigned indices: a moving screen's window
# as a 2-D array has runtime strides, and numba checks signed indices for wrap-around, both of which LLVM
# compiles into slower loops (measured inside fast-grid propagations, 6 alternations: 125-179 us per
# absorber-and-screen pass with 2-D indexing, 104-124 us flat). Unsigned arithmetic throughout: numba
# promotes a mix of signed and unsigned integers to float64.


@numba.njit(nogil=True, cache=True, boundscheck=False)
def _absorb_screen(fields, window, screen, r0, r1):
    """fields (B, m, 2n), window (m, n), screen (m, 2n) with contiguous rows, float32; rows [r0, r1) of every
    field. Indexed flat: u, w and s below."""
    batch, m, n = fields.shape[0], fields.shape[1], window.shape[1]
    u, w = fields.reshape(-1), window.reshape(-1)
    s, srow = _flat(screen)
    zero = np.float32(0.0)
    one, two, ahead = numba.uint64(1), numba.uint64(2), numba.uint64(AHEAD_ROWS)
    nn, stride, last = numba.uint64(n), numba.uint64(srow), numba.uint64(r1)
    for b in range(numba.uint64(batch)):
        field = b * numba.uint64(m)
        for i in range(numba.uint64(r0), last):
            ui, wi, si = (field + i) * two * nn, i * nn, i * stride
            if i + ahead < last:
                _prefetch_span(u, ui + ahead * two * nn, two * nn)
                _prefetch_span(w, wi + ahead * nn, nn)
                _prefetch_span(s, si + ahead * stride, two * nn)
            for j in range(nn):
                k = two * j
                xr, xi = _cmul(u[ui + k], u[ui + k + one], w[wi + j], zero)
                u[ui + k], u[ui + k + one] = _cmul(xr, xi, s[si + k], s[si + k + one])


@numba.njit(nogil=True, cache=True, boundscheck=False)
def _multiply_outer(fields, col, row, r0, r1):
    """fields (B, m, 2n), col (2m,) and row (2n,), float32; rows [r0, r1) of every field. Indexed flat: u."""
    batch, m, n = fields.shape[0], fields.shape[1], row.shape[0] // 2
    u = fields.reshape(-1)
    one, two, ahead = numba.uint64(1), numba.uint64(2), numba.uint64(AHEAD_ROWS)
    nn, last = numba.uint64(n), numba.uint64(r1)
    for b in range(numba.uint64(batch)):
        field = b * numba.uint64(m)
        for i in range(numba.uint64(r0), last):
            ui = (field + i) * two * nn
            if i + ahead < last:
                _prefetch_span(u, ui + ahead * two * nn, two * nn)
            cr, ci = col[two * i], col[two * i + one]
            for j in range(nn):
                k = two * j
                kr, ki = _cmul(cr, ci, row[k], row[k + one])
                u[ui + k], u[ui + k + one] = _cmul(u[ui + k], u[ui + k + one], kr, ki)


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
    screen = _plane(screen, n)
    if n[0] > 1 and screen.strides[0] < screen.shape[1] * screen.itemsize:
        raise TypeError(f"expected a screen whose rows are in order, got row strides {screen.strides}")
    return _fields(u), window, screen


def absorb_views(u: np.ndarray, window: np.ndarray, screen: np.ndarray) -> tuple[np.ndarray, ...] | None:
    """The views :func:`absorb_screen_views` takes for these arrays, checked once; None where the kernel cannot
    take them as they are (dtypes, shapes, layouts: a caller's own screens), for numpy's passes instead."""
    try:
        return _absorb_arrays(u, window, screen)
    except TypeError:
        return None


def absorb_screen_views(fields: np.ndarray, window: np.ndarray, screen: np.ndarray,
                        rows: tuple[int, int] | None = None) -> None:
    """:func:`absorb_screen` on the views :func:`absorb_views` returned (the arrays' checks already done)."""
    _absorb_screen(fields, window, screen, *_rows(fields, rows))


def absorb_screen(u: np.ndarray, window: np.ndarray, screen: np.ndarray, rows: tuple[int, int] | None = None) -> None:
    """u <- (u * window) * screen in place, as numpy's two products round it.

    u complex64 (N, N) or (B, N, N); window float32 (N, N); screen complex64 (N, N) with contiguous
    rows; ``rows`` (r0, r1) restricts the pass to those rows of every field (for threads). TypeError for
    arrays the kernel cannot take.
    """
    absorb_screen_views(*_absorb_arrays(u, window, screen), rows)


def multiply_outer(u: np.ndarray, col: np.ndarray, row: np.ndarray, rows: tuple[int, int] | None = None) -> None:
    """u <- u * (col[:, None] * row[None, :]) in place, the outer product rounded to complex64 first,
    as numpy computes it into a buffer and multiplies it in; col and row complex64 (N,)."""
    m, n = u.shape[-2:]
    _multiply_outer(_fields(u), _plane(col, (m,)), _plane(row, (n,)), *_rows(u, rows))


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
