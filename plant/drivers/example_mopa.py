"""A worked skeleton driver: an imaginary MOPA fiber array with a phase-shifter card and a PVA camera.

The rig: a master-oscillator power-amplifier (MOPA) laser split into ``N`` fibers
on a hexagonal grid (1 + 3 m (m + 1) fibers for m rings); each fiber has a phase
shifter driven by one DAC channel of a phase-shifter card; the beamlets overlap on
a photo-voltaic array (PVA) imaged by a camera. The controller commands one piston
phase per fiber in radians; the driver turns radians into volts with a per-channel
calibration table and reports the fraction of the PVA power inside a smooth bucket.

This file is the driver only (``ExampleMopaRig``), the part you copy and adapt. Each
lifecycle hook says what belongs there on real hardware: timing, actuator limits, the
safe state and calibration. The vendor SDK it calls (``PhaseShifterCard``, ``PvaCamera``)
is imported from :mod:`plant.drivers.mopa_sdk`, a software stand-in with a small
deterministic optical model so that the driver runs on any machine; on real hardware,
import the vendor's SDK instead. See docs/hardware.md for the walk-through and docs/protocol.md for
   what the plant service does around it (validation, clamping, watchdog).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from plant.drivers.mopa_sdk import OpticalBench, PhaseShifterCard, PvaCamera, hexagonal_centres  # the SDK
from plant.rig import Measurement, Rig, RigError
from protocol.messages import ChannelSpec, CommandKind, Geometry, ImageSpec, RigDescription, TimingMode

SOFTWARE = "powerbeam example_mopa driver 0.1 (software stand-in SDK)"


# =====================================================================================
# The driver.
# =====================================================================================


class MopaConfig(BaseModel):
    """Settings of the example MOPA rig (``--set KEY=VALUE`` on the plant command line)."""

    model_config = ConfigDict(extra="forbid")

    rig_name: str = Field("sim", description="the rig's name (keys powerbeam/<rig>/...; the plant's --rig)")
    card_device: str = "sim://phase-card-0"
    camera_device: str = "sim://pva-camera-0"
    rings: int = Field(1, ge=1, le=3, description="hexagonal rings of fibers: 7, 19 or 37 fibers")
    pitch_m: float = Field(0.03, gt=0, description="distance between neighbouring fibers")
    beamlet_radius_m: float = Field(0.0135, gt=0, description="e^-1 field radius a0 of one beamlet")
    wavelength_m: float = Field(1.064e-6, gt=0)
    distance_m: float = Field(100.0, gt=0, description="transmitter to PVA")
    grid: int = Field(32, ge=4, le=1024, description="camera pixels per side")
    pixel_pitch_m: float = Field(4e-4, gt=0, description="camera pixel pitch on the PVA")
    bucket_radius_m: float = Field(1.5e-3, gt=0, description="e^-1 radius of the smooth bucket of the metric")
    frame_rate_hz: float = Field(500.0, gt=0, description="the camera's frame rate: one time step per frame")
    settle_s: float = Field(0.0, ge=0, description="phase-shifter settling time between writing and triggering")
    exposure_timeout_s: float = Field(0.1, gt=0)
    calibration_file: str | None = Field(None, description="JSON {volts: [...], phase_rad: [[...] per channel]}")
    max_slew_rad: float = Field(0.0, ge=0, description="largest phase change per frame (0 = unlimited)")
    read_noise: float = Field(0.0, ge=0, description="stand-in camera: read noise, in units of the co-phased peak")
    seed: int = Field(0, ge=0, description="stand-in bench: piston errors and shifter spread")


class Calibration:
    """Phase (radians) versus voltage of every channel; converts both ways by linear interpolation."""

    def __init__(self, volts: np.ndarray, phase_rad: np.ndarray, source: str) -> None:
        volts, phase_rad = np.asarray(volts, dtype=np.float64), np.asarray(phase_rad, dtype=np.float64)
        if volts.ndim != 1 or phase_rad.ndim != 2 or phase_rad.shape[1] != volts.size or volts.size < 2:
            raise RigError(f"calibration {source}: need volts (m,) and phase_rad (channels, m), m >= 2")
        if not (np.all(np.diff(volts) > 0) and np.all(np.diff(phase_rad, axis=1) > 0)):
            # np.interp needs increasing tables; a non-monotonic shifter cannot be inverted at all.
            raise RigError(f"calibration {source}: volts and every channel's phase must increase strictly")
        self.volts, self.phase_rad, self.source = volts, phase_rad, source

    @classmethod
    def from_file(cls, path: str) -> Calibration:
        try:
            data = json.loads(Path(path).read_text())
            return cls(np.array(data["volts"]), np.array(data["phase_rad"]), path)
        except (OSError, KeyError, ValueError, TypeError) as exc:
            raise RigError(f"calibration file {path}: {exc}") from None

    @property
    def channels(self) -> int:
        return self.phase_rad.shape[0]

    def to_volts(self, radians: np.ndarray) -> np.ndarray:
        return np.array([np.interp(r, p, self.volts) for r, p in zip(radians, self.phase_rad, strict=True)])

    def to_radians(self, volts: np.ndarray) -> np.ndarray:
        return np.array([np.interp(v, self.volts, p) for v, p in zip(volts, self.phase_rad, strict=True)])


class ExampleMopaRig(Rig):
    """Piston control of a MOPA fiber array measured by a PVA camera (worked skeleton of a hardware driver)."""

    scenario = "example_mopa"

    config_model = MopaConfig

    def __init__(self, config: MopaConfig | None = None) -> None:
        super().__init__()
        self.config = c = config or MopaConfig()
        self.rig_name = c.rig_name
        # Stand-in only: the SDK objects below would be built from device addresses alone.
        self._bench = OpticalBench(rings=c.rings, pitch_m=c.pitch_m, beamlet_radius_m=c.beamlet_radius_m,
                                   wavelength_m=c.wavelength_m, distance_m=c.distance_m, grid=c.grid,
                                   pixel_pitch_m=c.pixel_pitch_m, seed=c.seed)
        self.card = PhaseShifterCard(self._bench)
        self.camera = PvaCamera(self._bench, c.pixel_pitch_m, c.read_noise, c.seed)
        self.calibration: Calibration | None = None
        self._description: RigDescription | None = None
        self._bucket: np.ndarray | None = None
        self._applied_at = 0.0
        self._activated_at = 0.0
        self._applied = np.zeros(0)

    # --- lifecycle -------------------------------------------------------------------

    def _on_configure(self) -> None:
        """Open the devices, load the calibration, read the actuator limits, build the description."""
        c = self.config
        self.card.open(c.card_device)
        self.camera.open(c.camera_device)
        # Calibration: a file from your own calibration run wins over the card's factory table.
        if c.calibration_file:
            self.calibration = Calibration.from_file(c.calibration_file)
        else:
            self.calibration = Calibration(*self.card.read_calibration(), source=f"{c.card_device} EEPROM")
        if self.calibration.channels != self.card.channels:
            raise RigError(f"calibration has {self.calibration.channels} channels, the card {self.card.channels}")
        # Actuator limits: the card's voltage range, mapped through the calibration into radians,
        # and never wider than the calibrated range (outside it the conversion would be a guess).
        v_lo, v_hi = self.card.voltage_limits()
        v_lo = np.maximum(v_lo, self.calibration.volts[0])
        v_hi = np.minimum(v_hi, self.calibration.volts[-1])
        if np.any(v_lo >= v_hi):
            raise RigError("calibration does not overlap the card's voltage range")
        lo, hi = self.calibration.to_radians(v_lo), self.calibration.to_radians(v_hi)
        safe = np.clip(0.0, lo, hi)  # zero phase: the fibers as they are, the state an idle card settles to
        channels = tuple(ChannelSpec(f"piston_{i:02d}", "rad", float(lo[i]), float(hi[i]), float(safe[i]),
                                     c.max_slew_rad) for i in range(self.card.channels))
        axis = (np.arange(c.grid) - (c.grid - 1) / 2) * c.pixel_pitch_m
        x, y = np.meshgrid(axis, axis)
        self._bucket = np.exp(-(x**2 + y**2) / c.bucket_radius_m**2).astype(np.float32)
        centres = hexagonal_centres(c.rings, c.pitch_m)
        self._description = RigDescription(
            rig=self.rig_name,
            scenario=self.scenario,
            channels=channels,
            image=ImageSpec(c.grid, c.grid, c.pixel_pitch_m, float(axis[0]), float(axis[0])),
            time_step_s=1.0 / c.frame_rate_hz,
            timing_mode=TimingMode.FREERUN,  # hardware runs at the camera's rate; the service sets the mode it serves
            frame_period_s=1.0 / c.frame_rate_hz,
            geometry=Geometry(
                subaperture_x_m=tuple(float(v) for v in centres[:, 0]),
                subaperture_y_m=tuple(float(v) for v in centres[:, 1]),
                subaperture_diameter_m=c.pitch_m,
                beamlet_radius_m=c.beamlet_radius_m,
                wavelength_m=c.wavelength_m,
                distance_m=c.distance_m,
                controls_per_subaperture=1,
                aperture_diameter_m=2 * c.rings * c.pitch_m + c.pitch_m,
            ),
            metric="power_in_bucket_fraction",
            config_json=json.dumps({**c.model_dump(), "calibration_source": self.calibration.source}),
            software=SOFTWARE,
            seed=c.seed,  # a real driver reports 0: hardware has no seed (this stand-in's bench has one)
        )

    def _on_activate(self) -> None:
        """Enable the output: first the safe phases, then emission, so the laser never starts at random phases."""
        self._write(self._description.safe_command)
        # Real hardware: arm the card's hardware watchdog here if it has one, so the output drops
        # by itself when this process stops writing (a crash the plant service cannot catch).
        self.card.enable_output(True)
        self._activated_at = time.monotonic()

    def _on_apply(self, control: np.ndarray, kind: CommandKind) -> None:
        """Radians -> volts through the calibration, with the limits enforced once more before the DAC."""
        # The plant service has clamped the command to the channel limits of describe(); a value
        # outside them here is a bug upstream, and writing it could damage the shifters: refuse.
        desc = self._description
        if np.any(control < desc.lower_limits) or np.any(control > desc.upper_limits):
            raise RigError("control outside the actuator limits reached the driver; refusing to write it")
        # MEASURE and APPLY are the same on hardware: both set the phases and measure.
        self._write(control)

    def _on_read(self) -> Measurement:
        """Trigger the camera once the shifters have settled, read the frame, compute the metric."""
        # Timing: the phases must have settled before the exposure starts. Electro-optic shifters
        # settle in well under a microsecond; piezo fiber stretchers take milliseconds.
        wait = self._applied_at + self.config.settle_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        self.camera.trigger()
        image = self.camera.read_frame(self.config.exposure_timeout_s)
        if image.shape != (self.config.grid, self.config.grid):
            raise RigError(f"camera frame is {image.shape}, configured {self.config.grid}x{self.config.grid}")
        total = float(image.sum(dtype=np.float64))
        # Metric: the power fraction inside the smooth bucket; 0 when the laser is off (no power at all).
        metric = float((image * self._bucket).sum(dtype=np.float64) / total) if total > 1e-30 else 0.0
        return Measurement(time.monotonic() - self._activated_at, metric, image, self._applied.copy())

    def _on_deactivate(self) -> None:
        """The safe state: laser off first, then the safe phases."""
        self.card.enable_output(False)
        self._write(self._description.safe_command)

    def _on_shutdown(self) -> None:
        """Close the devices; switch the laser off once more first: it costs nothing and covers a deactivation
        that itself failed (after a fault, shutdown() runs _on_deactivate() before this hook)."""
        try:
            self.card.enable_output(False)
        except RuntimeError:
            pass  # the card never opened: there is no output to disable
        self.camera.close()
        self.card.close()

    # --- the control interface ------------------------------------------------------

    def describe(self) -> RigDescription:
        if self._description is None:
            raise RigError("ExampleMopaRig.describe() needs configure() first: the limits come from the card")
        return self._description

    def _write(self, radians: np.ndarray) -> None:
        self.card.write_voltages(self.calibration.to_volts(radians))
        self._applied_at = time.monotonic()
        # Report what the DAC really outputs (quantized), converted back to radians: a frame's
        # control is the control actually applied (docs/protocol.md 3.1).
        self._applied = self.calibration.to_radians(self.card.read_voltages())
