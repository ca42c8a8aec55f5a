"""The beam scenario through the same Zenoh services: SPGD raises the metric well above no control."""

from __future__ import annotations

import pytest

from powerbeam.config import parse_run_config
from powerbeam.launcher import launch
from tests.helpers import descendants

pytestmark = pytest.mark.hil  # services as processes / Zenoh sessions (`-m "not hil"` skips)


def test_spgd_on_the_beam_plant_over_zenoh(tmp_path) -> None:
    def config(name: str):
        return parse_run_config({"seed": 3, "timeout_s": 900, "plant": {"scenario": "beam", "preset": "fast"},
                                 "controller": {"name": name, "exchanges": 2000}, "recorder": {"enabled": False}})

    spgd = launch(config("spgd"), workdir=str(tmp_path / "spgd"))
    none = launch(config("none"), workdir=str(tmp_path / "none"))
    assert spgd["scenario"] == "beam" and spgd["exchanges"] == 2000
    assert none["mean_metric"] < 0.05  # collimated beamlets (u = 0) barely hit the smooth-Strehl window
    # 1000 SPGD updates from the collimated u = 0 reach J 0.535 in the second half here (seed 3; from the
    # geometric focus: 0.76): the loop must focus and steer, not only beat a near-zero baseline.
    assert spgd["mean_metric_second_half"] >= 0.5, spgd["mean_metric_second_half"]
    assert not descendants()
