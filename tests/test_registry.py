"""The registry of controller facts (controller.registry.CONTROLLERS) agrees with the controllers it builds."""

from __future__ import annotations

import pytest

from controller.registry import CONTROLLERS, ControllerConfigError, controller_info, load_saved
from plant.scenarios import make_rig
from powerbeam.loop import run_inprocess
from protocol.messages import FrameFlag
from tests.helpers import hex_description


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_learns_is_what_the_built_controller_says(name: str) -> None:
    controller = controller_info(name).build(hex_description(), {}, 1)
    assert controller.learns is controller_info(name).learns


@pytest.mark.parametrize("name", sorted(set(CONTROLLERS) - {"centroid"}))  # centroid needs a fiber array
def test_exchanges_per_step_is_what_the_loop_measures(name: str) -> None:
    """Steps are the APPLY frames (a MEASURE probe measures without advancing the rig's time)."""
    rig = make_rig("tracking", seed=1)
    frames = run_inprocess(rig, controller_info(name).build(rig.describe(), {}, 1), 40, keep_frames=True).frames
    applies = sum(not f.flags & FrameFlag.PROBE for f in frames)
    assert applies * controller_info(name).exchanges_per_step == len(frames) == 40


def test_an_unknown_controller_is_a_user_error() -> None:
    with pytest.raises(ControllerConfigError, match="unknown controller 'pid'; choose one of none, spgd"):
        controller_info("pid")


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_a_learning_controller_loads_what_it_saved(name: str, tmp_path) -> None:
    """``load`` is stated for exactly the controllers that save, and restores the same controller."""
    info = controller_info(name)
    assert (info.load is not None) is info.learns
    if not info.learns:
        return
    description = make_rig("tracking", seed=1).describe()
    controller = info.build(description, {}, 1)
    controller.reset(description)
    controller.save(tmp_path / "net.pt")
    loaded = load_saved(str(tmp_path / "net.pt"), {"train_exchanges": 0})
    assert type(loaded) is type(controller) and loaded.config.algorithm == controller.config.algorithm
    assert loaded.config.train_exchanges == 0


def test_loading_a_file_that_is_no_saved_controller_is_one_line(tmp_path) -> None:
    with pytest.raises(ValueError, match="no saved controller at"):
        load_saved(str(tmp_path / "missing.pt"))
    (tmp_path / "junk.pt").write_bytes(b"not a network")
    with pytest.raises(ValueError, match="cannot load") as info:
        load_saved(str(tmp_path / "junk.pt"))
    assert "\n" not in str(info.value)
