"""The AI controllers by registry name, with per-scenario defaults (like controller.spgd.SCENARIO_DEFAULTS)."""

from __future__ import annotations

from controller.ai.config import SCENARIO_DEFAULTS, TOPOLOGY_PRESETS, AIConfig
from controller.ai.controller import AIController
from controller.base import Controller
from controller.space import ControlSpace
from protocol.messages import RigDescription

AI_CONTROLLERS: dict[str, str] = {"ai": "two_step", "ai-onestep": "one_step", "ai-spgd": "ai_spgd",
                                  "ai-gradient": "gradient"}
"""Registry name -> algorithm (eq. (ts), eq. (os), section 2.4, the probe-regression learner)."""


def scenario_key(description: RigDescription) -> str | None:
    """The SCENARIO_DEFAULTS key of a rig: its scenario, else ``beam`` for any rig with a fiber-array geometry."""
    if description.scenario in SCENARIO_DEFAULTS:
        return description.scenario
    if description.geometry.subaperture_x_m:
        return "beam"
    return None


def ai_config(name: str, description: RigDescription, overrides: dict, seed: int) -> AIConfig:
    """Validated settings of controller ``name`` on a rig: scenario defaults for the strategy, then ``overrides``."""
    from controller.settings import ControllerConfigError, validate

    if name not in AI_CONTROLLERS:
        raise ControllerConfigError(f"unknown AI controller {name!r}; choose one of {', '.join(AI_CONTROLLERS)}")
    algorithm = AI_CONTROLLERS[name]
    if overrides.get("algorithm", algorithm) != algorithm:
        raise ControllerConfigError(
            f"controller {name} runs algorithm {algorithm}, not {overrides['algorithm']!r} "
            f"(use {', '.join(f'{n} for {a}' for n, a in AI_CONTROLLERS.items())})"
        )
    strategy = overrides.get("strategy", "soft")
    conditioning = overrides.get("conditioning", "image")
    key = scenario_key(description)
    defaults = dict(SCENARIO_DEFAULTS.get(key, {}).get(conditioning, {}).get(strategy, {})) if key else {}
    if algorithm == "gradient":
        # The learner's output is the gradient itself: a scenario's incremental-output network does not apply.
        defaults.pop("output", None)
        defaults.pop("increment_leak", None)
    if "topology" in overrides:
        # An explicit topology preset replaces the scenario's network widths.
        for name_ in TOPOLOGY_PRESETS.get(overrides["topology"], {}):
            defaults.pop(name_, None)
    return validate(AIConfig, {**defaults, "algorithm": algorithm, "seed": seed, **overrides}, name)


def build_ai_controller(name: str, description: RigDescription, overrides: dict, seed: int) -> Controller:
    """An :class:`AIController` for registry name ``ai``, ``ai-onestep``, ``ai-spgd`` or ``ai-gradient``.

    Raises controller.settings.ControllerConfigError (one line) for an invalid setting,
    including a Zernike space on a rig without transmitter geometry.
    """
    from controller.settings import ControllerConfigError

    config = ai_config(name, description, dict(overrides or {}), seed)
    try:
        ControlSpace(description, config.space, config.channel_scale, config.zernike_order, config.tilt_scaling,
                     config.offset)
    except ValueError as exc:
        raise ControllerConfigError(f"{name} setting space: {exc}") from None
    controller = AIController(config)
    controller.name = name
    return controller
