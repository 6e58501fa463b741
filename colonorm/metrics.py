"""Evaluation metrics: depth (per-image median scaling), poses (ATE, RPE), surfaces (Chamfer, F-score), coverage.

Conventions: lengths in mm, angles in radians, z-depth, poses ``world_T_cam`` (camera to world) ``(N, 4, 4)``.
Every metric returns named values (dataclasses with ``to_dict``); bad input raises :class:`MetricError`
with a message that says what was expected and what came.

Depth (docs/METHOD.md section 4, Monodepth2's protocol): valid pixels are those with ground truth in
``(0, 100)`` mm (and a positive prediction); the prediction is scaled per image by
``median(gt) / median(pred)`` over them, clipped to ``[min_mm, max_mm]``, then

* Abs Rel ``mean(|d - d*| / d*)``, Sq Rel ``mean((d - d*)^2 / d*)`` (mm), RMSE ``sqrt(mean((d - d*)^2))`` (mm),
  log RMSE ``sqrt(mean((log d - log d*)^2))``, and ``delta_k`` = fraction with ``max(d/d*, d*/d) < 1.25^k``.

Surfaces: the paper's Chamfer distance is the mean distance **from the ground-truth surface to the
reconstruction** (:func:`align_and_chamfer`), after an ordinary Procrustes (similarity, Umeyama) alignment
whose correspondences are the camera positions frame by frame, followed by a 1-D optimisation of the
scale for that distance. **(choice)** Colonoscope paths are nearly straight, which leaves the roll
about the path undetermined by the centres alone; by default each camera also contributes the point
one trajectory-spread ahead on its optical axis (:class:`AlignConfig`). Distances between surfaces
are measured between dense point samples (vertices plus area-uniform samples), which overestimates a
point-to-surface distance by about half the sample spacing (reported as ``sample_spacing_mm``).

Coverage (:func:`coverage`): on the full ground-truth mesh, a face is *seen* when simlab counted it in
at least one frame (``face_seen_count.npy``; faces within ``seen_dilate_mm`` of a seen face count too, since
the counts come from one ray per pixel) and *covered* when the aligned reconstruction passes
within ``cover_tol_mm`` of its centroid. A *hole* is a face of the region of interest the camera never
saw; the reconstruction *detects* a hole where it does not cover the face. Hole recall and precision
are area-weighted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from colonorm.layout.codecs import to_jsonable

VALID_RANGE_MM = (0.0, 100.0)
"""Ground-truth depth counts as valid strictly inside this range (C3VD's depth encoding stops at 100 mm)."""


class MetricError(ValueError):
    """Input a metric cannot be computed on; the message names the argument and the problem."""


# ----------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------


class _Named:
    """Mixin: ``to_dict`` of the public fields with numpy scalars turned into plain floats / ints
    (:func:`colonorm.layout.to_jsonable`)."""

    def to_dict(self) -> dict:
        return {f.name: to_jsonable(getattr(self, f.name)) for f in fields(self) if not f.name.startswith("_")}


def _array(name: str, x, ndim: int | None = None, shape_text: str = "") -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise MetricError(f"{name}: expected a numeric array, got {type(x).__name__} ({e})") from None
    if ndim is not None and a.ndim != ndim:
        raise MetricError(f"{name}: expected shape {shape_text or f'{ndim} dimensions'}, got {a.shape}")
    return a


def _check_finite(name: str, a: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        raise MetricError(f"{name}: expected finite values, got {int(bad.sum())} NaN/inf of {a.size}")


def check_poses(name: str, world_T_cam, n: int | None = None) -> np.ndarray:
    """``world_T_cam`` as a finite ``(N, 4, 4)`` float64 array with rigid rotations (else :class:`MetricError`)."""
    T = _array(name, world_T_cam)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise MetricError(f"{name}: expected shape (N, 4, 4), got {T.shape}")
    if n is not None and len(T) != n:
        raise MetricError(f"{name}: expected {n} poses, got {len(T)}")
    _check_finite(name, T)
    R = T[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2)) if len(T) else np.zeros(0)
    if len(T) and (err.max() > 1e-3 or (np.linalg.det(R) < 0).any()):
        i = int(np.argmax(err))
        raise MetricError(f"{name}: pose {i} is not rigid (|R^T R - I| = {err[i]:.3g}, det {np.linalg.det(R[i]):.3g})")
    return T


# ----------------------------------------------------------------------------------------------
# Depth
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DepthMetricConfig:
    """How predicted depth is compared with ground truth."""

    median_scaling: bool = True
    """Scale each predicted image by median(gt) / median(pred) over the valid pixels (the paper's protocol)."""
    min_mm: float = 1e-3
    """Scaled predictions are clipped below at this depth (Monodepth2's MIN_DEPTH)."""
    max_mm: float = 100.0
    """Scaled predictions are clipped above at this depth (C3VD's depth range)."""
    min_valid_pixels: int = 1
    """Fewer valid pixels than this is an error (a frame without usable ground truth)."""

    def __post_init__(self):
        if not (math.isfinite(self.min_mm) and math.isfinite(self.max_mm) and 0 < self.min_mm < self.max_mm):
            raise MetricError(f"min_mm, max_mm: expected 0 < min_mm < max_mm, got {self.min_mm}, {self.max_mm}")
        if self.min_valid_pixels < 1:
            raise MetricError(f"min_valid_pixels: expected >= 1, got {self.min_valid_pixels}")


DEPTH_METRICS = ("abs_rel", "sq_rel", "rmse_mm", "log_rmse", "delta1", "delta2", "delta3")
"""The depth metric names, in table order."""


@dataclass(frozen=True)
class DepthMetrics(_Named):
    """Depth errors of one image (after median scaling when configured)."""

    abs_rel: float
    """mean |d - d*| / d*"""
    sq_rel: float
    """mean (d - d*)^2 / d*, mm"""
    rmse_mm: float
    """sqrt(mean (d - d*)^2), mm"""
    log_rmse: float
    """sqrt(mean (log d - log d*)^2)"""
    delta1: float
    """fraction of pixels with max(d/d*, d*/d) < 1.25"""
    delta2: float
    """... < 1.25^2"""
    delta3: float
    """... < 1.25^3"""
    scale: float
    """The median-scaling factor applied to the prediction (1 without median scaling)."""
    n_valid: int
    """Pixels compared: ground truth in (0, 100) mm and prediction > 0."""
    n_pred_missing: int
    """Pixels with valid ground truth but no prediction (pred <= 0), left out of the means."""


def depth_metrics(pred_mm, gt_mm, cfg: DepthMetricConfig = DepthMetricConfig(), mask=None) -> DepthMetrics:
    """Depth metrics of one image. ``pred_mm``, ``gt_mm``: ``(H, W)`` z-depth, mm; ``mask``: optional ``(H, W)`` bool.

    Valid pixels: ``0 < gt < 100`` mm, ``pred > 0`` and ``mask``. The prediction may be in any unit
    when ``cfg.median_scaling`` (the default); the result does not change when it is multiplied by a
    constant (up to float rounding).
    """
    pred = _array("pred_mm", pred_mm, 2, "(H, W)")
    gt = _array("gt_mm", gt_mm, 2, "(H, W)")
    if pred.shape != gt.shape:
        raise MetricError(f"pred_mm: expected the ground truth's shape {gt.shape}, got {pred.shape}")
    _check_finite("pred_mm", pred)
    _check_finite("gt_mm", gt)
    valid_gt = (gt > VALID_RANGE_MM[0]) & (gt < VALID_RANGE_MM[1])
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != gt.shape or m.dtype != bool:
            raise MetricError(f"mask: expected a bool array of shape {gt.shape}, got {m.dtype} {m.shape}")
        valid_gt &= m
    valid = valid_gt & (pred > 0)
    n = int(valid.sum())
    if n < cfg.min_valid_pixels:
        raise MetricError(f"gt_mm: expected at least {cfg.min_valid_pixels} valid pixel(s) (ground truth in (0, 100) mm "
                          f"and prediction > 0), got {n} ({int(valid_gt.sum())} with valid ground truth)")
    g, p = gt[valid], pred[valid]
    scale = float(np.median(g) / np.median(p)) if cfg.median_scaling else 1.0
    p = np.clip(p * scale, cfg.min_mm, cfg.max_mm)
    ratio = np.maximum(g / p, p / g)
    diff = p - g
    return DepthMetrics(
        abs_rel=float(np.mean(np.abs(diff) / g)),
        sq_rel=float(np.mean(diff ** 2 / g)),
        rmse_mm=float(np.sqrt(np.mean(diff ** 2))),
        log_rmse=float(np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2))),
        delta1=float(np.mean(ratio < 1.25)),
        delta2=float(np.mean(ratio < 1.25 ** 2)),
        delta3=float(np.mean(ratio < 1.25 ** 3)),
        scale=scale,
        n_valid=n,
        n_pred_missing=int((valid_gt & ~(pred > 0)).sum()),
    )


def scale_to_gt(pred_mm, gt_mm) -> np.ndarray:
    """``pred_mm`` times the per-image median-scaling factor of :func:`depth_metrics` (0 stays 0)."""
    m = depth_metrics(pred_mm, gt_mm)
    return np.asarray(pred_mm, dtype=np.float64) * m.scale


@dataclass(frozen=True)
class Summary(_Named):
    """Mean and (population) standard deviation of one metric over ``n`` items."""

    mean: float
    std: float
    n: int

    def __str__(self) -> str:
        return f"{self.mean:.4g} +- {self.std:.2g} (n={self.n})"


def summarize(values) -> Summary:
    """:class:`Summary` of the finite values (NaN when there are none)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if len(v) == 0:
        return Summary(float("nan"), float("nan"), 0)
    return Summary(float(v.mean()), float(v.std()), int(len(v)))


def aggregate(records: list[dict], by: str | None = None, names=DEPTH_METRICS, key: str = "depth") -> dict:
    """Per-group summaries of per-item metrics.

    ``records``: dicts holding the metrics under ``key`` (a :class:`DepthMetrics` or a dict) and tags
    such as ``sequence``, ``view_type``, ``fold``. ``by``: the tag to group on (None: one group,
    ``"all"``). Returns ``{group: {metric: Summary}}``, groups sorted.
    """
    groups: dict = {}
    for r in records:
        if by is not None and by not in r:
            raise MetricError(f"records: expected every record to have the tag {by!r}, got keys {sorted(r)}")
        g = "all" if by is None else r[by]
        groups.setdefault(g, []).append(r)
    out = {}
    for g in sorted(groups, key=str):
        vals = [r[key] if isinstance(r[key], dict) else r[key].to_dict() for r in groups[g]]
        out[g] = {n: summarize(v[n] for v in vals) for n in names}
    return out


# ----------------------------------------------------------------------------------------------
# Similarity alignment and poses
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Similarity(_Named):
    """``x -> scale * rotation @ x + translation`` (maps the source frame into the target frame)."""

    scale: float
    rotation: np.ndarray
    """(3, 3) proper rotation."""
    translation: np.ndarray
    """(3,) mm in the target frame."""

    @staticmethod
    def identity() -> "Similarity":
        return Similarity(1.0, np.eye(3), np.zeros(3))

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous matrix."""
        M = np.eye(4)
        M[:3, :3] = self.scale * self.rotation
        M[:3, 3] = self.translation
        return M

    def apply(self, points) -> np.ndarray:
        """Transform ``(..., 3)`` points."""
        p = np.asarray(points, dtype=np.float64)
        return self.scale * p @ self.rotation.T + self.translation

    def apply_poses(self, world_T_cam) -> np.ndarray:
        """Poses in the target frame: rotation ``R Rc``, centre ``s R c + t`` (camera-frame lengths scale by ``s``)."""
        T = np.array(world_T_cam, dtype=np.float64, copy=True)
        T[:, :3, :3] = self.rotation @ T[:, :3, :3]
        T[:, :3, 3] = self.apply(T[:, :3, 3])
        return T

    def compose_scale(self, factor: float, centre) -> "Similarity":
        """This transform followed by scaling by ``factor`` about ``centre`` (target frame)."""
        c = np.asarray(centre, dtype=np.float64)
        return Similarity(self.scale * factor, self.rotation, factor * self.translation + (1 - factor) * c)

    def rotation_angle(self, other_rotation=None) -> float:
        """Angle (rad) of ``rotation`` (or of ``rotation @ other^T``)."""
        R = self.rotation if other_rotation is None else self.rotation @ np.asarray(other_rotation).T
        return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


def umeyama(src, dst, with_scale: bool = True) -> Similarity:
    """Least-squares similarity (Umeyama 1991) mapping ``src`` ``(N, 3)`` onto ``dst`` ``(N, 3)``.

    Minimises ``sum |dst_i - (s R src_i + t)|^2`` over proper rotations ``R`` (no reflection), ``t``
    and (``with_scale``) ``s > 0``. Needs ``N >= 3`` points not all on one line.
    """
    a = _array("src", src, 2, "(N, 3)")
    b = _array("dst", dst, 2, "(N, 3)")
    if a.shape[1:] != (3,) or b.shape[1:] != (3,):
        raise MetricError(f"src, dst: expected (N, 3) points, got {a.shape} and {b.shape}")
    if len(a) != len(b):
        raise MetricError(f"src, dst: expected the same number of points (correspondences), got {len(a)} and {len(b)}")
    if len(a) < 3:
        raise MetricError(f"src: expected at least 3 corresponding points, got {len(a)}")
    _check_finite("src", a)
    _check_finite("dst", b)
    mu_a, mu_b = a.mean(0), b.mean(0)
    A, B = a - mu_a, b - mu_b
    var_a = (A ** 2).sum() / len(a)
    if var_a <= 1e-18:
        raise MetricError("src: all points coincide; a similarity cannot be estimated")
    cov = B.T @ A / len(a)
    U, S, Vt = np.linalg.svd(cov)
    sv = np.linalg.svd(A, compute_uv=False)
    if sv[1] <= 1e-9 * sv[0]:
        raise MetricError("src: the points lie on one line; the rotation about it is undetermined "
                          "(add off-line correspondences, e.g. AlignConfig.orientation_points)")
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / var_a) if with_scale else 1.0
    t = mu_b - s * R @ mu_a
    return Similarity(s, R, t)


@dataclass(frozen=True)
class AlignConfig:
    """How a predicted trajectory is aligned to the ground truth (source of the Chamfer alignment)."""

    with_scale: bool = True
    """Estimate a scale (a similarity); False: a rigid transform."""
    orientation_points: bool = True
    # the spread is the RMS distance of each trajectory's centres from their mean, so the points move with a
    # similarity; this fixes the roll about a straight path, which the centres alone leave free
    """Also match the point one trajectory-spread ahead of each camera centre on its optical axis."""


def trajectory_points(world_T_cam, orientation_points: bool = True) -> np.ndarray:
    """The correspondences of :func:`align_trajectories`: centres ``(N, 3)`` (+ optical-axis points ``(N, 3)``)."""
    T = np.asarray(world_T_cam, dtype=np.float64)
    c = T[:, :3, 3]
    if not orientation_points:
        return c
    spread = float(np.sqrt(((c - c.mean(0)) ** 2).sum(1).mean()))
    if spread <= 0:
        raise MetricError("world_T_cam: all camera centres coincide; the trajectory's scale is undefined")
    return np.concatenate([c, c + spread * T[:, :3, 2]])


def align_trajectories(pred_world_T_cam, gt_world_T_cam, cfg: AlignConfig = AlignConfig()) -> Similarity:
    """The similarity taking the predicted world frame onto the ground-truth one (Umeyama on camera points)."""
    gt = check_poses("gt_world_T_cam", gt_world_T_cam)
    pred = check_poses("pred_world_T_cam", pred_world_T_cam)
    if len(pred) != len(gt):
        raise MetricError(f"pred_world_T_cam: expected as many poses as the ground truth ({len(gt)}), got {len(pred)}")
    return umeyama(trajectory_points(pred, cfg.orientation_points), trajectory_points(gt, cfg.orientation_points), cfg.with_scale)


@dataclass(frozen=True)
class PoseMetrics(_Named):
    """Trajectory errors after aligning the prediction to the ground truth."""

    ate_rmse_mm: float
    """Absolute trajectory error: RMS distance between aligned and true camera centres."""
    ate_mean_mm: float
    ate_median_mm: float
    rpe_trans_rmse_mm: float
    """Relative pose error over ``delta`` frames, translation part (prediction scaled by the alignment)."""
    rpe_rot_rmse_rad: float
    """Relative pose error, rotation angle, RMS."""
    scale: float
    """Scale of the alignment (prediction units -> mm)."""
    delta: int
    n: int


def pose_metrics(pred_world_T_cam, gt_world_T_cam, delta: int = 1, with_scale: bool = True) -> PoseMetrics:
    """ATE after a Umeyama similarity on the camera centres, and RPE over ``delta`` frames.

    RPE: ``E_i = (G_i^-1 G_{i+d})^-1 (P_i^-1 P_{i+d})`` with the predicted translations scaled by the
    alignment's scale; translation RMS of ``E_i`` in mm, rotation RMS in radians.
    """
    gt = check_poses("gt_world_T_cam", gt_world_T_cam)
    pred = check_poses("pred_world_T_cam", pred_world_T_cam)
    if len(pred) != len(gt):
        raise MetricError(f"pred_world_T_cam: expected as many poses as the ground truth ({len(gt)}), got {len(pred)}")
    if not (isinstance(delta, (int, np.integer)) and 1 <= delta < len(gt)):
        raise MetricError(f"delta: expected an integer in [1, {len(gt) - 1}], got {delta!r}")
    sim = umeyama(pred[:, :3, 3], gt[:, :3, 3], with_scale)
    err = np.linalg.norm(sim.apply(pred[:, :3, 3]) - gt[:, :3, 3], axis=1)
    P = pred.copy()
    P[:, :3, 3] *= sim.scale
    rel_g = np.linalg.inv(gt[:-delta]) @ gt[delta:]
    rel_p = np.linalg.inv(P[:-delta]) @ P[delta:]
    E = np.linalg.inv(rel_g) @ rel_p
    ang = np.arccos(np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1.0, 1.0))
    return PoseMetrics(
        ate_rmse_mm=float(np.sqrt(np.mean(err ** 2))), ate_mean_mm=float(err.mean()), ate_median_mm=float(np.median(err)),
        rpe_trans_rmse_mm=float(np.sqrt(np.mean((np.linalg.norm(E[:, :3, 3], axis=1)) ** 2))),
        rpe_rot_rmse_rad=float(np.sqrt(np.mean(ang ** 2))), scale=sim.scale, delta=int(delta), n=len(gt))


# ----------------------------------------------------------------------------------------------
# Surfaces: sampling, Chamfer, F-score
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ChamferConfig:
    """How surfaces are compared (point samples; distances in mm)."""

    gt_points: int = 100_000
    """Area-uniform samples of the ground-truth surface (the points the Chamfer distance averages over)."""
    density_per_mm2: float = 16.0
    # sets the sample spacing ~ 1/sqrt(density) and so the bias of the nearest-sample distance
    """Samples per mm^2 of the surface a distance is measured to (plus its vertices)."""
    max_target_points: int = 3_000_000
    """Cap on the samples of a target surface (the density is lowered to fit; reported)."""
    thresholds_mm: tuple[float, ...] = (1.0, 2.0, 5.0)
    """Distance thresholds of the F-score."""
    scale_range: float = 1.5
    """The 1-D scale search looks for a factor in [1/scale_range, scale_range] after the Procrustes scale."""
    scale_tol: float = 1e-4
    """Tolerance of the 1-D scale search (on the log of the factor, i.e. relative)."""
    search_points: int = 20_000
    # keeps the search fast when a poor reconstruction is large; the reported distances use all gt_points
    """Ground-truth samples (a random subset of gt_points) the scale search evaluates."""
    workers: int = 1
    """Threads of the nearest-neighbour queries (-1: all cores; 1 avoids contention on a small shared machine)."""
    seed: int = 0
    """Seed of the surface sampling."""

    def __post_init__(self):
        if self.gt_points < 1 or self.max_target_points < 1:
            raise MetricError(f"gt_points, max_target_points: expected >= 1, got {self.gt_points}, {self.max_target_points}")
        if not (math.isfinite(self.density_per_mm2) and self.density_per_mm2 > 0):
            raise MetricError(f"density_per_mm2: expected > 0, got {self.density_per_mm2}")
        if not all(math.isfinite(t) and t > 0 for t in self.thresholds_mm):
            raise MetricError(f"thresholds_mm: expected positive distances, got {self.thresholds_mm}")
        if self.search_points < 1:
            raise MetricError(f"search_points: expected >= 1, got {self.search_points}")
        if not (math.isfinite(self.scale_range) and self.scale_range >= 1):
            raise MetricError(f"scale_range: expected >= 1, got {self.scale_range}")


def check_mesh(name: str, mesh):
    """``mesh`` must be a trimesh.Trimesh with faces and finite vertices (else :class:`MetricError`)."""
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh):
        raise MetricError(f"{name}: expected a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise MetricError(f"{name}: the mesh is empty ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise MetricError(f"{name}: expected finite vertices, got {int((~np.isfinite(mesh.vertices)).any(1).sum())} NaN/inf")
    if not mesh.area > 0:
        raise MetricError(f"{name}: the mesh has zero area")
    return mesh


def sample_surface(mesh, count: int, seed: int = 0) -> np.ndarray:
    """``count`` area-uniform points ``(count, 3)`` on ``mesh`` (deterministic for a seed)."""
    rng = np.random.default_rng(seed)
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    face = rng.choice(len(tri), size=int(count), p=area / area.sum())
    r1, r2 = rng.random(int(count)), rng.random(int(count))
    s1 = np.sqrt(r1)
    w0, w1, w2 = 1 - s1, s1 * (1 - r2), s1 * r2
    t = tri[face]
    return w0[:, None] * t[:, 0] + w1[:, None] * t[:, 1] + w2[:, None] * t[:, 2]


def coherent_order(points: np.ndarray, cells: int = 64) -> np.ndarray:
    """A permutation of ``points`` ``(N, 3)`` that visits them cell by cell of a ``cells``-cubed grid over their
    box: nearest-neighbour queries in this order find the tree nodes they need where the last query left them
    (about three times faster on a large tree than queries in sampling order)."""
    p = np.asarray(points, dtype=np.float64)
    lo = p.min(0)
    extent = max(float(np.ptp(p, axis=0).max()), 1e-12)
    k = np.minimum((p - lo) * (cells / extent), cells - 1).astype(np.int64)
    return np.lexsort((k[:, 2], k[:, 1], k[:, 0]))


def nearest_distances(tree, points: np.ndarray, workers: int = 1, order: np.ndarray | None = None) -> np.ndarray:
    """``tree.query(points)``'s distances, point for point (the same values), queried in :func:`coherent_order`
    (or ``order``, a permutation of ``points``)."""
    points = np.asarray(points, dtype=np.float64)
    order = coherent_order(points) if order is None else order
    d = np.empty(len(points))
    d[order] = tree.query(points[order], workers=workers)[0]
    return d


def target_points(mesh, cfg: ChamferConfig, seed_offset: int = 0) -> tuple[np.ndarray, float]:
    """Dense points of a surface distances are measured to: its vertices plus area samples. Returns (points, spacing_mm)."""
    area = float(mesh.area)
    n = int(min(cfg.max_target_points, max(1, round(area * cfg.density_per_mm2))))
    pts = np.concatenate([np.asarray(mesh.vertices, dtype=np.float64), sample_surface(mesh, n, cfg.seed + 1 + seed_offset)])
    return pts, float(1.0 / math.sqrt(len(pts) / area))


@dataclass(frozen=True)
class SurfaceDistance(_Named):
    """Distances between a ground-truth surface and a reconstruction (both in the ground-truth frame, mm)."""

    chamfer_mm: float
    """The paper's Chamfer distance: mean distance from ground-truth samples to the reconstruction."""
    gt_to_recon_mm: float
    """= chamfer_mm (completeness)."""
    recon_to_gt_mm: float
    """Mean distance from reconstruction samples to the ground truth (accuracy)."""
    symmetric_mm: float
    """(gt_to_recon + recon_to_gt) / 2."""
    gt_to_recon_median_mm: float
    recon_to_gt_median_mm: float
    precision: dict
    """threshold (mm) -> fraction of reconstruction samples within it of the ground truth."""
    recall: dict
    """threshold (mm) -> fraction of ground-truth samples within it of the reconstruction."""
    fscore: dict
    """threshold (mm) -> 2 P R / (P + R)."""
    sample_spacing_mm: float
    """Spacing of the target samples (the distances are biased up by about half of it)."""


def _fscores(d_gt, d_rec, thresholds):
    P, R, F = {}, {}, {}
    for t in thresholds:
        p, r = float(np.mean(d_rec <= t)), float(np.mean(d_gt <= t))
        key = f"{t:g}"
        P[key], R[key], F[key] = p, r, (2 * p * r / (p + r) if p + r > 0 else 0.0)
    return P, R, F


def surface_distance(gt_mesh, recon_mesh, cfg: ChamferConfig = ChamferConfig()) -> SurfaceDistance:
    """Chamfer distances and F-scores between two meshes already in the same frame (no alignment)."""
    from scipy.spatial import cKDTree
    check_mesh("gt_mesh", gt_mesh)
    check_mesh("recon_mesh", recon_mesh)
    g = sample_surface(gt_mesh, cfg.gt_points, cfg.seed)
    rec_pts, spacing_r = target_points(recon_mesh, cfg)
    gt_pts, spacing_g = target_points(gt_mesh, cfg, seed_offset=7)
    r = sample_surface(recon_mesh, cfg.gt_points, cfg.seed + 3)
    d_gt = nearest_distances(cKDTree(rec_pts), g, cfg.workers)
    d_rec = nearest_distances(cKDTree(gt_pts), r, cfg.workers)
    return _distance_result(d_gt, d_rec, cfg, max(spacing_r, spacing_g))


def _distance_result(d_gt, d_rec, cfg, spacing) -> SurfaceDistance:
    P, R, F = _fscores(d_gt, d_rec, cfg.thresholds_mm)
    a, b = float(d_gt.mean()), float(d_rec.mean())
    return SurfaceDistance(chamfer_mm=a, gt_to_recon_mm=a, recon_to_gt_mm=b, symmetric_mm=(a + b) / 2,
                           gt_to_recon_median_mm=float(np.median(d_gt)), recon_to_gt_median_mm=float(np.median(d_rec)),
                           precision=P, recall=R, fscore=F, sample_spacing_mm=spacing)


@dataclass(frozen=True)
class AlignedChamfer(_Named):
    """The paper's Chamfer protocol: Procrustes on camera points, then the 1-D scale search."""

    distance: SurfaceDistance
    """Distances after the full alignment."""
    procrustes_chamfer_mm: float
    """Chamfer (gt -> recon) after the Procrustes alignment alone, before the scale search."""
    alignment: Similarity
    """The final transform, reconstruction frame -> ground-truth frame."""
    procrustes: Similarity
    """The Procrustes transform alone."""
    scale_factor: float
    """The factor the 1-D search applied on top of the Procrustes scale (about ``scale_centre``)."""
    scale_centre: np.ndarray
    """(3,) mean of the ground-truth camera centres, the fixed point of the scale search."""

    def to_dict(self) -> dict:
        d = super().to_dict()
        d["distance"] = self.distance.to_dict()
        d["alignment"] = self.alignment.to_dict()
        d["procrustes"] = self.procrustes.to_dict()
        return d


def align_and_chamfer(gt_mesh, recon_mesh, gt_world_T_cam, recon_world_T_cam=None, cfg: ChamferConfig = ChamferConfig(),
                      align: AlignConfig = AlignConfig(), optimise_scale: bool = True) -> AlignedChamfer:
    """Chamfer distance (gt -> recon) after Procrustes on the camera points and a 1-D scale optimisation.

    ``recon_mesh`` lives in the frame of ``recon_world_T_cam`` (the poses it was fused with; None means
    the ground-truth poses, so the Procrustes step is the identity). The scale search minimises the
    Chamfer distance over a factor ``a`` in ``[1/scale_range, scale_range]`` applied about the mean
    ground-truth camera centre (bounded Brent search on ``log a``).
    """
    from scipy.optimize import minimize_scalar
    from scipy.spatial import cKDTree
    check_mesh("gt_mesh", gt_mesh)
    check_mesh("recon_mesh", recon_mesh)
    gt_T = check_poses("gt_world_T_cam", gt_world_T_cam)
    if recon_world_T_cam is None:
        proc = Similarity.identity()
    else:
        rec_T = check_poses("recon_world_T_cam", recon_world_T_cam)
        if len(rec_T) != len(gt_T):
            raise MetricError(f"recon_world_T_cam: expected as many poses as the ground truth ({len(gt_T)}), got {len(rec_T)}")
        proc = align_trajectories(rec_T, gt_T, align)
    centre = gt_T[:, :3, 3].mean(0)
    g = sample_surface(gt_mesh, cfg.gt_points, cfg.seed) - centre
    aligned = recon_mesh.copy()
    aligned.vertices = proc.apply(recon_mesh.vertices)  # sampled in mm of the ground truth
    rec_pts, spacing = target_points(aligned, cfg)
    rec_c = rec_pts - centre
    tree = cKDTree(rec_c)

    rng = np.random.default_rng(cfg.seed + 11)
    search = rng.choice(len(g), cfg.search_points, replace=False) if cfg.search_points < len(g) else None
    g_search = g[search] if search is not None else g
    g_order, search_order = coherent_order(g), coherent_order(g_search)  # also coherent for the scaled points

    def chamfer_at(log_a):
        a = math.exp(log_a)
        return a * float(nearest_distances(tree, g_search / a, cfg.workers, search_order).mean())

    d0 = nearest_distances(tree, g, cfg.workers, g_order)
    c0 = float(d0.mean())
    factor = 1.0
    if optimise_scale and cfg.scale_range > 1:
        lim = math.log(cfg.scale_range)
        res = minimize_scalar(chamfer_at, bounds=(-lim, lim), method="bounded", options={"xatol": cfg.scale_tol})
        # chamfer_at(0.0) from the distances at factor 1 already found (the same points' distances, the same mean)
        if res.fun < float((d0[search] if search is not None else d0).mean()):
            factor = math.exp(res.x)
    final = proc.compose_scale(factor, centre)
    # distances at the final alignment, both directions (at factor 1: those already found)
    d_gt = d0 if factor == 1.0 else factor * nearest_distances(tree, g / factor, cfg.workers, g_order)
    gt_pts, spacing_g = target_points(gt_mesh, cfg, seed_offset=7)
    r = centre + factor * (sample_surface(aligned, cfg.gt_points, cfg.seed + 3) - centre)
    d_rec = nearest_distances(cKDTree(gt_pts), r, cfg.workers)
    dist = _distance_result(d_gt, d_rec, cfg, max(spacing * factor, spacing_g))
    return AlignedChamfer(distance=dist, procrustes_chamfer_mm=c0, alignment=final, procrustes=proc,
                          scale_factor=factor, scale_centre=centre)


# ----------------------------------------------------------------------------------------------
# Coverage and holes
# ----------------------------------------------------------------------------------------------

STATUS_NAMES = ("outside", "seen_covered", "seen_missed", "hole_found", "hole_filled")
"""Per-face coverage status codes 0..4: outside the region of interest; seen and covered by the
reconstruction; seen but not covered (a false hole); never seen and not covered (a hole, detected);
never seen but covered (a hole the reconstruction filled in, i.e. missed)."""
STATUS_COLORS = np.array([[160, 160, 160, 255], [60, 180, 75, 255], [230, 25, 75, 255], [0, 130, 200, 255],
                          [255, 160, 20, 255]], dtype=np.uint8)
"""RGBA colour of each status (grey, green, red, blue, orange)."""


@dataclass(frozen=True)
class CoverageConfig:
    """How the reconstruction's coverage of the ground-truth surface is judged (mm)."""

    cover_tol_mm: float = 2.0
    """A face is covered when the reconstruction passes within this distance of its centroid."""
    roi_mm: float | None = 50.0
    """Region of interest: faces whose centroid lies within this distance of a camera centre (None: all faces)."""
    seen_dilate_mm: float = 1.0
    # the seen counts come from one ray per pixel, which misses faces smaller than a pixel's footprint
    """A face also counts as seen within this distance (mm) of a seen face's centroid (0: the counts as they are)."""
    density_per_mm2: float = 16.0
    """Samples per mm^2 of the reconstruction used for the distance."""

    def __post_init__(self):
        if not (math.isfinite(self.seen_dilate_mm) and self.seen_dilate_mm >= 0):
            raise MetricError(f"seen_dilate_mm: expected >= 0, got {self.seen_dilate_mm}")
        if not (math.isfinite(self.cover_tol_mm) and self.cover_tol_mm > 0):
            raise MetricError(f"cover_tol_mm: expected > 0, got {self.cover_tol_mm}")
        if self.roi_mm is not None and not (math.isfinite(self.roi_mm) and self.roi_mm > 0):
            raise MetricError(f"roi_mm: expected None or > 0, got {self.roi_mm}")


@dataclass(frozen=True)
class Coverage(_Named):
    """Coverage of the ground-truth surface by a reconstruction, against what the camera saw (areas in mm^2)."""

    hole_recall: float
    """Area of holes (never-seen faces in the ROI) the reconstruction leaves uncovered / area of holes (NaN if none)."""
    hole_precision: float
    """Area of uncovered faces that are holes / area of uncovered faces in the ROI (NaN if nothing is uncovered)."""
    seen_covered_fraction: float
    """Area of seen faces that are covered / area of seen faces in the ROI (completeness on what was seen)."""
    roi_area_mm2: float
    seen_area_mm2: float
    hole_area_mm2: float
    uncovered_area_mm2: float
    status_area_mm2: dict
    """status name -> area."""
    status: np.ndarray = field(repr=False)
    """(F,) uint8 per-face status code (see STATUS_NAMES)."""

    def to_dict(self) -> dict:
        d = super().to_dict()
        d.pop("status")
        return d


def coverage(gt_mesh, face_seen_count, recon_mesh, world_T_cam=None, cfg: CoverageConfig = CoverageConfig(), seed: int = 0) -> Coverage:
    """Which faces of ``gt_mesh`` (the full surface, e.g. simlab's ``colon.ply``) ``recon_mesh`` covers.

    ``face_seen_count``: ``(F,)`` frames in which each face was seen; ``recon_mesh`` already aligned to
    the ground-truth frame (an empty reconstruction is allowed: it covers nothing); ``world_T_cam``:
    the ground-truth poses that define the region of interest (needed unless ``cfg.roi_mm`` is None).
    """
    from scipy.spatial import cKDTree
    import trimesh

    check_mesh("gt_mesh", gt_mesh)
    seen = np.asarray(face_seen_count)
    if seen.ndim != 1 or len(seen) != len(gt_mesh.faces):
        raise MetricError(f"face_seen_count: expected one count per face of gt_mesh ({len(gt_mesh.faces)}), got shape {seen.shape}")
    if not isinstance(recon_mesh, trimesh.Trimesh):
        raise MetricError(f"recon_mesh: expected a trimesh.Trimesh, got {type(recon_mesh).__name__}")
    centroids = np.asarray(gt_mesh.triangles_center, dtype=np.float64)
    area = np.asarray(gt_mesh.area_faces, dtype=np.float64)
    if cfg.roi_mm is None:
        roi = np.ones(len(area), dtype=bool)
    else:
        if world_T_cam is None:
            raise MetricError("world_T_cam: needed to define the region of interest (or set CoverageConfig.roi_mm = None)")
        T = check_poses("world_T_cam", world_T_cam)
        roi = cKDTree(T[:, :3, 3]).query(centroids, distance_upper_bound=cfg.roi_mm)[0] <= cfg.roi_mm
    if len(recon_mesh.faces) and recon_mesh.area > 0:
        check_mesh("recon_mesh", recon_mesh)
        n = max(1, int(round(recon_mesh.area * cfg.density_per_mm2)))
        pts = np.concatenate([np.asarray(recon_mesh.vertices, dtype=np.float64), sample_surface(recon_mesh, n, seed)])
        covered = cKDTree(pts).query(centroids, distance_upper_bound=cfg.cover_tol_mm)[0] <= cfg.cover_tol_mm
    else:
        covered = np.zeros(len(area), dtype=bool)
    is_seen = seen > 0
    if cfg.seen_dilate_mm > 0 and is_seen.any() and not is_seen.all():
        near = cKDTree(centroids[is_seen]).query(centroids[~is_seen], distance_upper_bound=cfg.seen_dilate_mm)[0]
        is_seen[np.flatnonzero(~is_seen)[near <= cfg.seen_dilate_mm]] = True
    status = np.zeros(len(area), dtype=np.uint8)
    status[roi & is_seen & covered] = 1
    status[roi & is_seen & ~covered] = 2
    status[roi & ~is_seen & ~covered] = 3
    status[roi & ~is_seen & covered] = 4
    A = {name: float(area[status == k].sum()) for k, name in enumerate(STATUS_NAMES)}
    hole = A["hole_found"] + A["hole_filled"]
    unc = A["hole_found"] + A["seen_missed"]
    seen_a = A["seen_covered"] + A["seen_missed"]
    nan = float("nan")
    return Coverage(hole_recall=A["hole_found"] / hole if hole > 0 else nan,
                    hole_precision=A["hole_found"] / unc if unc > 0 else nan,
                    seen_covered_fraction=A["seen_covered"] / seen_a if seen_a > 0 else nan,
                    roi_area_mm2=float(area[roi].sum()), seen_area_mm2=seen_a, hole_area_mm2=hole,
                    uncovered_area_mm2=unc, status_area_mm2=A, status=status)


# ----------------------------------------------------------------------------------------------
# Paired comparisons
# ----------------------------------------------------------------------------------------------


def paired_bootstrap(diff: np.ndarray, clusters: np.ndarray, n: int, rng: np.random.Generator) -> tuple[tuple, tuple]:
    """95 % percentile intervals of the mean of ``diff`` (seeds x frames, paired within each seed), from
    replicates that resample the seeds and, crossed with them, (a) the frames, independently, or (b) whole
    sequences (``clusters``: each frame's sequence), since consecutive frames of one sequence are correlated.
    Returns ((lo, hi) over frames, (lo, hi) over sequences)."""
    S, F = diff.shape
    ids, inverse = np.unique(clusters, return_inverse=True)
    C = len(ids)
    sums = np.stack([np.bincount(inverse, weights=diff[s], minlength=C) for s in range(S)])  # seeds x sequences
    counts = np.bincount(inverse, minlength=C).astype(float)
    by_frame, by_seq = np.empty(n), np.empty(n)
    for b in range(n):
        si = rng.integers(0, S, S)
        by_frame[b] = diff[np.ix_(si, rng.integers(0, F, F))].mean()
        ci = rng.integers(0, C, C)
        by_seq[b] = sums[np.ix_(si, ci)].sum() / (S * counts[ci].sum())
    return tuple(np.percentile(by_frame, [2.5, 97.5]).tolist()), tuple(np.percentile(by_seq, [2.5, 97.5]).tolist())


__all__ = [
    "DEPTH_METRICS", "STATUS_COLORS", "STATUS_NAMES", "VALID_RANGE_MM", "AlignConfig", "AlignedChamfer", "ChamferConfig",
    "Coverage", "CoverageConfig", "DepthMetricConfig", "DepthMetrics", "MetricError", "PoseMetrics", "Similarity",
    "Summary", "SurfaceDistance", "aggregate", "align_and_chamfer", "align_trajectories", "check_mesh", "check_poses",
    "coherent_order", "coverage", "depth_metrics", "nearest_distances", "paired_bootstrap", "pose_metrics", "sample_surface", "scale_to_gt", "summarize", "surface_distance",
    "target_points", "trajectory_points", "umeyama",
]
