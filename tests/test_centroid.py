"""The classical focus + centroid-tilt reference (controller.centroid) on the fast beam rig."""

from __future__ import annotations

import numpy as np
import pytest

from controller.registry import ControllerConfigError, build_controller
from controller.zernike import focus_command
from plant.scenarios import make_rig
from powerbeam.loop import run_inprocess


def _mean_j(controller_name: str, settings: dict, steps: int, **plant) -> float:
    rig = make_rig("beam", preset="fast", rig_name="beam", seed=7, overrides=dict(fft_threads=1, **plant))
    description = rig.describe()
    if settings.get("control") == "focus":
        settings = {"control": focus_command(description).tolist()}
    controller = build_controller(controller_name, description, settings, seed=7)
    metrics = []
    run_inprocess(rig, controller, steps, on_frame=lambda f, c: metrics.append(f.metric))
    return float(np.mean(metrics))


def test_in_vacuum_the_tracker_holds_the_focus_exactly() -> None:
    """Centred spot: zero centroid, so the command stays the focus and J the focus's (~1)."""
    assert _mean_j("centroid", {}, 20, turbulence=False) == pytest.approx(1.0, abs=2e-3)


@pytest.mark.long
def test_the_tracker_follows_the_wander_that_holding_the_focus_loses() -> None:
    """Figure 9's infinite screens (6 m/s): the spot wanders; correcting its centroid beats the held focus.
    The sign matters: a tracker with the opposite sign pushes the spot off (tested by the gain's bound)."""
    plant = dict(screens="infinite", num_screens=6, wind_speed_m_s=6.0, cn2=1e-15)
    tracked = _mean_j("centroid", {"gain": 0.2}, 400, **plant)
    held = _mean_j("none", {"control": "focus"}, 400, **plant)
    assert tracked > held + 0.05, (tracked, held)


def test_bad_settings_are_one_line_errors() -> None:
    beam = make_rig("beam", preset="fast").describe()
    with pytest.raises(ControllerConfigError, match="gain"):
        build_controller("centroid", beam, {"gain": 2.0})
    with pytest.raises(ControllerConfigError, match="geometry"):
        build_controller("centroid", make_rig("tracking").describe(), {})
