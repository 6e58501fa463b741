"""``colonorm view SEQUENCE``: a sequence in 3-D, and how well its frames agree with each other.

One picture (pyvista; interactive where a display exists, ``--screenshot FILE.png`` off-screen):

* the camera path and, every ``every``-th frame, the camera's frustum;
* the depth of every ``every``-th frame back-projected through the sequence's own camera model
  (:meth:`colonorm.layout.cameras.PinholeCamera.rays` / :meth:`OmniCamera.rays`, so real C3VD's
  omnidirectional frames need no undistortion) and placed with its pose, coloured by frame index;
* a surface: the ground-truth mesh (simlab's ``colon.ply``, cut to the faces some frame saw within
  100 mm, or C3VD's ``coverage_mesh.obj``) or, without one, the TSDF fusion of the shown frames'
  depth (:func:`colonorm.recon.fuse`; an omnidirectional camera is first undistorted to a pinhole,
  :class:`colonorm.data.View`);
* optionally a prediction folder (``NNNN_depth.tiff`` as ``colonorm predict`` writes them, in the
  view its ``predict.json`` names) in a second panel: each frame median-scaled to the ground truth and
  placed with the ground-truth poses; a uint16 file's 0 and 65535 (saturated) are no value, as in the
  ground truth (:func:`read_prediction_depth`).

The function that builds this geometry (:func:`build_view`) also measures its **frame-to-frame
consistency**: for every shown frame ``i > 0``, the median distance (mm) from frame ``i``'s
back-projected points to the nearest point of frame ``i - 1``'s (``scipy.spatial.cKDTree``; frame
``i - 1`` sampled densely, at most :data:`REFERENCE_POINTS` points), and the median of that over the
frames. Each frame is sampled with a regular pixel stride chosen from its own count of valid depth
pixels inside the field of view (an omnidirectional frame, or one looking down the lumen past 100 mm,
has far fewer than ``width x height``), never below ``min_points`` points where the frame has that
many; a pair in which either frame has fewer than ``min_points`` (:data:`MIN_POINTS`) points is
skipped, and counted, rather than weighing as much as any other in the median. Right poses, camera
model and depth give about the points' own spacing (a fraction of a mm); a pose file read row-major,
poses that are ``cam_T_world``, a flipped axis or wrong intrinsics put consecutive frames' surfaces
millimetres apart. ``--compare-poses`` prints the number for each reading of the poses in
:data:`POSE_READINGS`.

Conventions: mm; OpenCV camera frame (+x right, +y down, +z forward); z-depth; ``world_T_cam``
poses (camera to world) as :func:`colonorm.data.open_sequence` reads them (column-major pose.txt).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from colonorm.metrics import _Named
from colonorm.commands import MIN_POINTS, view  # noqa: F401  (the command; its work is run_view)

POSE_READINGS = ("as-stored", "row-major", "inverted")
"""How the poses are read: as stored (``world_T_cam``, pose.txt column-major); ``row-major``: each
4x4 transposed, what reading pose.txt row by row gives (its rotation inverted, the translation
lost to the bottom row); ``inverted``: each pose inverted, as if the file held ``cam_T_world``."""
MESH_CHOICES = ("auto", "gt", "fused", "none")
REFERENCE_POINTS = 250_000
"""At most this many points of frame ``i - 1`` (a regular pixel stride) are searched for frame ``i``'s neighbours."""


class ViewError(ValueError):
    """A sequence, prediction or option the viewer cannot use; the message names it and says what was expected."""


@dataclass(frozen=True)
class Consistency(_Named):
    """How well consecutive frames' back-projected depth agrees (the module docstring says how it is measured)."""

    median_mm: float
    """Median over the frame pairs of each pair's median nearest-neighbour distance (NaN without a pair)."""
    per_frame_mm: dict
    """Frame ``i`` -> median distance (mm) from its points to frame ``i - 1``'s."""
    p90_mm: float
    """90th percentile over the pairs of each pair's median (how bad the worst pairs are)."""
    pairs: int
    """Frame pairs measured."""
    points: int
    """Query points in all (frame ``i``'s shown points, over the measured pairs)."""
    skipped: int = 0
    """Frame pairs not measured: frame ``i`` or frame ``i - 1`` has fewer than ``min_points`` points."""
    min_points: int = MIN_POINTS
    """The least number of points in each frame of a measured pair."""

    def _skipped_text(self) -> str:
        if not self.skipped:
            return ""
        return (f"{self.skipped} pair{'s' if self.skipped != 1 else ''} skipped "
                f"(a frame with fewer than {self.min_points} points)")

    def line(self) -> str:
        if not self.pairs:
            return "no pair of consecutive frames with depth" + (f"; {self._skipped_text()}" if self.skipped else "")
        vals = list(self.per_frame_mm.values())
        return (f"median {self.median_mm:.3g} mm over {self.pairs} frame pair{'s' if self.pairs != 1 else ''} "
                f"(frame i to frame i-1, nearest neighbour; per pair {min(vals):.3g}-{max(vals):.3g} mm)"
                + (f"; {self._skipped_text()}" if self.skipped else ""))


@dataclass
class Cloud:
    """Back-projected depth of the shown frames in the world frame (mm)."""

    label: str
    """'ground truth' or 'prediction ...'."""
    frames: list
    """Frame index of each entry of ``points``."""
    points: list
    """Per shown frame, its ``(M, 3)`` world points."""
    consistency: Consistency
    """Frame-to-frame consistency of this depth (see the module docstring)."""
    camera: object
    """The camera the depth was back-projected through."""

    def stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """All points ``(M, 3)`` and the frame index of each ``(M,)``."""
        if not self.points:
            return np.zeros((0, 3)), np.zeros(0)
        return (np.concatenate(self.points),
                np.concatenate([np.full(len(p), f, dtype=np.float64) for f, p in zip(self.frames, self.points)]))


@dataclass
class ViewGeometry:
    """Everything :func:`render_view` draws, and the consistency it reports."""

    name: str
    n_frames: int
    frames: list
    """The shown frames (every ``every``-th)."""
    world_T_cam: np.ndarray
    """``(N, 4, 4)`` the poses as read (``pose_reading``)."""
    pose_reading: str
    frustums: np.ndarray
    """``(len(frames), 5, 3)`` world points: camera centre, then four corners of the field of view."""
    clouds: list
    """The ground truth's :class:`Cloud`, then the prediction's (if any)."""
    mesh: object = None
    """trimesh.Trimesh in the world frame, or None."""
    mesh_source: str = "none"
    readings: dict = field(default_factory=dict)
    """With ``compare_poses``: pose reading -> :class:`Consistency` of the ground truth under it."""
    notes: list = field(default_factory=list)

    @property
    def consistency(self) -> Consistency:
        """The ground truth's frame-to-frame consistency."""
        return self.clouds[0].consistency

    def summary(self) -> str:
        gt = self.clouds[0]
        lines = [f"{self.name}: {self.n_frames} frames, showing {len(self.frames)} with "
                 f"{sum(len(p) for p in gt.points):,} points; camera {gt.camera.model} {gt.camera.width}x{gt.camera.height}; "
                 f"poses {self.pose_reading}; mesh: {self.mesh_source}",
                 f"frame-to-frame consistency, ground truth: {gt.consistency.line()}"]
        for c in self.clouds[1:]:
            lines.append(f"frame-to-frame consistency, {c.label}: {c.consistency.line()}")
        if self.readings:
            lines.append("pose reading     consistency (median mm)")
            lines += [f"  {r:<14} {c.median_mm:.3g}" for r, c in self.readings.items()]
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Geometry
# ----------------------------------------------------------------------------------------------


def read_poses(world_T_cam, reading: str = "as-stored") -> np.ndarray:
    """``(N, 4, 4)`` rigid poses under one of :data:`POSE_READINGS`: the top 3x4 of the reading (for
    'row-major', of each transposed matrix: the rotation inverted, no translation) over ``[0, 0, 0, 1]``."""
    T = np.asarray(world_T_cam, dtype=np.float64)
    if reading == "as-stored":
        out = T.copy()
    elif reading == "row-major":
        out = np.array(T.transpose(0, 2, 1), order="C")  # a copy: the caller's array is never changed
    elif reading == "inverted":
        out = np.linalg.inv(T)
    else:
        raise ViewError(f"poses: expected one of {POSE_READINGS}, got {reading!r}")
    out[:, 3] = (0.0, 0.0, 0.0, 1.0)
    return out


def to_world(points_cam: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Camera-frame points ``(M, 3)`` placed by the top 3x4 of ``T`` (``world_T_cam``)."""
    return points_cam @ T[:3, :3].T + T[:3, 3]


class _Backprojector:
    """z-depth ``(H, W)`` -> camera-frame points through a camera's own rays (pinhole or omnidirectional)."""

    def __init__(self, camera):
        rays, fov = camera.pixel_rays()
        with np.errstate(divide="ignore", invalid="ignore"):
            self.q = rays / rays[..., 2:3]  # z = 1: point = z-depth * q
        self.fov = fov & (rays[..., 2] > 0)
        self.rays = rays
        self.camera = camera

    def points(self, depth_mm: np.ndarray, valid: np.ndarray, target: int, min_points: int = 1) -> np.ndarray:
        """``(M, 3)`` camera-frame points of the valid in-view pixels on every ``s``-th row and column, where ``s``
        (:func:`_stride`) brings the frame's own count of such pixels to about ``target`` points, but no fewer
        than ``min_points`` where the frame has that many."""
        m = valid & self.fov & (depth_mm > 0)
        n = int(m.sum())
        s = _stride(n, target)
        while s > 1 and int(m[::s, ::s].sum()) < min(min_points, n):
            s -= 1
        sl = (slice(None, None, s), slice(None, None, s))
        m = m[sl]
        return depth_mm[sl][m].astype(np.float64)[:, None] * self.q[sl][m]

    def frustum_corners(self) -> np.ndarray:
        """``(4, 3)`` unit rays at the four corners of the field of view (the valid pixels furthest along each diagonal)."""
        H, W = self.fov.shape
        v, u = np.mgrid[0:H, 0:W]
        du, dv = (u - (W - 1) / 2) / W, (v - (H - 1) / 2) / H
        out = []
        for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            score = np.where(self.fov, su * du + sv * dv, -np.inf)
            out.append(self.rays.reshape(-1, 3)[int(np.argmax(score))])
        return np.stack(out)


def _stride(n_pixels: int, points: int) -> int:
    """The pixel stride (rows and columns) that leaves at most about ``points`` of ``n_pixels`` valid pixels."""
    return max(1, math.ceil(math.sqrt(n_pixels / max(points, 1))))


def _median_nn(query: np.ndarray, reference: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    d, _ = cKDTree(reference).query(query, k=1)
    return float(np.median(d))


def frame_consistency(frames, points, references, poses, min_points: int = MIN_POINTS) -> Consistency:
    """:class:`Consistency` of shown frames ``frames`` with camera-frame ``points`` against the camera-frame
    ``references`` of the frame before each (a dict frame -> points), placed by ``poses`` ``(N, 4, 4)``.

    A pair whose frame ``i`` has fewer than ``min_points`` points, or whose frame ``i - 1`` has fewer (or
    none in ``references``), is not measured; :attr:`Consistency.skipped` counts them."""
    per = {}
    n_points = skipped = 0
    for i, p in zip(frames, points):
        if i == 0:
            continue
        ref = references.get(i - 1)
        if ref is None or min(len(p), len(ref)) < max(min_points, 1):
            skipped += 1
            continue
        per[int(i)] = _median_nn(to_world(p, poses[i]), to_world(ref, poses[i - 1]))
        n_points += len(p)
    vals = np.array(list(per.values()))
    return Consistency(median_mm=float(np.median(vals)) if len(vals) else float("nan"), per_frame_mm=per,
                       p90_mm=float(np.percentile(vals, 90)) if len(vals) else float("nan"), pairs=len(per), points=n_points,
                       skipped=skipped, min_points=int(min_points))


class _DepthSource:
    """Depth maps of one kind (the ground truth, or a prediction) with the camera they were made in."""

    def __init__(self, label, camera, read):
        self.label, self.camera, self.read = label, camera, read
        self.bp = _Backprojector(camera)


def _gt_source(seq) -> _DepthSource:
    from colonorm.data.c3vd import read_depth

    W, H = seq.size

    def read(i):
        name = f"{seq.name}/{seq.path(i, 'depth').name}"
        depth, valid = read_depth(seq.path(i, "depth"), name)
        if depth.shape != (H, W):
            raise ViewError(f"{name}: {depth.shape[1]}x{depth.shape[0]} pixels, expected {W}x{H} like the colour frames")
        return depth, valid

    return _DepthSource("ground truth", seq.camera, read)


def prediction_camera(pred_dir: Path, seq, size: tuple[int, int], notes: list):
    """The camera a prediction folder's depth was made in: its ``predict.json`` intrinsics; without one,
    the sequence's camera when the sizes agree, else the default network view of the sequence's camera."""
    from colonorm.layout.codecs import read_json

    from colonorm.layout.cameras import CameraError, camera_from_meta
    from colonorm.data.regrid import View, ViewConfig

    info = pred_dir / "predict.json"
    if info.is_file():
        try:
            intr = read_json(info)["intrinsics"]
            cam = camera_from_meta(intr, f"{info}")
        except (ValueError, KeyError, TypeError, CameraError) as e:
            raise ViewError(f"{info}: no readable 'intrinsics' entry ({e})") from None
        if (cam.width, cam.height) != size:
            raise ViewError(f"{info}: intrinsics are for {cam.width}x{cam.height} images, the depth frames are {size[0]}x{size[1]}")
        return cam
    if size == tuple(seq.size):
        notes.append(f"{pred_dir.name}: no predict.json; the prediction is read in the sequence's own camera")
        return seq.camera
    notes.append(f"{pred_dir.name}: no predict.json; the prediction is read in the default {size[0]}x{size[1]} network view "
                 "(colonorm.data.ViewConfig)")
    return View(seq.camera, ViewConfig(resolution=size)).camera


def read_prediction_depth(path: Path, shape: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`colonorm.layout.read_prediction`: (depth ``(H, W)`` float32, valid ``(H, W)`` bool), the valid
    pixels by the ground truth's rule. ``shape``: the ``(H, W)`` expected (a :class:`ViewError` otherwise)."""
    from colonorm.layout import DataError, read_prediction

    try:
        return read_prediction(path, shape, like=" like the prediction's first frame")
    except DataError as e:
        raise ViewError(str(e)) from None


def _prediction_source(pred_dir: Path, seq, gt: _DepthSource, notes: list) -> _DepthSource:
    from colonorm.data.regrid import Regrid
    from colonorm.layout import prediction_frames
    from colonorm.metrics import MetricError, depth_metrics

    pred_dir = Path(pred_dir)
    files = prediction_frames(pred_dir, len(seq))
    H, W = read_prediction_depth(files[0])[0].shape
    for f in files[1:]:  # every frame decoded and its size checked, shown or not, as the ground truth's are
        read_prediction_depth(f, (H, W))
    cam = prediction_camera(pred_dir, seq, (W, H), notes)
    regrid = None if cam == seq.camera else Regrid(seq.camera, cam, "nearest")

    def read(i):
        pred, valid = read_prediction_depth(files[i], (H, W))
        g, gv = gt.read(i)
        if regrid is not None:
            g, gv = regrid.depth(g, gv)
        g = np.where(gv, g, 0.0)
        try:
            scale = depth_metrics(pred, g, mask=valid).scale  # scaled over the pixels shown
        except MetricError as e:
            note = f"{pred_dir.name}: frame {i} left out ({e})"
            notes.extend([] if note in notes else [note])
            return np.zeros_like(pred), np.zeros(pred.shape, dtype=bool)
        return np.where(valid, pred * np.float32(scale), np.float32(0.0)).astype(np.float32), valid

    return _DepthSource(f"prediction {pred_dir.name} (median-scaled per frame, ground-truth poses)", cam, read)


def _cloud(src: _DepthSource, frames, poses, points_per_frame: int, extra_poses: dict | None = None,
           min_points: int = MIN_POINTS):
    """The source's cloud over the shown frames, its consistency, and (``extra_poses``) the consistency under other poses."""
    cam_points, refs, last = [], {}, {}

    def depth(i):  # frame i - 1 of one shown frame may be the shown frame before it (every = 1): read once
        if i not in last:
            last.clear()
            last[i] = src.read(i)
        return last[i]

    for i in frames:
        if i > 0:
            refs[i - 1] = src.bp.points(*depth(i - 1), REFERENCE_POINTS, min_points)
        cam_points.append(src.bp.points(*depth(i), points_per_frame, min_points))
    world = [to_world(p, poses[i]) for i, p in zip(frames, cam_points)]
    cloud = Cloud(src.label, list(frames), world, frame_consistency(frames, cam_points, refs, poses, min_points), src.camera)
    readings = {r: frame_consistency(frames, cam_points, refs, T, min_points) for r, T in (extra_poses or {}).items()}
    return cloud, readings


def _load_mesh(path: Path):
    """:func:`colonorm.layout.read_mesh`, its :class:`DataError` as a :class:`ViewError`."""
    from colonorm.layout import DataError, read_mesh

    try:
        return read_mesh(path)
    except DataError as e:
        raise ViewError(str(e)) from None


def _gt_mesh(seq, notes: list):
    """simlab's colon.ply (cut to the faces seen within 100 mm when face_seen_count.npy is there), else coverage_mesh.obj."""
    colon, seen, cover = seq.root / "colon.ply", seq.root / "face_seen_count.npy", seq.root / "coverage_mesh.obj"
    if colon.is_file():
        m = _load_mesh(colon)
        if seen.is_file():
            count = np.load(seen)
            if count.shape == (len(m.faces),) and (count > 0).any():
                return m.submesh([np.flatnonzero(count > 0)], append=True), "colon.ply (the faces seen within 100 mm)"
            notes.append(f"{seen.name}: does not match colon.ply's {len(m.faces)} faces; the whole colon is shown")
        return m, "colon.ply"
    if cover.is_file():
        return _load_mesh(cover), "coverage_mesh.obj"
    return None, None


def _fused_mesh(seq, gt: _DepthSource, frames, poses, voxel_mm: float, notes: list):
    """TSDF fusion (colonorm.recon) of the shown frames' ground-truth depth; an omni camera is undistorted to a pinhole first."""
    from colonorm.data.regrid import View, ViewConfig
    from colonorm.recon import FusionConfig, ReconError, fuse

    cam = seq.camera
    regrid = None
    if cam.model != "pinhole":
        view = View(cam, ViewConfig(resolution=None))
        cam, regrid = view.camera, view.regrid

    class Depths:
        def __len__(self):
            return len(frames)

        def __getitem__(self, k):
            d, v = gt.read(frames[k])
            if regrid is not None:
                d, v = regrid.depth(d, v)
            return np.where(v, d, 0.0).astype(np.float32)

    try:
        res = fuse(Depths(), poses[frames], cam.K, FusionConfig(voxel_mm=voxel_mm, trunc_mm=4 * voxel_mm), progress=False)
    except ReconError as e:
        notes.append(f"no fused mesh: {e}")
        return None, "none (fusion failed)"
    what = f"TSDF fusion of the {len(frames)} shown frames, {voxel_mm:g} mm voxels"
    if regrid is not None:
        what += f" (undistorted to a {cam.width}x{cam.height} pinhole of {ViewConfig().fov_deg:g} degrees)"
    return res.mesh, what


def _refuse_broken_depth(seq) -> None:
    """:class:`ViewError` naming the first depth frame ``colonorm inspect`` reports (a frame not shown is checked too)."""
    from colonorm.data.inspection import depth_frame_problems

    problems = depth_frame_problems(seq.root)
    if problems:
        more = f" (and {len(problems) - 1} more: colonorm inspect {seq.root} lists them)" if len(problems) > 1 else ""
        raise ViewError(f"{seq.name}/{problems[0]}{more}")


def build_view(sequence, every: int = 10, points_per_frame: int = 4000, prediction: Path | None = None, mesh: str = "auto",
               pose_reading: str = "as-stored", compare_poses: bool = False, voxel_mm: float = 1.0,
               frustum_mm: float | None = None, min_points: int = MIN_POINTS) -> ViewGeometry:
    """The picture's geometry and its frame-to-frame consistency (see the module docstring).

    Args:
        sequence: A sequence folder (C3VD layout) or an opened :class:`colonorm.data.Sequence`.
        every: Show every ``every``-th frame (0, every, 2 every, ...).
        points_per_frame: About this many points drawn (and measured) per shown frame (a regular pixel stride
            chosen from the frame's count of valid in-view depth pixels).
        prediction: Optional folder of predicted ``NNNN_depth.tiff`` (``colonorm predict``'s output).
        mesh: 'auto' (ground-truth mesh, else fusion), 'gt', 'fused' or 'none'.
        pose_reading: One of :data:`POSE_READINGS` (the default reads pose.txt as the C3VD layout says).
        compare_poses: Also measure the ground truth's consistency under every pose reading.
        voxel_mm: Voxel size of the fusion.
        frustum_mm: Length of the frustums' edges (None: a quarter of the median distance to the shown points).
        min_points: A frame pair is measured only when both frames have at least this many points (else skipped, and counted).
    """
    from colonorm.data import Sequence, open_sequence

    if not (isinstance(every, int) and every >= 1):
        raise ViewError(f"every: expected an integer >= 1, got {every!r}")
    if not (isinstance(points_per_frame, int) and points_per_frame >= 1):
        raise ViewError(f"points_per_frame: expected an integer >= 1, got {points_per_frame!r}")
    if not (isinstance(min_points, int) and min_points >= 1):
        raise ViewError(f"min_points: expected an integer >= 1, got {min_points!r}")
    if mesh not in MESH_CHOICES:
        raise ViewError(f"mesh: expected one of {MESH_CHOICES}, got {mesh!r}")
    if pose_reading not in POSE_READINGS:
        raise ViewError(f"poses: expected one of {POSE_READINGS}, got {pose_reading!r}")
    if frustum_mm is not None and not (math.isfinite(frustum_mm) and frustum_mm > 0):
        raise ViewError(f"frustum_mm: expected a length > 0 mm, got {frustum_mm!r}")
    if not (math.isfinite(voxel_mm) and voxel_mm > 0):
        raise ViewError(f"voxel_mm: expected a size > 0 mm, got {voxel_mm!r}")
    seq = sequence if isinstance(sequence, Sequence) else open_sequence(sequence)
    _refuse_broken_depth(seq)
    n = len(seq)
    if n == 0 or len(seq.world_T_cam) != n:
        raise ViewError(f"{seq.root}: expected one pose per frame, got {len(seq.world_T_cam)} poses for {n} frames")
    notes: list = []
    frames = list(range(0, n, every))
    poses = read_poses(seq.world_T_cam, pose_reading)
    gt = _gt_source(seq)
    others = {r: read_poses(seq.world_T_cam, r) for r in POSE_READINGS} if compare_poses else None
    gt_cloud, readings = _cloud(gt, frames, poses, points_per_frame, others, min_points)
    clouds = [gt_cloud]
    if prediction is not None:
        clouds.append(_cloud(_prediction_source(Path(prediction), seq, gt, notes), frames, poses, points_per_frame,
                             min_points=min_points)[0])

    the_mesh, source = None, "none"
    if mesh in ("auto", "gt"):
        the_mesh, source = _gt_mesh(seq, notes)
        if the_mesh is None and mesh == "gt":
            raise ViewError(f"{seq.root}: no ground-truth mesh (colon.ply or coverage_mesh.obj); use --mesh fused or auto")
        source = source or "none"
        if pose_reading != "as-stored" and the_mesh is not None:
            notes.append("the ground-truth mesh lies in the world frame of the stored poses, not of the "
                         f"{pose_reading} reading")
    if mesh == "fused" or (mesh == "auto" and the_mesh is None):
        the_mesh, source = _fused_mesh(seq, gt, frames, poses, voxel_mm, notes)

    if frustum_mm is None:
        dist = [np.linalg.norm(p - poses[i][:3, 3], axis=1) for i, p in zip(frames, gt_cloud.points) if len(p)]
        frustum_mm = 0.25 * float(np.median(np.concatenate(dist))) if dist else 5.0
    corners = gt.bp.frustum_corners() * frustum_mm
    frustums = np.stack([to_world(np.concatenate([np.zeros((1, 3)), corners]), poses[i]) for i in frames])
    return ViewGeometry(name=str(seq.root), n_frames=n, frames=frames, world_T_cam=poses, pose_reading=pose_reading,
                        frustums=frustums, clouds=clouds, mesh=the_mesh, mesh_source=source, readings=readings, notes=notes)


# ----------------------------------------------------------------------------------------------
# Picture
# ----------------------------------------------------------------------------------------------


def has_display() -> bool:
    """Whether an interactive window can open: macOS and Windows always, elsewhere an X11 or Wayland display."""
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _frustum_lines(frustums: np.ndarray, frames) -> "object":
    import pyvista as pv

    pts = frustums.reshape(-1, 3)
    segs = []
    for k in range(len(frustums)):
        c, a, b, d, e = (5 * k + j for j in range(5))
        segs += [(c, a), (c, b), (c, d), (c, e), (a, b), (b, d), (d, e), (e, a)]
    lines = np.concatenate([np.full((len(segs), 1), 2), np.array(segs)], 1).reshape(-1)
    poly = pv.PolyData(pts, lines=lines)
    poly.point_data["frame"] = np.repeat(np.asarray(frames, dtype=np.float64), 5)
    return poly


def _add_panel(plotter, geo: ViewGeometry, cloud: Cloud, clim, point_size: float, first: bool, cut, view=None) -> None:
    import pyvista as pv

    from colonorm.pictures import _polydata

    if geo.mesh is not None and len(geo.mesh.faces):
        colour = "lightsteelblue" if geo.mesh_source.startswith(("colon", "coverage")) else "tan"
        poly = _polydata(geo.mesh)
        if cut is not None:  # the half of the surface between the viewer and the path is cut away
            poly = poly.clip(normal=cut[1], origin=cut[0])
        if poly.n_cells:
            plotter.add_mesh(poly, color=colour, smooth_shading=True)
    pts, idx = cloud.stacked()
    last = int(clim[1])
    labels = next((k for k in range(6, 2, -1) if last % (k - 1) == 0 and k <= last + 1), min(5, last + 1))  # integer labels
    bar = {"title": "frame", "n_labels": labels, "fmt": "%.0f", "title_font_size": TEXT_SIZE + 4, "label_font_size": TEXT_SIZE + 2}
    if len(pts):
        poly = pv.PolyData(pts)
        poly.point_data["frame"] = idx
        plotter.add_mesh(poly, scalars="frame", cmap="turbo", clim=clim, point_size=point_size, render_points_as_spheres=False,
                         show_scalar_bar=first, scalar_bar_args=bar)
    plotter.add_mesh(_frustum_lines(geo.frustums, geo.frames), scalars="frame", cmap="turbo", clim=clim, line_width=2,
                     show_scalar_bar=False)
    centres = geo.world_T_cam[:, :3, 3]
    if len(centres) > 1:
        plotter.add_mesh(pv.lines_from_points(centres), color="black", line_width=3)
    c = cloud.consistency
    text = f"{cloud.label}\nframe-to-frame consistency: " + (f"median {c.median_mm:.3g} mm ({c.pairs} pairs)" if c.pairs else "n/a")
    if c.skipped:
        text += f", {c.skipped} skipped"
    if first:
        text = f"{Path(geo.name).name}: {len(geo.frames)} of {geo.n_frames} frames, mesh {geo.mesh_source}\n" + text
    plotter.add_text(text, font_size=TEXT_SIZE, position="upper_left")
    ends = scale_bar(np.concatenate([pts, centres]) if len(pts) else centres, view)
    if ends is not None:
        plotter.add_ruler(ends[0], ends[1], number_labels=2, title="mm", label_format="%.0f", font_size_factor=1.0,
                          label_size_factor=1.0, label_color="black", tick_color="black")


TEXT_SIZE = 12
"""Point size of the view's text, read at the default 1200x800 window."""


def scale_bar(points: np.ndarray, view=None) -> tuple[np.ndarray, np.ndarray] | None:
    """The ends of the view's scale bar in world mm, from left to right on screen just below the points: a round
    length (1, 2 or 5 times a power of ten mm) of at most 40 % of their extent across the screen. ``view`` is the
    camera (position, focal point, up) of :func:`_view_camera`; None: the points' longest axis as the screen's
    horizontal and their second as its vertical. None for fewer than two distinct points."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 2:
        return None
    c = pts.mean(0)
    if view is None:
        _, _, Vt = np.linalg.svd(pts - c, full_matrices=False)
        right, up = Vt[0], Vt[1]
    else:
        eye, focus, up = (np.asarray(v, dtype=np.float64) for v in view)
        right = np.cross(focus - eye, up)
        right /= np.linalg.norm(right)
        up = np.cross(right, focus - eye)
        up /= np.linalg.norm(up)
    across, height = (pts - c) @ right, (pts - c) @ up
    side = float(np.ptp(across))
    if not side > 1e-9:
        return None
    power = 10.0 ** np.floor(np.log10(0.4 * side))
    length = max(m * power for m in (1.0, 2.0, 5.0) if m * power <= 0.4 * side)
    start = c + across.min() * right + (height.min() - 0.05 * side) * up
    return start, start + length * right


def _view_camera(geo: ViewGeometry):
    """Camera (position, focal point, up) across the longest axis of the shown points and camera path."""
    from types import SimpleNamespace

    from colonorm.pictures import _side_view

    pts = [p for p in geo.clouds[0].points if len(p)] + [geo.world_T_cam[geo.frames, :3, 3]]
    return _side_view(SimpleNamespace(vertices=np.concatenate(pts)))


def _owning_folder(path: Path) -> Path | None:
    """The folder holding ``path`` or any folder above it that holds a ``manifest.jsonl``, else None.

    Such a folder is written by simlab or colonorm (:class:`colonorm.files.OwnedFolder`); a file anything
    else puts anywhere inside it is foreign there, and the next run that writes the folder refuses it."""
    from colonorm.files import MANIFEST

    folder = Path(os.path.abspath(path)).parent
    for d in (folder, *folder.parents):
        if (d / MANIFEST).is_file():
            return d
    return None


def _check_screenshot(path: Path, overwrite: bool) -> None:
    """:class:`ViewError` when ``path`` cannot take the picture: not .png, exists (without ``overwrite``), a folder,
    in no folder, or inside a folder that simlab or colonorm owns (:func:`_owning_folder`)."""
    if path.suffix.lower() != ".png":
        raise ViewError(f"screenshot: expected a .png file name, got {path}")
    if path.is_dir():
        raise ViewError(f"{path}: is a folder, expected a file name")
    if path.exists() and not overwrite:
        raise ViewError(f"{path}: exists; pass --overwrite to replace it")
    if not path.parent.is_dir():
        raise ViewError(f"screenshot: {path.parent} is not a folder")
    owner = _owning_folder(path)
    if owner is not None:
        from colonorm.files import MANIFEST

        raise ViewError(f"screenshot: {owner} holds a {MANIFEST} (simlab or colonorm writes that folder, and a file "
                        "put there would make it refuse a later run); choose a path outside it")


def _write_png(path: Path, data: bytes, overwrite: bool) -> None:
    """Write ``data`` to ``path`` atomically; without ``overwrite`` the name is taken only if nothing holds it
    at that instant (:func:`colonorm.files.atomic_write_bytes` ``exclusive``), so a file that appeared after
    the first check is never replaced."""
    from colonorm.files import atomic_write_bytes

    _check_screenshot(path, overwrite)  # again, just before writing: the render took a while
    try:
        atomic_write_bytes(path, data, exclusive=not overwrite)
    except FileExistsError:
        raise ViewError(f"{path}: exists; pass --overwrite to replace it") from None


EGL_WINDOW = ("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
"""The environment variable, and its value, that makes VTK open an EGL render window (no X server needed)."""


@contextlib.contextmanager
def _egl_window(active: bool):
    """Within the block, VTK's render windows are EGL ones (when ``active`` and the variable is not set already);
    the environment is restored afterwards. VTK reads the variable each time it creates a render window
    (:class:`pyvista.Plotter`), so it is needed only while the plotter lives; without it VTK tries an X window
    first and warns when there is no X server, before falling back to EGL."""
    key, value = EGL_WINDOW
    if not active or key in os.environ:
        yield
        return
    os.environ[key] = value
    try:
        yield
    finally:
        if os.environ.get(key) == value:
            del os.environ[key]


def render_view(geo: ViewGeometry, screenshot: Path | None = None, size: tuple[int, int] = (1200, 800),
                point_size: float = 3.0, cut_mesh: bool = True, overwrite: bool = False) -> Path | None:
    """Draw ``geo``: off-screen into the PNG ``screenshot`` (written atomically), or in an interactive window.

    The view looks across the longest axis of the shown points; ``cut_mesh`` cuts away the half of the
    mesh on the viewer's side of the path (a colon hides what lies inside it). An existing ``screenshot``
    is replaced only with ``overwrite`` (checked again at the moment of writing), and never one inside a
    folder that simlab or colonorm owns (one holding a ``manifest.jsonl``). Off-screen without a display,
    VTK is sent to an EGL window for the plotter's life only (:func:`_egl_window`)."""
    if screenshot is not None:
        screenshot = Path(screenshot)
        _check_screenshot(screenshot, overwrite)
    with _egl_window(screenshot is not None and not has_display()):
        png = _render(geo, screenshot, size, point_size, cut_mesh)
    if png is None:
        return None
    _write_png(screenshot, png, overwrite)
    return screenshot


def _render(geo: ViewGeometry, screenshot, size, point_size, cut_mesh) -> bytes | None:
    """The picture as PNG bytes (``screenshot`` set), or None after the interactive window closed."""
    import pyvista as pv

    from colonorm.pictures import PictureError, screenshot_png

    panels = len(geo.clouds)
    clim = [0.0, float(max(geo.n_frames - 1, 1))]
    try:
        plotter = pv.Plotter(off_screen=screenshot is not None, shape=(1, panels), window_size=[int(size[0]), int(size[1])])
        try:
            position = _view_camera(geo)
            eye, focus = np.asarray(position[0]), np.asarray(position[1])
            cut = (focus, (eye - focus) / np.linalg.norm(eye - focus)) if cut_mesh else None
            for k, cloud in enumerate(geo.clouds):
                plotter.subplot(0, k)
                plotter.set_background("white")
                _add_panel(plotter, geo, cloud, clim, point_size, k == 0, cut, position)
            if panels > 1:
                plotter.link_views()
            plotter.camera_position = position
            plotter.reset_camera()  # the same direction, fitted to everything drawn
            plotter.camera.zoom(1.15)
            if screenshot is None:
                plotter.show(title=f"colonorm view {geo.name}")
                return None
            img = plotter.screenshot(None, return_img=True)
        finally:
            plotter.close()
        png = screenshot_png(img)
    except Exception as e:  # noqa: BLE001 - pyvista/VTK raise many kinds; one clear error
        name = screenshot.name if screenshot is not None else "the view"
        raise PictureError(f"{name}: could not render with pyvista{' off-screen' if screenshot is not None else ''} "
                           f"({type(e).__name__}: {e})") from e
    return png


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------


def run_view(sequence: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SEQUENCE")], every: int = 10,
             prediction: Path | None = None, mesh: Literal["auto", "gt", "fused", "none"] = "auto",
             screenshot: Path | None = None, overwrite: bool = False, size: tuple[int, int] = (1200, 800),
             points_per_frame: int = 4000, poses: Literal["as-stored", "row-major", "inverted"] = "as-stored",
             compare_poses: bool = False, voxel_mm: float = 1.0, frustum_mm: float | None = None,
             point_size: float = 3.0, min_points: int = MIN_POINTS) -> ViewGeometry:
    """:func:`colonorm.commands.view` (its arguments and help are there)."""
    if screenshot is not None:
        _check_screenshot(screenshot, overwrite)
    elif not has_display():
        raise ViewError("no display to open a window on (neither DISPLAY nor WAYLAND_DISPLAY is set): pass "
                        "--screenshot FILE.png to write the picture off-screen")
    if len(size) != 2 or min(size) < 16:
        raise ViewError(f"size: expected a width and height of at least 16 pixels, got {list(size)}")
    if not sequence.is_dir():
        raise ViewError(f"{sequence}: no such folder" if not sequence.exists() else f"{sequence}: not a folder")
    geo = build_view(sequence, every=every, points_per_frame=points_per_frame, prediction=prediction, mesh=mesh,
                     pose_reading=poses, compare_poses=compare_poses, voxel_mm=voxel_mm, frustum_mm=frustum_mm,
                     min_points=min_points)
    print(geo.summary())
    sys.stdout.flush()
    from colonorm.pictures import PictureError

    try:
        render_view(geo, screenshot, size, point_size, overwrite=overwrite)
    except PictureError as e:
        raise ViewError(str(e)) from None
    if screenshot is not None:
        print(f"wrote {screenshot}")
    return geo


__all__ = ["Cloud", "Consistency", "EGL_WINDOW", "MESH_CHOICES", "MIN_POINTS", "POSE_READINGS", "REFERENCE_POINTS",
           "ViewError", "ViewGeometry", "build_view", "frame_consistency", "has_display", "prediction_camera",
           "read_prediction_depth", "read_poses", "render_view", "to_world", "view"]
