"""The C3VD on-disk layout (post 05/2023 revision): encoders, decoders and atomic file writes.

| file                 | encoding                                                                  |
|----------------------|---------------------------------------------------------------------------|
| NNNN_color.png       | 8-bit RGB                                                                 |
| NNNN_depth.tiff      | uint16 ``Q(65535 * clip(z_mm / 100, 0, 1))``; 0 = no hit, 65535 = >= 100 mm   |
| NNNN_normals.tiff    | uint16 x3 ``Q(65535 * (n + 1) / 2)``, camera frame, facing the camera      |
| NNNN_occlusion.png   | uint8, 255 where the pixel's surface hides another surface within 100 mm  |
| NNNN_specular.png    | (simlab) uint8, 255 where the ground-truth specular highlight is          |
| pose.txt             | a line per frame: 16 comma-separated floats, ``world_T_cam`` column-major |

Frame numbers ``NNNN`` start at 0000. Pure numpy; no Mitsuba, no torch.

``Q`` is the quantiser (``render.quantize``): ``'round'`` (nearest step, simlab's default) or
``'truncate'`` (``floor``), which is what C3VD's ground-truth renderer does: in DurrLab/C3VD
``render/Render.cu`` the float ``65535.f*(owl::clamp(depth / MAX_DEPTH,0.f,1.f))`` (``MAX_DEPTH`` 100)
is assigned to the uint16 depth buffer, and each normal channel is cast
``(uint16_t)(65535.f*owl::clamp((normals.x + 1.f)/2.f,0.f,1.f))``; a float-to-unsigned conversion
drops the fraction. Both decode the same way (``raw * 100 / 65535``); truncated values lie half a step
(0.76 um of depth, 1.5e-5 per normal component) below the rounded ones on average.
"""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
import tifffile

DEPTH_RANGE_MM = 100.0
QUANTIZERS = ("round", "truncate")
FRAME_FILES = ("color.png", "depth.tiff", "normals.tiff", "occlusion.png", "specular.png")


def frame_name(index: int, kind: str) -> str:
    """``NNNN_<kind>``, e.g. ``frame_name(3, 'depth.tiff') == '0003_depth.tiff'``."""
    return f"{index:04d}_{kind}"


# -- atomic writes (one implementation for both packages: colonorm.files is torch-free) ---------------

from colonorm.files import atomic_write_bytes, atomic_write_text  # noqa: E402  (re-exported)


def png_bytes(image: np.ndarray) -> bytes:
    """PNG of an (H, W) or (H, W, 3) uint8 image in RGB order."""
    img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def tiff_bytes(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    tifffile.imwrite(buf, image, photometric="rgb" if image.ndim == 3 else "minisblack")
    return buf.getvalue()


# -- encoders -------------------------------------------------------------------------------------


def _check_finite(name: str, x: np.ndarray) -> None:
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name}: expected finite values, got {int(np.sum(~np.isfinite(x)))} NaN/inf")


def _quantize(x: np.ndarray, quantize: str) -> np.ndarray:
    """``65535 x`` (x in [0, 1]) as uint16: nearest step (``'round'``) or ``floor`` (``'truncate'``, C3VD's renderer)."""
    if quantize == "round":
        return np.round(65535.0 * x).astype(np.uint16)
    if quantize == "truncate":
        return np.floor(65535.0 * x).astype(np.uint16)
    raise ValueError(f"quantize: expected one of {QUANTIZERS}, got {quantize!r}")


def encode_depth(depth_mm: np.ndarray, quantize: str = "round") -> np.ndarray:
    """z-depth in mm ``(H, W)`` -> uint16 C3VD depth (0 stays 0 = no hit; >= 100 mm -> 65535).

    ``quantize``: ``'round'`` or ``'truncate'`` (``floor(65535 z / 100)``, as C3VD's renderer)."""
    d = np.asarray(depth_mm, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth_mm: expected shape (H, W), got {d.shape}")
    _check_finite("depth_mm", d)
    if np.any(d < 0):
        raise ValueError(f"depth_mm: expected values >= 0 (0 = no hit), got min {d.min()}")
    return _quantize(np.clip(d / DEPTH_RANGE_MM, 0.0, 1.0), quantize)


def decode_depth(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint16 C3VD depth -> (z-depth in mm float32, valid mask: not 0 and not 65535)."""
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"depth: expected a (H, W) uint16 image, got {raw.dtype} {raw.shape}")
    valid = (raw > 0) & (raw < 65535)
    return (raw.astype(np.float32) * np.float32(DEPTH_RANGE_MM / 65535.0)), valid


def encode_normals(normals: np.ndarray, quantize: str = "round") -> np.ndarray:
    """Unit normals ``(H, W, 3)`` in [-1, 1] -> uint16 x3 ``Q(65535 (n + 1) / 2)``, ``Q`` = ``quantize``
    (``'round'``, or ``'truncate'`` = ``floor`` as C3VD's renderer)."""
    n = np.asarray(normals, dtype=np.float64)
    if n.ndim != 3 or n.shape[2] != 3:
        raise ValueError(f"normals: expected shape (H, W, 3), got {n.shape}")
    _check_finite("normals", n)
    return _quantize((np.clip(n, -1.0, 1.0) + 1.0) / 2.0, quantize)


def decode_normals(raw: np.ndarray) -> np.ndarray:
    """uint16 x3 C3VD normals -> float32 normals in [-1, 1] (not renormalised)."""
    if raw.dtype != np.uint16 or raw.ndim != 3 or raw.shape[2] != 3:
        raise ValueError(f"normals: expected a (H, W, 3) uint16 image, got {raw.dtype} {raw.shape}")
    return raw.astype(np.float32) * np.float32(2.0 / 65535.0) - 1.0


def encode_color(rgb: np.ndarray, encoding: str = "linear") -> np.ndarray:
    """Linear radiance ``(H, W, 3)`` -> 8-bit RGB, clipped to [0, 1]; ``'srgb'`` applies the sRGB curve."""
    x = np.clip(np.nan_to_num(np.asarray(rgb, dtype=np.float64), nan=0.0), 0.0, 1.0)
    if encoding == "srgb":
        x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    elif encoding != "linear":
        raise ValueError(f"color_encoding: expected 'linear' or 'srgb', got {encoding!r}")
    return np.round(255.0 * x).astype(np.uint8)


def encode_mask(mask: np.ndarray) -> np.ndarray:
    return np.where(np.asarray(mask, dtype=bool), 255, 0).astype(np.uint8)


# -- poses ----------------------------------------------------------------------------------------


def format_poses(world_T_cam: np.ndarray) -> str:
    """pose.txt text: one line per frame, the 4x4 matrix flattened column-major (translation at 12-14)."""
    m = np.asarray(world_T_cam, dtype=np.float64)
    if m.ndim != 3 or m.shape[1:] != (4, 4):
        raise ValueError(f"world_T_cam: expected shape (N, 4, 4), got {m.shape}")
    _check_finite("world_T_cam", m)
    return "".join(",".join(f"{x:.10g}" for x in p.T.reshape(-1)) + "\n" for p in m)


def parse_poses(text: str, source: str = "pose.txt") -> np.ndarray:
    """Inverse of :func:`format_poses`: ``(N, 4, 4)`` float64 ``world_T_cam``.

    Blank lines are skipped; a line with other than 16 values, a value that is not a number, or
    NaN/inf raises ``ValueError`` naming ``source`` and the line (numbered from 1).
    """
    rows = []
    for i, line in enumerate(text.splitlines()):
        if not line.strip():
            continue
        vals = [v.strip() for v in line.split(",")]
        if len(vals) != 16:
            raise ValueError(f"{source}: line {i + 1} has {len(vals)} values, expected 16")
        nums = []
        for v in vals:
            try:
                nums.append(float(v))
            except ValueError:
                shown = v if len(v) <= 20 else v[:17] + "..."
                raise ValueError(f"{source}: line {i + 1}: {shown!r} is not a number") from None
        m = np.array(nums)
        if not np.all(np.isfinite(m)):
            raise ValueError(f"{source}: line {i + 1} has NaN/inf values")
        rows.append(m.reshape(4, 4).T)
    return np.stack(rows) if rows else np.zeros((0, 4, 4))


# -- whole frames -----------------------------------------------------------------------------------


def frame_files(index: int, rgb, depth_mm, normals_cam, occlusion, specular, color_encoding="linear",
                quantize="round") -> dict[str, bytes]:
    """One frame's five encoded files, ``{file name: bytes}``, the colour image last (it marks completion);
    ``quantize`` encodes depth and normals (:func:`encode_depth`)."""
    files = {
        "depth.tiff": tiff_bytes(encode_depth(depth_mm, quantize)),
        "normals.tiff": tiff_bytes(encode_normals(normals_cam, quantize)),
        "occlusion.png": png_bytes(encode_mask(occlusion)),
        "specular.png": png_bytes(encode_mask(specular)),
        "color.png": png_bytes(encode_color(rgb, color_encoding)),
    }
    return {frame_name(index, kind): data for kind, data in files.items()}


def write_frame(folder, index: int, rgb, depth_mm, normals_cam, occlusion, specular, color_encoding="linear",
                quantize="round") -> None:
    """Write one frame's five files atomically, the colour image last. ``folder``: a path, or an
    :class:`colonorm.files.OwnedFolder` (which records them in its manifest first)."""
    files = frame_files(index, rgb, depth_mm, normals_cam, occlusion, specular, color_encoding, quantize)
    if hasattr(folder, "write_many"):
        folder.write_many(files)
        return
    for name, data in files.items():
        atomic_write_bytes(Path(folder) / name, data)


def frame_complete(folder: Path, index: int) -> bool:
    return all((Path(folder) / frame_name(index, k)).is_file() for k in FRAME_FILES)


def read_frame(folder: Path, index: int) -> dict:
    """Decode one frame written by :func:`write_frame` (for checks; colonorm has its own reader)."""
    folder = Path(folder)
    color = cv2.imread(str(folder / frame_name(index, "color.png")), cv2.IMREAD_UNCHANGED)
    if color is None:
        raise ValueError(f"{folder / frame_name(index, 'color.png')}: not a readable PNG")
    depth, valid = decode_depth(tifffile.imread(folder / frame_name(index, "depth.tiff")))
    return {
        "rgb": cv2.cvtColor(color, cv2.COLOR_BGR2RGB),
        "depth_mm": depth,
        "depth_valid": valid,
        "normals_cam": decode_normals(tifffile.imread(folder / frame_name(index, "normals.tiff"))),
        "occlusion": cv2.imread(str(folder / frame_name(index, "occlusion.png")), cv2.IMREAD_UNCHANGED) > 0,
        "specular": cv2.imread(str(folder / frame_name(index, "specular.png")), cv2.IMREAD_UNCHANGED) > 0,
    }
