"""A classical image-based reference: the geometric focus plus an integrator on the PVA spot's centroid.

Not a controller of the paper: it answers "what does an image -> tilt law alone give on this rig?", the
part of the compensation the AI controller's network can learn from the PVA image (the rest, defocus and
higher orders, the image shows only through the spot's shape). Each step

    c_t = centroid of I_t (metres on the PVA),  a_{t+1} = a_t - g c_t k R / (2 L),
    u_{t+1} = u_focus + a_{t+1} R_tilt,

with a the Zernike tilts (rad RMS; Noll's Z_2 = 2 rho cos(theta) on the aperture of radius R moves the
spot by 2 a L / (k R)), R_tilt the tilt rows of section 2.6's matrix and g the fraction of the
displacement corrected per step (1: in one step for a linear phase; the fiber array's tilt rows make a
piecewise one, and in vacuum on the fast beam the spot moves 0.70-0.88 of 2 a L / (k R) for a = 0.5-1.5 rad,
so g = 1 undershoots). One APPLY per step; nothing is learned.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from controller.base import Action, Controller
from controller.zernike import ZernikeBasis, aperture_radius, focus_command
from protocol.messages import CommandKind, Frame, RigDescription


class CentroidConfig(BaseModel):
    """Gain of the centroid integrator."""

    model_config = ConfigDict(extra="forbid")

    gain: float = Field(0.05, gt=0, le=1, description="fraction of the spot's displacement corrected per step")


class CentroidTracker(Controller):
    """Focus + tilt integrator on the spot centroid (module docstring); needs a fiber-array geometry."""

    name = "centroid"

    def __init__(self, config: CentroidConfig | None = None) -> None:
        super().__init__()
        self.config = config or CentroidConfig()

    def reset(self, description: RigDescription) -> None:
        super().reset(description)
        g = description.geometry
        self.focus = focus_command(description)
        self.tilts = ZernikeBasis.from_description(description, 1).matrix  # (2, K): x, y tilt rows
        k = 2.0 * math.pi / g.wavelength_m
        self._metres_to_tilt = self.config.gain * k * aperture_radius(g) / (2.0 * g.distance_m)
        im = description.image
        self._x = im.origin_x_m + im.pixel_pitch_m * np.arange(im.width)
        self._y = im.origin_y_m + im.pixel_pitch_m * np.arange(im.height)
        self._lower, self._upper = description.lower_limits, description.upper_limits
        self.tilt = np.zeros(2)

    def _command(self) -> Action:
        u = np.clip(self.focus + self.tilt @ self.tilts, self._lower, self._upper)
        return Action(u, CommandKind.APPLY)

    def start(self) -> Action:
        self.tilt[:] = 0.0
        return self._command()

    def step(self, frame: Frame) -> Action:
        image = np.asarray(frame.image, dtype=np.float64)
        total = image.sum()
        if total > 0:
            cx = float(image.sum(axis=0) @ self._x) / total
            cy = float(image.sum(axis=1) @ self._y) / total
            self.tilt -= self._metres_to_tilt * np.array([cx, cy])
        self.updates += 1
        return self._command()

    def status(self) -> dict[str, float]:
        return {"tilt_x": float(self.tilt[0]), "tilt_y": float(self.tilt[1]), "updates": float(self.updates)}
