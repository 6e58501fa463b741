"""Predicted depth folders (``colonorm predict``, ``evaluate``'s refiner rows, or any other method):
``NNNN_depth.tiff`` for frames ``0..n-1``, beside a ``predict.json``.

A depth file is uint16 in the C3VD encoding (``raw * 100 / 65535`` mm, :func:`raw_depth_mm`: 65535
reads as 100 mm, saturated, not as missing) or float32/float64 depth in any unit (0 or less: no
prediction). Errors are :class:`DataError` naming the file. Pure numpy (OpenCV only to resize).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colonorm.layout.codecs import DataError, decode_depth, parse_frame_name, raw_depth_mm, read_tiff


def decode_prediction(raw: np.ndarray, source: str) -> np.ndarray:
    """A predicted depth TIFF's array -> ``(H, W)`` float32 depth (0 = no prediction); NaN/inf are an error."""
    if raw.ndim != 2:
        raise DataError(f"{source}: expected a single-channel (H, W) depth image, got shape {raw.shape}")
    if raw.dtype == np.uint16:
        return raw_depth_mm(raw)
    if raw.dtype in (np.float32, np.float64):
        d = raw.astype(np.float32)
        bad = ~np.isfinite(d)
        if bad.any():
            raise DataError(f"{source}: expected finite depth, got {int(bad.sum())} NaN/inf pixels")
        return np.where(d > 0, d, 0).astype(np.float32)
    raise DataError(f"{source}: expected uint16 (C3VD encoding) or float32 depth, got {raw.dtype}")


def prediction_frames(pred_dir: Path, n: int) -> list[Path]:
    """The ``NNNN_depth.tiff`` files of a predicted sequence; they must be exactly frames ``0..n-1``."""
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise DataError(f"{pred_dir}: missing prediction folder for this sequence (expected NNNN_depth.tiff "
                        f"for its {n} frames)")
    found = {}
    for p in pred_dir.iterdir():
        parsed = parse_frame_name(p.name)
        if parsed is not None and parsed[1:] in (("depth", "tiff"), ("depth", "tif")):
            found[parsed[0]] = p
    missing = [i for i in range(n) if i not in found]
    extra = sorted(i for i in found if i >= n)
    if missing or extra:
        what = []
        if missing:
            what.append(f"missing {', '.join(f'{i:04d}' for i in missing[:5])}{' ...' if len(missing) > 5 else ''}")
        if extra:
            what.append(f"extra {', '.join(f'{i:04d}' for i in extra[:5])}{' ...' if len(extra) > 5 else ''}")
        raise DataError(f"{pred_dir}: mismatched frame counts: {len(found)} predicted depth frames, the ground truth "
                        f"has {n} ({'; '.join(what)})")
    return [found[i] for i in range(n)]


def read_prediction(path: Path, shape: tuple[int, int] | None = None, resize: bool = False,
                    like: str = "") -> tuple[np.ndarray, np.ndarray]:
    """A predicted depth file -> (depth ``(H, W)`` float32, valid ``(H, W)`` bool).

    Valid pixels follow the ground truth's rule: a uint16 file's 0 (no value) and 65535 (at or beyond
    100 mm, saturated) are invalid, as :func:`decode_depth` has them; a float file's pixels are valid
    where > 0. ``shape``: the ``(H, W)`` expected; another size is an error (``like``: what the message
    says the size should be like), or with ``resize`` is resized to it (nearest)."""
    path = Path(path)
    source = f"{path.parent.name}/{path.name}"
    raw = read_tiff(path, source)
    depth = decode_prediction(raw, source)
    valid = decode_depth(raw, source)[1] if raw.dtype == np.uint16 else depth > 0
    if shape is not None and depth.shape != tuple(shape):
        if not resize:
            raise DataError(f"{source}: {depth.shape[1]}x{depth.shape[0]} pixels, expected {shape[1]}x{shape[0]}{like}")
        import cv2

        size = (shape[1], shape[0])
        depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
        valid = cv2.resize(valid.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    return depth, valid
