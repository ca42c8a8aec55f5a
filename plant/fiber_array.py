"""The fiber-array transmitter: hexagonal subapertures with Gaussian beamlets, paper eq. (1).

U0(r) = A0 sum_n H_n(r) exp(-|r - r_n|^2 / a0^2) exp(i theta_n(r)),
theta_n(r) = t_n . (r - r_n) + p_n (paper section 1.1, with k phi_n = theta_n).

Choices (documented, configurable):

- Beamlet radius a0 = 0.45 d. Eq. (1) puts exp(-|r|^2/a0^2) on the *field*, so a0 is
  the e^-1 field (1/e^2 intensity) radius, the usual Gaussian waist; section 3.2's
  "beamlet diameters a0 = 0.9 d" then reads as 2 a0 = 0.9 d, the fill factor of a
  fiber collimator. Section 1.1 calls a0 the "e^-1 fall-off in intensity" radius,
  which contradicts eq. (1) by sqrt(2); the equation is what is simulated, so we
  follow it. The hard aperture H cuts the beamlet at |r - r_n| = d/2 = 1.11 a0.
- Control units: piston p_n in radians of phase (p_n = k c_n, c_n the paper's path
  length in metres); tilt t_n = (t_x, t_y) in radians of phase per metre
  (t_n = k s_n, s_n the paper's dimensionless tilt angle). Radians keep the control
  vector on one scale and match the Zernike-space transform u = u_Z R of section 2.6,
  whose tilt rows are projections on (x - x_n) per metre.
- Control vector order (K = 3 N_sa): all pistons, then all x tilts, then all y tilts,
  the row order of the paper's matrix R (section 2.6); K = N_sa is piston only
  (tilts fixed at zero). Channels are named piston_00, ..., tilt_x_00, ..., tilt_y_00.
- Subaperture order: the centre, then ring by ring counter-clockwise from +x.
- A0 makes the transmitted power ``power_w`` watts (it does not depend on the controls).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.propagation import SamplingError

CONTROL_MODES = ("piston_tilt", "piston")


def hex_centres(rings: int, pitch: float) -> np.ndarray:
    """Centres (x, y) of a hexagonal array with ``rings`` rings around one centre: 1 + 3 m (m + 1) points."""
    pts = [(0.0, 0.0)]
    for m in range(1, rings + 1):
        corners = [
            (m * pitch * math.cos(math.radians(60 * k)), m * pitch * math.sin(math.radians(60 * k))) for k in range(7)
        ]
        for k in range(6):
            (x0, y0), (x1, y1) = corners[k], corners[k + 1]
            for i in range(m):
                pts.append((x0 + (x1 - x0) * i / m, y0 + (y1 - y0) * i / m))
    return np.array(pts)


@dataclass(frozen=True)
class _Box:
    ys: slice
    xs: slice
    amplitude: np.ndarray  # A0 H exp(-rho^2/a0^2) over the box, float64
    x: np.ndarray  # x - x_n along the box columns
    y: np.ndarray  # y - y_n along the box rows


class FiberArray:
    """A hexagonal fiber-array transmitter on an n x n grid of pitch delta (paper eq. (1), section 3.2)."""

    def __init__(
        self,
        n: int,
        delta: float,
        rings: int = 2,
        subaperture_diameter: float = 0.06,
        pitch: float = 0.06,
        beamlet_radius: float | None = None,
        controls: str = "piston_tilt",
        power_w: float = 1.0,
    ) -> None:
        if controls not in CONTROL_MODES:
            raise ValueError(f"controls must be one of {CONTROL_MODES}, got {controls!r}")
        self.n, self.delta = int(n), float(delta)
        self.rings = int(rings)
        self.subaperture_diameter = float(subaperture_diameter)
        self.pitch = float(pitch)
        self.beamlet_radius = 0.45 * self.subaperture_diameter if beamlet_radius is None else float(beamlet_radius)
        self.controls = controls
        self.power_w = float(power_w)
        self.centres = hex_centres(self.rings, self.pitch)
        if self.subaperture_diameter / self.delta < 8:
            raise SamplingError(
                f"subaperture diameter {self.subaperture_diameter:.4g} m is only "
                f"{self.subaperture_diameter / self.delta:.3g} grid pixels of {self.delta:.4g} m (need >= 8)"
            )
        self._boxes = self._build_boxes()
        self._u0 = np.zeros((self.n, self.n), dtype=np.complex64)

    # --- geometry ----------------------------------------------------------------------

    @property
    def num_subapertures(self) -> int:
        return int(self.centres.shape[0])

    @property
    def num_controls(self) -> int:
        """K: N_sa (piston only) or 3 N_sa (piston and tip/tilt)."""
        return self.num_subapertures * (3 if self.controls == "piston_tilt" else 1)

    @property
    def aperture_radius(self) -> float:
        """Radius of the circle enclosing all subapertures, metres."""
        return float(np.max(np.hypot(self.centres[:, 0], self.centres[:, 1]))) + self.subaperture_diameter / 2

    def channel_names(self) -> list[str]:
        """piston_00.., then tilt_x_00.., tilt_y_00.. (the R-matrix order of section 2.6)."""
        idx = [f"{i:02d}" for i in range(self.num_subapertures)]
        names = [f"piston_{i}" for i in idx]
        if self.controls == "piston_tilt":
            names += [f"tilt_x_{i}" for i in idx] + [f"tilt_y_{i}" for i in idx]
        return names

    def channel_units(self) -> list[str]:
        n = self.num_subapertures
        return ["rad"] * n + (["rad/m"] * (2 * n) if self.controls == "piston_tilt" else [])

    def _build_boxes(self) -> list[_Box]:
        n, d = self.n, self.delta
        half = self.subaperture_diameter / 2
        coords = (np.arange(n) - (n - 1) / 2.0) * d
        boxes = []
        for xc, yc in self.centres:
            i0 = math.ceil((xc - half) / d + (n - 1) / 2 - 1e-9)
            i1 = math.floor((xc + half) / d + (n - 1) / 2 + 1e-9) + 1
            j0 = math.ceil((yc - half) / d + (n - 1) / 2 - 1e-9)
            j1 = math.floor((yc + half) / d + (n - 1) / 2 + 1e-9) + 1
            if i0 < 0 or j0 < 0 or i1 > n or j1 > n:
                raise SamplingError(f"subaperture at ({xc:.3g}, {yc:.3g}) m leaves the {n * d:.3g} m grid")
            x = coords[i0:i1] - xc
            y = coords[j0:j1] - yc
            rho2 = x[None, :] ** 2 + y[:, None] ** 2
            amp = np.where(rho2 <= half * half, np.exp(-rho2 / self.beamlet_radius**2), 0.0)
            boxes.append(_Box(slice(j0, j1), slice(i0, i1), amp, x, y))
        power = sum(float(np.sum(b.amplitude**2)) for b in boxes) * d * d
        a0 = math.sqrt(self.power_w / power)
        return [_Box(b.ys, b.xs, a0 * b.amplitude, b.x, b.y) for b in boxes]

    # --- fields ------------------------------------------------------------------------

    def split_control(self, control: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pistons [rad], tilt_x [rad/m], tilt_y [rad/m]) from a control vector of length K."""
        u = np.asarray(control, dtype=np.float64)
        if u.shape != (self.num_controls,):
            raise ValueError(f"control vector must have shape ({self.num_controls},), got {u.shape}")
        n = self.num_subapertures
        if self.controls == "piston":
            return u, np.zeros(n), np.zeros(n)
        return u[:n], u[n : 2 * n], u[2 * n :]

    def transmitter_field(self, control: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """U0 on the grid (complex64, n x n) for one control vector, paper eq. (1).

        The phase is separable within a subaperture, exp(i p) exp(i t_y y) exp(i t_x x),
        so each beamlet costs one outer product over its bounding box.
        """
        p, tx, ty = self.split_control(control)
        u0 = self._u0 if out is None else out
        u0[...] = 0
        for k, b in enumerate(self._boxes):
            u0[b.ys, b.xs] += self._beamlet(k, p, tx, ty)
        return u0 if out is not None else u0.copy()

    def transmitter_field_batch(self, controls: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """U0 for a batch of control vectors (B, K) -> (B, n, n) complex64."""
        controls = np.asarray(controls, dtype=np.float64)
        if controls.ndim != 2:
            raise ValueError(f"controls must have shape (B, K), got {controls.shape}")
        if out is None:
            out = np.empty((controls.shape[0], self.n, self.n), dtype=np.complex64)
        for i, c in enumerate(controls):
            self.transmitter_field(c, out=out[i])
        return out

    def _beamlet(self, k: int, p: np.ndarray, tx: np.ndarray, ty: np.ndarray) -> np.ndarray:
        b = self._boxes[k]
        return b.amplitude * np.outer(np.exp(1j * (ty[k] * b.y + p[k])), np.exp(1j * tx[k] * b.x))

    def control_gradient(self, control: np.ndarray, adjoint: np.ndarray) -> np.ndarray:
        """dJ/du for J = <U_L, W U_L>, given the adjoint field V = P^dagger W U_L at z = 0.

        dJ = 2 Re sum conj(V) dU0 with dU0 = i U0_n dp_n (piston) and i (x - x_n) U0_n dt_x,n
        (tilt), U0_n the n-th beamlet alone (bounding boxes of neighbours overlap), so
        dJ/dp_n = -2 Im sum_box conj(V) U0_n, and likewise with x - x_n, y - y_n.
        """
        p, tx, ty = self.split_control(control)
        n = self.num_subapertures
        g = np.zeros(self.num_controls)
        for k, b in enumerate(self._boxes):
            prod = np.conj(adjoint[b.ys, b.xs]).astype(np.complex128) * self._beamlet(k, p, tx, ty)
            g[k] = -2.0 * np.sum(prod).imag
            if self.controls == "piston_tilt":
                g[n + k] = -2.0 * np.sum(prod * b.x[None, :]).imag
                g[2 * n + k] = -2.0 * np.sum(prod * b.y[:, None]).imag
        return g

    def focus_control(self, wavelength: float, distance: float) -> np.ndarray:
        """Controls approximating a lens of focal length ``distance`` with pistons and tilts.

        Each beamlet is tilted towards the axis, t_n = -k r_n / L, and its piston matches the
        focusing wavefront exp(-i k |r|^2 / 2L) at its centre, p_n = -k |r_n|^2 / (2L): the
        piecewise-linear approximation of the paraboloid of section 2.6.
        """
        k = 2.0 * math.pi / wavelength
        x, y = self.centres[:, 0], self.centres[:, 1]
        p = -k * (x * x + y * y) / (2.0 * distance)
        if self.controls == "piston":
            return p
        return np.concatenate([p, -k * x / distance, -k * y / distance])


class TorchTransmitter:
    """Eq. (1) evaluated where the propagation runs (a torch device: ``cuda``, or ``cpu`` for the torch backend).

    The beamlets' bounding boxes are padded to one size and stacked once: amplitudes A0 H exp(-rho^2/a0^2)
    (S, h, w), offsets x - x_n (S, w) and y - y_n (S, h), and each box pixel's index in the flat n x n
    grid. Per exchange only the K controls go to the device; each beamlet is the same separable outer
    product as :meth:`FiberArray.transmitter_field`, summed into the field with one ``index_add_``
    (neighbouring boxes overlap only where at most two beamlets are nonzero, so the sum does not depend
    on the order the device adds in). Computed in float64 and stored as complex64, like the numpy path.
    """

    def __init__(self, fiber: FiberArray, device: Any) -> None:
        import torch

        self._torch = torch
        self.fiber = fiber
        self.device = torch.device(device)
        boxes = fiber._boxes
        s, n = len(boxes), fiber.n
        h = max(b.amplitude.shape[0] for b in boxes)
        w = max(b.amplitude.shape[1] for b in boxes)
        amp, x, y = np.zeros((s, h, w)), np.zeros((s, w)), np.zeros((s, h))
        index = np.zeros((s, h, w), dtype=np.int64)
        for k, b in enumerate(boxes):
            bh, bw = b.amplitude.shape
            amp[k, :bh, :bw] = b.amplitude
            x[k, :bw], y[k, :bh] = b.x, b.y
            # Padding pixels carry amplitude 0; any index inside the grid does for them.
            rows = np.minimum(np.arange(h) + b.ys.start, n - 1)
            cols = np.minimum(np.arange(w) + b.xs.start, n - 1)
            index[k] = rows[:, None] * n + cols[None, :]
        self._amp, self._x, self._y = (torch.as_tensor(a, dtype=torch.float64, device=self.device)
                                       for a in (amp, x, y))
        self._index = torch.as_tensor(index.reshape(-1), dtype=torch.int64, device=self.device)
        self._zeros = torch.zeros(s, dtype=torch.float64, device=self.device)

    def field_into(self, controls: np.ndarray, out: Any) -> Any:
        """U0 of one control vector (K,) into ``out`` (n, n), or of a batch (B, K) into ``out`` (B, n, n)."""
        torch = self._torch
        u = torch.as_tensor(np.atleast_2d(np.asarray(controls, dtype=np.float64)), device=self.device)
        s = self._amp.shape[0]
        if u.shape[1] != self.fiber.num_controls:
            raise ValueError(f"control vector must have {self.fiber.num_controls} values, got {u.shape[1]}")
        p = u[:, :s]
        tx = u[:, s:2 * s] if u.shape[1] > s else self._zeros.expand_as(p)
        ty = u[:, 2 * s:] if u.shape[1] > s else self._zeros.expand_as(p)
        row = torch.exp(1j * (ty[:, :, None] * self._y + p[:, :, None]))  # (B, S, h)
        col = torch.exp(1j * (tx[:, :, None] * self._x))  # (B, S, w)
        beamlets = (self._amp * row[:, :, :, None] * col[:, :, None, :]).to(torch.complex64)
        flat = out.view(u.shape[0], -1)
        flat.zero_()
        flat.index_add_(1, self._index, beamlets.reshape(u.shape[0], -1))
        return out
