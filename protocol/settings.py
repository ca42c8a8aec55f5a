"""Validation of user settings (``--set KEY=VALUE``) into pydantic models, as one clear line."""

from __future__ import annotations

from pydantic import BaseModel, ValidationError


def validate_settings(model: type[BaseModel], values: dict, what: str, error: type[Exception]) -> BaseModel:
    """``model`` built from ``values``; the first problem raised as ``error("<what> setting <field>: <why>")``."""
    try:
        return model.model_validate(values)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or what
        raise error(f"{what} setting {where}: {first['msg']}") from None
