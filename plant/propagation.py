"""Wave propagation: angular-spectrum steps and the split-step (split-operator) method.

Integrates the paper's parabolic equation (Parab), 2ik dU/dz + laplacian_perp U + 2k^2 n U = 0,
by the split-operator method (paper section 3.2; Schmidt 2010, ch. 8-9): vacuum steps by
the angular spectrum on a fixed N x N grid of pitch delta, turbulence lumped into thin
phase screens exp(i phi_j) between steps.

- The vacuum transfer function of (Parab) is exactly the paraxial (Fresnel) one,
  H(f) = exp(-i pi lambda dz |f|^2) (the common factor e^{ikz} dropped); ``paraxial=False``
  gives the full angular spectrum exp(i 2 pi dz (sqrt(1/lambda^2 - f^2) - 1/lambda)).
  Both are unitary: power is conserved to rounding and +dz then -dz is the identity.
- A step over dz is alias-free only for dz <= N delta^2 / lambda: longer gaps are split
  into equal vacuum sub-steps, each followed by the absorbing window.
- A super-Gaussian window exp(-(r / (0.47 N delta))^16) after every step absorbs light
  scattered to large angles (hard subaperture edges) before it wraps around the grid.
- Sub-pixel wind offsets (plant/turbulence/motion.py, :class:`~plant.turbulence.Wind`): the
  screen j is applied at an offset c_j of a fraction of a pixel as
  exp(i phi(x - c_j)) U = T_c [exp(i phi) T_-c U], with T the exact Fourier shift of the
  field. The shifts commute with the vacuum steps, so they cost only a phase ramp
  folded into the transfer function of the step into screen j's frame (separable, so
  the fftw backend multiplies it in as an outer product of two vectors, never written
  out). The field stays in the frame of the last screen between screens; the last step
  returns it to the lab frame. The absorber is applied in the current frame, i.e.
  displaced by less than a pixel, which is immaterial.

Batched fields (shape (B, N, N)) share the screens and transfer functions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.fft import FFTBackend, TorchBackend, get_backend
from protocol.errors import UserError


class SamplingError(UserError, ValueError):
    """The grid cannot sample this configuration (the message names the numbers)."""


def fresnel_limit(n: int, delta: float, wavelength: float) -> float:
    """Longest alias-free angular-spectrum step on a fixed grid, N delta^2 / lambda, metres."""
    return n * delta * delta / wavelength


def transfer_function(n: int, delta: float, wavelength: float, dz: float, paraxial: bool = True) -> np.ndarray:
    """Vacuum transfer function over dz on the FFT frequency grid (complex128, FFT order)."""
    f = np.fft.fftfreq(n, delta)
    if paraxial:
        h = np.exp(-1j * math.pi * wavelength * dz * f * f)
        return np.outer(h, h)
    f2 = f[:, None] ** 2 + f[None, :] ** 2
    kz = np.sqrt(np.maximum(1.0 / wavelength**2 - f2, 0.0)) - 1.0 / wavelength
    return np.where(f2 < 1.0 / wavelength**2, np.exp(2j * math.pi * dz * kz), 0.0)


@dataclass(frozen=True)
class Absorber:
    """Super-Gaussian absorbing window exp(-(r / (fraction N delta))^order) (Schmidt 2010, sec. 8.6)."""

    fraction: float = 0.47
    order: int = 16
    cutoff: float = 1e-6
    """Window values below this are set to 0: float32 denormals (exp(-90)) make FFTs ~10x slower."""

    def window(self, n: int, delta: float) -> np.ndarray:
        x = (np.arange(n) - (n - 1) / 2.0) * delta
        r = np.hypot(x[:, None], x[None, :])
        w = np.exp(-((r / (self.fraction * n * delta)) ** self.order))
        w[w < self.cutoff] = 0.0
        return w

    def flat_radius(self, n: int, delta: float, tolerance: float = 1e-3) -> float:
        """Radius within which the window transmits at least 1 - tolerance."""
        return self.fraction * n * delta * (-math.log(1.0 - tolerance)) ** (1.0 / self.order)


class AngularSpectrum:
    """A vacuum propagator over one distance by the angular spectrum (transfer function precomputed).

    ``forward(field)`` propagates by +distance, ``backward(field)`` by -distance; both
    return a new array of the backend (numpy for ``fftw``). The distance may exceed
    N delta^2 / lambda only if the field is band-limited enough; this class does not
    sub-step (use :class:`SplitStepPropagator` for long paths).
    """

    def __init__(
        self,
        n: int,
        delta: float,
        wavelength: float,
        distance: float,
        backend: str | FFTBackend = "fftw",
        device: str | None = None,
        paraxial: bool = True,
        threads: int = 2,
    ) -> None:
        self.n, self.delta, self.wavelength, self.distance = int(n), float(delta), float(wavelength), float(distance)
        self.backend = get_backend(backend, device, threads)
        h = transfer_function(self.n, self.delta, self.wavelength, self.distance, paraxial) / (self.n * self.n)
        self._h = self.backend.asarray(h.astype(np.complex64))
        self._hc = self.backend.asarray(np.conj(h).astype(np.complex64))

    def _run(self, field, kernel):
        be = self.backend
        ws = be.workspace(tuple(field.shape))
        be.copy_into(ws.space, field)
        ws.forward()
        be.multiply(ws.spectrum, kernel, out=ws.spectrum)
        ws.inverse()
        return ws.space.copy() if hasattr(ws.space, "copy") else ws.space.clone()

    def forward(self, field):
        """The field after +distance (shape (..., N, N))."""
        return self._run(field, self._h)

    def backward(self, field):
        """The field after -distance: the inverse (and adjoint) of :meth:`forward`."""
        return self._run(field, self._hc)


@dataclass(frozen=True)
class _Op:
    kind: str  # "prop", "screen", "absorb", "shift"
    index: int = -1  # kernel id for prop, screen index for screen
    frame: int | None = None  # screen whose frame a prop/shift moves into (-1: lab frame)


class SplitStepPropagator:
    """Split-step propagation from z = 0 to ``distance`` through thin screens at ``screen_positions``.

    Paper eq. (Parab), section 3.2. Each gap between planes is split into
    ceil(gap / max_step) equal vacuum sub-steps (max_step = N delta^2 / lambda by
    default), each followed by the absorber; a screen multiplies the field at its
    plane. Transfer functions, the absorber and FFT plans are built at construction.

    :meth:`propagate` takes the field at z = 0 (numpy or backend array, (N, N) or
    (B, N, N)) and, per screen, exp(i phi_j) on the grid and its sub-pixel offset
    (y, x) in pixels; it returns the workspace buffer holding the field at z = L,
    valid until the next call with the same shape.

    ``source_radius`` / ``target_radius`` (metres), when given, are checked against
    the grid: both must lie inside the absorber's flat zone, and delta <=
    lambda L / (D_source + D_target) so the grid's band limit carries light from any
    source point to any target point (no sub-step fixes that). Violations raise
    :class:`SamplingError`.
    """

    def __init__(
        self,
        n: int,
        delta: float,
        wavelength: float,
        distance: float,
        screen_positions: Sequence[float] = (),
        backend: str | FFTBackend = "fftw",
        device: str | None = None,
        threads: int = 2,
        planner: str = "FFTW_MEASURE",
        absorber: Absorber | None = Absorber(),
        max_step: float | None = None,
        paraxial: bool = True,
        source_radius: float | None = None,
        target_radius: float | None = None,
    ) -> None:
        self.n, self.delta, self.wavelength, self.distance = int(n), float(delta), float(wavelength), float(distance)
        self.backend = get_backend(backend, device, threads, planner)
        self.paraxial = paraxial
        self.absorber = absorber
        limit = fresnel_limit(self.n, self.delta, self.wavelength)
        if max_step is None:
            max_step = limit
        elif max_step > limit * (1 + 1e-9):
            raise SamplingError(
                f"max_step {max_step:.4g} m exceeds the alias-free step N delta^2 / lambda = {limit:.4g} m "
                f"(N = {self.n}, delta = {self.delta:.4g} m, lambda = {self.wavelength:.4g} m)"
            )
        self.max_step = float(max_step)
        z = np.asarray(list(screen_positions), dtype=np.float64)
        if z.size and (np.any(np.diff(z) < 0) or z[0] < 0 or z[-1] >= self.distance):
            raise ValueError(f"screen positions must be sorted in [0, {self.distance}), got {z.tolist()}")
        self.screen_positions = z
        self._check_geometry(source_radius, target_radius)
        self._build(z)

    # --- construction ------------------------------------------------------------------------

    def _check_geometry(self, source_radius: float | None, target_radius: float | None) -> None:
        g = self.n * self.delta
        flat = self.absorber.flat_radius(self.n, self.delta) if self.absorber else g / 2
        for what, radius in (("transmitter aperture", source_radius), ("target (PVA)", target_radius)):
            if radius is not None and radius > flat:
                raise SamplingError(
                    f"the {what} radius {radius:.4g} m does not fit the grid: the absorber transmits > 99.9% "
                    f"only within {flat:.4g} m of the centre of the {self.n} x {self.delta:.4g} m = {g:.4g} m grid"
                )
        if source_radius is not None and target_radius is not None:
            dmax = self.wavelength * self.distance / (2 * source_radius + 2 * target_radius)
            if self.delta > dmax:
                raise SamplingError(
                    f"grid pitch {self.delta:.4g} m is too coarse: light from the transmitter (D = "
                    f"{2 * source_radius:.4g} m) to the target (D = {2 * target_radius:.4g} m) "
                    f"over {self.distance:.4g} m "
                    f"needs delta <= lambda L / (D1 + D2) = {dmax:.4g} m"
                )

    def _build(self, z: np.ndarray) -> None:
        be = self.backend
        planes = [0.0, *z.tolist(), self.distance]
        ops: list[_Op] = []
        kernel_ids: dict[float, int] = {}
        self._kernels = []  # backend arrays, 1/N^2 folded in
        self._kernel_axes = []  # per-axis factors (numpy complex128), for shifted kernels
        self.step_distances: list[float] = []
        for j in range(len(planes) - 1):
            gap = planes[j + 1] - planes[j]
            target = j if j < len(z) else -1  # the screen at the end of this gap, or the lab frame
            if gap <= 0:
                ops.append(_Op("shift", frame=target))
            else:
                m = max(1, math.ceil(gap / self.max_step - 1e-9))
                dz = gap / m
                kid = kernel_ids.get(dz)
                if kid is None:
                    kid = len(self._kernels)
                    kernel_ids[dz] = kid
                    self._add_kernel(dz)
                for s in range(m):
                    ops.append(_Op("prop", kid, frame=target if s == 0 else None))
                    self.step_distances.append(dz)
                    if self.absorber is not None:
                        ops.append(_Op("absorb"))
            if j < len(z):
                ops.append(_Op("screen", j))
        # The absorber and the screen after a step are fused into one pass over the field.
        fused: list[_Op] = []
        for op in ops:
            if op.kind == "screen" and fused and fused[-1].kind == "absorb":
                fused[-1] = _Op("absorb_screen", op.index)
            else:
                fused.append(op)
        self._ops = fused
        self._zero_kernel_id = None
        if any(op.kind == "shift" for op in ops):
            self._zero_kernel_id = len(self._kernels)
            self._add_kernel(0.0)
        self._absorb = None
        if self.absorber is not None:
            # numpy multiplies complex64 by float32 at full speed; torch promotes the real factor
            # on every call (3x slower), so it gets a complex window.
            dtype = np.float32 if isinstance(be.empty((1,), "float32"), np.ndarray) else np.complex64
            self._absorb = be.asarray(self.absorber.window(self.n, self.delta).astype(dtype))
        self._k_index = np.fft.fftfreq(self.n) * self.n  # integer FFT frequency index
        # On a torch device the shift ramps are made there, so no per-exchange vectors cross to it.
        self._device_ramps = _DeviceRamps(self) if isinstance(be, TorchBackend) else None

    def _add_kernel(self, dz: float) -> None:
        f = np.fft.fftfreq(self.n, self.delta)
        if self.paraxial:
            h = np.exp(-1j * math.pi * self.wavelength * dz * f * f) / self.n
            self._kernel_axes.append(h)
            full = np.outer(h, h)
        else:
            full = transfer_function(self.n, self.delta, self.wavelength, dz, paraxial=False) / (self.n * self.n)
            self._kernel_axes.append(None)
        self._kernels.append(self.backend.asarray(full.astype(np.complex64)))

    @property
    def num_steps(self) -> int:
        """Vacuum (sub-)steps per propagation, i.e. FFT pairs per field."""
        return sum(1 for op in self._ops if op.kind in ("prop", "shift"))

    @property
    def num_screens(self) -> int:
        return int(self.screen_positions.size)

    def workspace(self, batch: int | None = None):
        """The backend workspace for one field (batch None) or a batch of B fields."""
        shape = (self.n, self.n) if batch is None else (int(batch), self.n, self.n)
        return self.backend.workspace(shape)

    # --- propagation -------------------------------------------------------------------------

    def _shifted_multiply(self, spec, kid: int, dy: float, dx: float) -> None:
        """spec <- spec times the transfer function and the Fourier shift by (dy, dx) pixels.

        A paraxial kernel is separable, so the shifted one is the outer product of two vectors,
        multiplied in without being written out (``multiply_outer``); the full angular spectrum's
        is formed in the backend's scratch buffer.
        """
        be = self.backend
        axes = self._kernel_axes[kid]
        if self._device_ramps is not None:
            if axes is not None:
                be.multiply_outer(spec, *self._device_ramps.factors(kid, dy, dx))
            else:
                be.multiply(spec, self._device_ramps.full(kid, dy, dx, be.scratch(spec.shape[-2:])), out=spec)
            return
        ry = np.exp(-2j * math.pi * self._k_index * dy / self.n)
        rx = np.exp(-2j * math.pi * self._k_index * dx / self.n)
        if axes is not None:
            be.multiply_outer(spec, (axes * ry).astype(np.complex64), (axes * rx).astype(np.complex64))
            return
        buf = be.scratch(spec.shape[-2:])
        be.multiply(self._kernels[kid], be.asarray(ry.astype(np.complex64)[:, None]), out=buf)
        be.multiply(buf, be.asarray(rx.astype(np.complex64)[None, :]), out=buf)
        be.multiply(spec, buf, out=spec)

    def propagate(
        self, field, screens: Sequence[Any] | None = None, shifts: Sequence[tuple[float, float]] | None = None
    ):
        """Field at z = L from the field at z = 0 through the screens (exp(i phi_j), grid-sized).

        ``screens`` None means vacuum; ``shifts`` are the sub-pixel (y, x) offsets of the
        screens in pixels (default none).
        """
        be = self.backend
        ws = be.workspace(tuple(field.shape))
        if field is not ws.space:
            be.copy_into(ws.space, field)
        u, spec = ws.space, ws.spectrum
        if screens is not None and len(screens) != self.num_screens:
            raise ValueError(f"expected {self.num_screens} screens, got {len(screens)}")
        frames = [(0.0, 0.0)] * self.num_screens if shifts is None or screens is None else list(shifts)
        current = (0.0, 0.0)
        for op in self._ops:
            kind = op.kind
            if kind == "prop" or kind == "shift":
                kid = op.index if kind == "prop" else self._zero_kernel_id
                dy = dx = 0.0
                if op.frame is not None:
                    target = (0.0, 0.0) if op.frame < 0 else frames[op.frame]
                    dy, dx = current[0] - target[0], current[1] - target[1]
                    current = target
                ws.forward()
                if dy != 0.0 or dx != 0.0:
                    self._shifted_multiply(spec, kid, dy, dx)
                else:
                    be.multiply(spec, self._kernels[kid], out=spec)
                ws.inverse()
            elif kind == "absorb_screen":
                if screens is not None:
                    be.absorb_screen(u, self._absorb, screens[op.index])
                else:
                    be.multiply(u, self._absorb, out=u)
            elif kind == "absorb":
                be.multiply(u, self._absorb, out=u)
            elif screens is not None:
                be.multiply(u, screens[op.index], out=u)
        return u

    def propagate_adjoint(self, field):
        """The adjoint of vacuum :meth:`propagate` applied to a target-plane field (for gradients).

        With unitary steps and a real absorber, the adjoint runs the steps backwards with
        conjugate transfer functions: dJ/dU0 = P^dagger (dJ/dU_L).
        """
        be = self.backend
        ws = be.workspace(tuple(field.shape))
        if field is not ws.space:
            be.copy_into(ws.space, field)
        u, spec = ws.space, ws.spectrum
        for op in reversed(self._ops):
            if op.kind in ("absorb", "absorb_screen"):
                be.multiply(u, self._absorb, out=u)
            elif op.kind in ("prop", "shift"):
                kid = op.index if op.kind == "prop" else self._zero_kernel_id
                ws.forward()
                be.multiply(spec, self._conj_kernel(kid), out=spec)
                ws.inverse()
        return u

    def _conj_kernel(self, kid: int):
        cache = self.__dict__.setdefault("_conj_kernels", {})
        k = cache.get(kid)
        if k is None:
            k = self.backend.asarray(np.conj(self.backend.to_numpy(self._kernels[kid])).astype(np.complex64))
            cache[kid] = k
        return k


class _DeviceRamps:
    """The shifted paraxial transfer functions of :meth:`SplitStepPropagator._shifted_multiply` on a torch
    device: the frequency index and each kernel's axis factors live there (complex128, as the numpy path
    computes them), so a sub-pixel shift costs two small device vectors instead of two uploads."""

    def __init__(self, prop: SplitStepPropagator) -> None:
        import torch

        self._torch = torch
        device = prop.backend.device
        self.n = prop.n
        self.k = torch.as_tensor(prop._k_index, dtype=torch.float64, device=device)
        self.axes = [None if a is None else torch.as_tensor(a, dtype=torch.complex128, device=device)
                     for a in prop._kernel_axes]
        self.kernels = prop._kernels

    def factors(self, kid: int, dy: float, dx: float):
        """(col, row), complex64 on the device: the paraxial kernel ``kid`` shifted by (dy, dx) pixels
        is col[:, None] * row[None, :]."""
        torch = self._torch
        ry = torch.exp((-2j * math.pi * dy / self.n) * self.k)
        rx = torch.exp((-2j * math.pi * dx / self.n) * self.k)
        axes = self.axes[kid]
        return (axes * ry).to(torch.complex64), (axes * rx).to(torch.complex64)

    def full(self, kid: int, dy: float, dx: float, out):
        """The full angular-spectrum kernel ``kid`` shifted by (dy, dx) pixels, written to ``out``."""
        torch = self._torch
        ry = torch.exp((-2j * math.pi * dy / self.n) * self.k).to(torch.complex64)
        rx = torch.exp((-2j * math.pi * dx / self.n) * self.k).to(torch.complex64)
        torch.mul(self.kernels[kid], ry[:, None], out=out)
        return torch.mul(out, rx[None, :], out=out)
