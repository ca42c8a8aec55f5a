"""Validation of the propagators (plant/propagation.py): vacuum optics, unitarity, shifts, backends, turbulence.

Tolerances from shared/reference/physics.md; fixed seeds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.propagation import AngularSpectrum, SamplingError, SplitStepPropagator, fresnel_limit
from plant.turbulence import (
    phase_screen,
    r0_plane,
    rytov_variance_plane,
    screen_layout,
    screen_r0,
    structure_function_theory,
)

LAMBDA = 1.064e-6
L = 5000.0


def _gaussian(n: int, delta: float, w0: float) -> np.ndarray:
    x = (np.arange(n) - (n - 1) / 2) * delta
    return np.exp(-(x[None, :] ** 2 + x[:, None] ** 2) / w0**2).astype(np.complex64)


def _gaussian_at(n: int, delta: float, w0: float, z: float) -> np.ndarray:
    """Paraxial Gaussian beam: U = exp(-r^2 / (w0^2 (1 + i z/zR))) / (1 + i z/zR), zR = pi w0^2 / lambda."""
    x = (np.arange(n) - (n - 1) / 2) * delta
    q = 1 + 1j * z * LAMBDA / (math.pi * w0**2)
    return np.exp(-(x[None, :] ** 2 + x[:, None] ** 2) / (w0**2 * q)) / q


@pytest.mark.parametrize("backend", ["fftw", "torch"])
def test_vacuum_gaussian_beam_matches_analytic(backend):
    """W0 = 2 cm over 5 km (W = 8.70 cm): peak-normalized |dI| <= 1e-3, with sub-steps and the absorber;
    the field itself, phase included, to 1e-4 of its peak (measured 5e-7): the conjugate transfer function
    (propagation towards -z) gives the same intensity and a field 1.95 of its peak away."""
    n, delta = 256, 0.8 / 256
    prop = SplitStepPropagator(n, delta, LAMBDA, L, backend=backend)
    assert len(prop.step_distances) == math.ceil(L / fresnel_limit(n, delta, LAMBDA))
    out = prop.backend.to_numpy(prop.propagate(_gaussian(n, delta, 0.02)))
    ref = _gaussian_at(n, delta, 0.02, L)
    i_num = np.abs(out) ** 2
    i_ref = np.abs(ref) ** 2
    assert np.max(np.abs(i_num - i_ref)) / i_ref.max() <= 1e-3
    assert np.max(np.abs(out - ref)) / np.abs(ref).max() <= 1e-4
    # The 1/e^2 radius W = W0 sqrt(1 + (z/zR)^2) = 8.70 cm.
    x = (np.arange(n) - (n - 1) / 2) * delta
    w2 = 2 * np.sum(i_num * (x[None, :] ** 2 + x[:, None] ** 2)) / np.sum(i_num)
    assert math.sqrt(w2) == pytest.approx(0.0870, abs=0.0005)


@pytest.mark.parametrize("paraxial", [True, False])
def test_angular_spectrum_propagates_a_gaussian_beam_as_the_closed_form(paraxial):
    """One step of 1 km (inside N delta^2 / lambda = 2.35 km): the field, phase included, is the paraxial
    Gaussian beam's closed form to 1e-4 of its peak, and backward() returns the waist. The non-paraxial
    kernel differs from the paraxial one by ~z (k_perp / k)^4 k / 8, 1e-7 rad for this beam: the same
    closed form holds (a kernel of the wrong distance, or sign, misses it by its peak: see the last check)."""
    n, delta, z, w0 = 256, 0.8 / 256, 1000.0, 0.02
    asp = AngularSpectrum(n, delta, LAMBDA, z, paraxial=paraxial)
    out = asp.forward(_gaussian(n, delta, w0))
    ref = _gaussian_at(n, delta, w0, z)
    assert np.max(np.abs(out - ref)) / np.abs(ref).max() <= 1e-4
    waist = asp.backward(ref.astype(np.complex64))
    assert np.max(np.abs(waist - _gaussian(n, delta, w0))) <= 1e-4
    assert np.max(np.abs(out - _gaussian_at(n, delta, w0, -z))) / np.abs(ref).max() > 0.1  # the sign matters


def test_angular_spectrum_conserves_power_and_inverts():
    n, delta = 128, 0.8 / 256
    rng = np.random.default_rng(1)
    field = (rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))).astype(np.complex64)
    for paraxial in (True, False):
        asp = AngularSpectrum(n, delta, LAMBDA, 400.0, paraxial=paraxial)
        out = asp.forward(field)
        p_in, p_out = np.sum(np.abs(field) ** 2), np.sum(np.abs(out) ** 2)
        # The non-paraxial kernel drops evanescent waves; none exist on this grid (f_max < 1/lambda).
        assert p_out == pytest.approx(p_in, rel=1e-5)
        back = asp.backward(out)
        assert np.max(np.abs(back - field)) <= 1e-5 * np.max(np.abs(field))


def test_split_step_without_absorber_is_unitary():
    n, delta = 128, 0.8 / 256
    rng = np.random.default_rng(2)
    z, _ = screen_layout(L, 5)
    prop = SplitStepPropagator(n, delta, LAMBDA, L, z, absorber=None)
    screens = [np.exp(1j * phase_screen(n, delta, 0.2, 20.0, rng=rng)).astype(np.complex64) for _ in z]
    shifts = [tuple(rng.random(2)) for _ in z]
    field = _gaussian(n, delta, 0.05)
    out = prop.propagate(field, screens, shifts)
    assert np.sum(np.abs(out) ** 2) == pytest.approx(np.sum(np.abs(field) ** 2), rel=1e-5)


def test_substeps_keep_every_step_within_the_fresnel_limit():
    n, delta = 1024, 0.8 / 1024
    limit = fresnel_limit(n, delta, LAMBDA)
    assert limit == pytest.approx(587.3, abs=0.5)
    for num, steps in ((10, 11), (5, 10)):
        z, _ = screen_layout(L, num)
        prop = SplitStepPropagator(n, delta, LAMBDA, L, z, planner="FFTW_ESTIMATE")
        assert max(prop.step_distances) <= limit
        assert sum(prop.step_distances) == pytest.approx(L)
        assert prop.num_steps == steps


def test_sampling_errors_name_the_numbers():
    n, delta = 256, 0.8 / 256
    with pytest.raises(SamplingError, match="N delta"):
        SplitStepPropagator(n, delta, LAMBDA, L, max_step=3000.0)
    with pytest.raises(SamplingError, match="transmitter aperture radius 0.3"):
        SplitStepPropagator(n, delta, LAMBDA, L, source_radius=0.3, target_radius=0.1)
    with pytest.raises(SamplingError, match="too coarse"):
        SplitStepPropagator(64, 0.8 / 64, LAMBDA, L, source_radius=0.15, target_radius=0.14)
    assert issubclass(SamplingError, ValueError)


@pytest.mark.parametrize("placement", ["midpoint", "start"])
def test_subpixel_shift_is_an_exact_fourier_shift(placement):
    """A whole-pixel 'fractional' offset equals the rolled screen (no absorber: it sits in the field's frame)."""
    n, delta = 128, 0.8 / 256
    rng = np.random.default_rng(3)
    z, _ = screen_layout(L, 5, placement)
    prop = SplitStepPropagator(n, delta, LAMBDA, L, z, absorber=None)
    screens = [np.exp(1j * phase_screen(n, delta, 0.2, 20.0, rng=rng)).astype(np.complex64) for _ in z]
    field = _gaussian(n, delta, 0.04)
    shifted = prop.propagate(field, screens, [(0.0, 1.0), (1.0, 0.0), (0.0, 0.0), (-1.0, 1.0), (0.0, 0.0)]).copy()
    rolled = [
        np.roll(screens[0], 1, 1),
        np.roll(screens[1], 1, 0),
        screens[2],
        np.roll(screens[3], (-1, 1), (0, 1)),
        screens[4],
    ]
    ref = prop.propagate(field, rolled).copy()
    assert np.max(np.abs(shifted - ref)) <= 2e-5 * np.max(np.abs(ref))
    # A half-pixel offset lies between the neighbours: continuous in the offset.
    a = np.abs(prop.propagate(field, screens, [(0.0, 0.49)] * 5).copy()) ** 2
    b = np.abs(prop.propagate(field, screens, [(0.0, 0.51)] * 5).copy()) ** 2
    c = np.abs(prop.propagate(field, screens, [(0.0, 0.0)] * 5).copy()) ** 2
    assert np.max(np.abs(a - b)) <= 0.1 * np.max(np.abs(a - c))


def test_backends_agree_and_batches_match():
    n, delta = 128, 0.8 / 256
    rng = np.random.default_rng(4)
    z, _ = screen_layout(L, 5)
    screens = [np.exp(1j * phase_screen(n, delta, 0.2, 20.0, rng=rng)).astype(np.complex64) for _ in z]
    shifts = [tuple(rng.random(2)) for _ in z]
    fields = np.stack([_gaussian(n, delta, w) for w in (0.03, 0.05, 0.07)])
    p_fftw = SplitStepPropagator(n, delta, LAMBDA, L, z, backend="fftw")
    p_torch = SplitStepPropagator(n, delta, LAMBDA, L, z, backend="torch")
    t_screens = [p_torch.backend.asarray(s) for s in screens]
    a = p_fftw.propagate(fields, screens, shifts).copy()
    b = p_torch.backend.to_numpy(p_torch.propagate(p_torch.backend.asarray(fields), t_screens, shifts))
    assert np.max(np.abs(a - b)) <= 1e-4 * np.max(np.abs(a))
    for i in range(3):
        single = p_fftw.propagate(fields[i], screens, shifts)
        assert np.max(np.abs(single - a[i])) <= 1e-5 * np.max(np.abs(a[i]))


@pytest.mark.gpu
def test_cuda_backend_agrees_with_fftw():
    n, delta = 256, 0.8 / 256
    rng = np.random.default_rng(5)
    z, _ = screen_layout(L, 5)
    screens = [np.exp(1j * phase_screen(n, delta, 0.2, 20.0, rng=rng)).astype(np.complex64) for _ in z]
    shifts = [tuple(rng.random(2)) for _ in z]
    field = _gaussian(n, delta, 0.05)
    a = SplitStepPropagator(n, delta, LAMBDA, L, z).propagate(field, screens, shifts).copy()
    pc = SplitStepPropagator(n, delta, LAMBDA, L, z, backend="torch-cuda")
    b = pc.backend.to_numpy(pc.propagate(pc.backend.asarray(field), [pc.backend.asarray(s) for s in screens], shifts))
    assert np.max(np.abs(a - b)) <= 1e-4 * np.max(np.abs(a))


# --- turbulence statistics ----------------------------------------------------------------


def _plane_wave_runs(n, delta, cn2, num_screens, realizations, seed, subharmonics, L0=math.inf):
    """Plane waves through periodic screens without absorber (exact on a periodic grid)."""
    z, dz = screen_layout(L, num_screens)
    r0s = screen_r0(cn2, LAMBDA, dz)
    prop = SplitStepPropagator(n, delta, LAMBDA, L, z, absorber=None)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(realizations):
        screens = [
            np.exp(1j * phase_screen(n, delta, r0, L0, subharmonics=subharmonics, rng=rng)).astype(np.complex64)
            for r0 in r0s
        ]
        out.append(prop.propagate(np.ones((n, n), np.complex64), screens).copy())
    return np.array(out)


def _scintillation_index(fields: np.ndarray) -> float:
    i = np.abs(fields) ** 2
    return float(np.mean(i**2) / np.mean(i) ** 2 - 1)


def test_plane_wave_scintillation_matches_rytov_weak():
    """sigma_I^2 of a plane wave vs Rytov sigma_R^2 = 1.23 Cn2 k^7/6 L^11/6 = 0.1 (weak), within 20%."""
    cn2 = 0.1 / rytov_variance_plane(1.0, LAMBDA, L)  # sigma_R^2 is linear in Cn2
    fields = _plane_wave_runs(256, 0.8 / 256, cn2, 10, 12, seed=7, subharmonics=0)
    ratio = _scintillation_index(fields) / 0.1
    assert abs(ratio - 1) <= 0.20, ratio


def _coherence_r0(fields: np.ndarray, delta: float, L0: float, guess: float) -> float:
    """r0 fitted to the plane wave's coherence factor |mu(r)| = exp(-D(r)/2), D the von Karman form."""
    n = fields.shape[-1]
    c = slice(n // 4, 3 * n // 4)
    lags = np.arange(2, 40)
    mu = []
    for k in lags:
        a = fields[:, c, c]
        bx = fields[:, c, n // 4 + k : 3 * n // 4 + k]
        by = fields[:, n // 4 + k : 3 * n // 4 + k, c]
        g = 0.5 * (np.mean(a * np.conj(bx)) + np.mean(a * np.conj(by))) / np.mean(np.abs(a) ** 2)
        mu.append(abs(g))
    d_wave = -2 * np.log(np.array(mu))
    r = lags * delta
    use = (d_wave > 0.3) & (d_wave < 8)

    def misfit(r0: float) -> float:
        return float(np.sum(np.log(d_wave[use] / structure_function_theory(r[use], r0, L0)) ** 2))

    from scipy.optimize import minimize_scalar

    return float(minimize_scalar(misfit, bounds=(guess / 3, guess * 3), method="bounded").x)


def test_r0_recovered_from_coherence_factor():
    """Cn2 = 1e-15 (r0 = 7.6 cm): r0 from the simulated plane-wave coherence factor within 10%."""
    cn2, L0, delta = 1e-15, 50.0, 0.8 / 256
    fields = _plane_wave_runs(256, delta, cn2, 10, 6, seed=8, subharmonics=3, L0=L0)
    r0_true = r0_plane(cn2, LAMBDA, L)
    r0_fit = _coherence_r0(fields, delta, L0, r0_true)
    assert abs(r0_fit / r0_true - 1) <= 0.10, (r0_fit, r0_true)


@pytest.mark.slow
@pytest.mark.parametrize("sigma2", [0.05, 0.2])
def test_plane_wave_scintillation_fine_grid(sigma2):
    """512 / 0.8 m grid, 10 screens, 24 realizations: sigma_I^2 vs sigma_R^2 (weak regime) within 20%."""
    cn2 = sigma2 / rytov_variance_plane(1.0, LAMBDA, L)
    fields = _plane_wave_runs(512, 0.8 / 512, cn2, 10, 24, seed=17, subharmonics=0)
    ratio = _scintillation_index(fields) / sigma2
    assert abs(ratio - 1) <= 0.20, ratio


@pytest.mark.slow
@pytest.mark.parametrize("cn2", [5e-16, 1.5e-15])
def test_r0_recovered_fine_grid(cn2):
    L0, delta = 50.0, 0.8 / 512
    fields = _plane_wave_runs(512, delta, cn2, 10, 12, seed=18, subharmonics=3, L0=L0)
    r0_true = r0_plane(cn2, LAMBDA, L)
    r0_fit = _coherence_r0(fields, delta, L0, r0_true)
    assert abs(r0_fit / r0_true - 1) <= 0.10, (r0_fit, r0_true)


@pytest.mark.slow
def test_vacuum_gaussian_paper_grid():
    n, delta = 1024, 0.8 / 1024
    z, _ = screen_layout(L, 10)
    prop = SplitStepPropagator(n, delta, LAMBDA, L, z)
    out = prop.propagate(_gaussian(n, delta, 0.02))
    i_num = np.abs(out) ** 2
    i_ref = np.abs(_gaussian_at(n, delta, 0.02, L)) ** 2
    assert np.max(np.abs(i_num - i_ref)) / i_ref.max() <= 1e-3
