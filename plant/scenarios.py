"""Scenario registry: the emulated rigs a plant can run, by name and preset."""

from __future__ import annotations

import enum
import json
from collections.abc import Callable

from pydantic import BaseModel

from plant.rig import EmulatedRig
from protocol.errors import UserError
from protocol.settings import validate_settings


class ScenarioError(UserError, ValueError):
    """Unknown scenario or preset, or an invalid scenario setting (one line, user-facing)."""


def _tracking(preset: str | None, overrides: dict, rig_name: str, seed: int) -> EmulatedRig:
    from plant.tracking import TrackingConfig, TrackingRig

    if preset not in (None, "default", "paper", "fast"):
        raise ScenarioError(f"tracking has no preset {preset!r} (it has one configuration: the paper's)")
    config = _validate(TrackingConfig, {"seed": seed, "rig_name": rig_name, **overrides}, "tracking")
    return TrackingRig(config)


def _beam(preset: str | None, overrides: dict, rig_name: str, seed: int) -> EmulatedRig:
    from plant import beam

    name = preset or "fast"
    if name not in beam.PRESETS:
        raise ScenarioError(f"beam has no preset {name!r}; choose one of {', '.join(beam.PRESETS)}")
    config = _validate(beam.BeamConfig, {**beam.PRESETS[name], "seed": seed, "rig_name": rig_name, **overrides},
                       "beam")
    try:
        return beam.BeamRig(config)
    except ValueError as exc:  # SamplingError: a configuration the grid cannot sample
        raise ScenarioError(f"beam: {exc}") from None


class Scenario(enum.StrEnum):
    """The emulated rigs of :data:`SCENARIOS` (a test checks the two agree)."""

    TRACKING = "tracking"
    BEAM = "beam"


SCENARIOS: dict[str, Callable[[str | None, dict, str, int], EmulatedRig]] = {
    "tracking": _tracking,
    "beam": _beam,
}


def _validate(model: type[BaseModel], values: dict, scenario: str) -> BaseModel:
    return validate_settings(model, values, scenario, ScenarioError)


def make_rig(
    scenario: str, *, preset: str | None = None, overrides: dict | None = None, rig_name: str = "sim", seed: int = 0
) -> EmulatedRig:
    """Build an (unconfigured) emulated rig of a scenario; raise :class:`ScenarioError` on bad input."""
    if scenario not in SCENARIOS:
        raise ScenarioError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    return SCENARIOS[scenario](preset, dict(overrides or {}), rig_name, seed)


def parse_overrides(items: tuple[str, ...] | list[str]) -> dict:
    """``key=value`` strings to a dict; values are JSON when they parse as JSON, else strings."""
    out: dict = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ScenarioError(f"setting {item!r} is not of the form key=value")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out[key.strip()] = value
    return out
