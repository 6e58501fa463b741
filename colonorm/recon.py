"""Fusion of per-frame depth and poses into a surface: a TSDF volume in torch, marching cubes to a mesh.

Conventions: z-depth in mm, pinhole intrinsics ``K`` ``(3, 3)`` in pixels of the depth map (pixel
centres at integers), poses ``world_T_cam`` ``(4, 4)`` (camera to world, mm), OpenCV camera frame.

The volume is an axis-aligned grid in the world frame (voxel centres at ``origin + voxel_mm * index``).
Each frame updates, inside the box around its back-projected points, every voxel whose projective
signed distance ``sdf = D(pixel) - z`` exceeds ``-trunc_mm``: ``tsdf <- (w tsdf + min(1, sdf/trunc)) / (w + 1)``,
``w <- min(w + 1, max_weight)`` (nearest pixel; depth outside ``(0, max_depth_mm)`` is ignored). The
surface is the zero level set of the observed voxels: marching cubes (scikit-image) runs only on
cubes whose eight corners were all observed, so the never-observed space behind walls (tsdf = 1,
weight 0) makes no spurious surface. Face normals point towards the free space the cameras looked
through. Runs on CUDA when present (``FusionConfig.device``).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from colonorm.files import atomic_write_bytes
from colonorm.configs import FusionConfig, ReconError  # noqa: F401  (defined there, torch-free)


# ----------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------


def check_depth_frame(depth_mm, where: str = "depth_mm") -> np.ndarray:
    """A finite ``(H, W)`` float32 depth map (0 = no depth); NaN/inf and negative values are errors."""
    d = np.asarray(depth_mm.detach().cpu() if isinstance(depth_mm, torch.Tensor) else depth_mm)
    if d.ndim != 2:
        raise ReconError(f"{where}: expected an (H, W) depth map in mm, got shape {d.shape}")
    if not np.issubdtype(d.dtype, np.number):
        raise ReconError(f"{where}: expected numbers, got dtype {d.dtype}")
    d = d.astype(np.float32, copy=False)
    bad = ~np.isfinite(d)
    if bad.any():
        raise ReconError(f"{where}: expected finite depth (0 = no depth), got {int(bad.sum())} NaN/inf of {d.size} pixels")
    if (d < 0).any():
        raise ReconError(f"{where}: expected depth >= 0 mm, got min {float(d.min()):.4g}")
    return d


def check_K(K, width: int, height: int, where: str = "K") -> np.ndarray:
    """A pinhole ``(3, 3)`` matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` with positive focal lengths."""
    k = np.asarray(K, dtype=np.float64)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)):
        raise ReconError(f"{where}: expected a finite (3, 3) pinhole matrix, got shape {k.shape}")
    if k[0, 0] <= 0 or k[1, 1] <= 0 or not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
        raise ReconError(f"{where}: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {k.tolist()}")
    if not (-0.5 <= k[0, 2] <= width - 0.5 and -0.5 <= k[1, 2] <= height - 0.5):
        raise ReconError(f"{where}: principal point ({k[0, 2]:.1f}, {k[1, 2]:.1f}) lies outside the {width}x{height} "
                         "depth map: K must be in pixels of the depth map's own resolution")
    return k


def check_pose(T, where: str = "world_T_cam") -> np.ndarray:
    m = np.asarray(T, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ReconError(f"{where}: expected a finite (4, 4) camera-to-world matrix, got shape {m.shape}")
    R = m[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-3 or np.linalg.det(R) < 0 or not np.allclose(m[3], [0, 0, 0, 1]):
        raise ReconError(f"{where}: expected a rigid transform (rotation and translation), got |R^T R - I| = {err:.3g}, "
                         f"det {np.linalg.det(R):.3g}, last row {m[3].tolist()}")
    return m


def _backproject(depth: np.ndarray, K: np.ndarray, T: np.ndarray, max_depth: float, stride: int = 1) -> np.ndarray:
    """World points ``(M, 3)`` of the valid pixels (every ``stride``-th row and column)."""
    d = depth[::stride, ::stride]
    v, u = np.nonzero((d > 0) & (d < max_depth))
    z = d[v, u].astype(np.float64)
    u, v = u * stride, v * stride
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    p = np.stack([x * z, y * z, z], 1)
    return p @ T[:3, :3].T + T[:3, 3]


# ----------------------------------------------------------------------------------------------
# The volume
# ----------------------------------------------------------------------------------------------


class TSDFVolume:
    """A truncated signed distance volume (see the module docstring for the update rule).

    ``origin``: world position (mm) of the centre of voxel ``(0, 0, 0)``; ``shape``: voxels along
    world x, y, z. ``tsdf`` and ``weight`` are ``(X, Y, Z)`` float32 tensors on ``cfg.torch_device()``.
    """

    def __init__(self, origin, shape, cfg: FusionConfig = FusionConfig()):
        self.cfg = cfg
        self.origin = np.asarray(origin, dtype=np.float64).reshape(3)
        self.shape = tuple(int(s) for s in shape)
        n = int(np.prod(self.shape))
        if len(self.shape) != 3 or min(self.shape) < 2:
            raise ReconError(f"shape: expected 3 sizes >= 2 voxels, got {self.shape}")
        if n > cfg.max_voxels:
            raise ReconError(f"volume of {self.shape[0]}x{self.shape[1]}x{self.shape[2]} = {n:,} voxels exceeds "
                             f"max_voxels = {cfg.max_voxels:,} at voxel_mm = {cfg.voxel_mm}: raise voxel_mm or max_voxels")
        self.device = cfg.torch_device()
        self.tsdf = torch.ones(self.shape, dtype=torch.float32, device=self.device)
        self.weight = torch.zeros(self.shape, dtype=torch.float32, device=self.device)
        self.frames = 0
        self.last_box_voxels = 0
        """Voxels the last :meth:`integrate` visited (the box around its points)."""

    @classmethod
    def from_bounds(cls, lo, hi, cfg: FusionConfig = FusionConfig()) -> "TSDFVolume":
        """A volume covering the box ``[lo, hi]`` (mm, world frame) plus ``cfg.margin``."""
        lo = np.asarray(lo, dtype=np.float64) - cfg.margin
        hi = np.asarray(hi, dtype=np.float64) + cfg.margin
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi >= lo)):
            raise ReconError(f"bounds: expected finite lo <= hi, got {lo.tolist()} and {hi.tolist()}")
        shape = np.maximum(2, np.ceil((hi - lo) / cfg.voxel_mm).astype(np.int64) + 1)
        return cls(lo, shape, cfg)

    def integrate(self, depth_mm, K, world_T_cam) -> int:
        """Fuse one ``(H, W)`` depth map (mm, 0 = none) seen with ``K`` from ``world_T_cam``; returns voxels updated."""
        d = check_depth_frame(depth_mm)
        H, W = d.shape
        k = check_K(K, W, H)
        T = check_pose(world_T_cam)
        cfg = self.cfg
        pts = _backproject(d, k, T, cfg.max_depth_mm)
        self.frames += 1
        if len(pts) == 0:
            self.last_box_voxels = 0
            return 0
        v = cfg.voxel_mm
        lo = np.floor((pts.min(0) - cfg.trunc_mm - self.origin) / v).astype(np.int64)
        hi = np.ceil((pts.max(0) + cfg.trunc_mm - self.origin) / v).astype(np.int64) + 1
        lo = np.clip(lo, 0, self.shape)
        hi = np.clip(hi, 0, self.shape)
        if np.any(hi <= lo):
            self.last_box_voxels = 0
            return 0
        self.last_box_voxels = int(np.prod(hi - lo))
        dev = self.device
        ax = [torch.arange(int(lo[a]), int(hi[a]), device=dev, dtype=torch.float32) * v + float(self.origin[a] - T[a, 3])
              for a in range(3)]
        px, py, pz = ax[0].view(-1, 1, 1), ax[1].view(1, -1, 1), ax[2].view(1, 1, -1)
        # world -> camera: p_cam = R^T (p - t), by broadcasting (contiguous results, no meshgrid)
        R = T[:3, :3]
        xc = float(R[0, 0]) * px + float(R[1, 0]) * py + float(R[2, 0]) * pz
        yc = float(R[0, 1]) * px + float(R[1, 1]) * py + float(R[2, 1]) * pz
        zc = float(R[0, 2]) * px + float(R[1, 2]) * py + float(R[2, 2]) * pz
        zs = torch.clamp(zc, min=1e-6)
        u = torch.round(float(k[0, 0]) * xc / zs + float(k[0, 1]) * yc / zs + float(k[0, 2]))
        vv = torch.round(float(k[1, 1]) * yc / zs + float(k[1, 2]))
        inside = (zc > 1e-6) & (u >= 0) & (u <= W - 1) & (vv >= 0) & (vv <= H - 1)
        idx = (vv.clamp(0, H - 1) * W + u.clamp(0, W - 1)).long()
        depth_t = torch.as_tensor(d, device=dev).reshape(-1)
        dz = depth_t[idx]
        sdf = dz - zc
        upd = inside & (dz > 0) & (dz < cfg.max_depth_mm) & (sdf > -cfg.trunc_mm)
        sl = tuple(slice(int(lo[a]), int(hi[a])) for a in range(3))
        w_old = self.weight[sl]
        t_old = self.tsdf[sl]
        new = torch.clamp(sdf / cfg.trunc_mm, max=1.0)
        w_new = w_old + 1.0
        t_upd = (w_old * t_old + new) / w_new
        self.tsdf[sl] = torch.where(upd, t_upd, t_old)
        self.weight[sl] = torch.where(upd, torch.clamp(w_new, max=cfg.max_weight), w_old)
        return int(upd.sum())

    def extract_mesh(self):
        """The zero level set as a ``trimesh.Trimesh`` (world frame, mm); :class:`ReconError` if there is none."""
        import trimesh
        from skimage.measure import marching_cubes

        tsdf = self.tsdf.cpu().numpy()
        obs = (self.weight > 0).cpu().numpy()
        cube = obs[:-1, :-1, :-1].copy()
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    cube &= obs[dx:dx + obs.shape[0] - 1, dy:dy + obs.shape[1] - 1, dz:dz + obs.shape[2] - 1]
        mask = np.zeros_like(obs)
        mask[1:, 1:, 1:] = cube  # scikit-image's mask[x, y, z] enables the cube whose *upper* corner is (x, y, z)
        vals = tsdf[mask]
        if not mask.any() or vals.min() > 0 or vals.max() < 0:
            raise ReconError(f"no surface in the volume: {int(obs.sum()):,} voxels observed in {self.frames} frame(s), "
                             "no zero crossing among them (no valid depth, or the depth lies outside the volume)")
        try:
            verts, faces, normals, _ = marching_cubes(tsdf, level=0.0, spacing=(self.cfg.voxel_mm,) * 3, mask=mask,
                                                      gradient_direction="descent", allow_degenerate=False)
        except (ValueError, RuntimeError) as e:
            raise ReconError(f"marching cubes failed on the {self.shape} volume: {e}") from None
        if len(faces) == 0:
            raise ReconError(f"no surface in the volume: marching cubes found no faces ({self.frames} frame(s))")
        verts = verts.astype(np.float64) + self.origin
        return trimesh.Trimesh(verts, faces.astype(np.int64), vertex_normals=normals, process=False)


@dataclass
class FusionResult:
    """What :func:`fuse` made: the mesh and how."""

    mesh: object
    """trimesh.Trimesh in the poses' world frame (mm)."""
    origin: np.ndarray
    """(3,) world position of voxel (0, 0, 0)."""
    shape: tuple
    """Voxels along x, y, z."""
    frames: int
    """Frames integrated."""
    integrate_s: list
    """Wall time of each frame's integration."""
    box_voxels: list
    """Voxels each frame's integration visited (the box around its back-projected points)."""
    extract_s: float
    """Wall time of marching cubes."""
    device: str
    config: dict

    def summary(self) -> dict:
        return {"vertices": int(len(self.mesh.vertices)), "faces": int(len(self.mesh.faces)), "origin": self.origin.tolist(),
                "shape": list(self.shape), "frames": self.frames, "integrate_s_total": float(sum(self.integrate_s)),
                "box_voxels_median": int(np.median(self.box_voxels)) if self.box_voxels else 0,
                "extract_s": self.extract_s, "device": self.device, "config": self.config}


def fuse(depths, world_T_cam, K, cfg: FusionConfig = FusionConfig(), bounds=None, progress: bool = True,
         desc: str = "fusion") -> FusionResult:
    """Fuse depth maps into a mesh.

    Args:
        depths: N depth maps ``(H, W)`` in mm (0 = none): an ``(N, H, W)`` array or any indexable of
            arrays with ``len`` (e.g. a lazy reader); read twice (bounds, then fusion).
        world_T_cam: ``(N, 4, 4)`` camera-to-world poses, mm.
        K: ``(3, 3)`` pinhole intrinsics for all frames, or ``(N, 3, 3)``.
        cfg: Voxel size, truncation, device.
        bounds: ``(lo, hi)`` world box (mm) to fuse in; None: the box of all back-projected points.
        progress: Show a tqdm progress bar over frames.
    """
    try:
        n = len(depths)
    except TypeError:
        raise ReconError(f"depths: expected an indexable of (H, W) depth maps with len(), got {type(depths).__name__}") from None
    poses = np.asarray(world_T_cam, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ReconError(f"world_T_cam: expected shape (N, 4, 4), got {poses.shape}")
    if len(poses) != n:
        raise ReconError(f"mismatched frame counts: {n} depth maps but {len(poses)} poses")
    if n == 0:
        raise ReconError("depths: expected at least one frame, got none")
    Ks = np.asarray(K, dtype=np.float64)
    if Ks.shape == (3, 3):
        Ks = np.broadcast_to(Ks, (n, 3, 3))
    elif Ks.shape != (n, 3, 3):
        raise ReconError(f"K: expected (3, 3) or ({n}, 3, 3), got {Ks.shape}")
    if bounds is None:
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for i in range(n):
            d = check_depth_frame(depths[i], f"depth frame {i}")
            H, W = d.shape
            pts = _backproject(d, check_K(Ks[i], W, H, f"K of frame {i}"), check_pose(poses[i], f"world_T_cam[{i}]"),
                               cfg.max_depth_mm, cfg.bounds_stride)
            if len(pts):
                lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
        if not np.all(np.isfinite(lo)):
            raise ReconError(f"depths: no valid depth (in (0, {cfg.max_depth_mm:g}) mm) in any of the {n} frames")
    else:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
    vol = TSDFVolume.from_bounds(lo, hi, cfg)
    with _threads(cfg if vol.device.type == "cpu" else None):
        times, boxes = _integrate_all(vol, depths, Ks, poses, progress, desc)
    t0 = time.perf_counter()
    mesh = vol.extract_mesh()
    return FusionResult(mesh=mesh, origin=vol.origin, shape=vol.shape, frames=n, integrate_s=times, box_voxels=boxes,
                        extract_s=time.perf_counter() - t0, device=str(vol.device), config=asdict(cfg))


class _threads:
    """Set torch's intra-op threads to ``cfg.cpu_threads`` inside the block, restore them after."""

    def __init__(self, cfg):
        self.n = None if cfg is None else cfg.cpu_threads

    def __enter__(self):
        self.old = torch.get_num_threads()
        if self.n is not None:
            torch.set_num_threads(self.n)

    def __exit__(self, *exc):
        if self.n is not None:
            torch.set_num_threads(self.old)


def _integrate_all(vol, depths, Ks, poses, progress, desc) -> list:
    from tqdm import tqdm

    n = len(poses)
    times, boxes = [], []
    for i in tqdm(range(n), desc=desc, unit="frame", disable=not progress, dynamic_ncols=True):
        t0 = time.perf_counter()
        try:
            vol.integrate(depths[i], Ks[i], poses[i])
        except ReconError as e:
            raise ReconError(f"frame {i}: {e}") from None
        if vol.device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
        boxes.append(vol.last_box_voxels)
    return times, boxes


def coloured_coverage_mesh(gt_mesh, status, colors=None):
    """``gt_mesh`` with one RGBA colour per face by coverage status (see :data:`colonorm.metrics.STATUS_NAMES`).

    The faces get their own vertices, so :func:`write_ply` stores the same colour as face and as vertex colours.
    """
    import trimesh

    from colonorm.metrics import STATUS_COLORS

    colors = STATUS_COLORS if colors is None else np.asarray(colors, dtype=np.uint8)
    status = np.asarray(status)
    if status.shape != (len(gt_mesh.faces),):
        raise ReconError(f"status: expected one code per face ({len(gt_mesh.faces)}), got shape {status.shape}")
    faces = np.asarray(gt_mesh.faces)
    verts = np.asarray(gt_mesh.vertices)[faces.reshape(-1)]
    m = trimesh.Trimesh(verts, np.arange(len(verts)).reshape(-1, 3), process=False)
    m.visual.face_colors = colors[status]
    return m


def ply_bytes(mesh) -> bytes:
    """Binary PLY of a triangle mesh with RGBA face colours and, for every vertex, the colour of a face using it."""
    v = np.asarray(mesh.vertices, dtype=np.float32)
    f = np.asarray(mesh.faces, dtype=np.int32)
    fc = np.asarray(mesh.visual.face_colors, dtype=np.uint8)[:, :4] if len(f) else np.zeros((0, 4), np.uint8)
    vc = np.full((len(v), 4), 255, dtype=np.uint8)
    vc[f.reshape(-1)] = np.repeat(fc, 3, axis=0)
    vd = np.zeros(len(v), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1"), ("a", "u1")])
    vd["x"], vd["y"], vd["z"] = v.T
    vd["r"], vd["g"], vd["b"], vd["a"] = vc.T
    fd = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,)), ("r", "u1"), ("g", "u1"), ("b", "u1"), ("a", "u1")])
    fd["n"], fd["i"] = 3, f
    fd["r"], fd["g"], fd["b"], fd["a"] = fc.T
    header = ("ply\nformat binary_little_endian 1.0\ncomment colonorm coverage mesh\n"
              f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\nend_header\n")
    return header.encode() + vd.tobytes() + fd.tobytes()


def write_ply(path, mesh, colours: bool = False) -> None:
    """Write ``mesh`` as binary PLY (atomic); ``colours``: with face and vertex colours (:func:`ply_bytes`)."""
    atomic_write_bytes(path, ply_bytes(mesh) if colours else mesh.export(file_type="ply"))


__all__ = ["FusionConfig", "FusionResult", "ReconError", "TSDFVolume", "check_K", "check_depth_frame", "check_pose",
           "atomic_write_bytes", "coloured_coverage_mesh", "fuse", "ply_bytes", "write_ply"]
