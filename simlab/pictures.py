"""Picture strips of rendered frames: RGB | depth | normals | specular, one row per frame."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from simlab.c3vd import DEPTH_RANGE_MM, atomic_write_bytes, png_bytes


def colorize_depth(depth_mm: np.ndarray, max_mm: float | None = None) -> np.ndarray:
    """Depth ``(H, W)`` -> uint8 RGB with a perceptual colour map (near = bright); no hit = black."""
    from matplotlib import colormaps

    valid = depth_mm > 0
    top = max_mm or (float(np.percentile(depth_mm[valid], 98)) if valid.any() else DEPTH_RANGE_MM)
    x = np.clip(depth_mm / max(top, 1e-6), 0, 1)
    rgb = colormaps["magma"](1.0 - x)[..., :3]
    return np.round(255 * rgb * valid[..., None]).astype(np.uint8)


def colorize_normals(normals: np.ndarray) -> np.ndarray:
    """Camera-frame normals -> uint8 RGB with the usual (n + 1) / 2 mapping; zero vectors black."""
    valid = np.linalg.norm(normals, axis=-1) > 0.5
    return np.round(255 * (normals + 1) / 2 * valid[..., None]).clip(0, 255).astype(np.uint8)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    scale = max(img.shape[0] / 400.0, 0.35)
    cv2.putText(out, text, (4, int(16 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def frame_strip(frames: list[dict], titles: list[str] | None = None) -> np.ndarray:
    """One row per frame dict (``rgb`` uint8, ``depth_mm``, ``normals_cam``, ``specular`` bool)."""
    rows = []
    for k, fr in enumerate(frames):
        spec = np.repeat((np.asarray(fr["specular"], dtype=np.uint8) * 255)[..., None], 3, axis=-1)
        tiles = [fr["rgb"], colorize_depth(fr["depth_mm"]), colorize_normals(fr["normals_cam"]), spec]
        names = ["RGB", "depth", "normals", "specular"]
        if titles:
            names[0] = f"RGB {titles[k]}"
        rows.append(np.concatenate([_label(t, n) for t, n in zip(tiles, names)], axis=1))
    return np.concatenate(rows, axis=0)


def write_strip(path: str | Path, frames: list[dict], titles: list[str] | None = None) -> Path:
    path = Path(path)
    atomic_write_bytes(path, png_bytes(frame_strip(frames, titles)))
    return path
