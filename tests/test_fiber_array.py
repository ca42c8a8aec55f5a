"""The fiber-array transmitter (plant/fiber_array.py): geometry, eq. (1) field, control units and gradient."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.fiber_array import FiberArray, TorchTransmitter, hex_centres
from plant.propagation import SamplingError, SplitStepPropagator

N, DELTA = 256, 0.8 / 256


def test_hexagonal_geometry():
    c = hex_centres(2, 0.06)
    assert c.shape == (19, 2)
    np.testing.assert_allclose(c[0], (0.0, 0.0))
    d = np.hypot(c[:, None, 0] - c[None, :, 0], c[:, None, 1] - c[None, :, 1])
    np.fill_diagonal(d, np.inf)
    np.testing.assert_allclose(d.min(axis=1), 0.06, atol=1e-12)  # densely packed: spacing = d
    assert hex_centres(3, 0.06).shape == (37, 2)
    r = np.hypot(c[:, 0], c[:, 1])
    np.testing.assert_allclose(r[1:7], 0.06)
    assert r.max() == pytest.approx(0.12)


def test_channels_and_sizes():
    fa = FiberArray(N, DELTA)
    assert fa.num_subapertures == 19 and fa.num_controls == 57
    names = fa.channel_names()
    assert (names[0], names[19], names[38], names[-1]) == ("piston_00", "tilt_x_00", "tilt_y_00", "tilt_y_18")
    assert fa.channel_units()[:19] == ["rad"] * 19 and set(fa.channel_units()[19:]) == {"rad/m"}
    assert fa.beamlet_radius == pytest.approx(0.027)  # 2 a0 = 0.9 d
    assert fa.aperture_radius == pytest.approx(0.15)
    piston = FiberArray(N, DELTA, controls="piston")
    assert piston.num_controls == 19 and len(piston.channel_names()) == 19


def test_transmitter_field_is_eq1():
    fa = FiberArray(N, DELTA, power_w=2.0)
    u0 = fa.transmitter_field(np.zeros(57))
    assert u0.dtype == np.complex64
    assert np.sum(np.abs(u0.astype(np.complex128)) ** 2) * DELTA**2 == pytest.approx(2.0, rel=1e-6)
    x = (np.arange(N) - (N - 1) / 2) * DELTA
    # Along the x axis through the centre subaperture: Gaussian exp(-x^2/a0^2) cut at |x| = d/2.
    row = np.abs(u0[N // 2 - 1]) + np.abs(u0[N // 2])
    y0 = x[N // 2]
    inside = np.abs(x) <= 0.03 - 1e-9
    near = inside & (np.abs(x) < 0.02)
    ref = np.exp(-(x**2 + y0**2) / 0.027**2)
    np.testing.assert_allclose(row[near] / row[N // 2], ref[near] / ref[N // 2], rtol=1e-5)
    # Outside every subaperture the field vanishes.
    yy, xx = np.meshgrid(x, x, indexing="ij")
    far = np.hypot(xx, yy) > 0.15 + DELTA
    assert np.all(u0[far] == 0)


def test_controls_set_piston_and_tilt_in_radians():
    fa = FiberArray(N, DELTA)
    u = np.zeros(57)
    u[3] = 1.0  # piston of subaperture 3, radians
    u[19 + 3] = 50.0  # tilt x of subaperture 3, rad/m
    u0 = fa.transmitter_field(np.zeros(57))
    u1 = fa.transmitter_field(u)
    x = (np.arange(N) - (N - 1) / 2) * DELTA
    xc, yc = fa.centres[3]
    ys, xs = np.abs(x - yc) < 0.02, np.abs(x - xc) < 0.02
    ratio = (u1[np.ix_(ys, xs)] / u0[np.ix_(ys, xs)]).astype(np.complex128)
    expected = np.exp(1j * (1.0 + 50.0 * (x[xs] - xc)))[None, :]
    np.testing.assert_allclose(ratio, np.broadcast_to(expected, ratio.shape), atol=2e-6)
    # Other subapertures are untouched.
    ys0, xs0 = np.abs(x) < 0.02, np.abs(x) < 0.02
    np.testing.assert_array_equal(u1[np.ix_(ys0, xs0)], u0[np.ix_(ys0, xs0)])


def test_batch_equals_single():
    fa = FiberArray(N, DELTA)
    rng = np.random.default_rng(1)
    controls = rng.normal(0, 1, (3, 57)) * np.r_[np.ones(19), np.full(38, 30.0)]
    batch = fa.transmitter_field_batch(controls)
    for i in range(3):
        np.testing.assert_array_equal(batch[i], fa.transmitter_field(controls[i]))


def test_gradient_matches_finite_differences():
    """Adjoint gradient of J = sum w |P U0|^2 against central differences, all three control kinds."""
    n, delta = 128, 0.64 / 128
    fa = FiberArray(n, delta)
    prop = SplitStepPropagator(n, delta, 1.064e-6, 5000.0)
    x = (np.arange(n) - (n - 1) / 2) * delta
    w = np.exp(-(x[None, :] ** 2 + x[:, None] ** 2) / 0.03**2)

    def value(u):
        ul = prop.propagate(fa.transmitter_field(u)).astype(np.complex128)
        return float(np.sum(w * np.abs(ul) ** 2)), ul

    rng = np.random.default_rng(2)
    u = fa.focus_control(1.064e-6, 5000.0) + rng.normal(0, 0.3, 57) * np.r_[np.ones(19), np.full(38, 10.0)]
    _, ul = value(u)
    adj = prop.propagate_adjoint((w * ul).astype(np.complex64)).copy()
    g = fa.control_gradient(u, adj)
    for i, h in ((0, 1e-2), (5, 1e-2), (19 + 8, 0.3), (38 + 12, 0.3)):
        e = np.zeros(57)
        e[i] = h
        fd = (value(u + e)[0] - value(u - e)[0]) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=2e-2, abs=1e-3 * np.abs(g).max())


def test_focus_control_is_a_lens():
    fa = FiberArray(N, DELTA)
    f = fa.focus_control(1.064e-6, 5000.0)
    k = 2 * math.pi / 1.064e-6
    xc, yc = fa.centres[7]
    assert f[7] == pytest.approx(-k * (xc**2 + yc**2) / 1e4)
    assert f[19 + 7] == pytest.approx(-k * xc / 5000.0)


def test_undersampled_subaperture_is_a_sampling_error():
    with pytest.raises(SamplingError, match="pixels"):
        FiberArray(64, 0.8 / 64)


def _random_controls(fa: FiberArray, batch: int, seed: int = 3) -> np.ndarray:
    k, s = fa.num_controls, fa.num_subapertures
    scale = np.r_[np.full(s, 2.0), np.full(k - s, 150.0)]  # pistons in rad, tilts in rad/m (a few pixels)
    return np.random.default_rng(seed).normal(size=(batch, k)) * scale


@pytest.mark.parametrize("controls", ["piston_tilt", "piston"])
def test_the_device_transmitter_is_the_numpy_field(controls: str) -> None:
    """The torch-device eq. (1) (what the CUDA backend uses, here on the CPU) gives the numpy field bit for bit,
    one control vector and a batch; a wrong control length is refused."""
    torch = pytest.importorskip("torch")
    fa = FiberArray(256, 0.4 / 256, controls=controls)
    u = _random_controls(fa, 3)
    device = TorchTransmitter(fa, "cpu")
    batch = torch.zeros((3, 256, 256), dtype=torch.complex64)
    device.field_into(u, batch)
    assert np.array_equal(batch.numpy(), fa.transmitter_field_batch(u))
    one = torch.full((256, 256), 1 + 1j, dtype=torch.complex64)  # stale content must not survive
    device.field_into(u[1], one)
    assert np.array_equal(one.numpy(), fa.transmitter_field(u[1]))
    with pytest.raises(ValueError, match="control vector must have"):
        device.field_into(u[0, :-1], one)


@pytest.mark.gpu
def test_the_device_transmitter_on_cuda() -> None:
    torch = pytest.importorskip("torch")
    fa = FiberArray(256, 0.4 / 256)
    u = _random_controls(fa, 2)
    out = torch.zeros((2, 256, 256), dtype=torch.complex64, device="cuda")
    TorchTransmitter(fa, "cuda").field_into(u, out)
    np.testing.assert_allclose(out.cpu().numpy(), fa.transmitter_field_batch(u), rtol=0, atol=1e-5)
