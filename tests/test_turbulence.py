"""Validation of the phase screens (the plant/turbulence package) against their exact discrete expectation and theory.

Tolerances: docs physics reference (shared/reference/physics.md). Fixed seeds throughout.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.turbulence import (
    ExtrudedScreen,
    FrozenFlowScreen,
    InfiniteScreen,
    Wind,
    expected_structure_function,
    periodic_screen_shape,
    phase_screen,
    r0_plane,
    r0_spherical,
    rytov_variance_plane,
    screen_layout,
    screen_r0,
    split_offset,
    structure_function_theory,
    von_karman_covariance,
)

LAMBDA = 1.064e-6


def _sf_circular(ph: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """Structure function of a periodic screen along x and y (circular differences), averaged."""
    return np.array(
        [0.5 * (np.mean((np.roll(ph, -k, 1) - ph) ** 2) + np.mean((np.roll(ph, -k, 0) - ph) ** 2)) for k in lags]
    )


def _sf_open(ph: np.ndarray, lags: np.ndarray, axes=(0, 1)) -> np.ndarray:
    out = []
    for k in lags:
        vals = []
        if 1 in axes:
            vals.append(np.mean((ph[:, k:] - ph[:, :-k]) ** 2))
        if 0 in axes:
            vals.append(np.mean((ph[k:] - ph[:-k]) ** 2))
        out.append(np.mean(vals))
    return np.array(out)


def test_fft_screen_matches_its_discrete_expectation():
    """FFT-only screens: 64 screens, r <= G/8, within 5% of sum_k 2 Phi df^2 (1 - cos)."""
    n, delta, r0, L0 = 128, 0.8 / 256, 0.1, 20.0
    lags = np.array([1, 2, 4, 8, 16])
    rng = np.random.default_rng(11)
    acc = np.zeros(lags.size)
    for _ in range(64):
        acc += _sf_circular(phase_screen(n, delta, r0, L0, subharmonics=0, rng=rng), lags)
    ratio = acc / 64 / expected_structure_function(lags * delta, n, delta, r0, L0, subharmonics=0)
    assert np.all(np.abs(ratio - 1) < 0.05), ratio


def test_subharmonic_screen_matches_its_discrete_expectation():
    """With 3 subharmonic levels (low orders have few degrees of freedom: 300 screens), r <= G/8, 5%."""
    n, delta, r0, L0 = 128, 0.8 / 256, 0.1, 20.0
    lags = np.array([1, 2, 4, 8, 16])
    rng = np.random.default_rng(12)
    acc = np.zeros(lags.size)
    for _ in range(300):
        acc += _sf_open(phase_screen(n, delta, r0, L0, subharmonics=3, rng=rng), lags)
    ratio = acc / 300 / expected_structure_function(lags * delta, n, delta, r0, L0, subharmonics=3)
    assert np.all(np.abs(ratio - 1) < 0.05), ratio


def test_aliased_fft_screen_matches_its_discrete_expectation():
    """The infinite screen's start (PSD folded over 4 aliases): 64 screens within 5% of the folded sum.

    Folding raises D(1 px) by 10% over the band-limited screen, so ignoring ``aliases`` fails this.
    """
    n, delta, r0, L0 = 128, 0.8 / 256, 0.1, 20.0
    lags = np.array([1, 2, 4, 8, 16])
    rng = np.random.default_rng(13)
    acc = np.zeros(lags.size)
    for _ in range(64):
        acc += _sf_circular(phase_screen(n, delta, r0, L0, subharmonics=0, rng=rng, aliases=4), lags)
    expected = expected_structure_function(lags * delta, n, delta, r0, L0, subharmonics=0, aliases=4)
    assert expected[0] > 1.08 * expected_structure_function(delta, n, delta, r0, L0, subharmonics=0)[0]
    ratio = acc / 64 / expected
    assert np.all(np.abs(ratio - 1) < 0.05), ratio


@pytest.mark.parametrize(("L0", "l0", "subharmonics", "aliases"), [(math.inf, 0.0, 0, 0), (50.0, 0.0, 3, 4),
                                                                   (20.0, 0.004, 2, 1)])
def test_screens_scale_as_r0_to_the_minus_five_sixths(L0, l0, subharmonics, aliases):
    """Same random numbers, r0 doubled: the screen is exactly 2^(-5/6) times the first (Phi ~ r0^(-5/3)), whichever
    was generated first. The amplitude of the FFT grid is shared between screens of the same parameters, so this
    also catches a shared amplitude that ignores r0 (or any other parameter: the other cases differ)."""
    n, delta = (96, 80), 0.01
    first = {r0: phase_screen(n, delta, r0, L0, l0, subharmonics, rng=5, aliases=aliases) for r0 in (0.05, 0.1)}
    again = {r0: phase_screen(n, delta, r0, L0, l0, subharmonics, rng=5, aliases=aliases) for r0 in (0.1, 0.05)}
    for r0 in (0.05, 0.1):
        np.testing.assert_array_equal(first[r0], again[r0])
    np.testing.assert_allclose(first[0.1], 2.0 ** (-5.0 / 6.0) * first[0.05], rtol=1e-12, atol=1e-12)
    other = phase_screen(n, delta, 0.05, L0, l0, subharmonics, rng=5, aliases=aliases + 1)
    assert np.abs(other - first[0.05]).max() > 1e-6 * np.abs(first[0.05]).max()  # folded power: ~1e-4 of it


def test_extruded_rows_match_von_karman_theory():
    """Only the extruded rows (2N after the start), along and across rows, 1-16 px, against the von Karman
    structure function itself (not the generator's expectation), within 8%.

    Measured (80 screens of 64^2, 128 rows each): along rows 1.01-1.02, across rows 1.01-1.05.
    """
    n, delta, r0, L0, reps = 64, 0.01, 0.1, 10.0, 80
    lags = np.array([1, 2, 4, 8, 16])
    along = np.zeros(lags.size)
    across = np.zeros(lags.size)
    for seed in range(reps):
        rows = InfiniteScreen(n, delta, r0, L0, rng=500 + seed).advance(2 * n)
        along += _sf_open(rows, lags, axes=(1,))
        across += _sf_open(rows, lags, axes=(0,))
    theory = structure_function_theory(lags * delta, r0, L0)
    for name, measured in (("along", along), ("across", across)):
        ratio = measured / reps / theory
        assert np.all(np.abs(ratio - 1) < 0.08), (name, ratio)


def test_bias_against_von_karman_matches_reference_table():
    """Exact generator bias for 1024 / 0.8 m, r0 = 0.2 m, L0 = 50 m vs physics.md's table (r <= G/2)."""
    n, delta, r0, L0 = 1024, 0.8 / 1024, 0.2, 50.0
    r = np.array([0.006, 0.05, 0.10, 0.20, 0.40])
    theory = structure_function_theory(r, r0, L0)
    fft_only = expected_structure_function(r, n, delta, r0, L0, subharmonics=0) / theory
    with_sh = expected_structure_function(r, n, delta, r0, L0, subharmonics=3) / theory
    np.testing.assert_allclose(fft_only, [0.85, 0.68, 0.57, 0.43, 0.22], atol=0.015)
    np.testing.assert_allclose(with_sh, [0.98, 0.95, 0.93, 0.90, 0.85], atol=0.015)


def test_theory_limits():
    r = np.array([0.01, 0.05])
    np.testing.assert_allclose(structure_function_theory(r, 0.1), 6.8839 * (r / 0.1) ** (5 / 3), rtol=1e-4)
    # von Karman tends to Kolmogorov for r << L0, with the leading correction 1 - 1.485 (r/L0)^1/3.
    vk = structure_function_theory(np.array([1e-3]), 0.1, 1e4)
    np.testing.assert_allclose(vk, 6.8839 * (1e-3 / 0.1) ** (5 / 3) * (1 - 1.485 * 1e-7 ** (1 / 3)), rtol=1e-3)
    # The Hankel integral with a tiny inner scale reproduces the closed form, up to the PSD's
    # rounded coefficient 0.023 (the exact one is 0.02290).
    integral = structure_function_theory(r, 0.1, 50.0, 1e-7)
    closed = structure_function_theory(r, 0.1, 50.0)
    np.testing.assert_allclose(integral / closed, 0.023 / 0.022896, rtol=2e-3)
    # An inner scale lowers D at small r.
    assert structure_function_theory(np.array([0.002]), 0.1, 50.0, 0.01)[0] < closed[0] * (0.002 / 0.01) ** (5 / 3)
    assert von_karman_covariance(0.0, 0.1, 50.0) > von_karman_covariance(0.1, 0.1, 50.0) > 0


def test_path_r0_and_rytov_match_scenario_table():
    """physics.md's table: Cn2 = 1e-15 gives r0 7.6 / 13.6 cm, sigma_R^2 = 0.59, screens 30.2 / 19.9 cm."""
    assert r0_plane(1e-15, LAMBDA, 5000) == pytest.approx(0.076, abs=0.001)
    assert r0_spherical(1e-15, LAMBDA, 5000) == pytest.approx(0.136, abs=0.001)
    assert r0_spherical(1e-15, LAMBDA, 5000) / r0_plane(1e-15, LAMBDA, 5000) == pytest.approx(1.80, abs=0.01)
    assert rytov_variance_plane(1e-15, LAMBDA, 5000) == pytest.approx(0.59, abs=0.01)
    for num, expected in ((10, 0.302), (5, 0.199)):
        _, dz = screen_layout(5000, num)
        r0s = screen_r0(1e-15, LAMBDA, dz)
        assert r0s[0] == pytest.approx(expected, abs=0.002)
        assert np.sum(r0s ** (-5 / 3)) == pytest.approx(r0_plane(1e-15, LAMBDA, 5000) ** (-5 / 3), rel=1e-12)
    z, _ = screen_layout(5000, 10)
    np.testing.assert_allclose(z, 250 + 500 * np.arange(10))


def _strip(n: int, seed: int, extra: int, **kw) -> tuple[np.ndarray, InfiniteScreen]:
    s = InfiniteScreen(n, 0.01, 0.1, 10.0, rng=seed, **kw)
    initial = s.phase.copy()
    rows = s.advance(extra)
    return np.vstack([initial, rows]), s


def test_infinite_screen_is_stationary():
    """After extruding 2N rows the window's structure function matches the initial (FFT + SH) one within 10%."""
    n, reps = 64, 60
    lags = np.array([1, 2, 4, 8, 16])
    first = np.zeros(lags.size)
    last = np.zeros(lags.size)
    for seed in range(reps):
        strip, _ = _strip(n, 100 + seed, 2 * n)
        first += _sf_open(strip[:n], lags)
        last += _sf_open(strip[-n:], lags)
    ratio = last / first
    assert np.all(np.abs(ratio - 1) < 0.10), ratio


def test_infinite_screen_has_no_seam():
    """Along the extrusion axis, differences straddling the initial/new boundary match those elsewhere (10%).

    Measured (150 screens of 64^2): across / mean(initial, extruded) = 0.99, 0.96, 0.94, 0.92 at 1, 2, 4, 8 px.
    """
    n, reps = 64, 150
    lags = [1, 2, 4, 8]
    across = np.zeros(len(lags))
    inside = np.zeros(len(lags))
    initial = np.zeros(len(lags))
    for seed in range(reps):
        strip, _ = _strip(n, 1000 + seed, 2 * n)
        for i, k in enumerate(lags):
            # Pairs (n - j, n - j + k), j = 1..k, each contains one initial and one extruded row.
            across[i] += np.mean([(strip[n - j + k] - strip[n - j]) ** 2 for j in range(1, k + 1)])
            inside[i] += np.mean((strip[n + k :] - strip[n : 3 * n - k]) ** 2)
            initial[i] += np.mean((strip[k:n] - strip[: n - k]) ** 2)
    # Straddling pairs see half the initial (FFT + SH, ~5% low in low orders) and half the
    # extruded statistics; a seam would show as a departure from that mean.
    ratio = across / (0.5 * (initial + inside))
    assert np.all(np.abs(ratio - 1) < 0.10), ratio


def test_infinite_screen_ring_keeps_history():
    s = InfiniteScreen(32, 0.01, 0.1, 10.0, rng=3)
    rows = s.advance(100)
    np.testing.assert_array_equal(s.phase, rows[-32:])
    assert s.rows_added == 100


def test_wind_axis_components_are_exact():
    assert Wind(5.0, 180.0).velocity == (0.0, -5.0)
    assert Wind(5.0, 90.0).velocity == (5.0, 0.0)
    vy, vx = Wind(2.0, 30.0).velocity
    assert vy == pytest.approx(1.0) and vx == pytest.approx(math.sqrt(3))


def test_frozen_flow_moves_by_whole_pixels_and_fractions():
    n, delta = 32, 0.01
    wind = Wind(2.0, 0.0)
    shape = periodic_screen_shape(n, delta, wind, duration_s=0.5)
    assert shape[0] == n and shape[1] >= n + 100
    s = FrozenFlowScreen(shape, n, delta, 0.1, wind, 10.0, rng=5)
    w0, f0 = s.window(0.0)
    w1, f1 = s.window(delta / 2.0)  # exactly one pixel later
    assert f0 == (0.0, 0.0) and f1 == (0.0, 0.0)
    np.testing.assert_array_equal(w1[:, 1:], w0[:, :-1])  # frozen flow: content moves downwind (+x)
    _, f = s.window(0.25 * delta / 2.0)
    assert f == (0.0, pytest.approx(0.25))


def _interior(shift: int, axis: int, n: int):
    """Index of the part of a window rolled by ``shift`` that did not wrap."""
    sl = slice(shift, None) if shift >= 0 else slice(None, n + shift)
    return (slice(None), sl) if axis == 1 else (sl, slice(None))


@pytest.mark.parametrize("direction", [0.0, 90.0, 180.0, 270.0])
def test_extruded_screen_is_a_pure_function_of_time(direction):
    n, delta = 32, 0.01
    wind = Wind(3.0, direction)
    a = ExtrudedScreen(n, delta, 0.1, wind, 10.0, rng=np.random.default_rng(9), retain=3)
    b = ExtrudedScreen(n, delta, 0.1, wind, 10.0, rng=np.random.default_rng(9), retain=3)
    dt = 0.004  # 1.2 px per step
    for i in range(200):
        a.window(i * dt)
        a.window((i + 0.5) * dt)
    wa, fa = a.window(200 * dt)
    wa = wa.copy()
    a.window(199.5 * dt)  # half a step back stays legal
    wb, fb = b.window(200 * dt)  # one big jump: same rows
    np.testing.assert_array_equal(wa, wb)
    assert fa == fb
    # Frozen flow 1.5 pixels later: content moved by the change of the integer offset.
    t0 = 200 * dt
    t1 = t0 + delta / 2.0
    w0 = b.window(t0)[0].copy()
    w1 = b.window(t1)[0]
    axis = 1 if direction in (0.0, 180.0) else 0
    off0 = split_offset(wind.offset_px(t0, delta)[axis])[0]
    off1 = split_offset(wind.offset_px(t1, delta)[axis])[0]
    assert off1 != off0
    keep = _interior(off1 - off0, axis, n)
    np.testing.assert_array_equal(w1[keep], np.roll(w0, off1 - off0, axis=axis)[keep])
    with pytest.raises(ValueError, match="before"):
        b.window(0.0)


def test_extruded_screen_rejects_oblique_wind():
    with pytest.raises(ValueError, match="multiple of 90"):
        ExtrudedScreen(32, 0.01, 0.1, Wind(3.0, 45.0), 10.0, rng=1)


@pytest.mark.slow
def test_subharmonic_screen_paper_grid_bias_monte_carlo():
    """Monte Carlo at the paper's grid: 50 screens 1024 / 0.8 m vs exact expectation within 5% (r <= G/8)."""
    n, delta, r0, L0 = 1024, 0.8 / 1024, 0.2, 50.0
    lags = np.array([8, 32, 64, 128])
    rng = np.random.default_rng(21)
    acc = np.zeros(lags.size)
    for _ in range(50):
        acc += _sf_open(phase_screen(n, delta, r0, L0, subharmonics=3, rng=rng), lags)
    ratio = acc / 50 / expected_structure_function(lags * delta, n, delta, r0, L0, subharmonics=3)
    assert np.all(np.abs(ratio - 1) < 0.05), ratio


def test_infinite_screen_stationary_large():
    """n = 256 with the far-row stencil: 4N rows later the structure function holds within 10% (r <= G/4).

    About 2 s, in the fast suite: the stencil of far rows only exists at this size.
    """
    n, reps = 256, 8
    lags = np.array([1, 4, 16, 64])
    first = np.zeros(lags.size)
    last = np.zeros(lags.size)
    for seed in range(reps):
        s = InfiniteScreen(n, 0.8 / 1024, 0.2, 50.0, rng=300 + seed)
        first += _sf_open(s.phase, lags)
        s.advance(4 * n)
        last += _sf_open(s.phase, lags)
    ratio = last / first
    assert np.all(np.abs(ratio - 1) < 0.10), ratio
