"""Atmospheric turbulence: thin phase screens, their statistics, and the path's r0.

The paper (section 3.2) models the 5 km path by 5-10 equidistant thin phase
screens moved by a transverse wind, either periodic or "infinitely long in one
direction". This package makes those screens:

- :func:`phase_screen`: the FFT method with the von Karman / modified von Karman
  phase PSD and Lane et al. (1992) subharmonics (Schmidt 2010, ch. 9).
- :func:`expected_structure_function`: the exact expected structure function of
  that discrete generator, and :func:`structure_function_theory`: the continuous
  von Karman result (the generator's bias is the ratio of the two).
- :class:`InfiniteScreen`: the aperiodic "add row" screen of Assemat, Wilson &
  Gendron, Opt. Express 14:988 (2006).
- :class:`FrozenFlowScreen` and :class:`ExtrudedScreen`: a periodic or an
  infinite screen moved by a wind, sampled on the propagation grid at time t.
- Path helpers: per-screen r0, plane/spherical r0, the plane-wave Rytov variance
  (Andrews & Phillips, "Laser Beam Propagation through Random Media").

Units: lengths in metres, spatial frequency f in cycles/m, phase in radians.
Arrays are indexed [y, x]; grid coordinates are cell-centred,
x_j = (j - (n - 1)/2) * delta.
"""

from __future__ import annotations

from plant.turbulence.motion import (  # noqa: F401
    ExtrudedScreen,
    FrozenFlowScreen,
    MovingScreen,
    Wind,
    periodic_screen_shape,
    split_offset,
)
from plant.turbulence.path import (  # noqa: F401
    r0_plane,
    r0_spherical,
    rytov_variance_plane,
    screen_layout,
    screen_r0,
    wavenumber,
)
from plant.turbulence.screens import (  # noqa: F401
    InfiniteScreen,
    phase_screen,
)
from plant.turbulence.spectra import (  # noqa: F401
    expected_structure_function,
    grid_coordinates,
    structure_function_theory,
    von_karman_covariance,
    von_karman_psd,
)

__all__ = [
    "grid_coordinates",
    "von_karman_psd",
    "von_karman_covariance",
    "structure_function_theory",
    "expected_structure_function",
    "phase_screen",
    "InfiniteScreen",
    "Wind",
    "split_offset",
    "MovingScreen",
    "FrozenFlowScreen",
    "periodic_screen_shape",
    "ExtrudedScreen",
    "wavenumber",
    "r0_plane",
    "r0_spherical",
    "rytov_variance_plane",
    "screen_r0",
    "screen_layout",
]
