"""The self-learning AI controller (paper sections 1.4, 2.2-2.6): network, algorithms, training, factory."""

from controller.ai.config import SCENARIO_DEFAULTS, STRATEGY_PRESETS, TOPOLOGY_PRESETS, AIConfig
from controller.ai.controller import AIController
from controller.ai.factory import AI_CONTROLLERS, build_ai_controller

__all__ = [
    "AI_CONTROLLERS",
    "AIConfig",
    "AIController",
    "SCENARIO_DEFAULTS",
    "STRATEGY_PRESETS",
    "TOPOLOGY_PRESETS",
    "build_ai_controller",
]
