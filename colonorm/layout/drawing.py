"""How every picture of the lab draws depth, normals, errors and labels: one colour map, one normals encoding.

Depth is drawn with matplotlib's **magma** map, near = bright (``DEPTH_CMAP``, :func:`depth_unit`): the
convention of Monodepth2's disparity pictures, which readers of depth-estimation papers know; magma is
perceptually uniform and reads in grey scale and to colour-blind eyes; far is dark, so the black of "no
depth" (no surface hit, or invalid ground truth) reads as beyond the far end. Relative depth error is drawn with **viridis**
(``ERROR_CMAP``, 0 to ``ERROR_MAX``), so a depth map and an error map are never mistaken for one another.
Normals are drawn as ``(n + 1) / 2`` in the camera frame (x right, y down, z forward; a surface facing the
camera has n_z < 0), keyed by :func:`normals_key`: a disc whose pixel at (x, y) from its centre shows the
normal ``(x, y, -sqrt(1 - x^2 - y^2))``. simlab's strips and contact sheets, TensorBoard's images and
``colonorm evaluate``'s figures all use these.

The tiles are numpy ``(H, W, 3)`` uint8 arrays. The colour maps' tables come from matplotlib, which the
callers load (:func:`lut` takes the colour map object); text is drawn by cv2, loaded by the functions that draw
it, with a dark box behind it so that it reads on light images.
"""

from __future__ import annotations

import numpy as np

DEPTH_CMAP = "magma"
"""matplotlib colour map of depth, applied to :func:`depth_unit` (near = bright)."""
ERROR_CMAP = "viridis"
"""matplotlib colour map of the relative depth error ``|D - D_gt| / D_gt``, 0 to ``ERROR_MAX``."""
ERROR_MAX = 0.3
"""Top of the relative-error colour scale (errors above it are drawn as it)."""


def lut(cmap) -> np.ndarray:
    """``(256, 3)`` uint8 table of a matplotlib colour map object (``matplotlib.colormaps[DEPTH_CMAP]``)."""
    return np.round(255 * np.asarray(cmap(np.linspace(0.0, 1.0, 256)))[:, :3]).astype(np.uint8)


def depth_top(depth_mm: np.ndarray, valid: np.ndarray | None = None, fallback: float = 100.0) -> float:
    """The far end of a depth picture's scale: the 98th percentile of the valid depth (``fallback`` if none)."""
    d = np.asarray(depth_mm, dtype=np.float64)
    ok = (d > 0) & np.isfinite(d) if valid is None else (np.asarray(valid, bool) & np.isfinite(d))
    return float(np.percentile(d[ok], 98)) if ok.any() else float(fallback)


def depth_unit(depth_mm: np.ndarray, top_mm: float) -> np.ndarray:
    """Depth -> [0, 1] for ``DEPTH_CMAP``: 1 at 0 mm (bright), 0 at ``top_mm`` and beyond."""
    return 1.0 - np.clip(np.nan_to_num(np.asarray(depth_mm, dtype=np.float64)) / max(float(top_mm), 1e-6), 0.0, 1.0)


def coloured(unit: np.ndarray, table: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """``(H, W)`` values in [0, 1] through a :func:`lut` table; black where ``valid`` is False."""
    idx = np.round(np.clip(np.nan_to_num(np.asarray(unit, dtype=np.float64)), 0.0, 1.0) * 255).astype(np.intp)
    rgb = table[idx]
    if valid is not None:
        rgb[~np.asarray(valid, bool)] = 0
    return rgb


def normals_rgb(normals: np.ndarray) -> np.ndarray:
    """Camera-frame normals ``(H, W, 3)`` -> uint8 RGB ``(n + 1) / 2``; vectors shorter than 0.5 (none) black."""
    n = np.nan_to_num(np.asarray(normals, dtype=np.float64))
    valid = np.linalg.norm(n, axis=-1) > 0.5
    return np.round(255 * np.clip((n + 1.0) / 2.0, 0.0, 1.0) * valid[..., None]).astype(np.uint8)


def normals_key(size: int) -> np.ndarray:
    """``(size, size, 3)`` uint8 legend of :func:`normals_rgb`: the normals of a hemisphere facing the
    camera, seen by it (centre: facing the camera; right edge: pointing right, +x; bottom edge: down, +y);
    black outside the disc."""
    c = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    x, y = np.meshgrid(c, c)
    inside = x * x + y * y < 1.0
    n = np.stack([x, y, -np.sqrt(np.clip(1.0 - x * x - y * y, 0.0, 1.0))], -1) * inside[..., None]
    return normals_rgb(n)


def _text_scale(height: int) -> tuple[float, int]:
    scale = float(np.clip(height / 360.0, 0.35, 1.2))
    return scale, max(1, int(round(scale * 1.6)))


def label(img: np.ndarray, text: str, at: tuple[int, int] = (0, 0)) -> np.ndarray:
    """A copy of ``img`` with ``text`` in white on a dark box, its top-left corner at pixel ``at`` (x, y)."""
    import cv2

    out = np.ascontiguousarray(img, dtype=np.uint8).copy()
    scale, thick = _text_scale(max(out.shape[0], 120))
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    x0, y0 = at
    x1, y1 = min(x0 + w + 6, out.shape[1]), min(y0 + h + base + 6, out.shape[0])
    out[y0:y1, x0:x1] = (out[y0:y1, x0:x1] * 0.25).astype(np.uint8)
    cv2.putText(out, text, (x0 + 3, y0 + h + 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick, cv2.LINE_AA)
    return out


def colour_bar(height: int, table: np.ndarray, ticks: list[tuple[float, str]], width: int | None = None) -> np.ndarray:
    """A vertical colour bar ``(height, width, 3)``: ``table`` from bottom (0) to top (1); ``ticks`` are
    (position in [0, 1] along the table, text) drawn beside it on black."""
    import cv2

    scale, thick = _text_scale(max(height, 120))
    scale *= 0.8
    text_w = max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)[0][0] for t in [t for _, t in ticks] + ["000 mm"])
    bar_w = max(8, height // 16)
    width = width or bar_w + text_w + 12
    out = np.zeros((height, width, 3), np.uint8)
    pos = np.linspace(1.0, 0.0, height)[:, None]
    out[:, 2:2 + bar_w] = table[np.round(np.repeat(pos, bar_w, 1) * 255).astype(np.intp)]
    th = cv2.getTextSize("0", cv2.FONT_HERSHEY_SIMPLEX, scale, thick)[0][1]
    for p, text in ticks:
        r = int(round((1.0 - p) * (height - 1)))
        out[r, 2 + bar_w:6 + bar_w] = 255
        y = int(np.clip(r + th // 2, th + 1, height - 2))
        cv2.putText(out, text, (bar_w + 8, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick, cv2.LINE_AA)
    return out


def depth_bar(height: int, table: np.ndarray, top_mm: float) -> np.ndarray:
    """The colour bar of a depth tile drawn with ``depth_unit(., top_mm)``: 0 mm (bright) at the top."""
    digits = 0 if top_mm >= 10 else 1
    return colour_bar(height, table, [(1.0, "0 mm"), (0.5, f"{top_mm / 2:.{digits}f}"), (0.0, f"{top_mm:.{digits}f} mm")])


def error_bar(height: int, table: np.ndarray, top: float = ERROR_MAX) -> np.ndarray:
    """The colour bar of an error tile drawn with ``top`` at the table's end (0 at the bottom)."""
    return colour_bar(height, table, [(0.0, "0"), (0.5, f"{top / 2:g}"), (1.0, f">={top:g}")])


def key_corner(tile: np.ndarray, size: int | None = None) -> np.ndarray:
    """A copy of a normals tile with :func:`normals_key` in its bottom-right corner, on a thin grey frame."""
    out = np.ascontiguousarray(tile, dtype=np.uint8).copy()
    h, w = out.shape[:2]
    size = size or max(16, min(h, w) // 4)
    out[h - size - 4:h, w - size - 4:w] = 96
    out[h - size - 2:h - 2, w - size - 2:w - 2] = normals_key(size)
    return out


def row(tiles: list[np.ndarray], gap: int = 2) -> np.ndarray:
    """Tiles of one height side by side, ``gap`` white pixels between them."""
    sep = np.full((tiles[0].shape[0], gap, 3), 255, np.uint8)
    out = [tiles[0]]
    for t in tiles[1:]:
        out += [sep, t]
    return np.concatenate(out, 1)


__all__ = ["DEPTH_CMAP", "ERROR_CMAP", "ERROR_MAX", "colour_bar", "coloured", "depth_bar", "depth_top", "depth_unit",
           "error_bar", "key_corner", "label", "lut", "normals_key", "normals_rgb", "row"]
