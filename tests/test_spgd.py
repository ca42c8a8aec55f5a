"""SPGD (paper section 2.1) on the tracking plant, in process."""

from __future__ import annotations

import numpy as np
import pytest

from controller.registry import ControllerConfigError, build_controller
from controller.space import ControlSpace, aperture_scale
from controller.spgd import SPGD, SPGDConfig
from plant.scenarios import make_rig
from powerbeam.loop import run_inprocess
from protocol.messages import CommandKind


def run(controller: str, iterations: int = 3000, seed: int = 1, **plant) -> dict:
    rig = make_rig("tracking", seed=seed, overrides=plant)
    return run_inprocess(rig, build_controller(controller, rig.describe(), seed=seed), iterations).summary


def test_spgd_holds_the_spot_on_the_circle() -> None:
    spgd, none = run("spgd"), run("none")
    assert spgd["mean_metric_second_half"] >= 0.9
    assert none["mean_metric"] == pytest.approx(0.42, abs=0.01)
    assert spgd["updates"] == 1500  # two exchanges per update


def test_spgd_tracks_the_gaussian_random_trajectory() -> None:
    assert run("spgd", 4000, trajectory="gauss")["mean_metric_second_half"] >= 0.85


def test_two_step_sequence_and_update_rule() -> None:
    rig = make_rig("tracking")
    desc = rig.describe()
    spgd = SPGD(SPGDConfig(a_sigma=0.2, b_sigma=0.1, mu=1.0, a_gamma=3.0, b_gamma=1.0, seed=3))
    spgd.reset(desc)
    first = spgd.start()
    assert first.kind is CommandKind.APPLY and np.array_equal(first.control, np.zeros(2))

    class F:  # a frame is only read for its metric
        def __init__(self, metric):
            self.metric = metric

    probe = spgd.step(F(0.6))
    assert probe.kind is CommandKind.MEASURE
    sigma = 0.2 * 0.4 + 0.1
    assert spgd.sigma == pytest.approx(sigma)
    du = probe.control - first.control
    assert np.all(np.abs(du) <= sigma)
    nxt = spgd.step(F(0.7))
    assert nxt.kind is CommandKind.APPLY
    gamma = 3.0 * 0.4 + 1.0
    assert np.allclose(nxt.control, gamma * 0.1 * du)  # u1 = u0 + gamma dJ du


@pytest.mark.parametrize("kind", ["uniform", "bernoulli"])
def test_perturbation_statistics(kind: str) -> None:
    spgd = SPGD(SPGDConfig(perturbation=kind, channel_scale=[1.0, 2.0], seed=11))
    spgd.reset(make_rig("tracking").describe())
    draws = np.array([spgd.schedule.draw(0.5).copy() for _ in range(20000)])
    assert np.abs(draws.mean(axis=0)).max() < 0.02
    assert np.abs(draws).max(axis=0) == pytest.approx([0.5, 1.0], rel=1e-3)
    if kind == "bernoulli":
        assert set(np.unique(np.abs(draws[:, 0]))) == {0.5}
    else:
        assert draws[:, 0].std() == pytest.approx(0.5 / np.sqrt(3), rel=0.03)
    assert abs(np.corrcoef(draws.T)[0, 1]) < 0.03


def test_seeded_spgd_is_reproducible() -> None:
    a, b = run("spgd", 400, seed=4), run("spgd", 400, seed=4)
    assert a["mean_metric"] == b["mean_metric"]
    assert run("spgd", 400, seed=5)["mean_metric"] != a["mean_metric"]


def test_controller_settings_are_validated() -> None:
    desc = make_rig("tracking").describe()
    with pytest.raises(ControllerConfigError, match="a_gamma"):
        build_controller("spgd", desc, {"a_gamma": -1})
    with pytest.raises(ControllerConfigError, match="unknown controller"):
        build_controller("magic", desc)
    with pytest.raises(ValueError, match="channel_scale"):
        build_controller("spgd", desc, {"channel_scale": [1, 2, 3]}).reset(desc)


def test_the_aperture_scale_is_one_for_pistons_and_two_over_d_for_tilts() -> None:
    """A tilt t (rad/m) moves a subaperture's edge, d/2 from its centre, by t d/2 rad: with the scale 2/d one
    perturbation amplitude is one radian of edge phase through a piston or a tilt. SPGD draws with it and the
    AI's channel space (channel_scale="aperture") scales with it: one rule (controller.space.aperture_scale)."""
    description = make_rig("beam", preset="fast").describe()
    d = description.geometry.subaperture_diameter_m
    units = [c.unit for c in description.channels]
    assert d > 0 and units.count("rad/m") == 2 * units.count("rad") == 38
    expected = np.array([2.0 / d if u == "rad/m" else 1.0 for u in units])
    assert np.array_equal(aperture_scale(description), expected)
    spgd = SPGD(SPGDConfig(seed=1))
    spgd.reset(description)
    draws = np.array([spgd.schedule.draw(0.5).copy() for _ in range(3000)])
    assert np.abs(draws).max(axis=0) == pytest.approx(0.5 * expected, rel=0.01)
    assert np.array_equal(ControlSpace(description, "channels", channel_scale="aperture").scale, expected)
