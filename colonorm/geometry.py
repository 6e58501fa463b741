"""Projection geometry (pure torch functions, documented shapes).

Conventions: OpenCV camera frame (+x right, +y down, +z forward); pixel centres at integer
coordinates; depth is z-depth in mm; images ``(B, C, H, W)``; intrinsics ``K`` ``(B, 3, 3)`` in
pixels of the tensor's own resolution; poses ``world_T_cam`` ``(B, 4, 4)`` (camera to world), and
the relative pose ``src_T_tgt`` maps target-camera points into the source camera.
"""

from __future__ import annotations

import kornia
import torch
import torch.nn.functional as F

# ----------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------


def check_tensor(name: str, x, channels: int | None = None, ndim: int = 4, finite: bool = True) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``x`` is a finite ``(B, channels, H, W)`` tensor."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.ndim != ndim:
        shape = "(B, C, H, W)" if ndim == 4 else f"{ndim} dimensions"
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(x.shape)}")
    if channels is not None and x.shape[1] != channels:
        raise ValueError(f"{name}: expected {channels} channels, got shape {tuple(x.shape)}")
    # one reduction first: a finite sum means every value is finite (a NaN or inf makes it NaN or inf); only
    # when it is not (a bad value, or an overflow of the sum) are the values checked one by one
    if finite and x.is_floating_point() and not torch.isfinite(x.sum()) and not torch.isfinite(x).all():
        raise ValueError(f"{name}: expected finite values, got {int((~torch.isfinite(x)).sum())} NaN/inf")


def check_images(name: str, x, channels: int, multiple: int = 32) -> None:
    """Raise ``ValueError`` unless ``x`` is a finite ``(B, channels, H, W)`` tensor with H, W divisible by ``multiple``."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.ndim != 4:
        raise ValueError(f"{name}: expected shape (B, {channels}, H, W), got {tuple(x.shape)}")
    if x.shape[1] != channels:
        raise ValueError(f"{name}: expected {channels} channels, got shape {tuple(x.shape)}")
    H, W = x.shape[-2:]
    if H % multiple or W % multiple:
        raise ValueError(f"{name}: expected height and width divisible by {multiple}, got {H}x{W} (HxW); "
                         f"e.g. {max(multiple, H // multiple * multiple)}x{max(multiple, W // multiple * multiple)}")
    if not torch.isfinite(x).all():
        raise ValueError(f"{name}: expected finite values, got {int((~torch.isfinite(x)).sum())} NaN/inf")


def check_depth(name: str, depth: torch.Tensor) -> None:
    """``depth`` must be a finite, strictly positive ``(B, 1, H, W)`` tensor."""
    check_tensor(name, depth, channels=1)
    if (depth <= 0).any():
        raise ValueError(f"{name}: expected positive depth in mm, got min {float(depth.min()):.4g}")


def check_intrinsics(K: torch.Tensor, image: torch.Tensor, name: str = "K") -> None:
    """``K`` must be ``(B, 3, 3)`` with the batch size of ``image`` and a principal point inside it."""
    check_tensor(name, K, ndim=3)
    if K.shape[1:] != (3, 3) or K.shape[0] != image.shape[0]:
        raise ValueError(f"{name}: expected shape ({image.shape[0]}, 3, 3), got {tuple(K.shape)}")
    H, W = image.shape[-2:]
    cx, cy = K[:, 0, 2], K[:, 1, 2]
    if ((cx < -0.5) | (cx > W - 0.5) | (cy < -0.5) | (cy > H - 0.5)).any():
        raise ValueError(
            f"{name}: principal point ({float(cx[0]):.1f}, {float(cy[0]):.1f}) lies outside the {W}x{H} image: "
            "K must be in pixels of the tensor's own resolution"
        )


def check_pose(name: str, T: torch.Tensor, batch: int) -> None:
    check_tensor(name, T, ndim=3)
    if T.shape != (batch, 4, 4):
        raise ValueError(f"{name}: expected shape ({batch}, 4, 4), got {tuple(T.shape)}")


# ----------------------------------------------------------------------------------------------
# Pixels, rays and points
# ----------------------------------------------------------------------------------------------


def unit(v: torch.Tensor, dim: int = 1, eps: float = 1e-12) -> torch.Tensor:
    """``v / max(|v|, eps)`` along ``dim``: ``F.normalize``'s value, computed as ``v * rsqrt(max(|v|^2, eps^2))``,
    which is ~50x faster on the CPU for ``(B, 3, H, W)`` (torch's vector norm over the channel dimension
    is slow there) and has the same gradient."""
    return v * torch.rsqrt((v * v).sum(dim, keepdim=True).clamp(min=eps * eps))


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel centres ``(3, H*W)``: rows u (0..W-1), v (0..H-1), 1."""
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=dtype), torch.arange(width, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(height * width, device=device, dtype=dtype)])


def rays(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``K^-1 p`` for every pixel: ``(B, 3, H, W)`` with z = 1 (so ``depth * rays`` is the 3-D point)."""
    grid = pixel_grid(height, width, K.device, K.dtype)
    return (torch.linalg.inv(K) @ grid).reshape(K.shape[0], 3, height, width)


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """3-D points ``X = D(p) K^-1 p`` in the camera frame, ``(B, 3, H, W)``, mm."""
    return depth * rays(K, depth.shape[-2], depth.shape[-1])


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply ``(B, 4, 4)`` rigid transforms to ``(B, 3, H, W)`` points."""
    B, _, H, W = points.shape
    p = points.reshape(B, 3, -1)
    return (T[:, :3, :3] @ p + T[:, :3, 3:]).reshape(B, 3, H, W)


def rotate(R: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
    """Rotate ``(B, 3, H, W)`` vectors (e.g. normals) by ``(B, 3, 3)`` rotations."""
    B, _, H, W = vectors.shape
    return (R @ vectors.reshape(B, 3, -1)).reshape(B, 3, H, W)


def project(points: torch.Tensor, K: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates ``(B, H, W, 2)`` (u, v) and z-depth ``(B, 1, H, W)`` of camera-frame points."""
    z = points[:, 2:3]
    z_safe = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
    B, _, H, W = points.shape
    uvw = (K @ points.reshape(B, 3, -1)).reshape(B, 3, H, W)
    pix = (uvw[:, :2] / z_safe).permute(0, 2, 3, 1)
    return pix, z


def reproject(depth_tgt: torch.Tensor, K: torch.Tensor, src_T_tgt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 1: ``p_s, d_s^t ~ K src_T_tgt D_t(p_t) K^-1 p_t``.

    Returns the source pixel of every target pixel ``(B, H, W, 2)`` and the target's depth expressed
    in the source frame ("computed depth") ``(B, 1, H, W)``.
    """
    return project(transform_points(src_T_tgt, backproject(depth_tgt, K)), K)


def invert_rigid(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid ``(B, 4, 4)`` transforms, ``[R^T | -R^T t]`` (kornia's ``inverse_transformation``)."""
    return kornia.geometry.linalg.inverse_transformation(T)


def relative_pose(world_T_tgt: torch.Tensor, world_T_src: torch.Tensor) -> torch.Tensor:
    """``src_T_tgt = (world_T_src)^-1 world_T_tgt`` for rigid ``(B, 4, 4)`` poses."""
    return invert_rigid(world_T_src) @ world_T_tgt


def face_camera(normals: torch.Tensor, ray_dirs: torch.Tensor) -> torch.Tensor:
    """Unit normals ``(B, 3, H, W)`` reflected where they face away from the camera.

    ``n' = n - 2 max(0, n . r) r`` with ``r`` the unit viewing ray (``ray_dirs`` ``(B, 3, H, W)``, any
    length, e.g. :func:`rays`): identity where ``n . r <= 0``, a reflection (``n' . r = -n . r``, unit
    length kept) elsewhere; continuous at ``n . r = 0``.
    """
    r = unit(ray_dirs)
    return normals - 2.0 * (normals * r).sum(1, keepdim=True).clamp(min=0.0) * r


def sample(image: torch.Tensor, pix: torch.Tensor, mode: str = "bilinear") -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``image`` ``(B, C, H_s, W_s)`` at pixel coordinates ``(B, H, W, 2)``.

    Returns the samples ``(B, C, H, W)`` and a validity mask ``(B, 1, H, W)``: inside the image's
    pixels, ``[-0.5, W - 0.5)`` (beyond the outermost pixel centres the border value is used).
    """
    H, W = image.shape[-2:]
    grid = torch.stack([2.0 * pix[..., 0] / (W - 1) - 1.0, 2.0 * pix[..., 1] / (H - 1) - 1.0], dim=-1)
    out = F.grid_sample(image, grid, mode=mode, padding_mode="border", align_corners=True)
    inside = (pix[..., 0] >= -0.5) & (pix[..., 0] < W - 0.5) & (pix[..., 1] >= -0.5) & (pix[..., 1] < H - 0.5)
    return out, inside.unsqueeze(1).to(image.dtype)


def normals_from_depth(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Unit normals ``(B, 3, H, W)`` from the cross product of central-difference neighbour vectors,
    facing the camera (``n . X < 0``); borders use one-sided differences."""
    X = backproject(depth, K)
    Xp = F.pad(X, (1, 1, 1, 1), mode="replicate")
    du = Xp[:, :, 1:-1, 2:] - Xp[:, :, 1:-1, :-2]
    dv = Xp[:, :, 2:, 1:-1] - Xp[:, :, :-2, 1:-1]
    n = unit(torch.cross(du, dv, dim=1))
    facing = (n * X).sum(1, keepdim=True) > 0
    return torch.where(facing, -n, n)


def resize_intrinsics(K: torch.Tensor, scale_x: float, scale_y: float) -> torch.Tensor:
    """Intrinsics after resizing by ``(scale_x, scale_y)`` with pixel centres at integers:
    ``u' = s (u + 0.5) - 0.5``."""
    S = torch.tensor([[scale_x, 0.0, 0.5 * scale_x - 0.5], [0.0, scale_y, 0.5 * scale_y - 0.5], [0.0, 0.0, 1.0]], dtype=K.dtype, device=K.device)
    return S @ K
