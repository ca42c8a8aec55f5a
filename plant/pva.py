"""The photo-voltaic array (PVA) at the target plane and the smooth Strehl metric, paper eqs. (J), (Jvac).

The PVA is a square of side D (0.2 m) centred on the axis (section 1.2). Its image is
the intensity I = |U(r, L)|^2 in W/m^2 on the PVA; the metric is

    J = (1 / J_vac) sum_PVA I(r) exp(-|r|^2 / beta^2) delta^2,   beta = d_a / 4

(eq. (J); d_a = 40 mm Airy diameter, section 3.2), integrated over the PVA only, with
J_vac the maximum of the same integral over all controls in vacuum (eq. (Jvac)),
found by :func:`optimize_vacuum_metric` and cached on disk.

Image sampling: the metric always uses the native grid pixels inside the PVA (for the
paper's 1024 / 0.8 m grid exactly 256 x 256). ``pixels`` may ask for another image size
that is an integer multiple or divisor of the native count: coarser images are area
averages (power-preserving), finer ones repeat pixels (block-constant, no invented
detail). The ``fast`` preset uses native sampling (64 x 64 on a 256 / 0.8 m grid).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from plant.fft import cache_dir
from plant.propagation import SamplingError

VACUUM_CACHE_VERSION = 1


class PhotovoltaicArray:
    """The square PVA on the n x n target-plane grid, its image and the smooth-Strehl integral (eq. (J))."""

    def __init__(
        self,
        n: int,
        delta: float,
        side: float = 0.2,
        airy_diameter: float = 0.04,
        beta: float | None = None,
        pixels: int | None = None,
    ) -> None:
        self.n, self.delta, self.side = int(n), float(delta), float(side)
        native = self.side / self.delta
        if abs(native - round(native)) > 1e-6 * native:
            raise SamplingError(
                f"PVA side {self.side:.4g} m is {native:.4f} grid pixels of {self.delta:.4g} m: choose a grid whose "
                f"pitch divides the PVA side"
            )
        self.native_pixels = int(round(native))
        if self.native_pixels > self.n:
            raise SamplingError(f"PVA of {self.native_pixels} pixels does not fit the {self.n}-pixel grid")
        if (self.n - self.native_pixels) % 2:
            raise SamplingError(
                f"PVA of {self.native_pixels} pixels cannot be centred on the {self.n}-pixel grid (parity differs)"
            )
        self.beta = airy_diameter / 4.0 if beta is None else float(beta)
        self.pixels = self.native_pixels if pixels is None else int(pixels)
        a, b = max(self.pixels, self.native_pixels), min(self.pixels, self.native_pixels)
        if a % b:
            raise ValueError(
                f"image of {self.pixels} pixels is not an integer multiple or divisor of {self.native_pixels}"
            )
        lo = (self.n - self.native_pixels) // 2
        self.rows = slice(lo, lo + self.native_pixels)
        self.cols = self.rows
        x = (np.arange(self.native_pixels) - (self.native_pixels - 1) / 2.0) * self.delta
        weight = np.exp(-(x[None, :] ** 2 + x[:, None] ** 2) / self.beta**2) * self.delta**2
        self.weight = weight  # float64, native PVA pixels, includes the pixel area

    @property
    def pixel_pitch(self) -> float:
        return self.side / self.pixels

    @property
    def origin(self) -> float:
        """Coordinate of the centre of image pixel 0 (x and y), metres."""
        return -self.side / 2 + self.pixel_pitch / 2

    def crop(self, field):
        """The PVA part of a target-plane field (..., n, n) -> (..., P, P), a view."""
        return field[..., self.rows, self.cols]

    def metric_integral(self, intensity: np.ndarray) -> np.ndarray:
        """sum_PVA I exp(-r^2/beta^2) delta^2 of native PVA intensities (..., P, P): eq. (J) before 1/J_vac."""
        return np.tensordot(np.asarray(intensity, dtype=np.float64), self.weight, axes=([-2, -1], [0, 1]))

    def image(self, intensity: np.ndarray) -> np.ndarray:
        """The PVA image (float32, (..., pixels, pixels)) from native PVA intensities."""
        p, m = self.pixels, self.native_pixels
        if p == m:
            return np.ascontiguousarray(intensity, dtype=np.float32)
        if p < m:
            f = m // p
            shp = intensity.shape[:-2] + (p, f, p, f)
            return intensity.reshape(shp).mean(axis=(-3, -1)).astype(np.float32)
        f = p // m
        return np.repeat(np.repeat(intensity, f, axis=-2), f, axis=-1).astype(np.float32)


def smooth_strehl(intensity: np.ndarray, pva: PhotovoltaicArray, j_vac: float) -> np.ndarray:
    """The smooth Strehl ratio J of eq. (J) for native PVA intensities (..., P, P)."""
    return pva.metric_integral(intensity) / j_vac


# --- the vacuum normalization (eq. (Jvac)) -------------------------------------------------


def optimize_vacuum_metric(
    value_and_gradient: Callable[[np.ndarray], tuple[float, np.ndarray]],
    starts: list[np.ndarray],
    lower: np.ndarray,
    upper: np.ndarray,
    max_iter: int = 300,
) -> tuple[float, np.ndarray, list[float]]:
    """Maximize the vacuum metric integral over the controls (eq. (Jvac)) by L-BFGS-B from several starts.

    ``value_and_gradient(u)`` returns the integral and its gradient (adjoint method).
    Returns (J_vac, optimal control, the optimum reached from each start).
    """
    from scipy.optimize import minimize

    best_val, best_u, reached = -math.inf, None, []
    scale = None
    for u0 in starts:
        if scale is None:
            scale = max(value_and_gradient(np.asarray(u0, dtype=np.float64))[0], 1e-300)

        def fun(u: np.ndarray, scale: float = scale) -> tuple[float, np.ndarray]:
            v, g = value_and_gradient(u)
            return -v / scale, -g / scale

        res = minimize(
            fun,
            np.clip(np.asarray(u0, dtype=np.float64), lower, upper),
            jac=True,
            method="L-BFGS-B",
            bounds=list(zip(lower, upper, strict=True)),
            options={"maxiter": max_iter, "ftol": 1e-12, "gtol": 1e-9},
        )
        val = value_and_gradient(res.x)[0]
        reached.append(val)
        if val > best_val:
            best_val, best_u = val, res.x.copy()
    return best_val, best_u, reached


def config_hash(config: dict) -> str:
    """Stable hash of the parts of a configuration that determine J_vac."""
    blob = json.dumps({"version": VACUUM_CACHE_VERSION, **config}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def cached_vacuum_optimum(
    config: dict, compute: Callable[[], tuple[float, np.ndarray, list[float]]]
) -> tuple[float, np.ndarray, list[float]]:
    """J_vac and its control from the disk cache keyed by ``config``, else ``compute()`` and store.

    An unreadable or inconsistent cache entry is recomputed; write failures are ignored.
    """
    path = cache_dir() / "vacuum" / f"{config_hash(config)}.json"
    try:
        data = json.loads(Path(path).read_text())
        if data.get("config") == json.loads(json.dumps(config, sort_keys=True, default=str)):
            return float(data["j_vac"]), np.array(data["control"], dtype=np.float64), list(data["reached"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    j_vac, u, reached = compute()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(
            json.dumps(
                {
                    "config": json.loads(json.dumps(config, sort_keys=True, default=str)),
                    "j_vac": j_vac,
                    "control": u.tolist(),
                    "reached": reached,
                },
                sort_keys=True,
            )
        )
        tmp.replace(path)
    except OSError:
        pass
    return j_vac, u, reached
