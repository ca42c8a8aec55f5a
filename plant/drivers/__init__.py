"""Hardware drivers: :class:`~plant.rig.Rig` subclasses that front real devices.

A driver is named ``module:Class`` (e.g. ``plant.drivers.example_mopa:ExampleMopaRig``).
Like every rig (plant.rig.Rig: one constructor convention), it is built from one pydantic
configuration, its class attribute ``config_model``: ``Class(Class.config_model(rig_name=...,
**settings))``, the settings being the plant's ``--set KEY=VALUE`` pairs. docs/hardware.md
walks through writing one; the worked skeleton is :mod:`plant.drivers.example_mopa`.
"""

from __future__ import annotations

import importlib

from pydantic import BaseModel

from plant.rig import Rig, RigError


def load_driver(spec: str, *, rig_name: str = "sim", settings: dict | None = None) -> Rig:
    """Import and build the driver ``module:Class``; any failure is a one-line :class:`RigError`."""
    module_name, sep, class_name = spec.partition(":")
    if not sep or not module_name or not class_name:
        raise RigError(f"driver {spec!r} must be module:Class, e.g. plant.drivers.example_mopa:ExampleMopaRig")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise RigError(f"driver module {module_name!r} cannot be imported: {exc}") from None
    cls = getattr(module, class_name, None)
    if not (isinstance(cls, type) and issubclass(cls, Rig)):
        raise RigError(f"{spec!r} is not a plant.rig.Rig subclass")
    model = getattr(cls, "config_model", None)
    if not (isinstance(model, type) and issubclass(model, BaseModel) and "rig_name" in model.model_fields):
        raise RigError(f"{spec!r} has no config_model (a pydantic model with a rig_name field) to build it from")
    try:
        return cls(model.model_validate({**(settings or {}), "rig_name": rig_name}))
    except RigError:
        raise
    except (TypeError, ValueError) as exc:  # unknown or invalid settings (pydantic errors are ValueErrors)
        why = " ".join(line.strip() for line in str(exc).splitlines()[:3])
        raise RigError(f"driver {class_name}: invalid settings: {why}") from None
