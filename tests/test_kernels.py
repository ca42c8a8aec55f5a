"""The fused propagation passes (plant/kernels.py) against numpy's own two-pass products, bit for bit."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from plant import kernels
from plant.fft import FFTBackend, FFTWBackend, get_backend
from plant.propagation import SplitStepPropagator

N = 64


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.uint32)


def field(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    u = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)
    flat = u.reshape(-1)
    # Signed zeros in either part, and parts small enough that their products underflow.
    flat[:8] = np.array([0, -0.0, 1j * -0.0, -0.0 - 0j, complex(-0.0, -0.0), complex(0.0, -0.0), 1e-30, -1e-30j])
    flat[8:40] *= np.float32(1e-20)
    return u


def window() -> np.ndarray:
    """Ones in the middle, zeros in the corners, a taper between: what the absorber holds."""
    x = np.linspace(-1, 1, N)
    r = np.hypot(x[:, None], x[None, :])
    w = np.exp(-((r / 0.94) ** 16)).astype(np.float32)
    w[w < 1e-6] = 0
    w[0, :4] = [0.0, -0.0, 1.0, 0.5]
    return w


def numpy_absorb_screen(u, w, s):
    out = u.copy()
    np.multiply(out, w, out=out)
    np.multiply(out, s, out=out)
    return out


@pytest.mark.parametrize("batch", [None, 3])
def test_absorb_screen_is_numpys_two_products_bit_for_bit(batch):
    rng = np.random.default_rng(11)
    shape = (N, N) if batch is None else (batch, N, N)
    u, w = field(rng, shape), window()
    big = np.exp(1j * rng.uniform(-np.pi, np.pi, (N + 7, N + 13))).astype(np.complex64)
    screen = big[5 : 5 + N, 9 : 9 + N]  # a moving screen's window: rows not contiguous with each other
    screen[0, :3] = [0, -0.0, complex(0.0, -0.0)]
    expected = numpy_absorb_screen(u, w, screen)
    got = u.copy()
    kernels.absorb_screen(got, w, screen)
    assert np.array_equal(bits(got), bits(expected))


def test_absorb_screen_on_a_row_block_leaves_the_other_rows():
    rng = np.random.default_rng(12)
    u, w = field(rng, (2, N, N)), window()
    screen = np.exp(1j * rng.uniform(-np.pi, np.pi, (N, N))).astype(np.complex64)
    expected = u.copy()
    expected[:, 10:30] = numpy_absorb_screen(u, w, screen)[:, 10:30]
    got = u.copy()
    kernels.absorb_screen(got, w, screen, rows=(10, 30))
    assert np.array_equal(bits(got), bits(expected))
    with pytest.raises(ValueError, match="rows"):
        kernels.absorb_screen(got, w, screen, rows=(10, N + 1))


def test_multiply_outer_is_numpys_outer_product_then_product_bit_for_bit():
    rng = np.random.default_rng(13)
    u = field(rng, (2, N, N))
    col = np.exp(-2j * np.pi * rng.uniform(0, 1, N)).astype(np.complex64) * np.float32(0.9)
    row = (rng.standard_normal(N) + 1j * rng.standard_normal(N)).astype(np.complex64)
    col[:2] = [0, -0.0]
    buf = np.empty((N, N), np.complex64)
    np.multiply(col[:, None], row[None, :], out=buf)
    expected = u * buf
    got = u.copy()
    kernels.multiply_outer(got, col, row)
    assert np.array_equal(bits(got), bits(expected))


def test_arrays_the_kernels_cannot_take_are_refused_or_left_to_numpy():
    rng = np.random.default_rng(14)
    u, w = field(rng, (N, N)), window()
    s128 = np.exp(1j * rng.uniform(-np.pi, np.pi, (N, N)))
    assert kernels.absorb_views(u, w, s128) is None
    with pytest.raises(TypeError, match="complex64"):
        kernels.absorb_screen(u, w, s128)
    with pytest.raises(TypeError, match="contiguous"):
        kernels.multiply_outer(u[:, ::2].copy().T, u[0], u[0])
    backwards = np.exp(1j * rng.uniform(-np.pi, np.pi, (N, N))).astype(np.complex64)[::-1]  # rows in reverse
    assert kernels.absorb_views(u, w, backwards) is None
    with pytest.raises(TypeError, match="rows are in order"):
        kernels.absorb_screen(u, w, backwards)
    # The backend hands what the kernel cannot take to numpy's two products instead.
    be = get_backend("fftw", threads=1)
    expected = numpy_absorb_screen(u, w, s128)
    got = u.copy()
    be.absorb_screen(got, w, s128)
    assert np.array_equal(bits(got), bits(expected))
    got = u.copy()
    be.absorb_screen(got, w, backwards)
    assert np.array_equal(bits(got), bits(numpy_absorb_screen(u, w, backwards)))


@pytest.mark.parametrize("batch", [None, 2])
def test_a_fused_propagation_is_the_two_pass_one_bit_for_bit(batch):
    """Through screens at sub-pixel offsets, so every fused pass runs; the batch of 2 on 256 x 256
    is large enough for the fftw backend, with split_products, to split the passes over its two threads."""
    n = 256
    rng = np.random.default_rng(15)
    screens = [np.exp(1j * rng.uniform(-np.pi, np.pi, (n, n))).astype(np.complex64) for _ in range(3)]
    shifts = [(0.3, -0.2), (0.45, 0.1), (-0.35, 0.25)]
    shape = (n, n) if batch is None else (batch, n, n)
    u0 = field(rng, shape) * np.float32(1e-3)

    def run(two_pass: bool) -> np.ndarray:
        prop = SplitStepPropagator(n, 2e-3, 1.064e-6, 3000.0, [500.0, 1500.0, 2500.0], backend="fftw",
                                   threads=2, planner="FFTW_ESTIMATE")
        be = prop.backend
        if two_pass:
            be.absorb_screen = FFTBackend.absorb_screen.__get__(be)
            be.multiply_outer = FFTBackend.multiply_outer.__get__(be)
        else:
            be.split_products = batch is not None
            blocks = be._rows_in_parallel
            be._rows_in_parallel = lambda rows, part: (splits.append(rows), blocks(rows, part))
        return prop.propagate(u0.copy(), screens, shifts).copy()

    splits: list[int] = []
    fused, two_pass = run(False), run(True)
    assert np.abs(fused).max() > 0
    assert np.array_equal(bits(fused), bits(two_pass))
    assert bool(splits) == (batch is not None)  # the batch's passes ran in row blocks; a single field's did not


def test_the_fftw_backend_splits_products_over_threads_only_when_asked():
    """Off by default: on 2 cores the split waits for the core pyFFTW's OpenMP worker spins on (docs/benchmarks.md)."""
    batch = np.zeros((2, 256, 256), np.complex64)
    assert not get_backend("fftw", threads=2)._split(batch)
    assert FFTWBackend(threads=2, split_products=True)._split(batch)
    assert not FFTWBackend(threads=1, split_products=True)._split(batch)


def test_the_fftw_backend_compiles_every_kernel_a_propagation_uses_before_the_first_frame():
    """Compiling at the first turbulent frame would stall an exchange by seconds on a fresh machine; the backend
    warms the kernels up at construction, for the layouts a beam rig passes (a fresh process, so nothing of
    this test session's compilations counts)."""
    code = (
        "import numpy as np\n"
        "from plant import kernels\n"
        "from plant.beam import make_beam_rig\n"
        "rig = make_beam_rig('fast', duration_s=0.05)\n"
        "rig.setup(normalize=False)\n"
        "before = (len(kernels._absorb_screen.signatures), len(kernels._multiply_outer.signatures))\n"
        "for i in range(3):\n"
        "    rig.measure(np.zeros(57), 1e-3 * (i + 1))\n"
        "    rig.measure_batch(np.zeros((3, 57)), 1e-3 * (i + 1))\n"
        "after = (len(kernels._absorb_screen.signatures), len(kernels._multiply_outer.signatures))\n"
        "print(json.dumps([before, after]))\n"
    )
    out = subprocess.run([sys.executable, "-c", "import json\n" + code], capture_output=True, text=True,
                         timeout=240, check=True)
    before, after = json.loads(out.stdout)
    assert before == after and min(before) >= 1, (before, after)
