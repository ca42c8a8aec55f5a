"""FFT backends for the plant: complex64 2-D transforms behind one small interface.

The split-step propagator (plant/propagation.py) spends almost all of its time in
2-D FFTs and a few element-wise products, so both live here, per backend:

- ``fftw``: numpy arrays and pyfftw plans built once per shape on aligned buffers,
  with FFTW wisdom cached on disk (``$POWERBEAM_CACHE`` or ``~/.cache/powerbeam``)
  so the expensive ``FFTW_MEASURE`` planning happens once per machine and size;
  the absorber-and-screen and shifted-kernel products each in one pass by the numba
  kernels of plant/kernels.py, with numpy's bits.
- ``torch``: torch tensors and ``torch.fft`` on ``cpu`` or ``cuda``; products by torch.

A :class:`FFTWorkspace` owns two buffers of one shape, ``space`` and ``spectrum``;
``forward()`` transforms space -> spectrum and ``inverse()`` spectrum -> space,
both unnormalized (the caller folds 1/N^2 into its transfer function, which
saves one pass over the data per step). Leading dimensions are batch dimensions;
the transform is over the last two.
"""

from __future__ import annotations

import abc
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np

from plant.denormals import flush_denormals

DEFAULT_THREADS = 2


def cache_dir() -> Path:
    """Directory of the plant's on-disk caches (FFTW wisdom, vacuum optima)."""
    root = os.environ.get("POWERBEAM_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "powerbeam"


class FFTWorkspace(abc.ABC):
    """Two buffers of one shape and the unnormalized 2-D transforms between them."""

    space: Any
    spectrum: Any
    shape: tuple[int, ...]

    @abc.abstractmethod
    def forward(self) -> None:
        """spectrum <- FFT2(space), unnormalized, over the last two axes."""

    @abc.abstractmethod
    def inverse(self) -> None:
        """space <- N^2 IFFT2(spectrum) (unnormalized), over the last two axes."""


class FFTBackend(abc.ABC):
    """A numerical backend: array allocation, transfers, element-wise ops and FFT workspaces."""

    name: str
    device: str

    def __init__(self) -> None:
        self._workspaces: dict[tuple[int, ...], FFTWorkspace] = {}
        self._scratch: dict[tuple[int, ...], Any] = {}

    def workspace(self, shape: tuple[int, ...]) -> FFTWorkspace:
        """The (cached) workspace of this shape; plans are built on first request only."""
        shape = tuple(int(s) for s in shape)
        ws = self._workspaces.get(shape)
        if ws is None:
            ws = self._make_workspace(shape)
            self._workspaces[shape] = ws
        return ws

    @abc.abstractmethod
    def _make_workspace(self, shape: tuple[int, ...]) -> FFTWorkspace: ...

    @abc.abstractmethod
    def asarray(self, a: np.ndarray) -> Any:
        """A backend array holding a copy of ``a`` (complex64 or float32 kept as given)."""

    @abc.abstractmethod
    def to_numpy(self, a: Any) -> np.ndarray:
        """A numpy copy (or view, for numpy) of a backend array."""

    @abc.abstractmethod
    def multiply(self, a: Any, b: Any, out: Any) -> Any:
        """out <- a * b element-wise (broadcasting), in place when ``out`` is ``a``."""

    def absorb_screen(self, u: Any, window: Any, screen: Any) -> Any:
        """u <- (u * window) * screen in place: the absorber and a phase screen (plant/propagation.py).

        Two passes here; the fftw backend fuses them into one with the same bits (plant/kernels.py).
        """
        self.multiply(u, window, out=u)
        return self.multiply(u, screen, out=u)

    def multiply_outer(self, u: Any, col: Any, row: Any) -> Any:
        """u <- u * (col[:, None] * row[None, :]) in place, the outer product rounded to complex64 first.

        ``col`` and ``row`` are complex64 vectors of the backend. Here the outer product is written
        to a scratch buffer and multiplied in; the fftw backend does both in one pass, same bits.
        """
        buf = self.scratch(u.shape[-2:])
        self.multiply(col[:, None], row[None, :], out=buf)
        return self.multiply(u, buf, out=u)

    def scratch(self, shape: tuple[int, ...]) -> Any:
        """A complex64 buffer of ``shape`` kept for transient use within one call (its contents are undefined)."""
        shape = tuple(int(s) for s in shape)
        buf = self._scratch.get(shape)
        if buf is None:
            buf = self._scratch[shape] = self.empty(shape)
        return buf

    @abc.abstractmethod
    def copy_into(self, dst: Any, src: Any) -> None:
        """dst[...] <- src, where ``src`` may be a numpy array."""

    @abc.abstractmethod
    def abs2(self, a: Any) -> Any:
        """|a|^2 as a real array of the backend."""

    @abc.abstractmethod
    def empty(self, shape: tuple[int, ...], dtype: str = "complex64") -> Any: ...

    def synchronize(self) -> None:  # noqa: B027 - only asynchronous devices need it
        """Wait for queued device work (no-op on CPU); benchmarks call it before reading clocks."""


# --- numpy + pyfftw ----------------------------------------------------------------------

_wisdom_lock = threading.Lock()
_wisdom_loaded = False


def _wisdom_path() -> Path:
    return cache_dir() / "fftw_wisdom"


def load_wisdom() -> bool:
    """Import the cached FFTW wisdom once per process; an unreadable cache is ignored."""
    global _wisdom_loaded
    import pyfftw

    with _wisdom_lock:
        if _wisdom_loaded:
            return True
        _wisdom_loaded = True
        try:
            parts = []
            for suffix in ("double", "single", "longdouble"):
                parts.append((_wisdom_path() / f"{suffix}.wisdom").read_bytes())
            pyfftw.import_wisdom(tuple(parts))
            return True
        except (OSError, ValueError, TypeError):
            return False


def save_wisdom() -> None:
    """Write the process's accumulated FFTW wisdom; failures (read-only home) are ignored."""
    import pyfftw

    with _wisdom_lock:
        try:
            path = _wisdom_path()
            path.mkdir(parents=True, exist_ok=True)
            for suffix, blob in zip(("double", "single", "longdouble"), pyfftw.export_wisdom(), strict=True):
                tmp = path / f".{suffix}.wisdom.{os.getpid()}"
                tmp.write_bytes(blob)
                tmp.replace(path / f"{suffix}.wisdom")
        except OSError:
            pass


class _FFTWWorkspace(FFTWorkspace):
    def __init__(self, shape: tuple[int, ...], threads: int, planner: str) -> None:
        import pyfftw

        self.shape = shape
        self.space = pyfftw.empty_aligned(shape, dtype="complex64")
        self.spectrum = pyfftw.empty_aligned(shape, dtype="complex64")
        # Planning with FFTW_MEASURE overwrites the buffers; they hold nothing yet.
        before = pyfftw.export_wisdom()
        flags = (planner,)
        axes = (-2, -1)
        self._fwd = pyfftw.FFTW(self.space, self.spectrum, axes=axes, threads=threads, flags=flags)
        self._inv = pyfftw.FFTW(
            self.spectrum, self.space, axes=axes, direction="FFTW_BACKWARD", threads=threads, flags=flags
        )
        if pyfftw.export_wisdom() != before:
            save_wisdom()
        self.space[...] = 0
        self.spectrum[...] = 0

    def forward(self) -> None:
        self._fwd()

    def inverse(self) -> None:
        self._inv(normalise_idft=False)


class FFTWBackend(FFTBackend):
    """numpy arrays with pyfftw (FFTW) plans; element-wise work by numpy ufuncs with ``out=``."""

    name = "fftw"
    device = "cpu"

    SPLIT_MIN_SIZE = 1 << 17
    """With ``split_products``, element-wise products of at least this many elements are split over the threads."""

    def __init__(self, threads: int = DEFAULT_THREADS, planner: str = "FFTW_MEASURE",
                 split_products: bool = False) -> None:
        """``threads`` FFTW threads; ``split_products`` also runs the element-wise products of large grids in
        row blocks on ``threads`` threads. Off by default: on the 2-core machine kind pyFFTW's OpenMP worker
        spins on the other core after each FFT and a split product waits for that core (measured in one
        process, 12 alternations: a batch of 3 fast-grid fields 15.0 -> 13.4 ms per propagation unsplit, 12
        of 12 faster; the paper grid 0-5 % faster unsplit); a machine with cores to spare may differ."""
        super().__init__()
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        if planner not in ("FFTW_ESTIMATE", "FFTW_MEASURE", "FFTW_PATIENT", "FFTW_EXHAUSTIVE"):
            raise ValueError(f"unknown FFTW planner flag {planner!r}")
        self.threads = int(threads)
        self.planner = planner
        self.split_products = bool(split_products)
        self._pool = None
        load_wisdom()
        from plant import kernels  # numba (~0.4 s to import): only for plants that propagate

        kernels.warm_up()
        self._kernels = kernels

    def _make_workspace(self, shape: tuple[int, ...]) -> FFTWorkspace:
        return _FFTWWorkspace(shape, self.threads, self.planner)

    def asarray(self, a: np.ndarray) -> np.ndarray:
        import pyfftw

        a = np.asarray(a)
        out = pyfftw.empty_aligned(a.shape, dtype=a.dtype)
        out[...] = a
        return out

    def to_numpy(self, a: np.ndarray) -> np.ndarray:
        return a

    def _rows_in_parallel(self, rows: int, part) -> None:
        """Run part(r0, r1) over ``threads`` row blocks, one in this thread."""
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(self.threads - 1, thread_name_prefix="powerbeam-mul",
                                            initializer=flush_denormals)  # as the propagation's thread
        bounds = [rows * i // self.threads for i in range(self.threads + 1)]
        futures = [self._pool.submit(part, bounds[i], bounds[i + 1]) for i in range(1, self.threads)]
        part(bounds[0], bounds[1])
        for f in futures:
            f.result()

    def _split(self, a) -> bool:
        return self.split_products and self.threads > 1 and a.size >= self.SPLIT_MIN_SIZE and a.ndim >= 2

    def multiply(self, a, b, out):
        # numpy ufuncs run on one core and release the GIL: with split_products, row blocks on a small
        # persistent pool use the other core too (the product is element-wise, so results are identical).
        if out is not a or not self._split(a):
            return np.multiply(a, b, out=out)
        rows = a.shape[-2]
        split_b = np.ndim(b) >= 2 and np.shape(b)[-2] == rows

        def part(r0: int, r1: int) -> None:
            sl = (..., slice(r0, r1), slice(None))
            np.multiply(a[sl], b[sl] if split_b else b, out=a[sl])

        self._rows_in_parallel(rows, part)
        return a

    def _fused(self, u, kernel, *args) -> Any:
        """kernel(*args, rows) over all rows of u, in row blocks on the pool with split_products (the kernels
        of plant/kernels.py release the GIL)."""
        if not self._split(u):
            kernel(*args)
        else:
            self._rows_in_parallel(u.shape[-2], lambda r0, r1: kernel(*args, (r0, r1)))
        return u

    def absorb_screen(self, u, window, screen):
        # One pass instead of two, numpy's own roundings (plant/kernels.py), the arrays checked once. Other
        # dtypes or layouts (a caller's own screens) take numpy's two passes.
        views = self._kernels.absorb_views(u, window, screen)
        if views is None:
            return super().absorb_screen(u, window, screen)
        return self._fused(u, self._kernels.absorb_screen_views, *views)

    def multiply_outer(self, u, col, row):
        return self._fused(u, self._kernels.multiply_outer, u, col, row)

    def copy_into(self, dst, src) -> None:
        np.copyto(dst, src, casting="same_kind")

    def abs2(self, a):
        return a.real * a.real + a.imag * a.imag

    def empty(self, shape, dtype="complex64"):
        import pyfftw

        return pyfftw.empty_aligned(tuple(shape), dtype=dtype)


# --- torch --------------------------------------------------------------------------------


class _TorchWorkspace(FFTWorkspace):
    def __init__(self, shape: tuple[int, ...], device) -> None:
        import torch

        self.shape = shape
        self.space = torch.zeros(shape, dtype=torch.complex64, device=device)
        self.spectrum = torch.zeros(shape, dtype=torch.complex64, device=device)
        self._torch = torch

    def forward(self) -> None:
        self._torch.fft.fft2(self.space, norm="backward", out=self.spectrum)

    def inverse(self) -> None:
        # norm="forward" leaves the inverse unscaled, matching FFTW's unnormalized backward transform.
        self._torch.fft.ifft2(self.spectrum, norm="forward", out=self.space)


class TorchBackend(FFTBackend):
    """torch tensors and ``torch.fft`` on a CPU or CUDA device."""

    name = "torch"

    def __init__(self, device: str = "cpu", threads: int | None = None) -> None:
        import torch

        super().__init__()
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise RuntimeError(f"torch device {device!r} requested but CUDA is not available")
        self.device = device
        self._dev = torch.device(device)
        self._torch = torch
        if threads is not None and device == "cpu":
            torch.set_num_threads(int(threads))

    def _make_workspace(self, shape: tuple[int, ...]) -> FFTWorkspace:
        return _TorchWorkspace(shape, self._dev)

    def asarray(self, a: np.ndarray):
        return self._torch.from_numpy(np.ascontiguousarray(a)).to(self._dev, copy=True)

    def to_numpy(self, a) -> np.ndarray:
        if isinstance(a, np.ndarray):
            return a
        return a.detach().cpu().numpy()

    def multiply(self, a, b, out):
        return self._torch.mul(a, b, out=out)

    def copy_into(self, dst, src) -> None:
        if isinstance(src, np.ndarray):
            src = self._torch.from_numpy(np.ascontiguousarray(src))
        dst.copy_(src)

    def abs2(self, a):
        return a.real * a.real + a.imag * a.imag

    def empty(self, shape, dtype="complex64"):
        return self._torch.empty(tuple(shape), dtype=getattr(self._torch, dtype), device=self._dev)

    def synchronize(self) -> None:
        if self._dev.type == "cuda":
            self._torch.cuda.synchronize(self._dev)


BACKENDS = ("fftw", "torch", "torch-cuda")


def get_backend(
    name: str = "fftw", device: str | None = None, threads: int = DEFAULT_THREADS, planner: str = "FFTW_MEASURE"
) -> FFTBackend:
    """The backend named ``fftw``, ``torch`` (``device`` "cpu" or "cuda") or ``torch-cuda``."""
    if isinstance(name, FFTBackend):
        return name
    if name == "fftw":
        if device not in (None, "cpu"):
            raise ValueError(f"the fftw backend runs on the CPU only, got device {device!r}")
        return FFTWBackend(threads=threads, planner=planner)
    if name == "torch":
        return TorchBackend(device=device or "cpu", threads=threads)
    if name == "torch-cuda":
        return TorchBackend(device=device or "cuda", threads=threads)
    raise ValueError(f"unknown FFT backend {name!r}; choose one of {BACKENDS}")
