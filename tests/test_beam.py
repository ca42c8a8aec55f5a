"""The power-beaming rig (plant/beam.py): description, metric bounds, J_vac, determinism, batches, timing."""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import numpy as np
import pytest
from pydantic import ValidationError

from plant.beam import PRESETS, BeamConfig, BeamRig, make_beam_rig, preset_config
from plant.propagation import SamplingError
from plant.pva import cached_vacuum_optimum
from plant.rig import Measurement, RigState
from plant.turbulence import ExtrudedScreen, FrozenFlowScreen, Wind
from protocol.messages import CommandKind, TimingMode

# A small grid that keeps the paper's geometry: 128 x 128 over 0.64 m (delta = 5 mm, PVA 40 x 40).
TINY = {"grid_size": 128, "grid_extent_m": 0.64}


def _tiny(**kw) -> BeamRig:
    rig = make_beam_rig("fast", **{**TINY, **kw})
    rig.setup()
    return rig


@pytest.fixture(scope="module")
def vacuum_rig(tmp_path_factory) -> BeamRig:
    """The vacuum rig, its J_vac optimizer run cold: an empty cache before set-up, one entry after."""
    cache = tmp_path_factory.mktemp("cold-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("POWERBEAM_CACHE", str(cache))
        rig = _tiny(turbulence=False)
    assert [p.suffix for p in (cache / "vacuum").iterdir()] == [".json"]
    return rig


@pytest.fixture(scope="module")
def rig() -> BeamRig:
    return _tiny(seed=3)


def _random_controls(rig: BeamRig, count: int, seed: int) -> np.ndarray:
    lo, hi = rig.lower_limits, rig.upper_limits
    return np.random.default_rng(seed).uniform(lo, hi, (count, lo.size))


def test_description(rig):
    d = rig.describe()
    assert d.num_channels == 57 and d.timing_mode is TimingMode.LOCKSTEP
    assert d.channels[0].name == "piston_00" and d.channels[0].unit == "rad"
    assert d.channels[19].name == "tilt_x_00" and d.channels[19].unit == "rad/m"
    assert d.channels[56].name == "tilt_y_18"
    assert all(c.min == -c.max and c.safe == 0.0 for c in d.channels)
    assert d.image.width == d.image.height == 40 and d.image.pixel_pitch_m == pytest.approx(0.005)
    assert d.image.origin_x_m == pytest.approx(-0.1 + 0.0025)
    g = d.geometry
    assert len(g.subaperture_x_m) == 19 and g.subaperture_diameter_m == 0.06 and g.beamlet_radius_m == 0.027
    assert g.controls_per_subaperture == 3 and g.aperture_diameter_m == pytest.approx(0.30)
    assert g.wavelength_m == 1.064e-6 and g.distance_m == 5000.0
    assert d.time_step_s == 5e-5 and d.metric == "smooth_strehl"
    assert d.config["grid_size"] == 128 and d.seed == 3
    assert BeamConfig(**json.loads(d.config_json)) == rig.config


def test_presets():
    assert set(PRESETS) >= {"paper", "fast"}
    paper = preset_config("paper")
    assert (paper.grid_size, paper.grid_extent_m, paper.num_screens, paper.cn2) == (1024, 0.8, 10, 1e-15)
    assert (paper.distance_m, paper.wavelength_m, paper.time_step_s) == (5000.0, 1.064e-6, 5e-5)
    desc = BeamRig(paper).describe()  # cheap: no set-up before configure()
    assert desc.num_channels == 57 and desc.image.width == 256
    assert BeamRig(preset_config("fast")).describe().image.width == 64
    with pytest.raises(ValueError, match="unknown preset"):
        preset_config("nope")


def test_config_validation():
    with pytest.raises(ValidationError, match="Cn2"):
        BeamConfig(cn2=2e-15)
    with pytest.raises(ValidationError, match="wind speed"):
        BeamConfig(wind_speed_m_s=7.0)
    with pytest.raises(ValidationError, match="num_screens"):
        BeamConfig(num_screens=4)
    with pytest.raises(ValidationError, match="entries"):
        BeamConfig(wind_speed_m_s=[5.0, 4.0])
    with pytest.raises(ValidationError, match="multiple of 90"):
        BeamConfig(screens="infinite", wind_direction_deg=30.0)
    with pytest.raises(ValidationError, match="extra"):
        BeamConfig(bogus=1)
    with pytest.raises(SamplingError):
        make_beam_rig("fast", grid_size=128, grid_extent_m=0.8)  # 6.25 mm pixels: tilt limit undersampled


def test_vacuum_optimum_gives_unit_metric(vacuum_rig):
    """eq. (Jvac): J = 1 at the optimizer's control (1e-3), and no perturbation does better."""
    u = vacuum_rig.vacuum_control
    j, image = vacuum_rig.measure(u, 0.0)
    assert j == pytest.approx(1.0, abs=1e-3)
    assert image.dtype == np.float32 and image.shape == (40, 40)
    # Both starts (flat phase, lens) reach the same optimum: the *worst* of them within 1e-3 of J_vac (the
    # best is J_vac by construction), and the optimum is no worse than the lens control it started from.
    assert min(vacuum_rig.vacuum_starts) == pytest.approx(vacuum_rig.j_vac, rel=1e-3)
    lens_metric, _ = vacuum_rig.measure(vacuum_rig.fiber.focus_control(1.064e-6, 5000.0), 0.0)
    assert lens_metric <= 1.0 + 1e-9
    rng = np.random.default_rng(4)
    scale = np.r_[np.full(19, 0.05), np.full(38, 1.0)]
    for _ in range(5):
        assert vacuum_rig.measure(u + rng.normal(0, 1, 57) * scale, 0.0)[0] <= 1.0 + 1e-6
    # The optimum is close to the piecewise lens of section 2.6 (tilts towards the axis).
    lens = vacuum_rig.fiber.focus_control(1.064e-6, 5000.0)
    np.testing.assert_allclose(u[19:], lens[19:], atol=0.05 * np.abs(lens[19:]).max())


def test_metric_bounds_random_commands(rig, vacuum_rig):
    controls = _random_controls(rig, 8, seed=5)
    for r in (rig, vacuum_rig):
        for i, c in enumerate(controls):
            j, img = r.measure(c, i * 1e-3)
            assert 0.0 <= j <= 1.0
            assert np.all(img >= 0)


def test_image_is_pva_intensity(vacuum_rig):
    """Image in W/m^2: its sum times the pixel area is the power on the PVA (<= 1 W transmitted)."""
    j, img = vacuum_rig.measure(vacuum_rig.vacuum_control, 0.0)
    power = float(img.sum()) * 0.005**2
    assert 0.5 < power <= 1.0


def test_same_seed_same_frames_and_batch_matches():
    a, b = _tiny(seed=11), _tiny(seed=11)
    c = _tiny(seed=12)
    controls = _random_controls(a, 3, seed=6)
    for i, u in enumerate(controls):
        t = i * 5e-5
        ja, ia = a.measure(u, t)
        jb, ib = b.measure(u, t)
        assert ja == jb and np.array_equal(ia, ib)
    assert not np.array_equal(a.measure(controls[0], 0.0)[1], c.measure(controls[0], 0.0)[1])
    jbatch, ibatch = a.measure_batch(controls, 1e-3)
    for i, u in enumerate(controls):
        j, im = a.measure(u, 1e-3)
        assert jbatch[i] == pytest.approx(j, rel=1e-5)
        np.testing.assert_allclose(ibatch[i], im, rtol=1e-4, atol=1e-5 * im.max())


@pytest.mark.parametrize("screens", ["periodic", "infinite"])
def test_screen_position_is_a_pure_function_of_time(screens):
    """Frames at t agree whether the rig stepped there (with half-step probes) or jumped."""
    dt = 5e-5
    stepped, jumped = _tiny(screens=screens, seed=21), _tiny(screens=screens, seed=21)
    u = stepped.vacuum_control
    for i in range(40):
        stepped.measure(u, (i + 0.5) * dt)
        stepped.measure(u, (i + 1) * dt)
    stepped.measure(u, 40.5 * dt)  # probe after
    j1, im1 = stepped.measure(u, 40 * dt)  # half a step back
    j2, im2 = jumped.measure(u, 40 * dt)
    assert j1 == j2 and np.array_equal(im1, im2)
    # The turbulence evolves: a frame 20 ms later differs.
    assert stepped.measure(u, 0.02)[0] != j1


@pytest.mark.parametrize("screens", ["periodic", "infinite"])
def test_wind_moves_frames_continuously_across_a_pixel(screens):
    """Frames are continuous where the wind offset crosses an integer pixel (the window moves by one cell and
    the sub-pixel Fourier shift wraps from ~1 to 0): a sign error in either part jumps by ~2 px there."""
    rig = _tiny(screens=screens, seed=3)
    u, delta = rig.vacuum_control, rig.delta
    t_px = delta / 5.0  # one pixel of offset at the default 5 m/s
    t = 10 * t_px
    eps = 1e-3 * t_px
    _, before = rig.measure(u, t - eps)
    _, after = rig.measure(u, t + eps)
    _, near = rig.measure(u, t - 0.1 * t_px)
    _, far = rig.measure(u, t + 0.1 * t_px)
    across, tenth = np.abs(after - before).max(), np.abs(far - near).max()
    assert tenth > 0 and across < 0.05 * tenth, (across, tenth)


@pytest.mark.parametrize("direction,axis", [(0.0, 1), (90.0, 0), (180.0, 1), (270.0, 0)])
def test_wind_moves_the_screen_downwind(direction, axis):
    """Frozen flow phi(x, t) = phi_screen(x - v t): after 3 pixels of wind the lab window is the first one
    moved 3 cells downwind (+x for 0 deg, +y for 90 deg), for the periodic and the infinite screen."""
    n, delta = 32, 0.005
    wind = Wind(5.0, direction)
    sign = 1 if direction in (0.0, 90.0) else -1
    t = (3 + sign * 1e-6) * delta / 5.0  # an offset of 3 px and a fraction of 1e-6 px (floor of -2.999999 is -3)
    screens = (FrozenFlowScreen((64, 64), n, delta, 0.05, wind, rng=1),
               ExtrudedScreen(n, delta, 0.05, wind, 10.0, rng=1))
    for screen in screens:
        w0 = np.array(screen.window(0.0)[0])
        w1, frac = screen.window(t)
        moved = np.roll(np.array(w1), -3 * sign, axis=axis)
        keep = [slice(None), slice(None)]
        keep[axis] = slice(0, n - 3) if sign > 0 else slice(3, n)
        assert np.array_equal(moved[tuple(keep)], w0[tuple(keep)]), type(screen).__name__
        assert max(frac) < 1e-5 and not np.array_equal(np.array(w1), w0)


def test_backends_agree(rig):
    t_rig = _tiny(seed=3, backend="torch")
    for i, u in enumerate(_random_controls(rig, 2, seed=7)):
        ja, ia = rig.measure(u, i * 1e-3)
        jb, ib = t_rig.measure(u, i * 1e-3)
        assert jb == pytest.approx(ja, rel=1e-4)
        assert np.max(np.abs(ia - ib)) <= 1e-4 * ia.max()


def test_rig_lifecycle_lockstep():
    r = make_beam_rig("fast", **TINY, seed=2)
    with r:
        assert r.state is RigState.ACTIVE
        u = np.zeros(57)
        r.apply_command(u, CommandKind.APPLY)
        m0 = r.read()
        r.apply_command(u, CommandKind.APPLY)
        r.apply_command(u + 0.1, CommandKind.MEASURE)
        probe = r.read()
        assert isinstance(m0, Measurement) and m0.sim_time_s == 0.0
        assert probe.sim_time_s == pytest.approx(1.5 * 5e-5)  # half a step after the 2nd APPLY (t = dt)
        assert probe.image.shape == (40, 40)
    assert r.state is RigState.FINALIZED


_DENORMALS = """
import sys
import numpy as np
from plant.denormals import flush_denormals
tiny = np.full(4, 1e-37, np.float32)  # normal: the smallest normal float32 is 1.18e-38
denormal = np.full(4, 1, np.uint32).view(np.float32)  # the smallest denormal float32, 1.4e-45
bits = lambda a: a.view(np.uint32)  # with DAZ on, a float comparison reads a denormal as 0: compare bits
assert bits(tiny * np.float32(1e-3)).all() and bits(denormal * np.float32(1e30)).all()  # a fresh process
flush_denormals()
assert not bits(tiny * np.float32(1e-3)).any(), "FTZ: a denormal result is not zero"
assert not bits(denormal * np.float32(1e30)).any(), "DAZ: a denormal input is not read as zero"
print("torch" in sys.modules)
"""


@pytest.mark.skipif(not (sys.platform == "linux" and platform.machine() == "x86_64"), reason="x86-64 Linux only")
def test_denormals_are_flushed_without_importing_torch() -> None:
    """The plant's flush-to-zero (fields decaying in the absorber: a fast frame 35x slower without it) takes
    effect in the calling thread, results (FTZ) and inputs (DAZ), and costs a plant process no torch import."""
    out = subprocess.run([sys.executable, "-c", _DENORMALS], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_vacuum_cache_roundtrip(tmp_path, monkeypatch):
    monkeypatch.setenv("POWERBEAM_CACHE", str(tmp_path))
    calls = []

    def compute():
        calls.append(1)
        return 0.5, np.arange(3.0), [0.5]

    key = {"a": 1}
    assert cached_vacuum_optimum(key, compute)[0] == 0.5
    j, u, _ = cached_vacuum_optimum(key, compute)
    assert len(calls) == 1 and j == 0.5 and np.array_equal(u, np.arange(3.0))
    for f in (tmp_path / "vacuum").iterdir():
        f.write_text("{not json")
    assert cached_vacuum_optimum(key, compute)[0] == 0.5 and len(calls) == 2


@pytest.mark.slow
def test_paper_preset_vacuum_optimum_and_frames():
    """The paper's grid: J = 1 at the vacuum optimum (1e-3), frames of 256 x 256, 0 <= J <= 1."""
    vac = make_beam_rig("paper", turbulence=False)
    vac.setup()
    assert vac.measure(vac.vacuum_control, 0.0)[0] == pytest.approx(1.0, abs=1e-3)
    rig = make_beam_rig("paper", duration_s=0.2)
    rig.setup()
    j, img = rig.measure(vac.vacuum_control, 0.1)
    assert img.shape == (256, 256) and 0 <= j <= 1


@pytest.mark.slow
def test_paper_preset_infinite_screens():
    rig = make_beam_rig("paper", screens="infinite", wind_speed_m_s=6.0, num_screens=6)
    rig.setup()
    j, img = rig.measure(np.zeros(57), 0.05)
    assert 0 <= j <= 1 and img.shape == (256, 256)


@pytest.mark.gpu
def test_cuda_rig_matches_fftw():
    a = _tiny(seed=3)
    b = _tiny(seed=3, backend="torch-cuda")
    u = a.vacuum_control
    ja, ia = a.measure(u, 1e-3)
    jb, ib = b.measure(u, 1e-3)
    assert jb == pytest.approx(ja, rel=1e-4)
    assert np.max(np.abs(ia - ib)) <= 1e-4 * ia.max()
