"""Loading a hardware driver (plant.drivers.load_driver): the one rig constructor convention, one-line errors."""

from __future__ import annotations

import pytest

from plant.drivers import load_driver
from plant.rig import Rig, RigError
from plant.scenarios import make_rig


class NoModel(Rig):
    """A Rig without a config_model: nothing says how to build it from settings."""

    def _on_configure(self) -> None: ...

    def describe(self):  # pragma: no cover - never built
        raise NotImplementedError


def test_the_example_driver_is_built_from_its_config_model() -> None:
    rig = load_driver("plant.drivers.example_mopa:ExampleMopaRig", rig_name="mopa", settings={"rings": 2})
    assert type(rig.config) is type(rig).config_model
    assert rig.rig_name == "mopa" and rig.config.rings == 2


def test_emulated_rigs_follow_the_same_convention() -> None:
    for scenario in ("tracking", "beam"):
        rig = make_rig(scenario, rig_name="lab")
        assert isinstance(rig.config, type(rig).config_model) and rig.config.rig_name == "lab"
        assert rig.describe().rig == "lab"


@pytest.mark.parametrize("spec, settings, message", [
    ("example_mopa", {}, "must be module:Class"),
    ("no.such.module:Rig", {}, "cannot be imported"),
    ("plant.rig:RigError", {}, "is not a plant.rig.Rig subclass"),
    (f"{__name__}:NoModel", {}, "has no config_model"),
    ("plant.drivers.example_mopa:ExampleMopaRig", {"rings": 9}, "invalid settings"),
    ("plant.drivers.example_mopa:ExampleMopaRig", {"colour": "red"}, "invalid settings"),
])
def test_a_driver_that_cannot_be_built_is_one_line(spec: str, settings: dict, message: str) -> None:
    with pytest.raises(RigError, match=message) as info:
        load_driver(spec, settings=settings)
    assert "\n" not in str(info.value)
