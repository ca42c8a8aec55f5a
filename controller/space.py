"""The space a controller works in (SPGD in Zernike space, every AI algorithm), and its map to the
rig's K channels.

- ``channels``: normalized channels x = (u - u_0) / s, u = u_0 + s * x (s the
  per-channel scale, 1 by default, or ``"aperture"``: :func:`aperture_scale`), so one
  perturbation amplitude sigma suits all channels;
- ``zernike``: Q Zernike coefficients x = u_Z, u = u_0 + u_Z R (section 2.6).

The offset u_0 (the control at x = 0) is the rig's safe command (``offset="safe"``,
the paper's u_0 = 0: a collimated beam) or the geometric focus (``offset="focus"``):
each beamlet tilted to the target's centre and pistoned onto the focusing wavefront,
p_n = -k |r_n|^2 / (2L), t_n = -k r_n / L (the piecewise-linear thin lens of section
2.6), clamped to the rig's limits. On the fast beam rig the geometric focus reaches the
vacuum optimum J_vac to 1e-5, so x = 0 is a focused beam and x is the correction to it:
without it every output has to carry a constant defocus of about -3.8 rad RMS.

Perturbations, the network's outputs and its u_{t-1} input all live in this space;
:meth:`ControlSpace.from_rig` maps an applied rig command back (exactly for commands
inside the span of R, least squares otherwise).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Literal

import numpy as np

from controller.zernike import GeometryError, TiltScaling, ZernikeBasis, focus_command
from protocol.errors import UserError
from protocol.messages import ChannelSpec, RigDescription

Offset = Literal["safe", "focus"]


class SpaceError(UserError, ValueError):
    """A control space this rig cannot have (unknown space or offset, wrong scale length)."""


def aperture_scale(description: RigDescription) -> np.ndarray:
    """Per-channel scale 1 for pistons (rad) and 2/d for tilts (rad/m, d the subaperture diameter).

    A tilt t tilts a subaperture's phase by t d / 2 at its edge, so with this scale one
    perturbation amplitude moves the edge phase equally through a piston and a tilt (SPGD's
    ``tilt_scale="aperture"``, the AI's ``channel_scale="aperture"``). Without a geometry
    (d = 0) every channel keeps scale 1.
    """
    d = description.geometry.subaperture_diameter_m
    tilts = np.array([c.unit == "rad/m" for c in description.channels], dtype=bool)
    if d <= 0:
        return np.ones(description.num_channels)
    return np.where(tilts, 2.0 / d, 1.0)


class ControlSpace:
    """x (length D) -> rig command u (length K) and back; also the D-channel description the SPGD helper runs on."""

    def __init__(
        self,
        description: RigDescription,
        space: str = "channels",
        channel_scale: list[float] | str | None = None,
        zernike_order: int = 4,
        tilt_scaling: TiltScaling = "least_squares",
        offset: Offset = "safe",
    ) -> None:
        k = description.num_channels
        if offset == "safe":
            self.offset = description.safe_command
        elif offset == "focus":
            try:
                self.offset = focus_command(description)
            except GeometryError as exc:
                raise SpaceError(f"offset = focus: {exc} (or set offset=safe)") from None
        else:
            raise SpaceError(f"unknown offset {offset!r}; choose safe or focus")
        self.basis: ZernikeBasis | None = None
        if space == "zernike":
            if channel_scale is not None:
                raise SpaceError("channel_scale applies to the channels space; Zernike coefficients are unscaled")
            self.basis = ZernikeBasis.from_description(description, zernike_order, tilt_scaling)
            self.description = self.basis.coefficient_description(description)
            self.scale = None
            # Least-squares inverse of R, once: u -> u_Z for applied (clamped) commands.
            self._fit = np.linalg.pinv(self.basis.matrix)
        elif space == "channels":
            if isinstance(channel_scale, str):
                if channel_scale != "aperture":
                    raise SpaceError(f"channel_scale {channel_scale!r}: K numbers or 'aperture'")
                channel_scale = aperture_scale(description).tolist()
            if channel_scale is not None and len(channel_scale) != k:
                raise SpaceError(f"channel_scale has {len(channel_scale)} values, the rig has K = {k}")
            self.scale = np.ones(k) if channel_scale is None else np.asarray(channel_scale, dtype=np.float64)
            if np.any(self.scale <= 0):
                raise SpaceError("channel_scale values must be > 0")
            channels = tuple(ChannelSpec(f"x_{c.name}", "1", -math.inf, math.inf) for c in description.channels)
            self.description = replace(description, channels=channels)
        else:
            raise SpaceError(f"unknown control space {space!r}")
        self.dimension = self.description.num_channels

    def to_rig(self, x: np.ndarray) -> np.ndarray:
        """The rig command u for coordinates x (a new array)."""
        if self.basis is not None:
            return self.basis.to_channels(x) + self.offset
        return self.offset + self.scale * x

    def from_rig(self, u: np.ndarray) -> np.ndarray:
        """Coordinates of a rig command (a new array): exact inverse of :meth:`to_rig` on its range."""
        if self.basis is not None:
            return (np.asarray(u, dtype=np.float64) - self.offset) @ self._fit
        return (np.asarray(u, dtype=np.float64) - self.offset) / self.scale

    def tilt_map(self, description: RigDescription) -> np.ndarray | None:
        """(D, 2) matrix: a change dx of the coordinates -> the Zernike tilts (x, y; rad RMS) it makes.

        Zernike space: the first two coefficients; channels: the least-squares tilt of the command
        change s * dx. None for a rig without a fiber-array geometry.
        """
        if self.basis is not None:
            out = np.zeros((self.dimension, 2))
            out[0, 0] = out[1, 1] = 1.0
            return out
        if not description.geometry.subaperture_x_m:
            return None
        tilt = ZernikeBasis.from_description(description, 1)
        return self.scale[:, None] * np.linalg.pinv(tilt.matrix)

    def mode_map(self, description: RigDescription, zernike_order: int,
                 tilt_scaling: TiltScaling = "least_squares") -> np.ndarray:
        """(Q, D) matrix: the Zernike modes R (section 2.6) as changes of the channel coordinates, R / s, so a
        row times xi = 1 is 1 rad RMS of that mode (the AI's modal probes). Raises GeometryError without a
        fiber-array geometry."""
        if self.basis is not None:
            raise SpaceError("mode_map is a channels-space map (Zernike coordinates are the modes)")
        return ZernikeBasis.from_description(description, zernike_order, tilt_scaling).matrix / self.scale

    def rig_tilt_gain(self, description: RigDescription) -> float | None:
        """Zernike tilt (rad RMS) that moves the target spot by one PVA pixel: k R p / (2 L).

        Noll's tilt Z_2 = 2 rho cos(theta) on an aperture of radius R tilts the wavefront by
        2 a / (k R) rad per rad RMS a, which moves the spot by 2 a L / (k R) on the target at L.
        The reference gain of the image-sensitivity diagnostic; None without geometry.
        """
        from controller.zernike import aperture_radius

        g = description.geometry
        if not g.subaperture_x_m or g.distance_m <= 0 or g.wavelength_m <= 0:
            return None
        k = 2.0 * math.pi / g.wavelength_m
        return k * aperture_radius(g) * description.image.pixel_pitch_m / (2.0 * g.distance_m)
