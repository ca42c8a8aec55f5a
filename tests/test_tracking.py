"""Tracking rig (paper section 3.1): image (I), metric (M), trajectories, lifecycle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant import spot
from plant.rig import RigError, RigState
from plant.scenarios import ScenarioError, make_rig
from plant.tracking import TrackingConfig, TrackingRig
from protocol.messages import CommandKind


def test_metric_matches_closed_form() -> None:
    rig = TrackingRig()
    rng = np.random.default_rng(0)
    for _ in range(20):
        u, t = rng.uniform(-2, 2, 2), rng.uniform(0, 300)
        assert rig.measure(u, t)[0] == pytest.approx(rig.analytic_metric(u, t), abs=1e-9)


def test_centred_spot_has_unit_metric_and_none_gives_042() -> None:
    rig = TrackingRig()
    t = 37.0
    x, y = rig.trajectory.position(t)
    assert rig.measure(np.array([x, y]), t)[0] == pytest.approx(1.0, abs=1e-9)
    assert rig.measure(np.zeros(2), t)[0] == pytest.approx(np.exp(-1 / 1.16), abs=1e-9)  # 0.422


def test_image_is_the_gaussian_spot_of_equation_I() -> None:
    rig = TrackingRig()
    u = np.array([0.3, -0.2])
    _, image = rig.measure(u, 0.0)
    assert image.dtype == np.float32 and image.shape == (256, 256)
    x_t, y_t = rig.trajectory.position(0.0)
    xx, yy = np.meshgrid(rig.axis, rig.axis)  # rows are y
    expected = np.exp(-((xx - x_t + u[0]) ** 2 + (yy - y_t + u[1]) ** 2) / 0.4**2)
    assert np.max(np.abs(image - expected)) < 1e-6
    row, col = np.unravel_index(np.argmax(image), image.shape)
    assert abs(rig.axis[col] - (x_t - u[0])) < rig.pixel_pitch and abs(rig.axis[row] - (y_t - u[1])) < rig.pixel_pitch


def test_image_keeps_every_pixel_of_the_spot_to_its_cut() -> None:
    """The frame draws the spot everywhere both separable factors are above the 1.1e-19 cut (below it they
    would be float32 denormals), relative error < 1e-6 there, and zero elsewhere: checked against the formula
    on the whole grid, for spots in the middle, at the edges and off the grid."""
    for config in (TrackingConfig(), TrackingConfig(grid=64, beta1=0.4), TrackingConfig(beta1=0.17)):
        rig = TrackingRig(config)
        rng = np.random.default_rng(4)
        x_t, y_t = rig.trajectory.position(0.0)
        offsets = [*rng.uniform(-6, 6, (30, 2)), (4.9, 0.0), (-5.3, 0.2), (0.0, 5.2), (7.6, -7.6), (9.0, 9.0)]
        for offset in offsets:
            u = np.array([x_t, y_t]) - np.asarray(offset)  # the spot's centre at ``offset``
            _, image = rig.measure(u, 0.0)
            gx = np.exp(-((rig.axis - offset[0]) ** 2) / config.beta1**2)
            gy = np.exp(-((rig.axis - offset[1]) ** 2) / config.beta1**2)
            drawn = np.outer(gy >= 1.1e-19, gx >= 1.1e-19)
            assert np.array_equal(image > 0, drawn), offset
            expected = np.outer(gy, gx)[drawn]
            assert np.all(np.abs(image[drawn] - expected) <= 1e-6 * expected), offset



def _numpy_spot(rig: TrackingRig, u: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """The spot's profiles and frame computed by numpy ufuncs in the kernel's order of operations: the
    reference its bits must match (a seeded run reproduces only if they do)."""
    c = rig.config
    x_t, y_t = rig.trajectory.position(t)
    g = np.stack((rig.axis, rig.axis)) - np.array(((x_t,), (y_t,)))
    g += u[:, None]
    np.square(g, out=g)
    np.divide(g, -(c.beta1**2), out=g)
    # libm's exp, as the kernel's: numpy's own float64 exp is libm's on CPUs without AVX-512 but its SIMD
    # one (an ulp apart at some arguments) on CPUs with it.
    g[...] = np.frompyfunc(math.exp, 1, 1)(g).astype(np.float64)
    np.putmask(g, g < spot.UNDERFLOW, 0.0)
    g32 = g.astype(np.float32)
    image = np.outer(g32[1], g32[0])  # float32 products, one rounding each
    return g, image


def test_the_spot_kernel_has_numpy_bits_and_writes_every_pixel() -> None:
    """draw_spot against numpy's ufuncs bit for bit (profiles and frame), for spots in the middle, at the
    edges, off the grid and at non-finite controls, into a frame buffer that held NaNs before: every pixel
    outside the spot's window must be written as zero."""
    for config in (TrackingConfig(), TrackingConfig(grid=64), TrackingConfig(beta1=0.17, trajectory="gauss")):
        rig = TrackingRig(config)
        rng = np.random.default_rng(8)
        controls = [*rng.normal(0, 3, (40, 2)), (5.3, -1.0), (-9.0, 9.0), (30.0, 0.0), (np.nan, 0.0), (0.0, np.inf)]
        for u in map(np.asarray, controls):
            t = float(rng.uniform(0, 300))
            x_t, y_t = rig.trajectory.position(t)
            g = np.full((2, config.grid), np.nan)
            image = np.full((config.grid, config.grid), np.nan, dtype=np.float32)
            spot.draw_spot(rig.axis, x_t, y_t, u[0], u[1], -(config.beta1**2), rig._reach, config.half_width,
                           rig.pixel_pitch, g, image)
            ref_g, ref_image = _numpy_spot(rig, u, t)
            assert g.tobytes() == ref_g.tobytes(), u
            finite = np.isfinite(ref_image)  # a NaN control makes NaN profiles: its frame is drawn as zeros
            ref_image[~finite] = 0.0
            assert image.tobytes() == ref_image.tobytes(), u
            assert rig.measure(u, t)[1].tobytes() == image.tobytes()
            assert rig.spot_profiles(u, t).tobytes() == g.tobytes()

def test_circle_makes_one_revolution_per_period() -> None:
    rig = TrackingRig()
    assert rig.trajectory.position(0.0) == pytest.approx((0.0, 1.0))
    assert rig.trajectory.position(75.0) == pytest.approx((1.0, 0.0), abs=1e-12)
    assert rig.trajectory.position(300.0) == pytest.approx((0.0, 1.0), abs=1e-12)


def test_gaussian_trajectory_is_seeded_and_order_independent() -> None:
    a = TrackingRig(TrackingConfig(trajectory="gauss", seed=5))
    b = TrackingRig(TrackingConfig(trajectory="gauss", seed=5))
    c = TrackingRig(TrackingConfig(trajectory="gauss", seed=6))
    times = [0.0, 0.05, 3.0, 1000.0]
    pa = [a.trajectory.position(t) for t in times]
    pb = [b.trajectory.position(t) for t in times[::-1]][::-1]
    assert pa == pb
    assert pa != [c.trajectory.position(t) for t in times]
    samples = np.array([a.trajectory.position(t) for t in np.arange(0, 30000, 5.0)])
    assert np.std(samples, axis=0) == pytest.approx([1.0, 1.0], rel=0.15)  # stationary sigma


def test_lockstep_time_rule() -> None:
    """APPLY n is measured at n*dt; MEASURE half a step after the last APPLY."""
    rig = TrackingRig()
    with rig:
        times = []
        for kind in [CommandKind.APPLY, CommandKind.MEASURE, CommandKind.APPLY, CommandKind.MEASURE,
                     CommandKind.MEASURE, CommandKind.APPLY]:
            rig.apply_command(np.zeros(2), kind)
            times.append(rig.read().sim_time_s)
    assert times == pytest.approx([0.0, 0.05, 0.1, 0.15, 0.15, 0.2])


def test_lifecycle_is_enforced() -> None:
    rig = TrackingRig()
    with pytest.raises(RigError, match="needs state active"):
        rig.read()
    rig.configure()
    rig.activate()
    assert rig.state is RigState.ACTIVE
    rig.shutdown()
    assert rig.state is RigState.FINALIZED
    with pytest.raises(RigError):
        rig.apply_command(np.zeros(2))


def test_bad_settings_give_scenario_errors() -> None:
    with pytest.raises(ScenarioError, match="beta1"):
        make_rig("tracking", overrides={"beta1": -1})
    with pytest.raises(ScenarioError, match="unknown scenario"):
        make_rig("nope")
    with pytest.raises(ScenarioError, match="not sampled"):
        make_rig("tracking", overrides={"beta1": 0.01})
    with pytest.raises(ScenarioError, match="bogus"):
        make_rig("tracking", overrides={"bogus": 1})
