"""Camera trajectories through a procedural colon (pure numpy).

Three kinds of sequence, all smooth from frame to frame (they feed self-supervised depth / pose
training, which needs small, coherent inter-frame motion):

* ``"barrel"`` (down the barrel): the camera travels near the centreline looking down the lumen,
  with a smooth lateral offset, a smooth tilt of the optical axis and a slow roll.
* ``"enface"``: the camera faces the wall, the optical axis within ``enface_tilt_deg`` of the wall
  normal and the wall 5-25 mm ahead; the aim point glides around the lumen and sweeps back and forth
  along it, inside one haustrum (between two folds), so the view never crosses a fold ridge.
* ``"transition"``: barrel frames, then ``transition_frames`` frames that lerp the position and slerp
  the rotation from the barrel motion to an en face motion, then en face frames.

Poses are 4x4 ``world_T_cam`` (camera-to-world, mm) with the OpenCV camera frame: +x right, +y down,
+z forward (optical axis); the rotation columns are the camera axes in the world frame, det +1.
Every camera position keeps at least ``clearance_mm`` from the mesh (folds and polyps included),
measured as the exact point-to-triangle distance. The same (config, colon, seed) gives bit-identical
poses; jitters are sums of a few random sinusoids of long period (never per-frame noise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from colonorm.layout import KNOWN_VIEW_TYPES
from colonorm.layout.seeds import LEGACY_SEED_SCHEME, SEED_SCHEME, stream
from simlab.colon import ColonMesh
from simlab.validation import fail, is_int, is_range, is_real

__all__ = ["KINDS", "VIEW_TYPES", "Trajectory", "TrajectoryConfig", "make_trajectory"]

KINDS: tuple[str, ...] = ("barrel", "enface", "transition")
"""Trajectory kinds."""
VIEW_TYPES: tuple[str, ...] = KNOWN_VIEW_TYPES
"""Per-frame view labels (meta.json's ``view_type``: the format layer's vocabulary)."""

_NOISE_TERMS = 4  # sinusoids per jitter channel
_DISTANCE_STEP_MM = 0.25  # grid on which the en face camera distance is checked for clearance
_BISECTION_STEPS = 14  # pulling a barrel camera in towards the centreline: 2^-14 of its offset
_MAX_DISTANCE_RATE_MM = 1.0  # en face: largest change of the camera-wall distance per frame, where avoidable
_AIM_OFFSET_MM = 0.1  # rays from an aim point start this far in front of it, clear of its own facet
_ENFACE_PHI_TRIES = 12  # angular starts tried for an en face glide


@dataclass(frozen=True)
class TrajectoryConfig:
    """Camera path through a colon (lengths in mm, angles in degrees)."""

    kind: str = "barrel"
    """Trajectory kind: "barrel" (down the lumen), "enface" (facing the wall) or "transition" (barrel, then en face)."""
    n_frames: int = 60
    """Number of frames."""
    start_mm: float = 30.0
    """Arclength of the first frame (mm): barrel camera position, or first en face aim point before snapping."""
    speed_mm_per_frame: float = 1.0
    """Barrel: camera advance per frame along the centreline (mm, < 0 withdraws); en face: top speed of the aim's sweep."""
    lateral_jitter_mm: float = 2.0
    """Barrel: largest smooth offset of the camera from the centreline (mm)."""
    tilt_jitter_deg: float = 5.0
    """Barrel: largest smooth deviation of the optical axis from the centreline tangent (degrees)."""
    roll_deg_per_frame: float = 0.5
    """Slow roll about the optical axis (degrees per frame)."""
    enface_distance_mm: tuple[float, float] = (5.0, 25.0)
    """En face: range of the distance from the camera to the wall along the optical axis (mm)."""
    enface_tilt_deg: float = 15.0
    """En face: largest deviation of the optical axis from the (inverted, inward) wall normal (degrees)."""
    enface_phi_deg_per_frame: float = 1.0
    """En face: glide of the aim point around the lumen (degrees of phi per frame)."""
    enface_sweep_mm: float = 6.0
    """En face: the aim point sweeps back and forth along s by up to this much (mm), kept between folds."""
    enface_between_folds: bool = True
    """En face: move the first aim point to the middle of the haustrum (between two folds) nearest to start_mm."""
    transition_frames: int = 20
    """Transition: frames spent turning from the barrel view to the en face view."""
    clearance_mm: float = 3.0
    """Smallest distance kept between the camera centre and any surface (mm, >= 0.5)."""
    end_margin_mm: float = 5.0
    """Smallest distance of the path (barrel camera, en face aim point) from either end of the colon (mm)."""
    jitter_period_frames: tuple[float, float] = (60.0, 180.0)
    """Range of the periods of the smooth jitters (frames); the shortest bounds how fast they change."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            fail("kind", f"one of {KINDS}", self.kind)
        if not (is_int(self.n_frames) and self.n_frames >= 1):
            fail("n_frames", "an int >= 1", self.n_frames)
        if not is_real(self.start_mm):
            fail("start_mm", "a finite number", self.start_mm)
        if not (is_real(self.speed_mm_per_frame) and abs(self.speed_mm_per_frame) <= 10):
            fail("speed_mm_per_frame", "a number in [-10, 10]", self.speed_mm_per_frame)
        if not (is_real(self.lateral_jitter_mm) and self.lateral_jitter_mm >= 0):
            fail("lateral_jitter_mm", "a finite number >= 0", self.lateral_jitter_mm)
        if not (is_real(self.tilt_jitter_deg) and 0 <= self.tilt_jitter_deg <= 45):
            fail("tilt_jitter_deg", "a number in [0, 45]", self.tilt_jitter_deg)
        if not (is_real(self.roll_deg_per_frame) and abs(self.roll_deg_per_frame) <= 10):
            fail("roll_deg_per_frame", "a number in [-10, 10]", self.roll_deg_per_frame)
        if not (is_real(self.clearance_mm) and self.clearance_mm >= 0.5):
            fail("clearance_mm", "a finite number >= 0.5", self.clearance_mm)
        if not (is_range(self.enface_distance_mm) and self.enface_distance_mm[0] > self.clearance_mm):
            fail("enface_distance_mm", f"(lo, hi) with clearance_mm ({self.clearance_mm}) < lo <= hi", self.enface_distance_mm)
        if not (is_real(self.enface_tilt_deg) and 0 <= self.enface_tilt_deg <= 60):
            fail("enface_tilt_deg", "a number in [0, 60]", self.enface_tilt_deg)
        if not (is_real(self.enface_phi_deg_per_frame) and abs(self.enface_phi_deg_per_frame) <= 10):
            fail("enface_phi_deg_per_frame", "a number in [-10, 10]", self.enface_phi_deg_per_frame)
        if not (is_real(self.enface_sweep_mm) and self.enface_sweep_mm >= 0):
            fail("enface_sweep_mm", "a finite number >= 0", self.enface_sweep_mm)
        if not isinstance(self.enface_between_folds, (bool, np.bool_)):
            fail("enface_between_folds", "a bool", self.enface_between_folds)
        if not (is_int(self.transition_frames) and self.transition_frames >= 1):
            fail("transition_frames", "an int >= 1", self.transition_frames)
        if self.kind == "transition" and self.n_frames < self.transition_frames + 2:
            fail("n_frames", f"an int >= transition_frames + 2 = {self.transition_frames + 2} for kind 'transition' (or "
                 f"transition_frames, --trajectory.transition-frames, at most {max(self.n_frames - 2, 0)})", self.n_frames)
        if not (is_real(self.end_margin_mm) and self.end_margin_mm >= 0):
            fail("end_margin_mm", "a finite number >= 0", self.end_margin_mm)
        if not is_range(self.jitter_period_frames, lo=1.0):
            fail("jitter_period_frames", "(lo, hi) with 1 < lo <= hi", self.jitter_period_frames)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A camera sequence: poses and per-frame view labels."""

    world_T_cam: np.ndarray
    """(N, 4, 4) float64 camera-to-world poses (mm), OpenCV camera frame."""
    view_type: tuple[str, ...]
    """Per frame: "barrel", "enface" or "transition"."""

    def __post_init__(self) -> None:
        pose = np.asarray(self.world_T_cam)
        if pose.ndim != 3 or pose.shape[1:] != (4, 4):
            fail("world_T_cam", "an array of shape (N, 4, 4)", pose.shape)
        if len(self.view_type) != pose.shape[0] or any(v not in VIEW_TYPES for v in self.view_type):
            fail("view_type", f"{pose.shape[0]} labels from {VIEW_TYPES}", self.view_type)

    def __len__(self) -> int:
        return int(self.world_T_cam.shape[0])


# --------------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------------


def _normalise(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=-1)


def _point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Exact distance from points p (K, 3) to triangles (a, b, c), each (K, 3) -> (K,)."""
    ab, ac, ap = b - a, c - a, p - a
    n = np.cross(ab, ac)
    nn = _dot(n, n)
    ok = nn > 1e-24
    safe = np.where(ok, nn, 1.0)
    beta = _dot(np.cross(ap, ac), n) / safe
    gamma = _dot(np.cross(ab, ap), n) / safe
    inside = ok & (beta >= 0) & (gamma >= 0) & (beta + gamma <= 1)
    plane = np.abs(_dot(ap, n)) / np.sqrt(safe)

    def segment(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        uv = v - u
        t = np.clip(_dot(p - u, uv) / np.maximum(_dot(uv, uv), 1e-24), 0.0, 1.0)
        return np.linalg.norm(p - (u + t[:, None] * uv), axis=-1)

    edges = np.minimum(np.minimum(segment(a, b), segment(b, c)), segment(c, a))
    return np.where(inside, plane, edges)


class _MeshQuery:
    """Exact point-to-mesh distances (capped) and ray-mesh hits, over a k-d tree of face centroids.

    A triangle closer than ``cap`` to a point has its centroid within ``cap + R`` of it, with ``R``
    that triangle's largest centroid-to-vertex distance; likewise a triangle crossed by a ray segment
    has its centroid within ``R`` of the segment. So the tree finds every candidate, and the exact
    point-triangle distances / Moller-Trumbore tests run vectorised over the candidates.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, cap: float) -> None:
        from scipy.spatial import cKDTree
        self.cap = float(cap)
        self.triangles = vertices[faces]
        self.centroids = self.triangles.mean(axis=1)
        self.spread = np.max(np.linalg.norm(self.triangles - self.centroids[:, None], axis=-1), axis=1)
        self.reach = self.cap + float(self.spread.max())
        self.tree = cKDTree(self.centroids)

    def _candidates(self, points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        lists = self.tree.query_ball_point(points, radius)
        counts = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
        face = np.fromiter((f for x in lists for f in x), dtype=np.int64, count=int(counts.sum()))
        return np.repeat(np.arange(len(lists)), counts), face

    def distance(self, points: np.ndarray) -> np.ndarray:
        """min(distance to the mesh, cap) for points (M, 3) -> (M,)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.full(points.shape[0], self.cap)
        nearest, _ = self.tree.query(points, distance_upper_bound=self.reach)
        near = np.nonzero(np.isfinite(nearest))[0]
        if near.size == 0:
            return out
        point, face = self._candidates(points[near], self.reach)
        point = near[point]
        keep = np.linalg.norm(points[point] - self.centroids[face], axis=-1) - self.spread[face] < self.cap
        point, face = point[keep], face[keep]
        tri = self.triangles[face]
        np.minimum.at(out, point, _point_triangle_distance(points[point], tri[:, 0], tri[:, 1], tri[:, 2]))
        return out

    def hits(self, origin: np.ndarray, direction: np.ndarray, t_max: float) -> np.ndarray:
        """Sorted distances t in (0, t_max] at which the ray origin + t direction (unit) crosses the mesh."""
        n_samples = max(int(math.ceil(t_max / 1.0)), 1) + 1
        samples = origin + np.linspace(0.0, t_max, n_samples)[:, None] * direction
        _, face = self._candidates(samples, 0.5 * t_max / (n_samples - 1) + float(self.spread.max()) + 1e-9)
        tri = self.triangles[np.unique(face)]
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        pvec = np.cross(direction, e2)
        det = _dot(e1, pvec)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = origin - tri[:, 0]
        u = _dot(tvec, pvec) * inv
        qvec = np.cross(tvec, e1)
        v = (qvec @ direction) * inv
        t = _dot(e2, qvec) * inv
        t = np.sort(t[ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t <= t_max)])
        return t[np.concatenate([[True], np.diff(t) > 1e-7])] if t.size else t  # a ray through an edge hits twice


def _smooth_noise(rng: np.random.Generator, n: int, dims: int, periods: tuple[float, float]) -> np.ndarray:
    """(n, dims) smooth jitter in [-1, 1]: sums of sinusoids with periods in ``periods`` (frames)."""
    period = rng.uniform(periods[0], periods[1], size=(_NOISE_TERMS, dims))
    amplitude = rng.uniform(0.5, 1.0, size=(_NOISE_TERMS, dims))
    phase = rng.uniform(0.0, 2 * np.pi, size=(_NOISE_TERMS, dims))
    k = np.arange(n, dtype=np.float64)[:, None, None]
    return np.sum(amplitude * np.sin(2 * np.pi * k / period + phase), axis=1) / amplitude.sum(axis=0)


def _camera_rotation(z: np.ndarray, x_ref: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations with columns (x, y, z): z the optical axis, x = x_ref rolled about z."""
    z = _normalise(z)
    x0 = _normalise(x_ref - _dot(x_ref, z)[:, None] * z)
    y0 = np.cross(z, x0)
    x = np.cos(roll)[:, None] * x0 + np.sin(roll)[:, None] * y0
    return np.stack([x, np.cross(z, x), z], axis=-1)


def _poses(rotation: np.ndarray, position: np.ndarray) -> np.ndarray:
    out = np.broadcast_to(np.eye(4), (rotation.shape[0], 4, 4)).copy()
    out[:, :3, :3] = rotation
    out[:, :3, 3] = position
    return out


def _check_path(name: str, s: np.ndarray, colon: ColonMesh, margin: float, what: str) -> None:
    lo, hi = margin, colon.length_mm - margin
    bad = (s < lo - 1e-9) | (s > hi + 1e-9)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise ValueError(
            f"{name}: expected {what} within [{lo:.6g}, {hi:.6g}] mm of this {colon.length_mm:.6g} mm colon "
            f"(end_margin_mm from its ends), got s = {s[k]:.6g} mm at frame {k}"
        )


def _pull_to_centreline(
    position: np.ndarray, colon: ColonMesh, mesh: _MeshQuery, clearance: float
) -> np.ndarray:
    """Move each camera that lacks clearance towards its centreline point, as little as needed (bisection)."""
    position = position.copy()
    bad = np.nonzero(mesh.distance(position) < clearance)[0]
    if bad.size == 0:
        return position
    s, _, _ = colon.tube_coords(position[bad])
    centre = colon.frame_at(s)[0]
    free = mesh.distance(centre)
    if np.any(free < clearance):
        k = int(np.argmin(free))
        raise ValueError(
            f"clearance_mm: expected a clearance this colon allows along the path, got {clearance:.6g} mm "
            f"(the centreline at s = {s[k]:.6g} mm is only {free[k]:.3g} mm from the surface)"
        )
    lo, hi = np.zeros(bad.size), np.ones(bad.size)  # lo: known clear, hi: known blocked
    offset = position[bad] - centre
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        ok = mesh.distance(centre + mid[:, None] * offset) >= clearance
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    position[bad] = centre + lo[:, None] * offset
    return position


# --------------------------------------------------------------------------------------------------
# The three motions
# --------------------------------------------------------------------------------------------------


def _barrel(
    cfg: TrajectoryConfig, colon: ColonMesh, rng: np.random.Generator, n: int, mesh: _MeshQuery
) -> np.ndarray:
    """(n, 4, 4) down-the-barrel poses starting at cfg.start_mm."""
    k = np.arange(n, dtype=np.float64)
    s = cfg.start_mm + k * cfg.speed_mm_per_frame
    _check_path("start_mm", s[:1], colon, cfg.end_margin_mm, "the first barrel camera position")
    _check_path("n_frames", s, colon, cfg.end_margin_mm, "start_mm + frame * speed_mm_per_frame for every frame")
    c, t, nrm, b = colon.frame_at(s)
    offset = _smooth_noise(rng, n, 2, cfg.jitter_period_frames) * (cfg.lateral_jitter_mm / math.sqrt(2))
    tilt = _smooth_noise(rng, n, 2, cfg.jitter_period_frames) * (math.tan(math.radians(cfg.tilt_jitter_deg)) / math.sqrt(2))
    roll = rng.uniform(0.0, 2 * np.pi) + k * math.radians(cfg.roll_deg_per_frame)
    position = c + offset[:, :1] * nrm + offset[:, 1:] * b
    position = _pull_to_centreline(position, colon, mesh, cfg.clearance_mm)
    z = t + tilt[:, :1] * nrm + tilt[:, 1:] * b  # angle to the tangent = atan(|tilt|) <= tilt_jitter_deg
    return _poses(_camera_rotation(z, nrm, roll), position)


def _haustrum_centre(colon: ColonMesh, s: float) -> tuple[float, float]:
    """Middle of the haustrum (gap between consecutive folds) nearest to ``s``, and its half-length."""
    folds = colon.fold_positions_mm
    if folds.size < 2:
        return s, math.inf
    lo, hi = folds[:-1], folds[1:]
    inside = (lo <= s) & (s <= hi)
    g = int(np.argmax(inside)) if np.any(inside) else int(np.argmin(np.abs(0.5 * (lo + hi) - s)))
    return float(0.5 * (lo[g] + hi[g])), float(0.5 * (hi[g] - lo[g]))


def _inward_normal(colon: ColonMesh, s: np.ndarray, phi: np.ndarray, step_mm: float = 1.0) -> np.ndarray:
    """Unit normals (N, 3) of the wall without polyps, pointing into the lumen (central differences over +-step_mm).

    Polyps are left out so that the view stays steady while a sessile polyp passes under the aim.
    """
    r = colon.wall_radius(s, phi)
    dphi = step_mm / np.maximum(r, 1.0)
    d_s = colon.wall_point(s + step_mm, phi, polyps=False) - colon.wall_point(s - step_mm, phi, polyps=False)
    d_phi = colon.wall_point(s, phi + dphi, polyps=False) - colon.wall_point(s, phi - dphi, polyps=False)
    n = _normalise(np.cross(d_s, d_phi))  # t x e_phi = -e_r: inward
    towards_axis = colon.frame_at(s)[0] - colon.wall_point(s, phi)
    return np.where((_dot(n, towards_axis) < 0)[:, None], -n, n)


def _enface(
    cfg: TrajectoryConfig,
    colon: ColonMesh,
    rng: np.random.Generator,
    n: int,
    s_start: float,
    mesh: _MeshQuery,
    match: tuple[int, np.ndarray] | None = None,
) -> np.ndarray:
    """(n, 4, 4) en face poses whose first aim point is near arclength ``s_start``.

    ``match = (j, R)``: choose the roll so that frame j's rotation is as close as possible to R.
    All random draws happen first; then the angular start of the glide is tried at
    ``_ENFACE_PHI_TRIES`` evenly spaced offsets, keeping the first whose every frame sees the aim
    point unoccluded with a bounded-rate distance (a pedunculated polyp in the way spoils a start).
    """
    k = np.arange(n, dtype=np.float64)
    if cfg.enface_between_folds and colon.fold_positions_mm.size >= 2:
        s0, half = _haustrum_centre(colon, s_start)
        room = max(half - 2.0 * colon.wall.fold_width_mm, 0.0)
    else:
        s0, room = s_start, math.inf
    # Sweep along s: s0 + A sin(theta0 + k v / A) moves at most v = |speed| per frame and stays within +-A.
    sweep = min(cfg.enface_sweep_mm, room)
    theta0 = rng.uniform(0.0, 2 * np.pi)
    s = np.full(n, s0) if sweep == 0 else s0 + sweep * np.sin(theta0 + k * cfg.speed_mm_per_frame / sweep)
    _check_path("start_mm", s, colon, cfg.end_margin_mm, "the en face aim path")
    phi0 = rng.uniform(0.0, 2 * np.pi)
    tilt = _smooth_noise(rng, n, 2, cfg.jitter_period_frames) * (math.tan(math.radians(cfg.enface_tilt_deg)) / math.sqrt(2))
    d_lo, d_hi = (float(v) for v in cfg.enface_distance_mm)
    wanted = d_lo + (d_hi - d_lo) * 0.5 * (1 + _smooth_noise(rng, n, 1, cfg.jitter_period_frames)[:, 0])
    roll_random = rng.uniform(0.0, 2 * np.pi)

    fallback: np.ndarray | None = None
    error: ValueError | None = None
    for i in range(_ENFACE_PHI_TRIES):
        phi = phi0 + 2 * np.pi * i / _ENFACE_PHI_TRIES + k * math.radians(cfg.enface_phi_deg_per_frame)
        try:
            poses, clean = _enface_attempt(cfg, colon, mesh, s, phi, tilt, wanted, roll_random, match)
        except ValueError as err:
            error = error or err
            continue
        if clean:
            return poses
        fallback = poses if fallback is None else fallback
    if fallback is not None:
        return fallback
    assert error is not None
    raise error


def _enface_attempt(
    cfg: TrajectoryConfig,
    colon: ColonMesh,
    mesh: _MeshQuery,
    s: np.ndarray,
    phi: np.ndarray,
    tilt: np.ndarray,
    wanted: np.ndarray,
    roll_random: float,
    match: tuple[int, np.ndarray] | None,
) -> tuple[np.ndarray, bool]:
    """En face poses aiming at wall points (s, phi); also whether every frame sees its aim unoccluded."""
    n = s.size
    k = np.arange(n, dtype=np.float64)
    aim = colon.wall_point(s, phi)
    _, t, _, _ = colon.frame_at(s)

    # Optical axis: the outward wall normal, tilted by a smooth jitter of at most enface_tilt_deg.
    z0 = -_inward_normal(colon, s, phi)
    e1 = _normalise(t - _dot(t, z0)[:, None] * z0)
    e2 = np.cross(z0, e1)
    z = _normalise(z0 + tilt[:, :1] * e1 + tilt[:, 1:] * e2)

    # Distance to the wall: smooth within the range, limited to the clear stretch of the optical axis
    # in front of the aim point. Ray casting from the aim (backwards along the axis) splits the axis
    # into lumen intervals; the camera goes into the first one that has clear room within the range:
    # normally the first, so that nothing stands between camera and aim.
    d_lo, d_hi = (float(v) for v in cfg.enface_distance_mm)
    step = (d_hi - d_lo) / math.ceil((d_hi - d_lo) / _DISTANCE_STEP_MM) if d_hi > d_lo else _DISTANCE_STEP_MM
    grid = d_lo + step * np.arange(0, round((d_hi - d_lo) / step) + 1)  # from d_lo to d_hi exactly
    samples = aim[:, None, :] - grid[None, :, None] * z[:, None, :]
    clear = (mesh.distance(samples.reshape(-1, 3)) >= cfg.clearance_mm).reshape(n, grid.size)
    lo_d, hi_d = np.empty(n), np.empty(n)
    clean = True
    for f in range(n):
        crossings = mesh.hits(aim[f] - _AIM_OFFSET_MM * z[f], -z[f], d_hi) + _AIM_OFFSET_MM
        bounds = np.concatenate([[0.0], crossings, [np.inf] if crossings.size % 2 == 0 else []])
        for interval, (enter, leave) in enumerate(zip(bounds[0::2], bounds[1::2])):
            usable = clear[f] & (grid > enter) & (grid < leave)
            if np.any(usable):
                first = int(np.argmax(usable))
                rest = usable[first:]
                last = first + (rest.size if rest.all() else int(np.argmin(rest))) - 1
                lo_d[f], hi_d[f] = grid[first], grid[last]
                clean &= interval == 0
                break
        else:
            raise ValueError(
                f"enface_distance_mm: expected a distance range this colon allows with clearance_mm = "
                f"{cfg.clearance_mm}, got {cfg.enface_distance_mm} (no clear camera spot at frame {f}, s = {s[f]:.6g} mm)"
            )
    d, bounded = _rate_limited(wanted, lo_d, hi_d, _MAX_DISTANCE_RATE_MM)
    position = aim - d[:, None] * z
    # Between two clear grid points a camera could still be a hair too close: snap those down the grid.
    tight = np.nonzero(mesh.distance(position) < cfg.clearance_mm)[0]
    if tight.size:
        snapped = d_lo + step * np.floor((d[tight] - d_lo) / step + 1e-9)
        d[tight] = np.maximum(snapped, lo_d[tight])
        position[tight] = aim[tight] - d[tight, None] * z[tight]

    rate = math.radians(cfg.roll_deg_per_frame)
    if match is None:
        roll0 = roll_random
    else:
        # R(roll) = R(0) Rz(roll); the angle of R^T R(0) Rz(g) is smallest where its trace,
        # (M00 + M11) cos g + (M01 - M10) sin g + M22 with M = R^T R(0), is largest.
        j, target = match
        m = target.T @ _camera_rotation(z[j : j + 1], e1[j : j + 1], np.zeros(1))[0]
        roll0 = math.atan2(m[0, 1] - m[1, 0], m[0, 0] + m[1, 1]) - j * rate
    return _poses(_camera_rotation(z, e1, roll0 + k * rate), position), bool(clean and bounded)


def _rate_limited(wanted: np.ndarray, lo: np.ndarray, hi: np.ndarray, rate: float) -> tuple[np.ndarray, bool]:
    """Closest to ``wanted`` within [lo, hi] per frame, changing by at most ``rate`` per frame.

    A backward pass tightens the bounds so that a sudden narrowing ahead is approached in time, then
    a forward pass follows ``wanted``. Where the bounds themselves jump too far (no bounded-rate path
    exists) the plain per-frame clip is returned, with False.
    """
    lo2, hi2 = lo.copy(), hi.copy()
    for k in range(lo.size - 2, -1, -1):
        lo2[k] = max(lo2[k], lo2[k + 1] - rate)
        hi2[k] = min(hi2[k], hi2[k + 1] + rate)
    if np.any(lo2 > hi2 + 1e-12):
        return np.clip(wanted, lo, hi), False
    out = np.empty_like(wanted)
    out[0] = min(max(wanted[0], lo2[0]), hi2[0])
    for k in range(1, wanted.size):
        out[k] = min(max(wanted[k], lo2[k], out[k - 1] - rate), hi2[k], out[k - 1] + rate)
    return out, True


def _blend(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) lerped / slerped from ``a`` (w = 0) to ``b`` (w = 1)."""
    from scipy.spatial.transform import Rotation
    ra, rb = Rotation.from_matrix(a[:, :3, :3]), Rotation.from_matrix(b[:, :3, :3])
    rel = (ra.inv() * rb).as_rotvec()
    rot = (ra * Rotation.from_rotvec(w[:, None] * rel)).as_matrix()
    return _poses(rot, (1 - w[:, None]) * a[:, :3, 3] + w[:, None] * b[:, :3, 3])


def make_trajectory(cfg: TrajectoryConfig, colon: ColonMesh, seed: int, seed_scheme: int = SEED_SCHEME) -> Trajectory:
    """Camera poses for one sequence through ``colon``.

    Args:
        cfg: the trajectory kind and its parameters.
        colon: the mesh the camera moves in (its surface, folds and polyps are kept clear).
        seed: non-negative int; same (cfg, colon, seed, seed_scheme) -> bit-identical poses.
        seed_scheme: 2: the ``trajectory.*`` streams of :mod:`colonorm.layout.seeds`; 1: the scheme before it.

    Returns:
        ``Trajectory`` with (N, 4, 4) ``world_T_cam`` and per-frame ``view_type``.

    Raises:
        ValueError: the path would leave the colon (``start_mm`` / ``n_frames``), no clear spot for
            the camera (``clearance_mm`` / ``enface_distance_mm``), bad seed.
    """
    if not (is_int(seed) and seed >= 0):
        fail("seed", "an int >= 0", seed)
    if seed_scheme == LEGACY_SEED_SCHEME:  # scheme 1: the colon's first two streams (its centreline and radius)
        rng_barrel, rng_enface = (np.random.default_rng(c) for c in np.random.SeedSequence(int(seed)).spawn(2))
    else:
        rng_barrel, rng_enface = stream(seed, "trajectory.barrel"), stream(seed, "trajectory.enface")
    n = cfg.n_frames
    mesh = _MeshQuery(colon.vertices, colon.faces, cfg.clearance_mm)

    if cfg.kind == "barrel":
        poses = _barrel(cfg, colon, rng_barrel, n, mesh)
        labels = ("barrel",) * n
    elif cfg.kind == "enface":
        poses = _enface(cfg, colon, rng_enface, n, float(cfg.start_mm), mesh)
        labels = ("enface",) * n
    else:
        n_trans = cfg.transition_frames
        n_barrel = (n - n_trans) // 2
        n_enface = n - n_trans - n_barrel
        barrel = _barrel(cfg, colon, rng_barrel, n_barrel + n_trans, mesh)
        s_turn, _, _ = colon.tube_coords(barrel[-1, :3, 3])
        middle_frame = n_trans // 2
        enface = _enface(cfg, colon, rng_enface, n_trans + n_enface, float(s_turn), mesh,
                         match=(middle_frame, barrel[n_barrel + middle_frame, :3, :3]))
        x = (np.arange(n_trans) + 1.0) / (n_trans + 1)
        w = x * x * (3 - 2 * x)  # smoothstep: starts and ends with zero speed
        middle = _blend(barrel[n_barrel:], enface[:n_trans], w)
        middle[:, :3, 3] = _pull_to_centreline(middle[:, :3, 3], colon, mesh, cfg.clearance_mm)
        poses = np.concatenate([barrel[:n_barrel], middle, enface[n_trans:]])
        labels = ("barrel",) * n_barrel + ("transition",) * n_trans + ("enface",) * n_enface
    return Trajectory(world_T_cam=np.ascontiguousarray(poses, dtype=np.float64), view_type=labels)
