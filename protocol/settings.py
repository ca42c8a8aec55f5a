"""Validation of user settings (``--set KEY=VALUE``) into pydantic models, as one clear line."""

from __future__ import annotations

from pydantic import BaseModel, ValidationError


def validate_settings(model: type[BaseModel], values: dict, what: str, error: type[Exception]) -> BaseModel:
    """``model`` built from ``values``; the first problem raised as ``error("<what> setting <field>: <why>")``, or
    ``error("<what>: <why>")`` for a check of the whole model (no field to name)."""
    try:
        return model.model_validate(values)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise error(f"{what} setting {where}: {first['msg']}" if where else f"{what}: {first['msg']}") from None
