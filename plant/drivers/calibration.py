"""A lab's calibration file: the camera's settings, each control channel's volts, the PVA metric.

One TOML file describes how a lab's hardware maps onto the protocol (docs/hardware.md, "The
calibration file"):

- ``[camera]``: the GenICam settings (plant/drivers/genicam.py:CameraSettings);
- ``[actuator]`` and its ``[[actuator.channels]]``: per control channel ``u`` the volts
  ``v = gain_v_per_unit u + offset_v``, the limits ``min``/``max`` and ``safe`` value in control
  units, the slew limit per frame; ``tolerance_v`` for the read-back check and ``volts_min`` /
  ``volts_max``, the instrument's range, which every channel's range must map inside;
- ``[pva]``: the PVA's region of the camera image and the metric, the emulator's PVA weighting
  (plant/pva.py, paper eq. (J)) on the camera's pixels:

      J = sum_region (I - dark) exp(-|r|^2 / beta^2) / reference,

  r measured from the region's centre in metres (``pixel_pitch_m`` per pixel on the PVA). ``reference``
  is the same weighted sum measured once on the lab's reference beam (aligned, the paper's J_vac):
  set it to 1 and the metric *is* the weighted sum, read it off a frame, and write it here.
"""

from __future__ import annotations

import tomllib
from functools import cached_property
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from plant.drivers.genicam import CameraSettings
from plant.rig import RigError
from protocol.settings import validate_settings


class _Table(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ChannelCalibration(_Table):
    """One control channel: control units -> volts, limits, safe value, slew."""

    name: str
    unit: str = "rad"
    gain_v_per_unit: float
    offset_v: float = 0.0
    min: float
    max: float
    safe: float = 0.0
    slew: float = Field(0.0, ge=0, description="largest change per frame in control units (0 = none)")

    @model_validator(mode="after")
    def _check(self) -> ChannelCalibration:
        if self.gain_v_per_unit == 0:
            raise ValueError(f"channel {self.name}: gain_v_per_unit must not be 0")
        if not self.min < self.max or not self.min <= self.safe <= self.max:
            raise ValueError(f"channel {self.name}: need min < max and min <= safe <= max")
        return self


class ActuatorCalibration(_Table):
    volts_min: float = -10.0
    volts_max: float = 10.0
    tolerance_v: float = Field(1e-3, gt=0, description="largest read-back difference that is not a fault")
    verify_every: int = Field(1, ge=1, description="read back every n-th write (1: every write)")
    channels: list[ChannelCalibration] = Field(min_length=1)

    @model_validator(mode="after")
    def _check(self) -> ActuatorCalibration:
        names = [c.name for c in self.channels]
        if len(set(names)) != len(names):
            raise ValueError("channel names must be unique")
        for c in self.channels:
            ends = sorted((c.gain_v_per_unit * c.min + c.offset_v, c.gain_v_per_unit * c.max + c.offset_v))
            if ends[0] < self.volts_min or ends[1] > self.volts_max:
                raise ValueError(f"channel {c.name}: [{c.min}, {c.max}] maps to {ends[0]:.6g}..{ends[1]:.6g} V, "
                                 f"outside the instrument's {self.volts_min}..{self.volts_max} V")
        return self

    def to_volts(self, control: np.ndarray) -> np.ndarray:
        return self._gain * control + self._offset

    def to_control(self, volts: np.ndarray) -> np.ndarray:
        return (volts - self._offset) / self._gain

    # Built once: to_volts runs on every command.
    @cached_property
    def _gain(self) -> np.ndarray:
        return np.array([c.gain_v_per_unit for c in self.channels])

    @cached_property
    def _offset(self) -> np.ndarray:
        return np.array([c.offset_v for c in self.channels])


class PvaCalibration(_Table):
    region: tuple[int, int, int, int] = Field(description="x0, y0, width, height of the PVA in image pixels")
    pixel_pitch_m: float = Field(gt=0, description="one image pixel on the PVA")
    beta_m: float = Field(gt=0, description="the weighting's e^-1 radius (paper: d_a / 4 = 10 mm)")
    reference: float = Field(gt=0, description="the weighted sum of the reference beam (J = 1)")
    dark: float = Field(0.0, description="dark level subtracted from every pixel")


class LabCalibration(_Table):
    """The whole file."""

    camera: CameraSettings = Field(default_factory=CameraSettings)
    actuator: ActuatorCalibration
    pva: PvaCalibration
    source: str = ""

    @model_validator(mode="after")
    def _check(self) -> LabCalibration:
        x0, y0, w, h = self.pva.region
        if w < 1 or h < 1 or x0 < 0 or y0 < 0 or x0 + w > self.camera.width or y0 + h > self.camera.height:
            raise ValueError(f"pva.region {self.pva.region} is not inside the {self.camera.width}x"
                             f"{self.camera.height} image")
        return self

    @classmethod
    def from_file(cls, path: str | Path) -> LabCalibration:
        """Read and validate a calibration file; any problem is a one-line :class:`RigError`."""
        try:
            data = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise RigError(f"calibration file {path}: {exc}") from None
        return validate_settings(cls, {**data, "source": str(path)}, f"calibration file {path}", RigError)


class PvaMetric:
    """The metric of a camera image (``J`` above), its weights computed once."""

    def __init__(self, pva: PvaCalibration) -> None:
        x0, y0, w, h = pva.region
        self.rows, self.cols = slice(y0, y0 + h), slice(x0, x0 + w)
        x = (np.arange(w) - (w - 1) / 2) * pva.pixel_pitch_m
        y = (np.arange(h) - (h - 1) / 2) * pva.pixel_pitch_m
        self.weight = np.exp(-(x[None, :] ** 2 + y[:, None] ** 2) / pva.beta_m**2)
        self._flat = self.weight.ravel()
        # sum (I - dark) w = sum I w - dark sum w: one pass over the pixels, not two.
        self._dark_term = pva.dark * float(self.weight.sum())
        self.reference = pva.reference

    def __call__(self, image: np.ndarray) -> float:
        region = np.ravel(image[self.rows, self.cols]).astype(np.float64)
        return (float(np.dot(region, self._flat)) - self._dark_term) / self.reference
