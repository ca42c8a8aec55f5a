"""Zernike decoupling of the fiber-array control channels, paper section 2.6.

The controller works with Q coefficients u_Z of Zernike polynomials on the
transmitter aperture disc and the rig receives u = u_Z R, R of shape (Q, K)
(the paper writes R as K x Q with entries r_kq; here ``R[q, k] = r_kq`` so that
the row-vector product u = u_Z R of the paper is ``u_z @ R``).

- Polynomials: Noll (1976) ordering and normalization, orthonormal in the mean-square
  sense on the aperture disc (mean of Z_j^2 over the disc is 1), piston (j = 1) excluded:
  coefficient q = 1..Q is Noll index j = q + 1, Q = (N_Z + 1)(N_Z + 2)/2 - 1 (14 for N_Z = 4).
  So q = 1, 2 are the x and y tilts, q = 3 defocus, q = 4, 5 the oblique and vertical
  astigmatisms. (The paper's list in section 3.2, defocus as u_Z^4 between the two
  astigmatisms, follows no standard ordering; use :attr:`ZernikeBasis.names`.)
- Coefficient units: radians of phase RMS over the aperture (the rig's piston unit);
  the aperture disc has the rig's ``aperture_diameter_m`` (or the disc enclosing all
  subapertures when the rig reports none).
- Piston rows: r_kq = 4/(pi d^2) * integral H_k Z_q, the mean of Z_q over subaperture k.
- Tilt rows: the paper writes the same 4/(pi d^2) factor on integral (x - x_k) H_k Z_q,
  which is the mean of (x - x_k) Z_q, i.e. d^2/16 times the slope: not a tilt. The default
  ``tilt_scaling="least_squares"`` uses the least-squares slope
  integral (x - x_k) H_k Z_q / integral (x - x_k)^2 H_k = 64/(pi d^4) integral (x - x_k) H_k Z_q,
  so a Zernike tilt maps to the same tilt in rad/m on every subaperture (the rig's
  tilt unit: theta_k(r) = t_k . (r - r_k) + p_k). ``tilt_scaling="paper"`` keeps the
  literal 4/(pi d^2) factor.

The integrals are computed once per rig by a polar Gauss quadrature over each
subaperture disc that is exact for polynomials of degree N_Z + 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from protocol.errors import UserError
from protocol.messages import ChannelSpec, Geometry, RigDescription

TiltScaling = Literal["least_squares", "paper"]

_MODE_NAMES = {
    (1, 1): "tilt_x",
    (1, -1): "tilt_y",
    (2, 0): "defocus",
    (2, -2): "astig_oblique",
    (2, 2): "astig_vertical",
    (3, -1): "coma_y",
    (3, 1): "coma_x",
    (3, -3): "trefoil_y",
    (3, 3): "trefoil_x",
    (4, 0): "spherical",
    (4, 2): "astig2_vertical",
    (4, -2): "astig2_oblique",
    (4, 4): "quadrafoil_x",
    (4, -4): "quadrafoil_y",
}


class GeometryError(UserError, ValueError):
    """The rig description has no (usable) transmitter geometry for Zernike decoupling."""


def mode_count(n_z: int) -> int:
    """Q = (N_Z + 1)(N_Z + 2)/2 - 1, the number of Zernike polynomials of degree 1..N_Z (section 2.6)."""
    if n_z < 1:
        raise ValueError(f"Zernike order N_Z must be >= 1, got {n_z}")
    return (n_z + 1) * (n_z + 2) // 2 - 1


def noll_to_nm(j: int) -> tuple[int, int]:
    """Radial degree n and signed azimuthal order m of Noll index j >= 1 (m < 0: sin, m > 0: cos)."""
    if j < 1:
        raise ValueError(f"Noll index must be >= 1, got {j}")
    n = 0
    while (n + 1) * (n + 2) // 2 < j:
        n += 1
    position = j - n * (n + 1) // 2 - 1  # 0..n inside radial degree n
    m_abs = n % 2 + 2 * ((position + (n + 1) % 2) // 2)
    if m_abs == 0:
        return n, 0
    return n, m_abs if j % 2 == 0 else -m_abs


def mode_name(j: int) -> str:
    """A readable name of Noll mode j (``tilt_x``, ``defocus``, ...; ``z<j>`` beyond the named ones)."""
    return _MODE_NAMES.get(noll_to_nm(j), f"z{j}")


def radial(n: int, m_abs: int, rho: np.ndarray) -> np.ndarray:
    """Zernike radial polynomial R_n^|m|(rho)."""
    out = np.zeros_like(rho, dtype=np.float64)
    for s in range((n - m_abs) // 2 + 1):
        c = (-1) ** s * math.factorial(n - s)
        c /= math.factorial(s) * math.factorial((n + m_abs) // 2 - s) * math.factorial((n - m_abs) // 2 - s)
        out += c * rho ** (n - 2 * s)
    return out


def zernike(j: int, rho: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Noll-normalized Zernike polynomial Z_j at polar coordinates (rho in units of the disc radius)."""
    n, m = noll_to_nm(j)
    r = radial(n, abs(m), np.asarray(rho, dtype=np.float64))
    if m == 0:
        return math.sqrt(n + 1) * r
    angular = np.cos(m * theta) if m > 0 else np.sin(-m * theta)
    return math.sqrt(2 * (n + 1)) * r * angular


def disc_quadrature(radius: float, degree: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nodes (x, y) and weights of a polar Gauss rule on a disc, exact for polynomials up to ``degree``.

    Gauss-Legendre in r (with the Jacobian r in the weight) and equally spaced angles:
    a monomial of degree p is a trigonometric polynomial of order p in angle and a
    polynomial of degree p + 1 in r, so p // 2 + 2 radial and p + 2 angular nodes suffice.
    """
    n_r, n_theta = degree // 2 + 2, degree + 2
    t, w = np.polynomial.legendre.leggauss(n_r)
    r = radius * (t + 1) / 2
    w_r = w * r * radius / 2
    theta = 2 * np.pi * np.arange(n_theta) / n_theta
    x = (r[:, None] * np.cos(theta)[None, :]).ravel()
    y = (r[:, None] * np.sin(theta)[None, :]).ravel()
    weights = (w_r[:, None] * np.full(n_theta, 2 * np.pi / n_theta)[None, :]).ravel()
    return x, y, weights


def _geometry(source: RigDescription | Geometry) -> tuple[Geometry, str]:
    if isinstance(source, RigDescription):
        return source.geometry, f"rig {source.rig!r} (scenario {source.scenario})"
    return source, "the geometry"


def aperture_radius(geometry: Geometry) -> float:
    """Radius of the aperture disc: half the reported aperture diameter, else the disc enclosing the subapertures."""
    if geometry.aperture_diameter_m > 0:
        return geometry.aperture_diameter_m / 2
    xs, ys = np.asarray(geometry.subaperture_x_m), np.asarray(geometry.subaperture_y_m)
    return float(np.max(np.hypot(xs, ys))) + geometry.subaperture_diameter_m / 2


def zernike_matrix(
    source: RigDescription | Geometry, n_z: int = 4, tilt_scaling: TiltScaling = "least_squares"
) -> np.ndarray:
    """The matrix R of section 2.6, shape (Q, K): u = u_Z @ R maps Zernike coefficients to the rig's channels.

    K = N_sa (piston only) or 3 N_sa (pistons, then x tilts, then y tilts), as the
    geometry's ``controls_per_subaperture`` says. Raises :class:`GeometryError` for a
    rig without transmitter geometry (e.g. the tracking rig).
    """
    geometry, what = _geometry(source)
    xs = np.asarray(geometry.subaperture_x_m, dtype=np.float64)
    ys = np.asarray(geometry.subaperture_y_m, dtype=np.float64)
    d = geometry.subaperture_diameter_m
    if xs.size == 0 or d <= 0 or xs.size != ys.size:
        raise GeometryError(
            f"{what} has no transmitter geometry (subaperture centres and diameter): "
            "Zernike space needs a fiber-array rig"
        )
    per = geometry.controls_per_subaperture or 1
    if per not in (1, 3):
        raise GeometryError(f"{what} has {per} controls per subaperture; Zernike space supports 1 or 3")
    if tilt_scaling not in ("least_squares", "paper"):
        raise ValueError(f"tilt_scaling must be 'least_squares' or 'paper', got {tilt_scaling!r}")
    q = mode_count(n_z)
    radius = aperture_radius(geometry)
    # Tilt rows integrate (x - x_k) Z_q: one degree above the polynomials.
    qx, qy, qw = disc_quadrature(d / 2, n_z + 1)
    px = xs[:, None] + qx[None, :]
    py = ys[:, None] + qy[None, :]
    rho, theta = np.hypot(px, py) / radius, np.arctan2(py, px)
    area = math.pi * d * d / 4
    tilt_norm = 1.0 / area if tilt_scaling == "paper" else 1.0 / float(np.sum(qw * qx * qx))
    n_sa = xs.size
    r = np.zeros((q, per * n_sa))
    for row in range(q):
        z = zernike(row + 2, rho, theta)
        r[row, :n_sa] = z @ qw / area
        if per == 3:
            r[row, n_sa : 2 * n_sa] = (z * qx[None, :]) @ qw * tilt_norm
            r[row, 2 * n_sa :] = (z * qy[None, :]) @ qw * tilt_norm
    return r


def focus_command(description: RigDescription) -> np.ndarray:
    """The geometric focus on the target: each beamlet tilted to the target's centre and pistoned
    onto the focusing wavefront, p_n = -k |r_n|^2 / (2L), t_n = -k r_n / L (the piecewise-linear
    thin lens of section 2.6), clamped to the rig's limits.

    On the fast beam rig it reaches the vacuum optimum J_vac to 1e-5 (the plant's own lens start,
    plant.fiber_array.FiberArray.focus_control, is the same formula). Raises :class:`GeometryError`
    for a rig without a fiber-array geometry.
    """
    g = description.geometry
    x = np.asarray(g.subaperture_x_m, dtype=np.float64)
    y = np.asarray(g.subaperture_y_m, dtype=np.float64)
    if x.size == 0 or g.wavelength_m <= 0 or g.distance_m <= 0:
        raise GeometryError(f"rig {description.rig!r} has no transmitter geometry (subaperture centres, "
                            "wavelength, distance): a focus needs a fiber array")
    k = 2.0 * math.pi / g.wavelength_m
    piston = -k * (x * x + y * y) / (2.0 * g.distance_m)
    per = g.controls_per_subaperture or 1
    if per == 1:
        u = piston
    elif per == 3:
        u = np.concatenate([piston, -k * x / g.distance_m, -k * y / g.distance_m])
    else:
        raise GeometryError(f"rig {description.rig!r} has {per} controls per subaperture; a focus needs 1 or 3")
    if u.size != description.num_channels:
        raise GeometryError(f"rig {description.rig!r}: its geometry gives {u.size} channels, it has "
                            f"{description.num_channels}")
    return np.clip(u, description.lower_limits, description.upper_limits)


@dataclass(frozen=True)
class ZernikeBasis:
    """Zernike control space of a rig (section 2.6): R once from the geometry, then u = u_Z R per step."""

    n_z: int
    matrix: np.ndarray
    """R, shape (Q, K)."""
    noll: tuple[int, ...]
    aperture_radius_m: float
    tilt_scaling: TiltScaling = "least_squares"

    @classmethod
    def from_description(
        cls, source: RigDescription | Geometry, n_z: int = 4, tilt_scaling: TiltScaling = "least_squares"
    ) -> ZernikeBasis:
        """Build R for a rig description (or its geometry); :class:`GeometryError` if it has none."""
        matrix = zernike_matrix(source, n_z, tilt_scaling)
        matrix.setflags(write=False)
        geometry, _ = _geometry(source)
        noll = tuple(range(2, mode_count(n_z) + 2))
        return cls(n_z, matrix, noll, aperture_radius(geometry), tilt_scaling)

    @property
    def num_channels(self) -> int:
        """K."""
        return self.matrix.shape[1]

    @property
    def names(self) -> tuple[str, ...]:
        """Mode names in coefficient order (``tilt_x``, ``tilt_y``, ``defocus``, ...)."""
        return tuple(mode_name(j) for j in self.noll)

    def to_channels(self, u_z: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """u = u_Z R (length K) for coefficients u_Z (length Q)."""
        return np.matmul(u_z, self.matrix, out=out)

    def fit(self, u: np.ndarray) -> np.ndarray:
        """Least-squares coefficients u_Z with u_Z R closest to a channel vector u (diagnostics)."""
        return np.linalg.lstsq(self.matrix.T, u, rcond=None)[0]

    def coefficient_description(self, description: RigDescription) -> RigDescription:
        """A description of the Q-channel coefficient space, for controllers that work in it (SPGD, AI).

        Coefficients are unbounded (the plant clamps the channels) and start at 0.
        """
        channels = tuple(ChannelSpec(f"zernike_{j:02d}_{mode_name(j)}", "rad", -math.inf, math.inf) for j in self.noll)
        return replace(description, channels=channels)
