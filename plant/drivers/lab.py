"""``LabRig``: a lab's PVA camera (GigE Vision), actuator instrument and MOPA laser (SCPI) behind one Rig.

    powerbeam plant --driver plant.drivers.lab:LabRig --rig lab --set camera=127.0.0.1 \\
        --set actuator=TCPIP::127.0.0.1::5025::SOCKET --set laser=none --set calibration=lab.toml

The camera is plant/drivers/genicam.py, the instruments plant/drivers/scpi.py, the calibration file
(camera settings, channel volts, the PVA metric) plant/drivers/calibration.py. The safety order, which
the tests check on the fake instrument's log:

- activate: the safe command written, read back and checked, output on, then emission on;
- deactivate and every fault: emission off first, then the safe command, then output off;
- a fault is a :class:`~plant.rig.RigError` and the rig's FAULT state, never a silent retry: a read-back
  that differs from what was written by more than ``tolerance_v``, a camera that delivers no frame
  within ``frame_timeout_s``, an instrument error in ``SYST:ERR?``, a wrong acknowledgement, a timeout,
  a lost connection. The safe sequence runs at once, before the error is raised; a step that fails
  does not skip the next, and an actuator whose connection broke is reopened once for it.

Time: ``sim_time_s`` is seconds since activation by the host's clock at the frame's arrival; a frame's
control is what the instrument read back (converted to control units), or what it acknowledged between
read-backs (``verify_every``).
"""

from __future__ import annotations

import json
import time

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from plant.drivers.calibration import LabCalibration, PvaMetric
from plant.drivers.genicam import Acquisition, GenICamCamera
from plant.drivers.scpi import ActuatorInstrument, InstrumentError, LaserInstrument, load_profile
from plant.rig import Measurement, Rig, RigError
from protocol.messages import ChannelSpec, CommandKind, ImageSpec, RigDescription, TimingMode

SOFTWARE = "powerbeam lab driver 1 (Aravis GenICam camera, PyVISA SCPI instruments)"
NONE = "none"


class LabConfig(BaseModel):
    """Settings of the lab rig (``--set KEY=VALUE`` on the plant command line)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rig_name: str = Field("lab", description="the rig's name (keys powerbeam/<rig>/...; the plant's --rig)")
    camera: str = Field(description="the camera's IP address or Aravis device id")
    actuator: str = Field(description="the actuator instrument's VISA resource, e.g. TCPIP::host::5025::SOCKET")
    laser: str = Field(NONE, description="the laser's VISA resource, or none")
    calibration: str = Field(description="the lab's calibration file (TOML)")
    actuator_profile: str | None = Field(None, description="SCPI profile of the actuator (default profile if unset)")
    laser_profile: str | None = Field(None, description="SCPI profile of the laser (default profile if unset)")
    visa_library: str = Field("@py", description="PyVISA backend: @py (pyvisa-py), a vendor VISA path, or @sim")
    settle_s: float = Field(0.0, ge=0, description="wait between a write and the frame that measures it")


class LabRig(Rig):
    """A GigE Vision camera, an actuator instrument and an optional laser, by a calibration file."""

    scenario = "lab"
    config_model = LabConfig

    def __init__(self, config: LabConfig) -> None:
        super().__init__()
        self.config = config
        self.rig_name = config.rig_name
        self.calibration: LabCalibration | None = None
        self.camera: GenICamCamera | None = None
        self.actuator: ActuatorInstrument | None = None
        self.laser: LaserInstrument | None = None
        self.fault_log: list[str] = []
        """The safe sequence's steps after a fault, in order, with the errors of those that failed."""
        self._description: RigDescription | None = None
        self._metric: PvaMetric | None = None
        self._applied = np.zeros(0)
        self._written_at = 0.0
        self._activated_ns = 0
        self._writes = 0
        self._verified = 0
        self._safe = True  # nothing is driven before activate()

    # --- lifecycle ---------------------------------------------------------------------------

    def _on_configure(self) -> None:
        c = self.config
        self.calibration = cal = LabCalibration.from_file(c.calibration)
        self._metric = PvaMetric(cal.pva)
        self.camera = GenICamCamera(c.camera, cal.camera)
        self.actuator = ActuatorInstrument(c.actuator, load_profile(c.actuator_profile), visa_library=c.visa_library)
        if c.laser.lower() != NONE:
            self.laser = LaserInstrument(c.laser, load_profile(c.laser_profile), visa_library=c.visa_library)
        camera_id = self.camera.open()
        actuator_id = self.actuator.open()
        self.actuator.read_volts(len(cal.actuator.channels))  # the instrument has as many channels as the file
        laser_id = ""
        if self.laser is not None:
            laser_id = self.laser.open()
            self.laser.set_emission(False)  # never start with a laser that someone left emitting
        self._description = self._describe(cal, {"camera": camera_id, "actuator": actuator_id, "laser": laser_id})

    def _describe(self, cal: LabCalibration, identities: dict) -> RigDescription:
        cam, pva = cal.camera, cal.pva
        x0, y0, w, h = pva.region
        # The PVA region's centre is the origin, as in the emulator's images.
        origin_x = -(x0 + (w - 1) / 2) * pva.pixel_pitch_m
        origin_y = -(y0 + (h - 1) / 2) * pva.pixel_pitch_m
        period = 1.0 / cam.frame_rate_hz
        channels = tuple(ChannelSpec(ch.name, ch.unit, ch.min, ch.max, ch.safe, ch.slew)
                         for ch in cal.actuator.channels)
        return RigDescription(
            rig=self.rig_name, scenario=self.scenario, channels=channels,
            image=ImageSpec(cam.width, cam.height, pva.pixel_pitch_m, origin_x, origin_y),
            time_step_s=period, timing_mode=TimingMode.FREERUN, frame_period_s=period,
            metric="pva_weighted_sum_over_reference",
            config_json=json.dumps({**self.config.model_dump(), "calibration_file": cal.model_dump(mode="json"),
                                    "identities": identities}),
            software=SOFTWARE, seed=0,
        )

    def _on_activate(self) -> None:
        self.camera.start()
        self.camera.check_delivers()  # a camera that shows nothing must not see the laser switched on
        self._activated_ns = time.time_ns()
        safe = self._description.safe_command
        self._safe = False  # from here on a fault runs the safe sequence (_on_fault)
        self._write(safe, verify=True)
        self.actuator.set_output(True)
        if self.laser is not None:
            self.laser.set_emission(True)

    def _on_deactivate(self) -> None:
        if not self._safe:
            self._safe_sequence(fault=False)
        self.camera.stop()

    def _on_fault(self) -> None:
        if not self._safe:  # nothing is driven before activate(), nor after a safe sequence
            self._safe_sequence(fault=True)

    def _on_shutdown(self) -> None:
        for device in (self.laser, self.actuator, self.camera):
            if device is not None:
                device.close()

    # --- the control interface ------------------------------------------------------------------

    def describe(self) -> RigDescription:
        if self._description is None:
            raise RigError("LabRig.describe() needs configure() first: the channels come from the calibration file")
        return self._description

    def counters(self) -> dict[str, int]:
        out = {"actuator_writes": self._writes, "actuator_readbacks": self._verified}
        if self.camera is not None:
            out.update(self.camera.counter_snapshot())
        return out

    def _on_apply(self, control: np.ndarray, kind: CommandKind) -> None:
        desc = self._description
        if np.any(control < desc.lower_limits) or np.any(control > desc.upper_limits):
            raise RigError("control outside the actuator limits reached the driver; refusing to write it")
        self._write(control, self._writes % self.calibration.actuator.verify_every == 0)

    def _on_read(self) -> Measurement:
        camera = self.camera
        wait = self._written_at + self.config.settle_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        if camera.settings.acquisition is Acquisition.TRIGGERED:
            before = camera.delivered
            camera.trigger()
            frame = camera.next_frame(after=before)
        else:
            frame = camera.next_frame()
        image = frame.image.astype(np.float32)
        t = (frame.system_timestamp_ns - self._activated_ns) / 1e9
        return Measurement(t, self._metric(image), image, self._applied.copy())

    # --- writing and the safe sequence -----------------------------------------------------------

    def _write(self, control: np.ndarray, verify: bool) -> None:
        actuator, cal = self.actuator, self.calibration.actuator
        volts = cal.to_volts(np.asarray(control, dtype=np.float64))
        actuator.write_volts(volts)
        self._written_at = time.monotonic()
        self._writes += 1
        self._applied = np.array(control, dtype=np.float64)
        if verify:
            back = actuator.read_volts(volts.size)
            self._verified += 1
            worst = int(np.argmax(np.abs(back - volts)))
            if abs(back[worst] - volts[worst]) > cal.tolerance_v:
                actuator.check_errors()  # an instrument error explains the difference better than we can
                raise InstrumentError(
                    f"{actuator.resource}: read-back of {cal.channels[worst].name} is {back[worst]:.6f} V, "
                    f"{volts[worst]:.6f} V written (tolerance {cal.tolerance_v:g} V)")
            self._applied = cal.to_control(back)

    def _safe_sequence(self, fault: bool) -> None:
        """Emission off, the safe command, output off: each step tried even if one before it failed.

        After a fault the steps that failed are logged in :attr:`fault_log` (the fault itself is what is
        raised); on a plain deactivation the first failure is raised after all steps were tried.
        """
        errors: list[str] = []
        self.fault_log.clear()

        def step(name: str, fn, *args) -> None:
            try:
                fn(*args)
                self.fault_log.append(name)
            except Exception as exc:
                errors.append(f"{name}: {exc}")
                self.fault_log.append(f"{name} FAILED: {exc}")

        if self.laser is not None:
            step("emission off", self.laser.set_emission, False)
        if fault:
            self._reopen_actuator_if_broken()
        step("safe command", self._write_safe)
        step("output off", self.actuator.set_output, False)
        self._safe = True
        if errors and not fault:
            raise RigError(f"LabRig: the safe sequence failed: {'; '.join(errors)}")

    def _write_safe(self) -> None:
        # Verified whatever verify_every says: the one write that must be known to have landed.
        self._write(self._description.safe_command, verify=True)

    def _reopen_actuator_if_broken(self) -> None:
        """A connection that failed mid-message holds a half-read reply or none: start a fresh one."""
        try:
            if self.actuator.query(self.actuator.profile.common.identify).strip() == self.actuator.identity:
                return  # a late reply of the failed query would answer instead, and differ
        except InstrumentError:
            pass
        self.actuator.close()
        try:
            self.actuator.open()
            self.fault_log.append("actuator reopened")
        except InstrumentError as exc:
            self.fault_log.append(f"actuator reopen FAILED: {exc}")
