"""The typed configuration of a run: :class:`RunConfig`, what ``powerbeam run`` starts, as one frozen model.

A RunConfig is data. ``powerbeam run --config FILE`` reads it from TOML (written by hand) or JSON, the
command's flags and ``--set`` override it (:func:`apply_overrides`; :func:`route_settings` routes each
``--set plant.KEY=VALUE`` / ``controller.KEY=VALUE``, its value parsed by ``plant.scenarios.parse_overrides``),
the recording's ``run_config`` metadata is its whole dump, and every
experiment run directory holds the RunConfig that re-runs it over Zenoh (``config.toml``).

The launcher derives each service's own frozen model from it (:meth:`RunConfig.plant_config`,
:meth:`~RunConfig.controller_config`, :meth:`~RunConfig.recorder_config`, :meth:`~RunConfig.view_config`) and hands
it to the child process as a JSON file: ``powerbeam plant --config plant.json``. What the launcher owns
(endpoints, summary paths, the parent pid) is added there and is not part of a RunConfig.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from controller.service import ControllerServiceConfig, ControllerSettings
from plant.scenarios import Scenario
from plant.service import PlantConfig, PlantServiceConfig, SafeAction
from powerbeam.view import ViewConfig, parse_address
from protocol.errors import UserError
from protocol.files import write_json, write_text
from protocol.messages import TimingMode
from protocol.session import TransportConfig, ZenohThreads
from protocol.settings import validate_settings
from recorder.service import RecorderServiceConfig, RecorderSettings


class ConfigError(UserError, ValueError):
    """A configuration file or override that cannot be used (one line, user-facing)."""


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class RunPlant(_Frozen):
    """The plant of a run."""

    scenario: Scenario = Scenario.TRACKING
    """The emulated rig: ``tracking`` (section 3.1) or ``beam`` (section 3.2)."""
    preset: str | None = None
    """The scenario's preset (beam: ``fast`` | ``paper``; default ``fast``)."""
    mode: TimingMode = TimingMode.LOCKSTEP
    """``lockstep``: one frame per command (reproducible bit for bit); ``freerun``: frames at ``frame_rate_hz``."""
    frame_rate_hz: float = Field(1000.0, gt=0)
    """Free-run frame rate."""
    watchdog_s: float | None = Field(None, gt=0)
    """Free run: the safe state after this long without a valid command (default: 5 frame periods, >= 20 ms)."""
    safe_action: SafeAction = SafeAction.SAFE
    """What the safe state applies: the rig's safe command, or the last valid one."""
    settings: dict[str, Any] = Field(default_factory=dict)
    """Scenario settings over the preset (``--set plant.KEY=VALUE``); with a ``driver``, its constructor's."""
    driver: str | None = None
    """``module:Class`` of a hardware driver (a plant.rig.Rig subclass, docs/hardware.md) instead of the scenario."""


class RunRecorder(RecorderSettings):
    """The recorder of a run: the recorder library's own :class:`~recorder.service.RecorderSettings` (``path``,
    ``writer``), and whether to start it. A file of the first layout (``out``, ``compression`` and ``rotate_mb``
    beside ``enabled``) is read as it was meant."""

    enabled: bool = True
    """Start the recorder (``--no-record``: not)."""

    @model_validator(mode="before")
    @classmethod
    def _first_layout(cls, values: Any) -> Any:
        if not isinstance(values, dict) or not {"compression", "rotate_mb"} & set(values):
            return values
        values = dict(values)
        writer = dict(values.get("writer") or {})
        if "compression" in values:
            writer["compression"] = values.pop("compression")
        rotate_mb = values.pop("rotate_mb", None)
        if rotate_mb is not None:
            if not isinstance(rotate_mb, (int, float)) or rotate_mb <= 0:
                raise ValueError(f"rotate_mb must be a number of MB above 0, got {rotate_mb!r}")
            writer["rotate_bytes"] = int(rotate_mb * 1e6)
        values["writer"] = writer
        return values


class RunView(_Frozen):
    """The live view of a run (``powerbeam run --view``: a Foxglove WebSocket bridge, powerbeam.view)."""

    enabled: bool = False
    """Start the view beside plant, controller and recorder."""
    listen: str = "127.0.0.1:8765"
    """WebSocket address HOST:PORT (loopback: the WebSocket has no authentication, docs/security.md)."""
    image_rate_hz: float = Field(30.0, gt=0)
    """At most this many PVA images per second (and frames, unless ``every_frame``)."""
    every_frame: bool = False
    """Every frame's J and controls at the loop's rate (the view then receives every frame: it costs the loop CPU)."""
    nice: int = Field(19, ge=0, le=19)
    """The view's CPU niceness (19: it runs in what the loop leaves; powerbeam.view.ViewConfig.nice)."""

    @field_validator("listen")
    @classmethod
    def _address(cls, value: str) -> str:
        parse_address(value)
        return value


class RunConfig(_Frozen):
    """What ``powerbeam run`` starts: plant, controller and recorder on one rig, with one seed."""

    rig: str = "sim"
    """The rig's name: its keys are ``powerbeam/<rig>/...``."""
    seed: int = Field(0, ge=0)
    """Seed of the rig (screens, noise) and of the controller (perturbations, weights)."""
    zenoh_config: str | None = None
    """Zenoh JSON5 config file passed to every process (endpoints on loopback are added)."""
    zenoh_threads: ZenohThreads = ZenohThreads.SHARED
    """Zenoh's threads in every process (protocol.session.ZenohThreads)."""
    timeout_s: float = Field(600.0, gt=0)
    """Give up (and stop every process) after this many seconds."""
    plant: RunPlant = Field(default_factory=RunPlant)
    """The plant (``[plant]`` in a TOML file)."""
    controller: ControllerSettings = Field(default_factory=ControllerSettings)
    """The controller (``[controller]``)."""
    recorder: RunRecorder = Field(default_factory=RunRecorder)
    """The recorder (``[recorder]``)."""
    view: RunView = Field(default_factory=RunView)
    """The live view (``[view]``)."""

    def plant_config(self, transport: TransportConfig, summary_path: str | None = None) -> PlantConfig:
        """The plant service's model."""
        p = self.plant
        return PlantConfig(
            scenario=p.scenario, preset=p.preset, seed=self.seed, settings=p.settings, driver=p.driver,
            service=PlantServiceConfig(rig=self.rig, mode=p.mode, frame_rate_hz=p.frame_rate_hz,
                                       watchdog_s=p.watchdog_s, safe_action=p.safe_action,
                                       summary_path=summary_path, transport=transport))

    def controller_config(self, transport: TransportConfig, summary_path: str | None = None,
                          wait_for: tuple[str, ...] = ()) -> ControllerServiceConfig:
        """The controller service's model. It waits for the plant as long as the run may take: the beam
        plant's set-up (FFT planning, the J_vac optimum) takes tens of seconds on a busy machine, and the
        launcher watches every child itself."""
        c = self.controller
        return ControllerServiceConfig(
            **c.model_dump(exclude={"load", "save"}), load=_absolute(c.load), save=_absolute(c.save), rig=self.rig,
            seed=self.seed, wait_for=wait_for, wait_timeout_s=self.timeout_s, summary_path=summary_path,
            transport=transport)

    def recorder_config(self, transport: TransportConfig, summary_path: str | None = None,
                        expect: tuple[str, ...] = ()) -> RecorderServiceConfig:
        """The recorder service's model; its ``run_config`` metadata is this whole RunConfig."""
        r = self.recorder
        return RecorderServiceConfig(
            path=r.path, writer=r.writer, rig=self.rig, expect=expect, expect_timeout_s=self.timeout_s,
            summary_path=summary_path, transport=transport, run_config=self.model_dump(mode="json"))

    def view_config(self, transport: TransportConfig, summary_path: str | None = None) -> ViewConfig:
        """The view bridge's model."""
        host, port = parse_address(self.view.listen)
        return ViewConfig(rig=self.rig, host=host, port=port, image_rate_hz=self.view.image_rate_hz,
                          every_frame=self.view.every_frame, nice=self.view.nice, summary_path=summary_path,
                          transport=transport)

    def check(self) -> None:
        """Build the rig and the controller once (cheap: the rig's expensive set-up is in configure()),
        so a bad setting fails at once with one line, before any process starts. A driver's rig is built (its
        settings checked) but not described: its description comes from the hardware, in configure()."""
        from controller.registry import build_controller

        rig = self.plant_config(TransportConfig()).build_rig()
        if self.plant.driver:
            return
        build_controller(self.controller.name.value, rig.describe(), self.controller.overrides(), self.seed)


def _absolute(path: str | None) -> str | None:
    return str(Path(path).resolve()) if path else None


def parse_run_config(values: dict, where: str = "run config") -> RunConfig:
    """A RunConfig from plain values; ConfigError naming the first bad field otherwise."""
    return validate_settings(RunConfig, values, where, ConfigError)


def read_config_file(path: str | Path) -> dict:
    """The values of a TOML (``.toml``) or JSON file; ConfigError (one line) if unreadable."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror or exc}") from None
    try:
        values = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: not valid {'TOML' if path.suffix.lower() == '.toml' else 'JSON'}: {exc}") \
            from None
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: a config file holds a table (JSON object), not {type(values).__name__}")
    return values


def load_run_config(path: str | Path) -> RunConfig:
    """A RunConfig from a TOML or JSON file; relative ``controller.load``/``save`` are taken relative to it."""
    path = Path(path)
    config = parse_run_config(read_config_file(path), str(path))
    updates = {}
    for key in ("load", "save"):
        value = getattr(config.controller, key)
        if value and not Path(value).is_absolute():
            updates[key] = str((path.parent / value).resolve())
    if updates:
        config = config.model_copy(update={"controller": config.controller.model_copy(update=updates)})
    if config.controller.load and not Path(config.controller.load).is_file():
        raise ConfigError(f"{path}: controller.load: no such file {config.controller.load}")
    return config


def _drop_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _drop_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_drop_none(v) for v in value]
    return value


def toml_representable(config: RunConfig) -> bool:
    """TOML has no null: a config with a ``None`` inside a settings table must be written as JSON."""
    return all(_drop_none(section.settings) == section.settings for section in (config.plant, config.controller))


def write_run_config(config: RunConfig, path: str | Path) -> Path:
    """Write ``config`` as TOML (``.toml``; unset fields left out) or JSON, atomically; returns the path."""
    import tomli_w

    path = Path(path)
    values = config.model_dump(mode="json")
    if path.suffix.lower() == ".toml":
        if values["controller"]["exchanges"] is None:  # until the duration or stopped: 0 in TOML, which has no null
            values["controller"]["exchanges"] = 0
        if not toml_representable(config):
            raise ConfigError(f"{path}: a setting is None, which TOML cannot hold; write JSON instead")
        return write_text(path, tomli_w.dumps(_drop_none(values)))
    return write_json(path, values)


def route_settings(items: list[str] | tuple[str, ...]) -> dict[str, dict]:
    """``--set plant.KEY=V`` / ``controller.KEY=V`` into ``{"plant": {...}, "controller": {...}}``.

    Values are JSON when they parse as JSON, else strings. The one place ``--set`` is routed.
    """
    from plant.scenarios import parse_overrides

    out: dict[str, dict] = {"plant": {}, "controller": {}}
    for item in items:
        target, dot, rest = item.partition(".")
        if target not in out or not dot:
            raise ConfigError(f"--set {item!r}: must start with plant. or controller.")
        out[target].update(parse_overrides([rest]))
    return out


def apply_overrides(config: RunConfig, updates: dict[str, Any], settings: dict[str, dict] | None = None) -> RunConfig:
    """``config`` with dotted-path ``updates`` (``controller.exchanges``: 100) and extra settings merged
    over each section's ``settings``; validated again as a whole."""
    values = config.model_dump(mode="json")
    for dotted, value in updates.items():
        node = values
        *parents, leaf = dotted.split(".")
        for key in parents:
            node = node[key]
        if leaf not in node:
            raise ConfigError(f"unknown run config field {dotted!r}")
        node[leaf] = value
    for section, extra in (settings or {}).items():
        values[section]["settings"] = {**values[section]["settings"], **extra}
    return parse_run_config(values)
