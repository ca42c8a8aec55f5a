"""The inference loop's gain along the image, measured on the network and bounded (beyond the paper).

A network that maps the PVA image to a control closes a loop through the optics: a spot
displaced by one pixel changes the image, the network's step changes the tilt, the tilt moves
the spot. The loop's gain per step is the **tilt-gain ratio** r: the correcting tilt the step
makes per pixel of spot shift over the tilt that moves the spot by one pixel, k R p / (2 L)
(controller.space.ControlSpace.rig_tilt_gain). r = 1 corrects a displacement in one step
(deadbeat); an integrator x <- x + r e oscillates for 1 < r < 2 and diverges above 2. Nothing in
the paper's training keeps r below 2 (figure 10's AI reached 2-4x), so in inference the step is
scaled by kappa = min(1, bound / |r|), r measured on the live image every ``every`` steps and held
between measurements.

The measurement evaluates the network on the step's own inputs with the image shifted by
+-``shift_px`` pixels along x (columns) and y (rows) (:meth:`ControlNetwork.variants`: no GRU
state advanced, no running statistic observed, no random number drawn) and takes the central
difference of the step, mapped to the least-squares Zernike tilt (controller.space.tilt_map).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from controller.space import ControlSpace
from protocol.messages import RigDescription


def shifted_images(image: torch.Tensor, shift: int) -> torch.Tensor:
    """[I, I moved +s/-s pixels along x (columns), +s/-s along y (rows)] of a (1, 1, Nx, Ny) image; moved-in
    pixels are zero."""
    base = image[0]
    out = [base]
    for dim in (2, 1):
        for s in (shift, -shift):
            n = base.shape[dim]
            moved = torch.zeros_like(base)
            if s > 0:
                moved.narrow(dim, s, n - s).copy_(base.narrow(dim, 0, n - s))
            else:
                moved.narrow(dim, 0, n + s).copy_(base.narrow(dim, -s, n + s))
            out.append(moved)
    return torch.stack(out)


class TiltResponse:
    """Correcting tilt per pixel of spot shift of a change of the controller's coordinates (module docstring)."""

    def __init__(self, space: ControlSpace, description: RigDescription, shift_px: int = 2) -> None:
        self.shift = shift_px
        # Without a fiber array (the tracking rig of section 3.1) the outputs are the spot's
        # coordinates: u moves the spot by -u, so one pixel is corrected by +1 pixel pitch.
        geometry = bool(description.geometry.subaperture_x_m)
        self.reference_gain = space.rig_tilt_gain(description) if geometry else description.image.pixel_pitch_m
        self.sign = -1.0 if geometry else 1.0
        self.to_tilt = space.tilt_map(description)

    def gain(self, outputs: np.ndarray) -> tuple[float, float, float]:
        """(tilt_gain, image_sensitivity, ratio) of the steps for :func:`shifted_images`' five images (rows)."""
        dx = (outputs[1] - outputs[2]) / (2 * self.shift)
        dy = (outputs[3] - outputs[4]) / (2 * self.shift)
        if self.to_tilt is not None:
            gx, gy = dx @ self.to_tilt, dy @ self.to_tilt
        else:
            gx, gy = dx, dy
        tilt_gain = self.sign * 0.5 * (gx[0] + gy[1])
        sensitivity = math.sqrt(0.5 * (gx[0] ** 2 + gy[1] ** 2))
        ratio = tilt_gain / self.reference_gain if self.reference_gain else float("nan")
        return float(tilt_gain), float(sensitivity), float(ratio)


class LoopGainBound:
    """kappa = min(1, bound / |r|) of the inference step, r re-measured every ``every`` steps (module docstring)."""

    def __init__(self, network, space: ControlSpace, description: RigDescription, bound: float, every: int,
                 shift_px: int = 2) -> None:
        if bound <= 0 or every < 1:
            raise ValueError(f"loop-gain bound must be > 0 and its period >= 1, got {bound} and {every}")
        self.network = network
        self.response = TiltResponse(space, description, shift_px)
        if not self.response.reference_gain:
            raise ValueError("the loop-gain bound needs the rig's tilt reference (its geometry or pixel pitch)")
        self.bound = bound
        self.every = every
        self.reset()

    def reset(self) -> None:
        self.kappa = 1.0
        self.steps = 0
        self.measurements = 0
        self.ratio = float("nan")
        """The last measured ratio of the unscaled step."""
        self.max_ratio = 0.0
        """The largest |r| of the unscaled step measured."""
        self.max_applied = 0.0
        """The largest |kappa r| applied."""
        self._kappa_sum = 0.0

    def update(self, image: torch.Tensor, extra: torch.Tensor, state: torch.Tensor, step_of) -> float:
        """kappa for this step: re-measured when due on the step's inputs; ``step_of`` maps the network's
        outputs (B, K) (float64 numpy) to the unscaled steps of the controller's coordinates."""
        if self.steps % self.every == 0:
            images = shifted_images(image, self.response.shift)
            outputs, _ = self.network.variants(images, extra.expand(images.shape[0], -1), state)
            ratio = self.response.gain(step_of(outputs.to("cpu", torch.float64).numpy()))[2]
            self.ratio = ratio
            magnitude = abs(ratio) if math.isfinite(ratio) else 0.0
            self.kappa = min(1.0, self.bound / magnitude) if magnitude > 0 else 1.0
            self.max_ratio = max(self.max_ratio, magnitude)
            self.max_applied = max(self.max_applied, self.kappa * magnitude)
            self.measurements += 1
            self._kappa_sum += self.kappa
        self.steps += 1
        return self.kappa

    def report(self) -> dict[str, float]:
        """Bound, measurements, the largest raw and applied |r|, the mean kappa."""
        mean = self._kappa_sum / self.measurements if self.measurements else 1.0
        return {"loop_gain_bound": self.bound, "loop_gain_measurements": float(self.measurements),
                "loop_gain_max_ratio": self.max_ratio, "loop_gain_max_applied": self.max_applied,
                "loop_gain_mean_kappa": mean}
