"""Procedural colon lumen meshes (pure numpy).

The lumen is a tube around a smooth 3-D centreline ``c(s)``, with ``s`` the arclength in mm. A point
of the wall is

    W(s, phi) = c(s) + r(s, phi) * (cos(phi) * n(s) + sin(phi) * b(s)),

where ``(t, n, b)`` is a rotation-minimising frame along the centreline (tangent, normal,
binormal = t x n) and ``r(s, phi)`` is a pure function (:class:`WallModel`, in :mod:`simlab.tube`) built from

* a slow, smooth change of the radius along ``s`` (``radius_variation``),
* ``n_taeniae`` longitudinal taeniae, bands where the wall is pulled inward (haustra bulge between them),
* semilunar haustral folds: at each fold position one crescent per arc between two neighbouring
  taeniae, fading to zero at the taeniae and slightly staggered along ``s``,
* sessile polyps, smooth inward bumps of the wall.

Pedunculated polyps (stalk plus round head) are separate closed sub-meshes anchored on the wall and
merged into the same vertex / face arrays, so a renderer sees one mesh whose face indices are global.

Conventions: millimetres, radians in code (``*_deg`` config fields are degrees). Faces are wound so
that their normals point into the lumen, towards the centreline (for the polyp sub-meshes: out of
the polyp, which is also into the lumen). ``build_colon`` is deterministic: the same config and seed
give bit-identical arrays; independent parts (centreline, radius, taeniae, folds, each polyp kind)
draw from their own streams of the seed (:mod:`colonorm.layout.seeds`, ``colon.*``; seed scheme 1:
the sub-streams of ``np.random.SeedSequence(seed)``), so e.g. changing the polyp count does not move the folds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from types import MappingProxyType
from typing import TYPE_CHECKING

import numpy as np

from simlab.tube import WallModel, _interp_frame, _normalise, _tube_coords, _wrap_angle
from colonorm.layout.seeds import LEGACY_SEED_SCHEME, SEED_SCHEME, stream
from simlab.validation import fail, is_int, is_real

if TYPE_CHECKING:  # pragma: no cover
    import trimesh

__all__ = [
    "SEGMENTS",
    "ColonConfig",
    "ColonMesh",
    "Polyp",
    "WallModel",
    "build_colon",
]

SEGMENTS: tuple[str, ...] = ("ascending", "transverse", "descending")
"""Colon segments with anatomical defaults."""

# Segment defaults: (lumen radius mm, haustral fold height mm, relative taenia pull).
# Diameters and fold heights from the anatomy literature (docs/METHOD.md section 7); the transverse colon
# gets the deepest taenia pull, which together with the crescent folds gives its triangular lumen.
_SEGMENT_DEFAULTS = MappingProxyType(
    {
        "ascending": (23.0, 14.6, 0.05),
        "transverse": (19.0, 9.5, 0.12),
        "descending": (14.5, 6.5, 0.05),
    }
)

_RADIUS_WAVELENGTH_MM = (80.0, 240.0)  # wavelengths of the slow radius change
_SELF_CLEARANCE_MM = 5.0  # extra gap kept between far-apart parts of the tube
_CENTRELINE_ATTEMPTS = 32
_PLACEMENT_ATTEMPTS = 200
_PEDUNCULATED_REACH = 0.75  # a pedunculated polyp reaches at most this fraction of the way to the centreline
_POLYP_STALK_BURY_MM = 1.5  # the stalk starts this far behind the wall, so it never floats


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ColonConfig:
    """Shape of a procedural colon segment (lengths in mm, angles in degrees)."""

    length_mm: float = 200.0
    """Length of the centreline (mm)."""
    segment: str = "ascending"
    """Colon segment ("ascending", "transverse" or "descending"); picks the defaults of fields left at None."""
    radius_mm: float | None = None
    """Mean lumen radius (mm); None: segment default (ascending 23, transverse 19, descending 14.5)."""
    radius_variation: float = 0.1
    """Relative amplitude of a slow, smooth change of the radius along the length, in [0, 0.5)."""
    bend_radius_mm: float = 60.0
    """Smallest bend radius of the centreline (mm); must be >= 1.5 x the largest lumen radius."""
    n_bends: int = 2
    """Number of smooth bends along the length (each in its own equal share of the length)."""
    max_bend_angle_deg: float = 80.0
    """Largest total turning of one bend (degrees, in [0, 180]); limited by the share's length at bend_radius_mm."""
    fold_spacing_mm: float = 30.0
    """Mean distance between haustral fold positions (mm); 20-50 anatomically."""
    fold_spacing_jitter: float = 0.2
    """Relative jitter of the fold spacing, in [0, 1)."""
    fold_height_mm: float | None = None
    """Mean inward height of a fold crescent (mm); None: segment default (14.6 asc, 9.5 transverse, 6.5 desc)."""
    fold_height_jitter: float = 0.2
    """Relative jitter of each crescent's height, in [0, 1)."""
    fold_width_mm: float = 4.0
    """Axial width of a fold ridge (mm, full width at half height)."""
    fold_sharpness: float = 2.0
    """Exponent of the fold cross-section exp(-ln2 |2u/width|^p): 2 = gaussian, larger = flatter top, steeper sides."""
    fold_stagger_mm: float = 1.0
    """Largest axial offset of one crescent from its fold's nominal position (mm)."""
    n_taeniae: int = 3
    """Number of taeniae coli (0 gives annular folds)."""
    taenia_width_mm: float = 10.0
    """Width of a taenia band (mm, full width at half pull)."""
    taenia_depth: float | None = None
    """Relative inward pull of the wall at a taenia, in [0, 0.5); None: segment default (asc/desc 0.05, transverse 0.12)."""
    n_sessile_polyps: int = 0
    """Number of sessile polyps (smooth inward bumps of the wall)."""
    n_pedunculated_polyps: int = 0
    """Number of pedunculated polyps (stalk plus round head, a closed sub-mesh)."""
    polyp_radius_mm: tuple[float, float] = (2.0, 6.0)
    """Range of polyp radii (mm): footprint radius of a sessile polyp, head radius of a pedunculated one."""
    ring_spacing_mm: float = 0.5
    """Mesh resolution along the centreline (mm); the rings are spread evenly over length_mm."""
    n_around: int = 160
    """Vertices per ring (the seam column is stored twice so that uv is continuous)."""

    def __post_init__(self) -> None:
        if not (is_real(self.length_mm) and self.length_mm > 0):
            fail("length_mm", "a finite number > 0", self.length_mm)
        if self.segment not in SEGMENTS:
            fail("segment", f"one of {SEGMENTS}", self.segment)
        if self.radius_mm is not None and not (is_real(self.radius_mm) and self.radius_mm > 0):
            fail("radius_mm", "None or a finite number > 0", self.radius_mm)
        if not (is_real(self.radius_variation) and 0 <= self.radius_variation < 0.5):
            fail("radius_variation", "a number in [0, 0.5)", self.radius_variation)
        if not is_real(self.bend_radius_mm):
            fail("bend_radius_mm", "a finite number", self.bend_radius_mm)
        r_max = self.max_radius_mm
        if self.bend_radius_mm < 1.5 * r_max:
            fail("bend_radius_mm", f">= 1.5 x the largest lumen radius ({1.5 * r_max:.6g} mm)", self.bend_radius_mm)
        if not (is_int(self.n_bends) and self.n_bends >= 0):
            fail("n_bends", "an int >= 0", self.n_bends)
        if not (is_real(self.max_bend_angle_deg) and 0 <= self.max_bend_angle_deg <= 180):
            fail("max_bend_angle_deg", "a number in [0, 180]", self.max_bend_angle_deg)
        if not (is_real(self.fold_width_mm) and self.fold_width_mm > 0):
            fail("fold_width_mm", "a finite number > 0", self.fold_width_mm)
        if not (is_real(self.fold_spacing_jitter) and 0 <= self.fold_spacing_jitter < 1):
            fail("fold_spacing_jitter", "a number in [0, 1)", self.fold_spacing_jitter)
        if not is_real(self.fold_spacing_mm) or self.fold_spacing_mm <= 0:
            fail("fold_spacing_mm", "a finite number > 0", self.fold_spacing_mm)
        min_gap = self.fold_spacing_mm * (1 - self.fold_spacing_jitter)
        if min_gap < self.fold_width_mm:
            fail(
                "fold_spacing_mm",
                f"fold_spacing_mm * (1 - fold_spacing_jitter) >= fold_width_mm ({self.fold_width_mm:.6g} mm)",
                self.fold_spacing_mm,
            )
        if not (is_real(self.fold_height_jitter) and 0 <= self.fold_height_jitter < 1):
            fail("fold_height_jitter", "a number in [0, 1)", self.fold_height_jitter)
        if self.fold_height_mm is not None and not (is_real(self.fold_height_mm) and self.fold_height_mm >= 0):
            fail("fold_height_mm", "None or a finite number >= 0", self.fold_height_mm)
        r_min = self.mean_radius_mm * (1 - self.radius_variation)
        tallest = self.resolved_fold_height_mm * (1 + self.fold_height_jitter)
        if tallest >= r_min:
            fail(
                "fold_height_mm",
                f"fold_height_mm * (1 + fold_height_jitter) < the smallest lumen radius ({r_min:.6g} mm)",
                self.resolved_fold_height_mm,
            )
        if not (is_real(self.fold_sharpness) and 1 <= self.fold_sharpness <= 20):
            fail("fold_sharpness", "a number in [1, 20]", self.fold_sharpness)
        if not (is_real(self.fold_stagger_mm) and 0 <= self.fold_stagger_mm <= 0.25 * min_gap):
            limit = f"[0, {0.25 * min_gap:.6g}] (a quarter of the smallest fold gap)"
            fail("fold_stagger_mm", f"a number in {limit}", self.fold_stagger_mm)
        if not (is_int(self.n_taeniae) and self.n_taeniae >= 0):
            fail("n_taeniae", "an int >= 0", self.n_taeniae)
        arc = 2 * math.pi * self.mean_radius_mm / max(self.n_taeniae, 1)
        if not (is_real(self.taenia_width_mm) and 0 < self.taenia_width_mm < 0.5 * arc):
            limit = f"(0, {0.5 * arc:.6g}) (half the arc between taeniae)"
            fail("taenia_width_mm", f"a number in {limit}", self.taenia_width_mm)
        if self.taenia_depth is not None and not (is_real(self.taenia_depth) and 0 <= self.taenia_depth < 0.5):
            fail("taenia_depth", "None or a number in [0, 0.5)", self.taenia_depth)
        if not (is_int(self.n_sessile_polyps) and self.n_sessile_polyps >= 0):
            fail("n_sessile_polyps", "an int >= 0", self.n_sessile_polyps)
        if not (is_int(self.n_pedunculated_polyps) and self.n_pedunculated_polyps >= 0):
            fail("n_pedunculated_polyps", "an int >= 0", self.n_pedunculated_polyps)
        pr = self.polyp_radius_mm
        if not (
            isinstance(pr, (tuple, list))
            and len(pr) == 2
            and all(is_real(v) for v in pr)
            and 0 < pr[0] <= pr[1] <= 0.5 * r_min
        ):
            fail("polyp_radius_mm", f"(lo, hi) with 0 < lo <= hi <= {0.5 * r_min:.6g} (half the smallest lumen radius)", pr)
        if not (is_real(self.ring_spacing_mm) and 0 < self.ring_spacing_mm <= self.length_mm / 4):
            fail("ring_spacing_mm", f"a number in (0, {self.length_mm / 4:.6g}] (a quarter of length_mm)", self.ring_spacing_mm)
        if not (is_int(self.n_around) and self.n_around >= 8):
            fail("n_around", "an int >= 8", self.n_around)

    # Resolved values of the fields whose default depends on the segment.
    @property
    def mean_radius_mm(self) -> float:
        """Lumen radius (mm): radius_mm, or the segment default."""
        return float(self.radius_mm if self.radius_mm is not None else _SEGMENT_DEFAULTS[self.segment][0])

    @property
    def resolved_fold_height_mm(self) -> float:
        """Mean fold crescent height (mm): fold_height_mm, or the segment default."""
        return float(self.fold_height_mm if self.fold_height_mm is not None else _SEGMENT_DEFAULTS[self.segment][1])

    @property
    def resolved_taenia_depth(self) -> float:
        """Relative taenia pull: taenia_depth, or the segment default."""
        return float(self.taenia_depth if self.taenia_depth is not None else _SEGMENT_DEFAULTS[self.segment][2])

    @property
    def max_radius_mm(self) -> float:
        """Largest radius the wall reaches anywhere (mm): mean_radius_mm * (1 + radius_variation)."""
        return self.mean_radius_mm * (1 + self.radius_variation)

    def resolved(self) -> ColonConfig:
        """This config with every segment-dependent None replaced by its value."""
        return replace(
            self,
            radius_mm=self.mean_radius_mm,
            fold_height_mm=self.resolved_fold_height_mm,
            taenia_depth=self.resolved_taenia_depth,
        )


# --------------------------------------------------------------------------------------------------
# Centreline
# --------------------------------------------------------------------------------------------------


def _tukey_cumulative(u: np.ndarray) -> np.ndarray:
    """Integral over [0, u] of a Tukey window on [0, 1] with cosine tapers of 1/4 at each end.

    The window is the curvature profile of one bend; its full integral is 0.75.
    """
    u = np.clip(u, 0.0, 1.0)
    q = 0.25

    def ramp(x: np.ndarray) -> np.ndarray:
        return 0.5 * x - q / (2 * np.pi) * np.sin(np.pi * x / q)

    return np.where(u < q, ramp(u), np.where(u <= 1 - q, ramp(q) + (u - q), 0.75 - ramp(1 - u)))


def _axis_angle_matrices(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: rotations about a fixed unit ``axis`` (3,) by ``angle`` (S,) -> (S, 3, 3)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    sin, cos = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + sin * k + (1 - cos) * (k @ k)


@dataclass(frozen=True)
class _Bends:
    """Planar bends of the centreline: curvature follows a Tukey window over [start, start + width]."""

    start: np.ndarray  # (K,) mm
    width: np.ndarray  # (K,) mm
    angle: np.ndarray  # (K,) total turning, rad
    axis: np.ndarray  # (K, 3) rotation axis in the body frame of the start, perpendicular to +z

    def rotation(self, s: np.ndarray) -> np.ndarray:
        """Frame rotation (S, 3, 3) at arclengths ``s``: columns are (normal, binormal, tangent).

        Within a bend the frame rotates about a fixed axis perpendicular to the tangent, which
        carries the normal without twist: the frame is exactly rotation minimising.
        """
        rot = np.broadcast_to(np.eye(3), (s.size, 3, 3)).copy()
        for start, width, angle, axis in zip(self.start, self.width, self.angle, self.axis):
            theta = angle * _tukey_cumulative((s - start) / width) / 0.75
            rot = rot @ _axis_angle_matrices(axis, theta)
        return rot


def _draw_bends(cfg: ColonConfig, rng: np.random.Generator) -> _Bends:
    """Random bends: one per equal share of the length, peak curvature <= 1 / bend_radius_mm."""
    k = cfg.n_bends
    share = cfg.length_mm / max(k, 1)
    width = share * rng.uniform(0.6, 0.95, size=k)
    start = np.arange(k) * share + rng.uniform(0.0, 1.0, size=k) * (share - width)
    angle = np.deg2rad(cfg.max_bend_angle_deg) * rng.uniform(0.5, 1.0, size=k)
    angle = np.minimum(angle, 0.75 * width / cfg.bend_radius_mm)  # peak curvature = angle / (0.75 width)
    psi = rng.uniform(0.0, 2 * np.pi, size=k)
    axis = np.stack([np.cos(psi), np.sin(psi), np.zeros(k)], axis=-1)
    return _Bends(start=start, width=width, angle=angle, axis=axis)


def _sample_centreline(bends: _Bends, s: np.ndarray) -> tuple[np.ndarray, ...]:
    """Points, tangents, normals, binormals at the sorted, evenly spaced arclengths ``s``."""
    rot = bends.rotation(s)
    normal, binormal, tangent = rot[:, :, 0], rot[:, :, 1], rot[:, :, 2]
    h = np.diff(s)
    mid_tangent = bends.rotation(s[:-1] + 0.5 * h)[:, :, 2]
    steps = (h / 6.0)[:, None] * (tangent[:-1] + 4 * mid_tangent + tangent[1:])  # Simpson's rule
    points = np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)], axis=0)
    return points, tangent, normal, binormal


def _self_approach(points: np.ndarray, s: np.ndarray, cfg: ColonConfig) -> bool:
    """True if two parts of the centreline far apart in arclength come closer than 2 r_max + margin."""
    from scipy.spatial import cKDTree
    reach = 2 * cfg.max_radius_mm + _SELF_CLEARANCE_MM
    pairs = cKDTree(points).query_pairs(reach, output_type="ndarray")
    if pairs.size == 0:
        return False
    # Within half a turn of the tightest bend, nearby points are neighbours along the curve.
    far = np.pi * max(cfg.bend_radius_mm, 0.5 * reach)
    return bool(np.any(np.abs(s[pairs[:, 0]] - s[pairs[:, 1]]) > far))


# --------------------------------------------------------------------------------------------------
# Mesh container
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Polyp:
    """One polyp of a procedural colon."""

    kind: str
    """"sessile" or "pedunculated"."""
    s_mm: float
    """Arclength of its anchor on the wall (mm)."""
    phi: float
    """Angle of its anchor around the centreline (rad)."""
    radius_mm: float
    """Sessile: footprint radius; pedunculated: head radius (mm)."""
    height_mm: float
    """Sessile: inward height of the dome; pedunculated: stalk length (mm)."""
    tip: np.ndarray
    """(3,) its most protruding point, world frame (mm)."""


@dataclass(frozen=True, eq=False)
class ColonMesh:
    """A colon lumen mesh with its centreline, frames and the exact wall radius function.

    Faces are wound so that their normals point into the lumen. Face indices are global ids; the
    first ``2 (S - 1) n_around`` faces are the wall, followed by the pedunculated polyp sub-meshes.
    """

    vertices: np.ndarray
    """(V, 3) float64 vertex positions, world frame (mm)."""
    faces: np.ndarray
    """(F, 3) int64 vertex indices, normals pointing into the lumen."""
    uv: np.ndarray
    """(V, 2) float64 (phi / 2 pi, s / length) in [0, 1]."""
    uv_scale_mm: tuple[float, float]
    """Physical size of the uv unit square (2 pi mean_radius_mm, length) (mm), for isotropic textures."""
    face_part: np.ndarray
    """(F,) int8: 0 wall, 1 sessile polyp, 2 pedunculated polyp."""
    centreline: np.ndarray
    """(S, 3) centreline points (mm), one per ring."""
    arclength: np.ndarray
    """(S,) arclength of each centreline point (mm), evenly spaced from 0 to the length."""
    tangent: np.ndarray
    """(S, 3) unit tangents."""
    normal: np.ndarray
    """(S, 3) unit normals of the rotation-minimising frame (phi = 0 direction)."""
    binormal: np.ndarray
    """(S, 3) unit binormals, tangent x normal (phi = pi / 2 direction)."""
    fold_positions_mm: np.ndarray
    """(n_folds,) nominal arclength of each haustral fold (its crescents are staggered around it)."""
    mean_radius_mm: float
    """Mean lumen radius of the config (mm), before taeniae and folds."""
    vertex_normals: np.ndarray
    """(V, 3) unit area-weighted vertex normals into the lumen (welded across the uv seam)."""
    wall: WallModel
    """The pure radius function the wall vertices were made from."""
    polyps: tuple[Polyp, ...] = ()
    """All polyps, sessile first."""

    def __repr__(self) -> str:
        return (
            f"ColonMesh(vertices={self.vertices.shape[0]}, faces={self.faces.shape[0]}, length_mm={self.length_mm:.6g}, "
            f"mean_radius_mm={self.mean_radius_mm:.6g}, folds={self.fold_positions_mm.size}, polyps={len(self.polyps)})"
        )

    @property
    def length_mm(self) -> float:
        """Length of the centreline (mm)."""
        return float(self.arclength[-1])

    def frame_at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Centreline point, tangent, normal and binormal at arclength(s) ``s`` (mm).

        Args:
            s: scalar or array of any shape.

        Returns:
            Four arrays of shape ``s.shape + (3,)``. Cubic Hermite interpolation of the points and
            normalised linear interpolation of the frame (exact at the samples); beyond the ends the
            centreline continues straight.
        """
        return _interp_frame(np.asarray(s, dtype=np.float64), self.arclength, self.centreline, self.tangent, self.normal)

    def wall_radius(self, s: np.ndarray | float, phi: np.ndarray | float) -> np.ndarray:
        """Radial distance of the wall (mm) at (s, phi), folds and taeniae included, polyps excluded."""
        return self.wall.radius(s, phi)

    def surface_radius(self, s: np.ndarray | float, phi: np.ndarray | float) -> np.ndarray:
        """Radial distance of the wall mesh (mm) at (s, phi): wall_radius minus the sessile polyps."""
        return self.wall.surface_radius(s, phi)

    def wall_point(self, s: np.ndarray | float, phi: np.ndarray | float, polyps: bool = True) -> np.ndarray:
        """World point (..., 3) of the wall at (s, phi), broadcast; with ``polyps`` the sessile bumps count."""
        s, phi = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(phi, dtype=np.float64))
        c, _, n, b = self.frame_at(s)
        r = self.surface_radius(s, phi) if polyps else self.wall_radius(s, phi)
        return c + r[..., None] * (np.cos(phi)[..., None] * n + np.sin(phi)[..., None] * b)

    def tube_coords(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tube coordinates of world points (..., 3): arclength s (mm), angle phi in [0, 2 pi), distance rho (mm).

        ``s`` is the foot of the perpendicular from the point to the centreline; unique for points
        inside the lumen because bends are wider than the lumen and the tube never comes back near
        itself.
        """
        return _tube_coords(points, self.arclength, self.centreline, self.tangent, self.normal)

    def to_trimesh(self) -> trimesh.Trimesh:
        """The mesh as a ``trimesh.Trimesh`` (process=False, so vertex and face ids are preserved), uv attached."""
        import trimesh

        return trimesh.Trimesh(
            vertices=self.vertices,
            faces=self.faces,
            vertex_normals=self.vertex_normals,
            visual=trimesh.visual.TextureVisuals(uv=self.uv),
            process=False,
            validate=False,
        )


# --------------------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------------------


def _draw_radius_noise(rng: np.random.Generator, s_grid: np.ndarray) -> dict:
    """Three sinusoids of random wavelength, centred to zero mean and scaled to max |.| = 1 on the grid."""
    omega = 2 * np.pi / rng.uniform(*_RADIUS_WAVELENGTH_MM, size=3)
    amplitude = rng.uniform(0.5, 1.0, size=3)
    phase = rng.uniform(0.0, 2 * np.pi, size=3)
    raw = np.sin(s_grid[:, None] * omega + phase) @ amplitude
    offset = float(raw.mean())
    scale = float(np.max(np.abs(raw - offset)))
    return dict(noise_omega=omega, noise_amplitude=amplitude, noise_phase=phase, noise_offset=offset, noise_scale=scale)


def _draw_folds(cfg: ColonConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nominal fold positions, crescent positions (F, n_sect) and crescent heights (F, n_sect)."""
    margin = 1.5 * cfg.fold_width_mm + cfg.fold_stagger_mm
    positions = []
    s = margin + rng.uniform(0.0, 1.0) * cfg.fold_spacing_mm
    while True:
        if s > cfg.length_mm - margin:
            break
        positions.append(s)
        s += cfg.fold_spacing_mm * (1 + cfg.fold_spacing_jitter * rng.uniform(-1.0, 1.0))
    nominal = np.asarray(positions, dtype=np.float64)
    n_sect = max(cfg.n_taeniae, 1)
    stagger = cfg.fold_stagger_mm * rng.uniform(-1.0, 1.0, size=(nominal.size, n_sect))
    height = cfg.resolved_fold_height_mm * (1 + cfg.fold_height_jitter * rng.uniform(-1.0, 1.0, size=(nominal.size, n_sect)))
    return nominal, nominal[:, None] + stagger, height


def _taenia_power(cfg: ColonConfig) -> float:
    """Exponent p so that ((1 + cos(n dphi)) / 2)^p has full width at half maximum taenia_width_mm."""
    half_phase = cfg.n_taeniae * cfg.taenia_width_mm / (4 * cfg.mean_radius_mm)  # n * (w / r) / 4
    return math.log(0.5) / (2 * math.log(math.cos(half_phase)))


def _gaps(fold_positions: np.ndarray, length: float, margin: float) -> np.ndarray:
    """(G, 2) intervals of s between consecutive folds (or the whole length without two folds)."""
    if fold_positions.size < 2:
        return np.array([[margin, length - margin]])
    return np.stack([fold_positions[:-1], fold_positions[1:]], axis=-1)


def _place_polyps(
    cfg: ColonConfig,
    rng: np.random.Generator,
    count: int,
    pedunculated: bool,
    wall: WallModel,
    fold_positions: np.ndarray,
    taken: list[tuple[float, float, float, float]],
) -> list[tuple[float, float, float, float]]:
    """Anchors (s, phi, radius, footprint) between folds, away from taeniae, not overlapping ``taken``."""
    name = "n_pedunculated_polyps" if pedunculated else "n_sessile_polyps"
    edge = 2 * cfg.fold_width_mm  # keep this far from a fold's centre
    gaps = _gaps(fold_positions, cfg.length_mm, edge)
    n_sect = max(cfg.n_taeniae, 1)
    out: list[tuple[float, float, float, float]] = []
    for _ in range(count):
        for _attempt in range(_PLACEMENT_ATTEMPTS):
            g0, g1 = gaps[rng.integers(len(gaps))]
            radius = rng.uniform(*cfg.polyp_radius_mm)
            half = 0.5 * (g1 - g0) - edge
            if half < 1.0:
                continue
            radius = min(radius, half)
            centre = 0.5 * (g0 + g1)
            s = centre if pedunculated else centre + rng.uniform(-1.0, 1.0) * (half - radius)
            sector = rng.integers(n_sect)
            phi = wall.taenia_phase + (sector + 0.5 + rng.uniform(-0.25, 0.25)) * (2 * np.pi / n_sect)
            phi = float(np.mod(phi, 2 * np.pi))
            r_wall = float(wall.radius(s, phi))
            footprint = radius * (1.5 if pedunculated else 1.0)
            ok = True
            for s2, phi2, _, fp2 in taken + out:
                gap = math.hypot(s - s2, r_wall * float(_wrap_angle(np.asarray(phi - phi2))))
                if gap < footprint + fp2 + 2.0:
                    ok = False
                    break
            if ok:
                out.append((float(s), phi, float(radius), float(footprint)))
                break
        else:
            raise ValueError(
                f"{name}: expected a count that fits between the folds without overlap, got {count} "
                f"(no free spot after {_PLACEMENT_ATTEMPTS} tries)"
            )
    return out


def _revolve(profile_z: np.ndarray, profile_rho: np.ndarray, n_seg: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface of revolution about +z from a profile that starts and ends on the axis.

    Returns local vertices (V, 3) and faces (F, 3) wound outward (counter-clockwise seen from outside).
    """
    inner_z, inner_rho = profile_z[1:-1], profile_rho[1:-1]
    m = inner_z.size
    alpha = 2 * np.pi * np.arange(n_seg) / n_seg
    ring = np.stack(
        [inner_rho[:, None] * np.cos(alpha), inner_rho[:, None] * np.sin(alpha), np.broadcast_to(inner_z[:, None], (m, n_seg))],
        axis=-1,
    ).reshape(-1, 3)
    bottom, top = m * n_seg, m * n_seg + 1
    vertices = np.concatenate([ring, [[0.0, 0.0, profile_z[0]]], [[0.0, 0.0, profile_z[-1]]]])
    j = np.arange(n_seg)
    jn = (j + 1) % n_seg
    faces = [np.stack([np.full(n_seg, bottom), jn, j], axis=-1)]  # bottom fan, facing -z
    for i in range(m - 1):
        a, b = i * n_seg + j, i * n_seg + jn
        c, d = (i + 1) * n_seg + j, (i + 1) * n_seg + jn
        faces += [np.stack([a, b, d], axis=-1), np.stack([a, d, c], axis=-1)]
    last = (m - 1) * n_seg
    faces.append(np.stack([np.full(n_seg, top), last + j, last + jn], axis=-1))  # top fan, facing +z
    return vertices, np.concatenate(faces).astype(np.int64)


def _pedunculated_mesh(
    rng: np.random.Generator, base: np.ndarray, inward: np.ndarray, around: np.ndarray, head: float, r_wall: float
) -> tuple[np.ndarray, np.ndarray, float, float, np.ndarray]:
    """A stalk plus a spherical head standing on the wall at ``base``, leaning around the lumen.

    The head is shrunk where needed so that the polyp reaches at most ``_PEDUNCULATED_REACH`` of the
    way to the centreline. Returns world vertices, faces (outward), the stalk length and head radius
    actually used, and the tip.
    """
    stalk_rel = rng.uniform(0.5, 1.5)
    head = min(head, _PEDUNCULATED_REACH * r_wall / (2 + stalk_rel))
    stalk = stalk_rel * head
    stalk_radius = head * rng.uniform(0.3, 0.45)
    lean = np.deg2rad(rng.uniform(-20.0, 20.0))
    axis = np.cos(lean) * inward + np.sin(lean) * around
    u1 = _normalise(np.cross(axis, around))
    u2 = np.cross(axis, u1)
    bury = _POLYP_STALK_BURY_MM
    z_centre = stalk + math.sqrt(head**2 - stalk_radius**2)
    theta_joint = math.pi - math.asin(stalk_radius / head)
    theta = np.linspace(theta_joint, 0.0, 15)
    z = np.concatenate([[-bury, -bury], np.linspace(-bury, stalk, 7)[:-1], z_centre + head * np.cos(theta)])
    rho = np.concatenate([[0.0, 0.5 * stalk_radius], np.full(6, stalk_radius), head * np.sin(theta)])
    local, faces = _revolve(z, rho, n_seg=32)
    world = base + local[:, :1] * u1 + local[:, 1:2] * u2 + local[:, 2:3] * axis
    tip = base + (z_centre + head) * axis
    return world, faces, float(stalk), float(head), tip


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray, weld: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals; vertices sharing a ``weld`` id get the same normal."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # |fn| = 2 area
    ids = weld[faces].ravel()
    acc = np.stack([np.bincount(ids, np.repeat(fn[:, k], 3), minlength=vertices.shape[0]) for k in range(3)], axis=-1)
    acc = acc[weld]
    norm = np.linalg.norm(acc, axis=-1, keepdims=True)
    return acc / np.where(norm > 0, norm, 1.0)


def _centreline(cfg: ColonConfig, rng: np.random.Generator, s_grid: np.ndarray, seed: int) -> tuple[np.ndarray, ...]:
    """Centre (R, 3), tangent, normal and binormal (R, 3) at ``s_grid`` (mm) of the first bends drawn from
    ``rng`` (redrawn from the same stream) that keep the tube clear of itself."""
    for _ in range(_CENTRELINE_ATTEMPTS):
        bends = _draw_bends(cfg, rng)
        frame = _sample_centreline(bends, s_grid)
        if not _self_approach(frame[0], s_grid, cfg):
            return frame
    raise ValueError(
        f"n_bends: expected bends that keep the tube clear of itself, got {cfg.n_bends} bends of up to "
        f"{cfg.max_bend_angle_deg} deg over {cfg.length_mm} mm that self-approach in {_CENTRELINE_ATTEMPTS} "
        f"draws (seed {seed})"
    )


def _wall_model(cfg: ColonConfig, rng_radius: np.random.Generator, rng_taenia: np.random.Generator, s_grid: np.ndarray,
                fold_s: np.ndarray, fold_h: np.ndarray) -> WallModel:
    """The wall radius function without sessile polyps: radius noise, taeniae and the folds drawn
    (crescent positions and heights (F, n_sect), mm)."""
    return WallModel(
        radius_mm=cfg.mean_radius_mm,
        variation=float(cfg.radius_variation),
        **_draw_radius_noise(rng_radius, s_grid),
        n_taeniae=int(cfg.n_taeniae),
        taenia_phase=float(rng_taenia.uniform(0.0, 2 * np.pi / max(cfg.n_taeniae, 1))),
        taenia_depth=cfg.resolved_taenia_depth,
        taenia_power=_taenia_power(cfg) if cfg.n_taeniae else 1.0,
        fold_s_mm=fold_s,
        fold_height_mm=fold_h,
        fold_width_mm=float(cfg.fold_width_mm),
        fold_sharpness=float(cfg.fold_sharpness),
    )


def _sessile_bumps(rng: np.random.Generator, wall: WallModel, anchors: list[tuple[float, float, float, float]]) -> np.ndarray:
    """(P, 5) sessile polyps of the radius function, one per anchor: s (mm), phi, radius (mm), height
    (mm, drawn from ``rng``) and the wall radius (mm) at the anchor."""
    return np.array(
        [(s, phi, a, a * rng.uniform(0.4, 0.8), float(wall.radius(s, phi))) for s, phi, a, _ in anchors],
        dtype=np.float64,
    ).reshape(-1, 5)


def _wall_mesh(cfg: ColonConfig, wall: WallModel, s_grid: np.ndarray, centre: np.ndarray, normal: np.ndarray,
               binormal: np.ndarray) -> tuple[np.ndarray, ...]:
    """The wall as rings at ``s_grid`` of ``n_around + 1`` columns (the seam column duplicated for uv).

    Returns vertices (V, 3) in mm, faces (F, 3), face parts (F,) int8 (1: touches a sessile polyp,
    else 0), uv (V, 2) and weld ids (V,) (the seam column shares the ids of the first).
    """
    n, n_rings = cfg.n_around, s_grid.size
    phi = 2 * np.pi * np.arange(n + 1) / n
    radius = wall.surface_radius(s_grid[:, None], phi[None, :n])
    radius = np.concatenate([radius, radius[:, :1]], axis=1)
    direction = np.cos(phi)[None, :, None] * normal[:, None, :] + np.sin(phi)[None, :, None] * binormal[:, None, :]
    direction[:, n] = direction[:, 0]
    vertices = (centre[:, None, :] + radius[..., None] * direction).reshape(-1, 3)
    uv = np.stack(np.broadcast_arrays(phi[None, :] / (2 * np.pi), s_grid[:, None] / cfg.length_mm), axis=-1).reshape(-1, 2)

    i, j = np.meshgrid(np.arange(n_rings - 1), np.arange(n), indexing="ij")
    v00 = (i * (n + 1) + j).ravel()
    v10, v01, v11 = v00 + (n + 1), v00 + 1, v00 + (n + 1) + 1
    faces = np.concatenate(
        [np.stack([v00, v10, v01], axis=-1), np.stack([v10, v11, v01], axis=-1)], axis=0
    ).astype(np.int64)
    bump = wall.sessile_depth(s_grid[:, None], phi[None, :]).ravel() if wall.sessile.size else np.zeros(vertices.shape[0])
    face_part = np.where(np.any(bump[faces] > 0, axis=1), 1, 0).astype(np.int8)
    weld = (np.arange(n_rings)[:, None] * (n + 1) + np.mod(np.arange(n + 1), n)[None, :]).ravel()
    return vertices, faces, face_part, uv, weld


def _sessile_polyps(sessile: np.ndarray, s_grid: np.ndarray, centre: np.ndarray, tangent: np.ndarray,
                    normal: np.ndarray) -> list[Polyp]:
    """The records of the (P, 5) sessile bumps of the radius function, tips on the wall (mm)."""
    polyps = []
    for s, ph, a, h, r_p in sessile:
        c, _, nrm, bin_ = (x[0] for x in _interp_frame(np.array([s]), s_grid, centre, tangent, normal))
        tip = c + (r_p - h) * (np.cos(ph) * nrm + np.sin(ph) * bin_)
        polyps.append(Polyp(kind="sessile", s_mm=float(s), phi=float(ph), radius_mm=float(a), height_mm=float(h), tip=tip))
    return polyps


def _pedunculated_polyp(cfg: ColonConfig, rng: np.random.Generator, anchor: tuple[float, float, float, float],
                        wall: WallModel, s_grid: np.ndarray, centre: np.ndarray, tangent: np.ndarray,
                        normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, Polyp]:
    """A pedunculated polyp standing on the wall at ``anchor`` (s, phi, head radius, footprint).

    Returns its world vertices (V, 3) in mm, faces (F, 3) indexing those vertices, uv (V, 2) (the
    wall's, clipped to [0, 1]) and its record.
    """
    s, ph, head_radius, _ = anchor
    c, _, nrm, bin_ = (x[0] for x in _interp_frame(np.array([s]), s_grid, centre, tangent, normal))
    e_r = np.cos(ph) * nrm + np.sin(ph) * bin_
    e_phi = -np.sin(ph) * nrm + np.cos(ph) * bin_
    r_wall = float(wall.surface_radius(s, ph))
    base = c + r_wall * e_r
    pv, pf, stalk, head, tip = _pedunculated_mesh(rng, base, -e_r, e_phi, head_radius, r_wall)
    ps, pphi, _ = _tube_coords(pv, s_grid, centre, tangent, normal)
    pu = np.clip((ph + _wrap_angle(pphi - ph)) / (2 * np.pi), 0.0, 1.0)
    uv = np.stack([pu, np.clip(ps / cfg.length_mm, 0.0, 1.0)], axis=-1)
    return pv, pf, uv, Polyp(kind="pedunculated", s_mm=float(s), phi=float(ph), radius_mm=head, height_mm=stalk, tip=tip)


def build_colon(cfg: ColonConfig, seed: int, seed_scheme: int = SEED_SCHEME) -> ColonMesh:
    """Build a procedural colon lumen mesh.

    Args:
        cfg: shape parameters (segment defaults are resolved here).
        seed: non-negative int; the same (cfg, seed, seed_scheme) gives bit-identical arrays.
        seed_scheme: 2: the parts' streams of :mod:`colonorm.layout.seeds`; 1: the scheme before it.

    Returns:
        The mesh, its centreline with a rotation-minimising frame, fold positions, polyps and the
        exact wall radius function.

    Raises:
        ValueError: bad seed, or no centreline without self-approach / no room for the polyps.
    """
    if not (is_int(seed) and seed >= 0):
        fail("seed", "an int >= 0", seed)
    cfg = cfg.resolved()
    if seed_scheme == LEGACY_SEED_SCHEME:  # scheme 1: six children of SeedSequence(seed)
        streams = [np.random.default_rng(child) for child in np.random.SeedSequence(int(seed)).spawn(6)]
    else:
        streams = [stream(seed, f"colon.{part}") for part in
                   ("centreline", "radius", "taeniae", "folds", "sessile_polyps", "pedunculated_polyps")]
    rng_centre, rng_radius, rng_taenia, rng_folds, rng_sessile, rng_pedunculated = streams

    n_rings = max(int(round(cfg.length_mm / cfg.ring_spacing_mm)) + 1, 2)
    s_grid = np.linspace(0.0, cfg.length_mm, n_rings)
    centre, tangent, normal, binormal = _centreline(cfg, rng_centre, s_grid, seed)
    fold_positions, fold_s, fold_h = _draw_folds(cfg, rng_folds)
    wall = _wall_model(cfg, rng_radius, rng_taenia, s_grid, fold_s, fold_h)

    # Polyps: sessile bumps go into the radius function, pedunculated ones become sub-meshes.
    sessile_anchors = _place_polyps(cfg, rng_sessile, cfg.n_sessile_polyps, False, wall, fold_positions, [])
    pedunculated_anchors = _place_polyps(
        cfg, rng_pedunculated, cfg.n_pedunculated_polyps, True, wall, fold_positions, sessile_anchors
    )
    wall = replace(wall, sessile=_sessile_bumps(rng_sessile, wall, sessile_anchors))

    blocks = [_wall_mesh(cfg, wall, s_grid, centre, normal, binormal)]  # (vertices, faces, face part, uv, weld)
    polyps = _sessile_polyps(wall.sessile, s_grid, centre, tangent, normal)
    offset = blocks[0][0].shape[0]
    for anchor in pedunculated_anchors:
        pv, pf, puv, polyp = _pedunculated_polyp(cfg, rng_pedunculated, anchor, wall, s_grid, centre, tangent, normal)
        blocks.append((pv, pf + offset, np.full(pf.shape[0], 2, dtype=np.int8), puv, np.arange(pv.shape[0]) + offset))
        offset += pv.shape[0]
        polyps.append(polyp)

    vertices, faces, face_part, uv, weld = (np.concatenate(b) for b in zip(*blocks))
    return ColonMesh(
        vertices=vertices,
        faces=faces,
        uv=uv,
        uv_scale_mm=(2 * math.pi * cfg.mean_radius_mm, float(cfg.length_mm)),
        face_part=face_part,
        centreline=centre,
        arclength=s_grid,
        tangent=tangent,
        normal=normal,
        binormal=binormal,
        fold_positions_mm=fold_positions,
        mean_radius_mm=cfg.mean_radius_mm,
        vertex_normals=_vertex_normals(vertices, faces, weld),
        wall=wall,
        polyps=tuple(polyps),
    )
