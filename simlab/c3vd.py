"""simlab's side of the C3VD layout: writing a frame's files (atomically), and reading one back for checks.

The format itself (the table of files and encodings, frame naming, the depth / normal / colour codecs,
``pose.txt``, ``meta.json``) is the format layer's, :mod:`colonorm.layout`, which colonorm reads
with: one implementation, re-exported here under the names simlab has always used. Importing it
loads numpy only (never torch); writes go through :mod:`colonorm.files` (temporary name, fsync, rename).

``quantize`` (``render.quantize``) is ``'round'`` (nearest step, simlab's default) or ``'truncate'``
(``floor``, what C3VD's ground-truth renderer does; see :mod:`colonorm.layout.codecs`).
"""

from __future__ import annotations

from pathlib import Path

from colonorm.files import atomic_write_bytes, atomic_write_text  # noqa: F401  (re-exported)
from colonorm.layout import (  # noqa: F401  (re-exported)
    DEPTH_RANGE_MM,
    FRAME_KINDS,
    QUANTIZERS,
    decode_depth,
    decode_normals,
    encode_color,
    encode_depth,
    encode_mask,
    encode_normals,
    format_poses,
    frame_files,
    frame_name,
    parse_poses,
    png_bytes,
    read_depth,
    read_mask,
    read_normals,
    read_png,
    tiff_bytes,
)

FRAME_FILES = FRAME_KINDS
"""The kinds of the five files simlab writes per frame (``frame_name(i, kind)`` names each), colour last."""


def write_frame(folder, index: int, rgb, depth_mm, normals_cam, occlusion, specular, color_encoding="linear",
                quantize="round", objects=None) -> None:
    """Write one frame's five files (six with ``objects``, the uint8 object-id mask) atomically
    (:func:`colonorm.layout.frame_files`), the colour image last. ``folder``: a path, or an
    :class:`colonorm.files.OwnedFolder` (which records them in its manifest first)."""
    files = frame_files(index, rgb, depth_mm, normals_cam, occlusion, specular, color_encoding, quantize, objects)
    if hasattr(folder, "write_many"):
        folder.write_many(files)
        return
    for name, data in files.items():
        atomic_write_bytes(Path(folder) / name, data)


def frame_complete(folder: Path, index: int) -> bool:
    return all((Path(folder) / frame_name(index, k)).is_file() for k in FRAME_FILES)


def read_frame(folder: Path, index: int) -> dict:
    """Decode one frame written by :func:`write_frame` with the layer's readers (for checks and pictures):
    ``rgb`` (H, W, 3) uint8 as stored, ``depth_mm`` (0 where invalid) and ``depth_valid``,
    ``normals_cam`` (unit, 0 where invalid) and ``normals_valid``, ``occlusion``, ``specular``."""
    folder = Path(folder)
    depth, valid = read_depth(folder / frame_name(index, "depth"))
    normals, nvalid = read_normals(folder / frame_name(index, "normals"))
    return {
        "rgb": read_png(folder / frame_name(index, "color")),
        "depth_mm": depth,
        "depth_valid": valid,
        "normals_cam": normals,
        "normals_valid": nvalid,
        "occlusion": read_mask(folder / frame_name(index, "occlusion")),
        "specular": read_mask(folder / frame_name(index, "specular")),
    }
