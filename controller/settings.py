"""Controller settings: their validation error and validator, shared by the registry and every controller.

Kept apart from controller.registry so that controllers (controller/ai) do not import the registry
that builds them.
"""

from __future__ import annotations

from pydantic import BaseModel

from protocol.errors import UserError
from protocol.settings import validate_settings


class ControllerConfigError(UserError, ValueError):
    """Unknown controller or invalid controller setting (one line, user-facing)."""


def validate(model: type[BaseModel], values: dict, what: str) -> BaseModel:
    """Validate controller settings into a pydantic model; the first problem as a ControllerConfigError."""
    return validate_settings(model, values, what, ControllerConfigError)
