"""The power-beaming plant: fiber array -> 5 km of turbulence -> PVA, as an emulated rig.

Paper section 3.2: a 19-subaperture hexagonal fiber array (d = 60 mm), L = 5000 m,
lambda = 1.064 um, Cn2 5e-16..1.5e-15 m^-2/3, 5-10 thin screens moved by a transverse
wind of 1-6 m/s, a 1024 x 1024 grid over 0.8 m, a 0.2 m PVA imaged at 256 x 256, the
smooth Strehl metric with beta = d_a / 4, time step 5e-5 s, K = 3 N_sa = 57 controls.

:class:`BeamRig` implements :class:`plant.rig.EmulatedRig`: ``measure(control, t)`` moves
each screen to its wind offset at t (a pure function of t), builds U0 (eq. (1)),
propagates by the split-step method and returns (J, PVA image). The expensive set-up
(FFT plans, transfer functions, screens, J_vac) happens once in ``_on_configure``.

Presets (:data:`PRESETS`, :func:`make_beam_rig`):

- ``paper``: exactly the numbers above, 10 screens at the slab midpoints.
- ``fast``: 256 x 256 over 0.8 m (delta = 3.125 mm), 5 screens, PVA at native sampling
  (64 x 64 image), hundreds of frames/s on 2 cores. It gives up: 4x coarser sampling
  (19 pixels per subaperture instead of 77, the 40 mm Airy spot and beta = 10 mm span
  13 and 3 pixels), turbulence finer than 6 mm (the grid's Nyquist scale) is absent
  (r0 per screen is still >= 60 pixels), a 64 x 64 instead of 256 x 256 image, and
  5 thicker slabs (weaker modelling of the distributed scintillation).
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from plant.denormals import flush_denormals
from plant.fft import TorchBackend, get_backend
from plant.fiber_array import FiberArray, TorchTransmitter
from plant.propagation import Absorber, SamplingError, SplitStepPropagator
from plant.pva import PhotovoltaicArray, cached_vacuum_optimum, optimize_vacuum_metric
from plant.rig import EmulatedRig
from plant.turbulence import (
    ExtrudedScreen,
    FrozenFlowScreen,
    Wind,
    periodic_screen_shape,
    screen_layout,
    screen_r0,
    wavenumber,
)
from protocol.messages import ChannelSpec, Geometry, ImageSpec, RigDescription, TimingMode

CN2_RANGE = (5e-16, 1.5e-15)
WIND_RANGE = (1.0, 6.0)
SCREENS_RANGE = (5, 10)


class BeamConfig(BaseModel):
    """Configuration of the power-beaming plant (paper section 3.2); lengths in metres, times in seconds."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: str = "paper"
    """Name of the preset this configuration came from (informative)."""
    rig_name: str = "beam"
    seed: int = 0
    # Grid and path.
    grid_size: int = Field(1024, ge=32)
    grid_extent_m: float = Field(0.8, gt=0)
    wavelength_m: float = Field(1.064e-6, gt=0)
    distance_m: float = Field(5000.0, gt=0)
    time_step_s: float = Field(5e-5, gt=0)
    # Turbulence.
    turbulence: bool = True
    cn2: float = 1e-15
    num_screens: int = 10
    screen_placement: Literal["midpoint", "start"] = "midpoint"
    screens: Literal["periodic", "infinite"] = "periodic"
    wind_speed_m_s: float | list[float] = 5.0
    wind_direction_deg: float | list[float] = 0.0
    outer_scale_m: float = Field(50.0, gt=0)
    inner_scale_m: float = Field(0.0, ge=0)
    subharmonics: int = Field(3, ge=0, le=6)
    duration_s: float = Field(2.0, gt=0)
    """Periodic screens are sized not to repeat within this simulated time."""
    screen_cells: int | None = None
    """Periodic screen length (cells) along moving axes instead of the duration-derived one."""
    screen_memory_gb: float = Field(6.0, gt=0)
    # Transmitter.
    rings: int = Field(2, ge=0)
    subaperture_diameter_m: float = Field(0.06, gt=0)
    subaperture_pitch_m: float = Field(0.06, gt=0)
    beamlet_radius_m: float | None = None
    """e^-1 field radius a0 of eq. (1); None means 0.45 d (2 a0 = 0.9 d, section 3.2)."""
    controls: Literal["piston_tilt", "piston"] = "piston_tilt"
    power_w: float = Field(1.0, gt=0)
    piston_limit_rad: float = Field(8 * math.pi, gt=0)
    tilt_limit_rad_per_m: float | None = None
    """None: k (D_pva/2 + max |r_n|) / L, enough to focus every beamlet anywhere on the PVA."""
    # Target.
    pva_side_m: float = Field(0.2, gt=0)
    pva_pixels: int | None = None
    airy_diameter_m: float = Field(0.04, gt=0)
    metric_beta_m: float | None = None
    # Numerics.
    absorber_fraction: float = Field(0.47, gt=0)
    absorber_order: int = Field(16, ge=2)
    paraxial: bool = True
    backend: Literal["fftw", "torch", "torch-cuda"] = "fftw"
    device: str | None = None
    fft_threads: int = Field(2, ge=1)
    fftw_planner: Literal["FFTW_ESTIMATE", "FFTW_MEASURE", "FFTW_PATIENT"] = "FFTW_MEASURE"
    vacuum_cache: bool = True

    @field_validator("cn2")
    @classmethod
    def _cn2_in_scenario(cls, v: float) -> float:
        if not CN2_RANGE[0] <= v <= CN2_RANGE[1]:
            raise ValueError(f"Cn2 {v:g} m^-2/3 outside the paper's range {CN2_RANGE[0]:g}..{CN2_RANGE[1]:g}")
        return v

    @field_validator("num_screens")
    @classmethod
    def _screens_in_scenario(cls, v: int) -> int:
        if not SCREENS_RANGE[0] <= v <= SCREENS_RANGE[1]:
            raise ValueError(f"num_screens {v} outside the paper's range {SCREENS_RANGE[0]}..{SCREENS_RANGE[1]}")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> BeamConfig:
        for name in ("wind_speed_m_s", "wind_direction_deg"):
            v = getattr(self, name)
            if isinstance(v, list) and len(v) != self.num_screens:
                raise ValueError(f"{name} has {len(v)} entries for {self.num_screens} screens")
        for s in self.wind_speeds:
            if not WIND_RANGE[0] <= s <= WIND_RANGE[1]:
                raise ValueError(f"wind speed {s} m/s outside the paper's range {WIND_RANGE[0]}..{WIND_RANGE[1]}")
        if self.screens == "infinite":
            for d in self.wind_directions:
                if abs(d / 90.0 - round(d / 90.0)) > 1e-9:
                    raise ValueError(f"infinite screens need wind along a grid axis (multiple of 90 deg), got {d}")
            if self.inner_scale_m > 0:
                raise ValueError("infinite screens use the von Karman covariance: inner_scale_m must be 0")
        if self.screen_cells is not None and self.screen_cells < self.grid_size:
            raise ValueError(f"screen_cells {self.screen_cells} is smaller than the grid {self.grid_size}")
        if self.backend == "fftw" and self.device not in (None, "cpu"):
            raise ValueError(f"the fftw backend runs on the CPU, got device {self.device!r}")
        return self

    @property
    def delta(self) -> float:
        return self.grid_extent_m / self.grid_size

    @property
    def wind_speeds(self) -> list[float]:
        v = self.wind_speed_m_s
        return list(v) if isinstance(v, list) else [float(v)] * self.num_screens

    @property
    def wind_directions(self) -> list[float]:
        v = self.wind_direction_deg
        return list(v) if isinstance(v, list) else [float(v)] * self.num_screens


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"preset": "paper"},
    "fast": {"preset": "fast", "grid_size": 256, "grid_extent_m": 0.8, "num_screens": 5},
}
"""Named presets; the values override :class:`BeamConfig`'s defaults (which are the paper's)."""


def preset_config(preset: str, **overrides: Any) -> BeamConfig:
    """The :class:`BeamConfig` of a preset with ``overrides`` applied."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    return BeamConfig(**{**PRESETS[preset], **overrides})


def make_beam_rig(preset: str = "paper", **overrides: Any) -> BeamRig:
    """A :class:`BeamRig` for a preset (``paper`` or ``fast``) with config overrides."""
    return BeamRig(preset_config(preset, **overrides))


class BeamRig(EmulatedRig):
    """The emulated power-beaming rig of paper section 3.2 (fiber array, turbulent path, PVA)."""

    config_model = BeamConfig

    def __init__(self, config: BeamConfig | None = None) -> None:
        self.config = config or BeamConfig()
        super().__init__(self.config.time_step_s)
        c = self.config
        self.delta = c.delta
        self.k = wavenumber(c.wavelength_m)
        self.fiber = FiberArray(
            c.grid_size,
            self.delta,
            c.rings,
            c.subaperture_diameter_m,
            c.subaperture_pitch_m,
            c.beamlet_radius_m,
            c.controls,
            c.power_w,
        )
        self.pva = PhotovoltaicArray(
            c.grid_size, self.delta, c.pva_side_m, c.airy_diameter_m, c.metric_beta_m, c.pva_pixels
        )
        max_r = float(np.max(np.hypot(self.fiber.centres[:, 0], self.fiber.centres[:, 1])))
        self.tilt_limit = (
            c.tilt_limit_rad_per_m
            if c.tilt_limit_rad_per_m is not None
            else self.k * (c.pva_side_m / 2 + max_r) / c.distance_m
        )
        if self.fiber.controls == "piston_tilt" and self.tilt_limit * self.delta > math.pi / 2:
            raise SamplingError(
                f"tilt limit {self.tilt_limit:.4g} rad/m gives {self.tilt_limit * self.delta:.3g} rad per "
                f"{self.delta:.4g} m pixel; the grid samples at most pi/2 rad per pixel"
            )
        self.screen_z, self.slab_dz = screen_layout(c.distance_m, c.num_screens, c.screen_placement)
        self.screen_r0 = screen_r0(c.cn2, c.wavelength_m, self.slab_dz)
        self.winds = [Wind(s, d) for s, d in zip(c.wind_speeds, c.wind_directions, strict=True)]
        self._setup_done = False
        self.j_vac: float | None = None
        self.vacuum_control: np.ndarray | None = None
        self.vacuum_starts: list[float] = []

    # --- description ---------------------------------------------------------------------

    def describe(self) -> RigDescription:
        c = self.config
        n = self.fiber.num_subapertures
        channels = []
        for name, unit in zip(self.fiber.channel_names(), self.fiber.channel_units(), strict=True):
            lim = c.piston_limit_rad if unit == "rad" else self.tilt_limit
            channels.append(ChannelSpec(name=name, unit=unit, min=-lim, max=lim, safe=0.0))
        image = ImageSpec(
            width=self.pva.pixels,
            height=self.pva.pixels,
            pixel_pitch_m=self.pva.pixel_pitch,
            origin_x_m=self.pva.origin,
            origin_y_m=self.pva.origin,
        )
        geometry = Geometry(
            subaperture_x_m=tuple(float(x) for x in self.fiber.centres[:, 0]),
            subaperture_y_m=tuple(float(y) for y in self.fiber.centres[:, 1]),
            subaperture_diameter_m=c.subaperture_diameter_m,
            beamlet_radius_m=self.fiber.beamlet_radius,
            wavelength_m=c.wavelength_m,
            distance_m=c.distance_m,
            controls_per_subaperture=self.fiber.num_controls // n,
            aperture_diameter_m=2 * self.fiber.aperture_radius,
        )
        return RigDescription(
            rig=c.rig_name,
            scenario="beam",
            channels=tuple(channels),
            image=image,
            time_step_s=c.time_step_s,
            timing_mode=TimingMode.LOCKSTEP,
            geometry=geometry,
            metric="smooth_strehl",
            config_json=c.model_dump_json(),
            software="powerbeam plant.beam",
            seed=c.seed,
        )

    @property
    def lower_limits(self) -> np.ndarray:
        return self.describe().lower_limits

    @property
    def upper_limits(self) -> np.ndarray:
        return self.describe().upper_limits

    # --- set-up --------------------------------------------------------------------------

    def _on_configure(self) -> None:
        self.setup()

    def setup(self, normalize: bool = True) -> None:
        """Build FFT plans, transfer functions, screens and J_vac (idempotent; configure() calls it).

        ``normalize=False`` skips the J_vac optimization and leaves J un-normalized (J_vac = 1),
        for benchmarks that time the propagation only.
        """
        if self._setup_done:
            return
        flush_denormals()  # the J_vac optimization propagates too (see _propagate)
        c = self.config
        self.backend = get_backend(c.backend, c.device, c.fft_threads, c.fftw_planner)
        pva_corner = self.pva.side / math.sqrt(2)
        self.propagator = SplitStepPropagator(
            c.grid_size,
            self.delta,
            c.wavelength_m,
            c.distance_m,
            self.screen_z,
            backend=self.backend,
            absorber=Absorber(c.absorber_fraction, c.absorber_order),
            paraxial=c.paraxial,
            source_radius=self.fiber.aperture_radius,
            target_radius=pva_corner,
        )
        self.propagator.workspace()
        self._transmitter = (TorchTransmitter(self.fiber, self.backend.device)
                             if isinstance(self.backend, TorchBackend) else None)
        self._screens = self._make_screens() if c.turbulence else None
        if normalize:
            self._compute_j_vac()
        else:
            self.j_vac = 1.0
        self._setup_done = True

    def _make_screens(self) -> list:
        c = self.config
        n = c.grid_size
        seeds = np.random.SeedSequence(c.seed).spawn(c.num_screens)
        screens = []
        if c.screens == "periodic":
            shapes = []
            for w in self.winds:
                shape = periodic_screen_shape(n, self.delta, w, c.duration_s)
                if c.screen_cells is not None:
                    shape = tuple(n if m == n else c.screen_cells for m in shape)
                shapes.append(shape)
            total = sum((sy + n) * (sx + n) * 8 for sy, sx in shapes) / 1e9
            if total > c.screen_memory_gb:
                raise ValueError(
                    f"periodic screens {shapes} need {total:.2f} GB > screen_memory_gb = {c.screen_memory_gb}: "
                    f"shorten duration_s, set screen_cells, or use axis-aligned winds"
                )
            for j, (w, shape) in enumerate(zip(self.winds, shapes, strict=True)):
                screens.append(
                    FrozenFlowScreen(
                        shape,
                        n,
                        self.delta,
                        float(self.screen_r0[j]),
                        w,
                        c.outer_scale_m,
                        c.inner_scale_m,
                        c.subharmonics,
                        np.random.default_rng(seeds[j]),
                        asarray=self.backend.asarray,
                    )
                )
        else:
            for j, w in enumerate(self.winds):
                retain = math.ceil(w.speed * c.time_step_s / self.delta) + 2
                screens.append(
                    ExtrudedScreen(
                        n,
                        self.delta,
                        float(self.screen_r0[j]),
                        w,
                        c.outer_scale_m,
                        np.random.default_rng(seeds[j]),
                        retain=retain,
                        asarray=self.backend.asarray,
                        backend_copy=self.backend.copy_into,
                        subharmonics=c.subharmonics,
                    )
                )
        return screens

    def _vacuum_key(self) -> dict:
        c = self.config
        keys = (
            "grid_size",
            "grid_extent_m",
            "wavelength_m",
            "distance_m",
            "num_screens",
            "screen_placement",
            "rings",
            "subaperture_diameter_m",
            "subaperture_pitch_m",
            "beamlet_radius_m",
            "controls",
            "power_w",
            "piston_limit_rad",
            "tilt_limit_rad_per_m",
            "pva_side_m",
            "airy_diameter_m",
            "metric_beta_m",
            "absorber_fraction",
            "absorber_order",
            "paraxial",
        )
        return {k: getattr(c, k) for k in keys}

    def vacuum_metric_integral(self, control: np.ndarray) -> tuple[float, np.ndarray]:
        """The eq. (Jvac) integral in vacuum for one control and its gradient (adjoint method)."""
        be, prop, pva = self.backend, self.propagator, self.pva
        u0 = self.fiber.transmitter_field(control)
        ul = prop.propagate(u0)
        crop = be.to_numpy(pva.crop(ul)).astype(np.complex128)
        value = float(np.sum(pva.weight * (crop.real**2 + crop.imag**2)))
        weighted = np.zeros((self.config.grid_size, self.config.grid_size), dtype=np.complex64)
        wu = pva.weight * crop
        # exp(-r^2/beta^2) reaches 1e-44 at the PVA edge: float32 denormals would slow the FFTs ~50x.
        wu[np.abs(wu) < 1e-20 * np.abs(wu).max()] = 0.0
        weighted[pva.rows, pva.cols] = wu
        adjoint = be.to_numpy(prop.propagate_adjoint(weighted))
        return value, self.fiber.control_gradient(control, adjoint)

    def _compute_j_vac(self) -> None:
        lower, upper = self.lower_limits, self.upper_limits
        starts = [
            np.zeros(self.fiber.num_controls),
            self.fiber.focus_control(self.config.wavelength_m, self.config.distance_m),
        ]

        def compute():
            return optimize_vacuum_metric(self.vacuum_metric_integral, starts, lower, upper)

        if self.config.vacuum_cache:
            self.j_vac, self.vacuum_control, self.vacuum_starts = cached_vacuum_optimum(self._vacuum_key(), compute)
        else:
            self.j_vac, self.vacuum_control, self.vacuum_starts = compute()

    # --- physics ---------------------------------------------------------------------------

    def screens_at(self, t: float) -> tuple[list | None, list[tuple[float, float]] | None]:
        """exp(i phi_j) windows and sub-pixel offsets of every screen at time t (pure in t)."""
        if not (math.isfinite(t) and t >= 0):
            raise ValueError(f"simulated time must be finite and >= 0, got {t}")
        if self._screens is None:
            return None, None
        wins, shifts = [], []
        for s in self._screens:
            w, f = s.window(t)
            wins.append(w)
            shifts.append(f)
        return wins, shifts

    def _propagate(self, controls: np.ndarray, t: float, batch: int | None):
        # Fields decaying into the absorber reach float32 denormals, which make every
        # FFT and product ~30x slower (120 ms vs 3.4 ms per frame on the fast grid):
        # flush them to zero (sets the CPU's FTZ/DAZ bits for this thread).
        flush_denormals()
        self.setup()
        be, prop = self.backend, self.propagator
        screens, shifts = self.screens_at(t)
        ws = prop.workspace(batch)
        if isinstance(ws.space, np.ndarray):
            if batch is None:
                self.fiber.transmitter_field(controls, out=ws.space)
            else:
                self.fiber.transmitter_field_batch(controls, out=ws.space)
        else:
            # On a torch device the field is made there: only the K controls cross to it.
            self._transmitter.field_into(controls, ws.space)
        ul = prop.propagate(ws.space, screens, shifts)
        intensity = be.to_numpy(be.abs2(self.pva.crop(ul)))
        metric = self.pva.metric_integral(intensity) / self.j_vac
        return metric, self.pva.image(intensity)

    def measure(self, control: np.ndarray, t: float) -> tuple[float, np.ndarray]:
        """(J of eq. (J), float32 PVA image in W/m^2) for one control vector at simulated time t."""
        metric, image = self._propagate(np.asarray(control, dtype=np.float64), t, None)
        return float(metric), image

    def measure_batch(self, controls: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Metrics (B,) and images (B, P, P) of several control vectors through the same turbulence at t."""
        controls = np.atleast_2d(np.asarray(controls, dtype=np.float64))
        metric, image = self._propagate(controls, t, controls.shape[0])
        return np.asarray(metric, dtype=np.float64), image
