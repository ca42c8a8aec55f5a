"""Flush-to-zero for float32 denormals in the calling thread (docs/physics.md, "denormals").

Fields decaying into the absorber reach float32 denormals, which make every FFT and product
~30x slower (120 ms vs 3.4 ms per fast-preset frame). The x86 MXCSR register has two switches
for it, flush-to-zero (FTZ, bit 15: results) and denormals-are-zero (DAZ, bit 6: inputs), and
they are per thread. On x86-64 Linux they are set through the C library's ``fegetenv`` /
``fesetenv`` (its ``fenv_t`` ends with the MXCSR word, which ``fesetenv`` loads as given), so a
plant process need not import torch (about 1.8 s) for two bits; elsewhere, or if the switch
does not take, ``torch.set_flush_denormal`` does the same.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform
import sys
import threading

import numpy as np

_FTZ_DAZ = 0x8000 | 0x0040
_FENV_WORDS = 8  # fenv_t on x86-64 (glibc and musl): 28 bytes of x87 environment, then MXCSR
_state = threading.local()
_libm: ctypes.CDLL | None = None
_use_torch: bool | None = None  # decided once per process, on the first call


def _flushes() -> bool:
    """Whether this thread flushes now: a float32 product below the smallest normal comes out 0 (its bits, since
    with DAZ on a float comparison reads a denormal as 0 anyway) and a denormal input is read as 0."""
    tiny = np.full(4, 1e-37, dtype=np.float32)  # normal (the smallest is 1.18e-38); the product is not
    denormal = np.full(4, 1, dtype=np.uint32).view(np.float32)  # the smallest denormal, 1.4e-45
    products = np.concatenate([tiny * np.float32(1e-3), denormal * np.float32(1e30)])
    return not np.any(products.view(np.uint32))


def _set_mxcsr() -> bool:
    global _libm
    if _libm is None:
        _libm = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
    env = (ctypes.c_uint32 * _FENV_WORDS)()
    if _libm.fegetenv(env) != 0:
        return False
    env[_FENV_WORDS - 1] |= _FTZ_DAZ
    return _libm.fesetenv(env) == 0


def _set_by_torch() -> None:
    import torch

    torch.set_flush_denormal(True)


def flush_denormals() -> None:
    """Set FTZ and DAZ for the calling thread (idempotent; cheap after the first call in a thread)."""
    global _use_torch
    if getattr(_state, "done", False):
        return
    if _use_torch is None:  # the first call: set the bits natively and see that they took
        native = sys.platform == "linux" and platform.machine() in ("x86_64", "AMD64")
        _use_torch = not (native and _set_mxcsr() and _flushes())
    elif not _use_torch:
        _set_mxcsr()
    if _use_torch:
        _set_by_torch()
    _state.done = True
