"""The tube around a sampled centreline (pure numpy): the wall radius ``r(s, phi)`` as a pure function
(:class:`WallModel`), the rotation-minimising frame between centreline samples, and the tube coordinates
``(s, phi, rho)`` of world points. :mod:`simlab.colon` builds its meshes on these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

_CRESCENT_EXPONENT = 1.5  # angular profile of a fold crescent: sin(pi x)^1.5 over its arc
_CHUNK = 1 << 16  # points per chunk when evaluating the fold sum (bounds temporary memory)


# --------------------------------------------------------------------------------------------------
# The wall radius r(s, phi)
# --------------------------------------------------------------------------------------------------


def _wrap_angle(x: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return np.mod(x + np.pi, 2 * np.pi) - np.pi


@dataclass(frozen=True, eq=False)
class WallModel:
    """The lumen radius as a pure function of arclength ``s`` (mm) and angle ``phi`` (rad).

    ``radius(s, phi)`` is the wall (slow radius change, taeniae, folds); ``sessile_depth(s, phi)``
    the inward height of the sessile polyps; the mesh vertices lie at
    ``radius - sessile_depth``. ``phi`` is measured from the centreline normal towards the binormal.
    """

    radius_mm: float
    """Mean lumen radius (mm)."""
    variation: float
    """Relative amplitude of the slow radius change."""
    noise_omega: np.ndarray
    """(K,) angular wavenumbers of the slow radius change (rad/mm)."""
    noise_amplitude: np.ndarray
    """(K,) amplitudes of its terms."""
    noise_phase: np.ndarray
    """(K,) phases of its terms (rad)."""
    noise_offset: float
    """Mean of the raw sum over [0, length], subtracted so the change averages to zero."""
    noise_scale: float
    """Largest |raw sum - offset| over [0, length], so the change stays within +-variation."""
    n_taeniae: int
    """Number of taeniae."""
    taenia_phase: float
    """Angle of the first taenia (rad); the others follow every 2 pi / n_taeniae."""
    taenia_depth: float
    """Relative inward pull at a taenia."""
    taenia_power: float
    """Exponent p of the taenia profile ((1 + cos(n (phi - phase))) / 2)^p."""
    fold_s_mm: np.ndarray
    """(F, max(n_taeniae, 1)) arclength of each crescent (fold position plus stagger)."""
    fold_height_mm: np.ndarray
    """(F, max(n_taeniae, 1)) inward height of each crescent (mm)."""
    fold_width_mm: float
    """Full axial width at half height of a fold (mm)."""
    fold_sharpness: float
    """Exponent of the fold cross-section."""
    sessile: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    """(P, 5) sessile polyps: s (mm), phi (rad), footprint radius (mm), height (mm), wall radius at the centre (mm)."""

    def base_radius(self, s: np.ndarray) -> np.ndarray:
        """Radius of the haustral wall before taeniae and folds (mm), shape of ``s``."""
        s = np.asarray(s, dtype=np.float64)
        if self.variation == 0 or self.noise_omega.size == 0:
            return np.full(s.shape, self.radius_mm)
        raw = np.sin(s[..., None] * self.noise_omega + self.noise_phase) @ self.noise_amplitude
        return self.radius_mm * (1 + self.variation * (raw - self.noise_offset) / self.noise_scale)

    def taenia_pull(self, phi: np.ndarray) -> np.ndarray:
        """Relative inward pull of the taeniae in [0, taenia_depth], shape of ``phi``."""
        phi = np.asarray(phi, dtype=np.float64)
        if self.n_taeniae == 0 or self.taenia_depth == 0:
            return np.zeros(phi.shape)
        c = 0.5 * (1 + np.cos(self.n_taeniae * (phi - self.taenia_phase)))
        return self.taenia_depth * c**self.taenia_power

    def fold_depth(self, s: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Inward height of the haustral folds (mm) at (s, phi), broadcast."""
        s, phi = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(phi, dtype=np.float64))
        out = np.zeros(s.shape)
        if self.fold_s_mm.shape[0] == 0:
            return out
        s_flat, phi_flat = s.ravel(), phi.ravel()
        if self.n_taeniae == 0:
            sector = np.zeros(s_flat.shape, dtype=np.int64)
            arc = np.ones(s_flat.shape)
        else:
            x = np.mod(phi_flat - self.taenia_phase, 2 * np.pi) * (self.n_taeniae / (2 * np.pi))
            sector = np.minimum(np.floor(x).astype(np.int64), self.n_taeniae - 1)
            arc = np.sin(np.pi * np.clip(x - sector, 0.0, 1.0)) ** _CRESCENT_EXPONENT
        flat = out.ravel()
        for lo in range(0, s_flat.size, _CHUNK):
            hi = min(lo + _CHUNK, s_flat.size)
            k = sector[lo:hi]
            u = (s_flat[lo:hi][None, :] - self.fold_s_mm[:, k]) * (2.0 / self.fold_width_mm)
            profile = np.exp(-math.log(2.0) * np.abs(u) ** self.fold_sharpness)
            flat[lo:hi] = arc[lo:hi] * np.einsum("fm,fm->m", self.fold_height_mm[:, k], profile)
        return flat.reshape(s.shape)

    def radius(self, s: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Radial distance of the wall from the centreline (mm), folds and taeniae included, polyps not."""
        s, phi = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(phi, dtype=np.float64))
        return self.base_radius(s) * (1 - self.taenia_pull(phi)) - self.fold_depth(s, phi)

    def sessile_depth(self, s: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Inward height of the sessile polyps (mm) at (s, phi), broadcast; zero outside their footprints.

        Each polyp is a dome ``h (1 - rho^2)^1.5`` of footprint radius ``a``, with ``rho`` the distance
        on the (locally unrolled) wall divided by ``a``; it meets the wall with zero slope.
        """
        s, phi = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(phi, dtype=np.float64))
        out = np.zeros(s.shape)
        for s_p, phi_p, a, h, r_p in self.sessile:
            rho2 = ((s - s_p) ** 2 + (r_p * _wrap_angle(phi - phi_p)) ** 2) / a**2
            out += h * np.clip(1 - rho2, 0.0, None) ** 1.5
        return out

    def surface_radius(self, s: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Radial distance of the meshed surface (mm): the wall minus the sessile polyps."""
        return self.radius(s, phi) - self.sessile_depth(s, phi)


# --------------------------------------------------------------------------------------------------
# Frames and tube coordinates on sampled centrelines
# --------------------------------------------------------------------------------------------------


def _normalise(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _interp_frame(
    s: np.ndarray, arclength: np.ndarray, points: np.ndarray, tangent: np.ndarray, normal: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Frame at arclengths ``s`` (any shape) by cubic Hermite (points) and normalised lerp (frame).

    Beyond the ends the centreline continues straight along the end tangent.
    """
    s = np.asarray(s, dtype=np.float64)
    shape = s.shape
    s = s.ravel()
    i = np.clip(np.searchsorted(arclength, s, side="right") - 1, 0, arclength.size - 2)
    h = arclength[i + 1] - arclength[i]
    u = (s - arclength[i]) / h
    inside = (u >= 0) & (u <= 1)
    uc = np.clip(u, 0.0, 1.0)[:, None]
    h00, h10 = 2 * uc**3 - 3 * uc**2 + 1, uc**3 - 2 * uc**2 + uc
    h01, h11 = -2 * uc**3 + 3 * uc**2, uc**3 - uc**2
    hh = h[:, None]
    p = h00 * points[i] + h10 * hh * tangent[i] + h01 * points[i + 1] + h11 * hh * tangent[i + 1]
    t = _normalise((1 - uc) * tangent[i] + uc * tangent[i + 1])
    n = (1 - uc) * normal[i] + uc * normal[i + 1]
    n = _normalise(n - np.sum(n * t, axis=-1, keepdims=True) * t)
    # Straight extrapolation outside [0, length].
    end = np.where(u < 0, arclength[i], arclength[i + 1])
    p = np.where(inside[:, None], p, p + (s - end)[:, None] * t)
    b = np.cross(t, n)
    return tuple(x.reshape(shape + (3,)) for x in (p, t, n, b))  # type: ignore[return-value]


def _tube_coords(
    points: np.ndarray, arclength: np.ndarray, centre: np.ndarray, tangent: np.ndarray, normal: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s, phi, rho) of world points: foot of the perpendicular on the centreline, angle, distance."""
    from scipy.spatial import cKDTree
    p = np.asarray(points, dtype=np.float64)
    shape = p.shape[:-1]
    p = p.reshape(-1, 3)
    _, i = cKDTree(centre).query(p)
    s = arclength[i] + np.sum((p - centre[i]) * tangent[i], axis=-1)
    eps = 1e-3
    for _ in range(10):  # Newton on g(s) = (p - c(s)) . t(s) = 0; g' = -1 + (p - c) . t' < -1/3 inside the lumen
        c, t, _, _ = _interp_frame(s, arclength, centre, tangent, normal)
        g = np.sum((p - c) * t, axis=-1)
        if np.all(np.abs(g) < 1e-11):
            break
        dt = (
            _interp_frame(s + eps, arclength, centre, tangent, normal)[1]
            - _interp_frame(s - eps, arclength, centre, tangent, normal)[1]
        ) / (2 * eps)
        s = s - g / (np.sum((p - c) * dt, axis=-1) - 1.0)
    c, t, n, b = _interp_frame(s, arclength, centre, tangent, normal)
    v = p - c
    x, y = np.sum(v * n, axis=-1), np.sum(v * b, axis=-1)
    phi = np.mod(np.arctan2(y, x), 2 * np.pi)
    return s.reshape(shape), phi.reshape(shape), np.hypot(x, y).reshape(shape)
