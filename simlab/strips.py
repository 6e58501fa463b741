"""Picture strips of rendered frames: RGB | depth (with its colour bar in mm) | normals (with their key) |
occlusion | specular, one row per frame; colours and labels as :mod:`colonorm.layout.drawing` draws them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colonorm.layout import drawing as pic
from simlab.c3vd import DEPTH_RANGE_MM, atomic_write_bytes, png_bytes


def _depth_table() -> np.ndarray:
    from matplotlib import colormaps

    return pic.lut(colormaps[pic.DEPTH_CMAP])


def colorize_depth(depth_mm: np.ndarray, max_mm: float | None = None) -> np.ndarray:
    """Depth ``(H, W)`` -> uint8 RGB in the lab's depth colour map (near = bright); no hit = black."""
    valid = depth_mm > 0
    top = max_mm or pic.depth_top(depth_mm, valid, DEPTH_RANGE_MM)
    return pic.coloured(pic.depth_unit(depth_mm, top), _depth_table(), valid)


def colorize_normals(normals: np.ndarray) -> np.ndarray:
    """Camera-frame normals -> uint8 RGB with the usual (n + 1) / 2 mapping; zero vectors black."""
    return pic.normals_rgb(normals)


def _mask(m) -> np.ndarray:
    return np.repeat((np.asarray(m, dtype=np.uint8) * 255)[..., None], 3, axis=-1)


def frame_row(fr: dict, title: str | None = None) -> np.ndarray:
    """One frame dict (``rgb`` uint8, ``depth_mm``, ``normals_cam``, ``specular`` bool, optional ``occlusion``)
    as labelled tiles side by side; the depth tile's colour bar beside it."""
    depth = np.asarray(fr["depth_mm"])
    top = pic.depth_top(depth, depth > 0, DEPTH_RANGE_MM)
    tiles = [(fr["rgb"], f"RGB {title}" if title else "RGB"), (colorize_depth(depth, top), "depth")]
    bar = pic.depth_bar(depth.shape[0], _depth_table(), top)
    tiles.append((pic.key_corner(colorize_normals(fr["normals_cam"])), "normals"))
    if fr.get("occlusion") is not None:
        tiles.append((_mask(fr["occlusion"]), "occlusion"))
    tiles.append((_mask(fr["specular"]), "specular"))
    labelled = [pic.label(t, n) for t, n in tiles]
    return pic.row(labelled[:2] + [bar] + labelled[2:], gap=0)


def frame_strip(frames: list[dict], titles: list[str] | None = None) -> np.ndarray:
    """One :func:`frame_row` per frame dict, stacked."""
    rows = [frame_row(fr, titles[k] if titles else None) for k, fr in enumerate(frames)]
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)


def sequence_strip(seq: str | Path, n: int = 4) -> bytes:
    """PNG of ``n`` evenly spaced frames of a rendered sequence folder, one :func:`frame_row` each (titled
    with the frame index and view type)."""
    from colonorm.layout.codecs import read_json
    from simlab.c3vd import read_frame

    meta = read_json(Path(seq) / "meta.json")
    frames = int(meta["n_frames"])
    picks = sorted(set(np.linspace(0, frames - 1, min(n, frames)).round().astype(int).tolist()))
    views = meta.get("view_type", [])
    titles = [f"#{i} {views[i] if i < len(views) else ''}".strip() for i in picks]
    return png_bytes(frame_strip([read_frame(Path(seq), i) for i in picks], titles))


def write_strip(path: str | Path, frames: list[dict], titles: list[str] | None = None) -> Path:
    path = Path(path)
    atomic_write_bytes(path, png_bytes(frame_strip(frames, titles)))
    return path
