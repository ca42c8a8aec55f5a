"""Path integrals of a uniform Cn2 path: plane and spherical r0, Rytov variances, per-screen r0 and the screens'
layout (Andrews & Phillips).

Part of :mod:`plant.turbulence`; units and conventions as stated there.
"""

from __future__ import annotations

import math

import numpy as np

# --- path integrals ---------------------------------------------------------------------


def wavenumber(wavelength: float) -> float:
    """k = 2 pi / lambda, 1/m."""
    return 2.0 * math.pi / wavelength


def r0_plane(cn2: float, wavelength: float, distance: float) -> float:
    """Plane-wave Fried parameter of a uniform path, (0.423 k^2 Cn2 L)^-3/5, metres."""
    return (0.423 * wavenumber(wavelength) ** 2 * cn2 * distance) ** (-3.0 / 5.0)


def r0_spherical(cn2: float, wavelength: float, distance: float) -> float:
    """Spherical-wave Fried parameter of a uniform path: int (z/L)^5/3 dz = 3L/8; 1.80 x plane."""
    return (0.423 * wavenumber(wavelength) ** 2 * cn2 * distance * 3.0 / 8.0) ** (-3.0 / 5.0)


def rytov_variance_plane(cn2: float, wavelength: float, distance: float) -> float:
    """Plane-wave Rytov variance sigma_R^2 = 1.23 Cn2 k^7/6 L^11/6."""
    return 1.23 * cn2 * wavenumber(wavelength) ** (7.0 / 6.0) * distance ** (11.0 / 6.0)


def screen_r0(cn2: float, wavelength: float, thickness: np.ndarray | float) -> np.ndarray:
    """r0 of thin screens standing for slabs of the given thickness: (0.423 k^2 Cn2 dz_i)^-3/5.

    With equal slabs, sum_i r0_i^-5/3 = r0_plane^-5/3 of the whole path.
    """
    dz = np.asarray(thickness, dtype=np.float64)
    return (0.423 * wavenumber(wavelength) ** 2 * cn2 * dz) ** (-3.0 / 5.0)


def screen_layout(distance: float, num_screens: int, placement: str = "midpoint") -> tuple[np.ndarray, np.ndarray]:
    """Positions z_i and slab thicknesses dz_i of equidistant screens over [0, L].

    ``midpoint``: each screen at the centre of its slab, z_i = (i + 1/2) L / n (second-order
    accurate in the split-step sense); ``start``: at the slab's start, z_i = i L / n.
    """
    dz = distance / num_screens
    i = np.arange(num_screens)
    if placement == "midpoint":
        z = (i + 0.5) * dz
    elif placement == "start":
        z = i * dz
    else:
        raise ValueError(f"unknown screen placement {placement!r}")
    return z, np.full(num_screens, dz)
