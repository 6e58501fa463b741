"""Analytic test surfaces with known depth and normals: plane, cylinder, sphere (pure numpy).

Each returns a :class:`simlab.scene.Surface` wound so that its faces point towards where a camera
is meant to look from (Mitsuba's BSDFs are one-sided).
"""

from __future__ import annotations

import numpy as np

from simlab.scene import Surface


def plane(distance_mm: float, half_size_mm: float = 500.0) -> Surface:
    """The plane z = distance, facing a camera at the origin looking along +z."""
    s, d = half_size_mm, distance_mm
    v = np.array([[-s, -s, d], [s, -s, d], [s, s, d], [-s, s, d]], dtype=np.float64)
    f = np.array([[0, 2, 1], [0, 3, 2]], dtype=np.int64)  # normal -z, towards the camera
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    return Surface(v, f, uv, (2 * s, 2 * s))


def grid_surface(points: np.ndarray, wrap_u: bool) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of an (n_v, n_u, 3) grid of points; ``wrap_u`` closes the u direction."""
    nv, nu, _ = points.shape
    idx = np.arange(nv * nu).reshape(nv, nu)
    right = np.roll(idx, -1, axis=1) if wrap_u else idx[:, 1:]
    left = idx if wrap_u else idx[:, :-1]
    a, b = left[:-1], right[:-1]
    c, d = right[1:], left[1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return points.reshape(-1, 3), faces


def cylinder(radius_mm: float, z_min_mm: float = -5.0, z_max_mm: float = 400.0, n_around: int = 256, n_along: int = 200) -> Surface:
    """Open cylinder of the given radius around the z axis, faces pointing inwards."""
    phi = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    z = np.linspace(z_min_mm, z_max_mm, n_along)
    P = np.stack([radius_mm * np.cos(phi)[None, :].repeat(n_along, 0), radius_mm * np.sin(phi)[None, :].repeat(n_along, 0),
                  z[:, None].repeat(n_around, 1)], axis=-1)
    v, f = grid_surface(P, wrap_u=True)
    # winding (a, b, c) with u = phi increasing and v = z increasing gives normal d/dphi x d/dz = outward: flip.
    f = f[:, ::-1].copy()
    uv = np.stack(np.meshgrid(phi / (2 * np.pi), (z - z_min_mm) / (z_max_mm - z_min_mm)), -1).reshape(-1, 2)
    return Surface(v, f, uv, (2 * np.pi * radius_mm, z_max_mm - z_min_mm))


def sphere(center_mm, radius_mm: float, n_theta: int = 128, n_phi: int = 256, inward: bool = False) -> Surface:
    """UV sphere with its poles on the y axis (so a camera looking along z sees a regular patch);
    faces point outwards (or inwards with ``inward=True``)."""
    th = np.linspace(0.0, np.pi, n_theta)
    ph = np.linspace(0.0, 2 * np.pi, n_phi, endpoint=False)
    T, PH = np.meshgrid(th, ph, indexing="ij")
    P = np.asarray(center_mm, dtype=np.float64) + radius_mm * np.stack([np.sin(T) * np.cos(PH), np.cos(T), np.sin(T) * np.sin(PH)], -1)
    v, f = grid_surface(P, wrap_u=True)
    e1 = v[f[:, 1]] - v[f[:, 0]]
    e2 = v[f[:, 2]] - v[f[:, 0]]
    n = np.cross(e1, e2)
    centroid = v[f].mean(axis=1) - np.asarray(center_mm)
    area_ok = np.linalg.norm(n, axis=1) > 1e-12
    f = f[area_ok]
    outward = np.einsum("ij,ij->i", n[area_ok], centroid[area_ok]) > 0
    flip = outward == inward
    f[flip] = f[flip][:, ::-1]
    uv = np.stack([PH / (2 * np.pi), T / np.pi], -1).reshape(-1, 2)
    return Surface(v, f, uv, (2 * np.pi * radius_mm, np.pi * radius_mm))
