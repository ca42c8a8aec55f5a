"""Controllers by name, built for a rig description with user overrides."""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from controller.base import Controller, NullController
from controller.settings import ControllerConfigError, validate  # noqa: F401 (re-exported)
from controller.spgd import SCENARIO_DEFAULTS, SPGD, ZERNIKE_DEFAULTS, SPGDConfig
from protocol.messages import RigDescription


def _none(description: RigDescription, overrides: dict, seed: int) -> Controller:
    unknown = set(overrides) - {"control"}
    if unknown:
        raise ControllerConfigError(f"controller none has no setting {sorted(unknown)[0]!r} (only 'control')")
    control = overrides.get("control")
    if isinstance(control, str):
        if control != "focus":
            raise ControllerConfigError(f"controller none setting control: 'focus' or {description.num_channels} "
                                        f"numbers, not {control!r}")
        from controller.zernike import GeometryError, focus_command

        try:
            control = focus_command(description)
        except GeometryError as exc:
            raise ControllerConfigError(f"controller none setting control=focus: {exc}") from None
    elif control is not None:
        try:
            control = np.asarray(control, dtype=np.float64)
        except (TypeError, ValueError):
            raise ControllerConfigError(f"controller none setting control: not numbers: {control!r}") from None
        if control.shape != (description.num_channels,) or not np.isfinite(control).all():
            raise ControllerConfigError(f"controller none setting control: {control.size} values, the rig has "
                                        f"K = {description.num_channels} (finite numbers or 'focus')")
    return NullController(control)


def _spgd(description: RigDescription, overrides: dict, seed: int) -> Controller:
    """SPGD on the channels, or in Zernike space (``space=zernike``, ``zernike_order``; section 2.6); held
    after ``hold_after`` exchanges (controller.hold) when given."""
    overrides = dict(overrides)
    hold_after = overrides.pop("hold_after", None)
    if hold_after is not None and not (isinstance(hold_after, int) and not isinstance(hold_after, bool)
                                       and hold_after >= 0):
        raise ControllerConfigError(f"spgd setting hold_after: an exchange count >= 0, not {hold_after!r}")
    spgd = _spgd_itself(description, overrides, seed)
    if hold_after is None:
        return spgd
    from controller.hold import HoldAfter

    return HoldAfter(spgd, hold_after)


def _spgd_itself(description: RigDescription, overrides: dict, seed: int) -> Controller:
    space = overrides.pop("space", "channels")
    order = overrides.pop("zernike_order", 4)
    defaults = (ZERNIKE_DEFAULTS if space == "zernike" else SCENARIO_DEFAULTS).get(description.scenario, {})
    config = validate(SPGDConfig, {**defaults, "seed": seed, **overrides}, "spgd")
    if space == "channels":
        if config.offset == "focus":
            from controller.zernike import GeometryError, focus_command

            try:
                focus_command(description)
            except GeometryError as exc:
                raise ControllerConfigError(f"spgd setting offset: {exc}") from None
        return SPGD(config)
    if space != "zernike":
        raise ControllerConfigError(f"spgd setting space: 'channels' or 'zernike', not {space!r}")
    from controller.spgd import zernike_spgd

    try:
        return zernike_spgd(description, config, int(order))
    except ValueError as exc:
        raise ControllerConfigError(f"spgd setting space: {exc}") from None


def _centroid(description: RigDescription, overrides: dict, seed: int) -> Controller:
    """The classical focus + centroid-tilt reference (controller.centroid): needs a fiber-array geometry."""
    from controller.centroid import CentroidConfig, CentroidTracker
    from controller.zernike import GeometryError, focus_command

    config = validate(CentroidConfig, dict(overrides), "centroid")
    try:
        focus_command(description)
    except GeometryError as exc:
        raise ControllerConfigError(f"controller centroid: {exc}") from None
    return CentroidTracker(config)


def _ai(name: str) -> Callable[[RigDescription, dict, int], Controller]:
    def build(description: RigDescription, overrides: dict, seed: int) -> Controller:
        # Imported on use: torch stays out of the start-up of every other command.
        from controller.ai import build_ai_controller

        return build_ai_controller(name, description, overrides, seed)

    return build


def _ai_load(path: str, overrides: dict) -> Controller:
    from controller.ai import AIController

    return AIController.load(path, **overrides)


@dataclass(frozen=True)
class ControllerInfo:
    """What the rest of the product needs to know about a controller, stated once (not re-derived from names)."""

    build: Callable[[RigDescription, dict, int], Controller]
    """``(description, overrides, seed) -> Controller``; raises :class:`ControllerConfigError` on bad settings."""
    learns: bool = False
    """A learning controller: it has training and inference phases, a network to save and load, and torch."""
    exchanges_per_step: int = 1
    """Command/frame exchanges per rig time step while it iterates (SPGD) or trains (AI): 2 for the two-step
    perturbation (an APPLY and a MEASURE probe, paper section 2.1 and eq. (ts)), 1 otherwise."""
    summary: str = ""
    load: Callable[[str, dict], Controller] | None = None
    """``(path, overrides) -> Controller``: restore what this controller saved (its own config and weights,
    ``overrides`` over them); None for a controller with nothing to save."""
    hold_setting: str | None = None
    """The setting that stops its iterations after that many exchanges and holds the control (SPGD's
    ``hold_after``); None where it has none (learners stop training by ``train_exchanges``)."""
    keeps_probing: Callable[[dict], bool] | None = None
    """``settings -> bool``: whether it keeps its two-step probes after training (the combined SPGD + AI keeps
    SPGD on w, section 2.4's listing); None: its probes stop with training."""


class ControllerName(enum.StrEnum):
    """The controllers of :data:`CONTROLLERS` (a test checks the two agree)."""

    NONE = "none"
    SPGD = "spgd"
    CENTROID = "centroid"
    AI = "ai"
    AI_ONESTEP = "ai-onestep"
    AI_SPGD = "ai-spgd"
    AI_GRADIENT = "ai-gradient"


CONTROLLERS: dict[str, ControllerInfo] = {
    "none": ControllerInfo(_none, summary="no compensation: a constant command (the safe one, 'focus' or K numbers)"),
    "spgd": ControllerInfo(_spgd, exchanges_per_step=2, hold_setting="hold_after",
                           summary="two-step SPGD (section 2.1), channels or Zernike"),
    "centroid": ControllerInfo(_centroid, summary="the geometric focus plus a centroid-tilt integrator (classical)"),
    "ai": ControllerInfo(_ai("ai"), learns=True, exchanges_per_step=2, load=_ai_load,
                         summary="the self-learning CNN+GRU controller, two-step training (eq. ts)"),
    "ai-onestep": ControllerInfo(_ai("ai-onestep"), learns=True, load=_ai_load,
                                 summary="the AI controller, one-step training (os)"),
    "ai-spgd": ControllerInfo(_ai("ai-spgd"), learns=True, exchanges_per_step=2, load=_ai_load,
                              keeps_probing=lambda settings: settings.get("ai_spgd_inference", "spgd") == "spgd",
                              summary="SPGD plus the AI controller combined (section 2.4)"),
    "ai-gradient": ControllerInfo(_ai("ai-gradient"), learns=True, exchanges_per_step=2, load=_ai_load,
                                  summary="probe regression: SPGD that fits the gradient G(I, x, J) to its "
                                  "probes, then steps along G with no probes (beyond the paper)"),
}


def controller_info(name: str) -> ControllerInfo:
    """The registry entry of ``name``; :class:`ControllerConfigError` for an unknown controller."""
    info = CONTROLLERS.get(name)
    if info is None:
        raise ControllerConfigError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")
    return info


def build_controller(
    name: str, description: RigDescription, overrides: dict | None = None, seed: int = 0
) -> Controller:
    """A controller ready to be reset on ``description``; raise :class:`ControllerConfigError` on bad input."""
    return controller_info(name).build(description, dict(overrides or {}), seed)


def load_saved(path: str, overrides: dict | None = None) -> Controller:
    """The controller saved in ``path`` (``--load``, ``powerbeam control load``), whatever runs now: a saved
    file restores the controller that wrote it. Every learning controller saves the AI format today, so its
    loader reads it; ValueError (one line) for a missing or foreign file or a bad setting."""
    from pathlib import Path

    if not Path(path).is_file():
        raise ValueError(f"no saved controller at {path}")
    loaders = {info.load for info in CONTROLLERS.values() if info.load is not None}
    errors = []
    for loader in loaders:
        try:
            return loader(path, dict(overrides or {}))
        except Exception as exc:  # pydantic and torch errors: a bad file or a bad setting
            errors.append((str(exc).strip().splitlines() or [type(exc).__name__])[0])
    raise ValueError(f"cannot load {path}: {'; '.join(errors)}")
