"""The space the AI controller works in, and its map to the rig's K channels.

- ``channels``: normalized channels x = (u - u_safe) / s, u = u_safe + s * x (s the
  per-channel scale, 1 by default), so one perturbation amplitude sigma suits all channels;
- ``zernike``: Q Zernike coefficients x = u_Z, u = u_safe + u_Z R (section 2.6).

Perturbations, the network's outputs and its u_{t-1} input all live in this space.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from controller.zernike import TiltScaling, ZernikeBasis
from protocol.messages import ChannelSpec, RigDescription


class ControlSpace:
    """x (length D) -> rig command u (length K); also the D-channel description the SPGD helper runs on."""

    def __init__(
        self,
        description: RigDescription,
        space: str = "channels",
        channel_scale: list[float] | None = None,
        zernike_order: int = 4,
        tilt_scaling: TiltScaling = "least_squares",
    ) -> None:
        k = description.num_channels
        self.offset = description.safe_command
        self.basis: ZernikeBasis | None = None
        if space == "zernike":
            if channel_scale is not None:
                raise ValueError("channel_scale applies to the channels space; Zernike coefficients are unscaled")
            self.basis = ZernikeBasis.from_description(description, zernike_order, tilt_scaling)
            self.description = self.basis.coefficient_description(description)
            self.scale = None
        elif space == "channels":
            if channel_scale is not None and len(channel_scale) != k:
                raise ValueError(f"channel_scale has {len(channel_scale)} values, the rig has K = {k}")
            self.scale = np.ones(k) if channel_scale is None else np.asarray(channel_scale, dtype=np.float64)
            if np.any(self.scale <= 0):
                raise ValueError("channel_scale values must be > 0")
            channels = tuple(ChannelSpec(f"x_{c.name}", "1", -math.inf, math.inf) for c in description.channels)
            self.description = replace(description, channels=channels)
        else:
            raise ValueError(f"unknown control space {space!r}")
        self.dimension = self.description.num_channels

    def to_rig(self, x: np.ndarray) -> np.ndarray:
        """The rig command u for coordinates x (a new array)."""
        if self.basis is not None:
            return self.basis.to_channels(x) + self.offset
        return self.offset + self.scale * x
