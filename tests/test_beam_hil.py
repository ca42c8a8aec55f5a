"""The beam scenario through the same Zenoh services: SPGD raises the metric well above no control."""

from __future__ import annotations

import pytest

from controller.registry import build_controller
from plant.scenarios import make_rig
from powerbeam.config import parse_run_config
from powerbeam.launcher import launch
from powerbeam.loop import run_inprocess
from tests.helpers import descendants

pytestmark = pytest.mark.hil  # services as processes / Zenoh sessions (`-m "not hil"` skips)


def test_spgd_on_the_beam_plant_over_zenoh(tmp_path) -> None:
    spgd = launch(parse_run_config({"seed": 3, "timeout_s": 900, "plant": {"scenario": "beam", "preset": "fast"},
                                    "controller": {"name": "spgd", "exchanges": 2000},
                                    "recorder": {"enabled": False}}), workdir=str(tmp_path / "spgd"))
    assert spgd["scenario"] == "beam" and spgd["exchanges"] == 2000
    # The baseline in process (the same frames as over Zenoh, tests/test_service_hil.py): collimated beamlets (u = 0)
    # barely hit the smooth-Strehl window.
    rig = make_rig("beam", preset="fast", seed=3)
    none = run_inprocess(rig, build_controller("none", rig.describe()), 200).summary
    assert none["mean_metric"] < 0.05
    # 1000 SPGD updates from the collimated u = 0 reach J 0.535 in the second half here (seed 3; from the
    # geometric focus: 0.76): the loop must focus and steer, not only beat a near-zero baseline.
    assert spgd["mean_metric_second_half"] >= 0.5, spgd["mean_metric_second_half"]
    assert not descendants()
