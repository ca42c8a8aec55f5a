"""A software stand-in for the vendor SDK of the imaginary MOPA rig driven by plant/drivers/example_mopa.py.

``PhaseShifterCard`` (open, voltage_limits, read_calibration, write_voltages, read_voltages,
enable_output, close) and ``PvaCamera`` (open, trigger, read_frame, close), backed by
``OpticalBench``, a small deterministic optical model, so that the example driver runs on any
machine. On real hardware this module is the vendor's SDK: the driver imports the SDK instead and
this file is not needed (docs/hardware.md).
"""

from __future__ import annotations

import math

import numpy as np


def hexagonal_centres(rings: int, pitch_m: float) -> np.ndarray:
    """Fiber centres (x, y), metres: the centre, then ring by ring counter-clockwise from +x."""
    points = [(0.0, 0.0)]
    for m in range(1, rings + 1):
        corners = [(m * pitch_m * math.cos(math.pi / 3 * k), m * pitch_m * math.sin(math.pi / 3 * k)) for k in range(7)]
        for k in range(6):
            (x0, y0), (x1, y1) = corners[k], corners[k + 1]
            points.extend((x0 + (x1 - x0) * i / m, y0 + (y1 - y0) * i / m) for i in range(m))
    return np.array(points)


class OpticalBench:
    """The optics between the card's phase shifters and the camera: Fraunhofer far field of Gaussian beamlets.

    Field on the PVA: E(x) = G(x) sum_n exp(i (phi_n(V_n) + a_n)) exp(-i k r_n . x / L), with
    G the far-field envelope of one beamlet (e^-1 field radius w = lambda L / (pi a0)), phi_n(V)
    the true phase response of shifter n and a_n its static piston error (the fiber length
    mismatch the controller has to cancel). Intensity is |E|^2 in units of the co-phased peak.
    """

    def __init__(self, *, rings: int, pitch_m: float, beamlet_radius_m: float, wavelength_m: float,
                 distance_m: float, grid: int, pixel_pitch_m: float, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.centres = hexagonal_centres(rings, pitch_m)
        n = len(self.centres)
        self.piston_error = rng.uniform(-math.pi, math.pi, n)
        # Electro-optic shifters: about V_pi = 3 V per pi radians, a few percent spread, slightly quadratic.
        self.v_pi = 3.0 * (1.0 + 0.05 * rng.standard_normal(n))
        self.quadratic = 0.01 * (1.0 + 0.2 * rng.standard_normal(n))
        axis = (np.arange(grid) - (grid - 1) / 2) * pixel_pitch_m
        x, y = np.meshgrid(axis, axis)  # rows along y, columns along x
        k = 2 * math.pi / wavelength_m
        w = wavelength_m * distance_m / (math.pi * beamlet_radius_m)
        envelope = np.exp(-(x**2 + y**2) / w**2) / n
        tilt = self.centres[:, 0, None] * x.ravel()[None, :] + self.centres[:, 1, None] * y.ravel()[None, :]
        self._basis = envelope.ravel()[None, :] * np.exp(-1j * k * tilt / distance_m)  # (n, pixels)
        self._shape = (grid, grid)
        self.voltages = np.zeros(n)
        self.emission = False

    @property
    def fibers(self) -> int:
        return len(self.centres)

    def phase(self, volts: np.ndarray) -> np.ndarray:
        """The true phase of every shifter at these voltages (what a calibration measures)."""
        return math.pi * volts / self.v_pi + self.quadratic * volts**2

    def intensity(self) -> np.ndarray:
        """The PVA intensity now; zero when the laser does not emit."""
        if not self.emission:
            return np.zeros(self._shape, dtype=np.float32)
        phasors = np.exp(1j * (self.phase(self.voltages) + self.piston_error))
        # A broadcast sum, not a matrix product: BLAS's threaded zgemv costs milliseconds at this size.
        field = (phasors[:, None] * self._basis).sum(axis=0)
        return (np.abs(field) ** 2).reshape(self._shape).astype(np.float32)


class PhaseShifterCard:
    """Stand-in for the SDK of a multichannel phase-shifter card: a 16-bit DAC per fiber plus the emission line.

    The emission enable line is wired through the card in this imaginary rig, so disabling
    the card's output is what switches the laser off.
    """

    VOLTS = (-10.0, 10.0)
    DAC_BITS = 16

    def __init__(self, bench: OpticalBench) -> None:
        self._bench = bench
        self._open = False

    def open(self, device: str) -> None:
        if self._open:
            raise RuntimeError(f"phase-shifter card {device} is already open")
        self._open, self.device = True, device

    def _check_open(self) -> None:
        if not self._open:
            raise RuntimeError("phase-shifter card is not open")

    @property
    def channels(self) -> int:
        return self._bench.fibers

    def voltage_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Lowest and highest voltage of every channel (the DAC range)."""
        self._check_open()
        n = self.channels
        return np.full(n, self.VOLTS[0]), np.full(n, self.VOLTS[1])

    def read_calibration(self) -> tuple[np.ndarray, np.ndarray]:
        """The factory calibration in the card's EEPROM: volts (m,) and the phase of every channel (n, m)."""
        self._check_open()
        volts = np.linspace(*self.VOLTS, 41)
        return volts, np.array([self._bench.phase(np.full(self.channels, v)) for v in volts]).T

    def write_voltages(self, volts: np.ndarray) -> None:
        self._check_open()
        volts = np.asarray(volts, dtype=np.float64)
        if volts.shape != (self.channels,):
            raise ValueError(f"expected {self.channels} voltages, got shape {volts.shape}")
        lo, hi = self.VOLTS
        if not (np.all(volts >= lo) and np.all(volts <= hi)):
            raise ValueError(f"voltage outside [{lo}, {hi}] V")
        step = (hi - lo) / (2**self.DAC_BITS - 1)
        self._bench.voltages = lo + np.round((volts - lo) / step) * step  # what the DAC really outputs

    def read_voltages(self) -> np.ndarray:
        """The voltages the DAC outputs now (after quantization)."""
        self._check_open()
        return self._bench.voltages.copy()

    def enable_output(self, enabled: bool) -> None:
        """Switch the laser emission on or off."""
        self._check_open()
        self._bench.emission = bool(enabled)

    @property
    def output_enabled(self) -> bool:
        return self._bench.emission

    def close(self) -> None:
        if self._open:
            self._bench.emission = False  # the card's own fail-safe: closing it stops emission
            self._open = False


class PvaCamera:
    """Stand-in for the SDK of the camera that reads the PVA: software trigger, then read the exposed frame."""

    def __init__(self, bench: OpticalBench, pixel_pitch_m: float, read_noise: float, seed: int) -> None:
        self._bench = bench
        self.pixel_pitch_m = pixel_pitch_m
        self._read_noise = read_noise
        self._rng = np.random.default_rng(seed + 1)
        self._exposed: np.ndarray | None = None
        self._open = False

    def open(self, device: str) -> None:
        if self._open:
            raise RuntimeError(f"camera {device} is already open")
        self._open, self.device = True, device

    def trigger(self) -> None:
        if not self._open:
            raise RuntimeError("camera is not open")
        image = self._bench.intensity()
        if self._read_noise:
            image = image + self._rng.normal(0.0, self._read_noise, image.shape).astype(np.float32)
        self._exposed = image

    def read_frame(self, timeout_s: float) -> np.ndarray:
        """The frame of the last trigger (float32, rows along y); TimeoutError if none was triggered."""
        if self._exposed is None:
            raise TimeoutError(f"no frame within {timeout_s:g} s (camera not triggered)")
        image, self._exposed = self._exposed, None
        return image

    def close(self) -> None:
        self._open = False
        self._exposed = None
