"""Reading sequences in the C3VD layout (post 05/2023 revision): real C3VD and simlab output alike.

One flat folder per sequence:

| file                 | encoding                                                                        |
|----------------------|---------------------------------------------------------------------------------|
| NNNN_color.png       | 8-bit RGB                                                                       |
| NNNN_depth.tiff      | uint16 ``Q(65535 * clip(z_mm / 100, 0, 1))``; 0 = no hit, 65535 = >= 100 mm      |
| NNNN_normals.tiff    | uint16 x3 ``Q(65535 * (n + 1) / 2)``, camera frame, facing the camera            |
| NNNN_occlusion.png   | 8-bit mask, > 0 where the surface hides another surface within 100 mm           |
| NNNN_specular.png    | (simlab only, optional) 8-bit mask of the ground-truth specular highlight       |
| pose.txt             | a line per frame: 16 comma-separated floats, ``world_T_cam`` column-major (mm)  |
| meta.json            | (simlab only, optional) intrinsics, light, view type per frame, ...             |

``Q`` is ``round`` (simlab's default) or ``floor`` (real C3VD; simlab's ``render.quantize = 'truncate'``).

Real C3VD has no ``meta.json``: its camera is then the Olympus CF-HQ190L calibration of METHOD.md
section 4 (1350 x 1080), rescaled to the images' size, with the stretch matrix read as C3VD's
ground-truth renderer reads it (``affine_convention='c3vd-renderer'``, see :mod:`colonorm.cameras`).
That renderer (DurrLab/C3VD ``render/Render.cu``) stores flat face normals and truncates depth and
normals to uint16 (``floor``, not ``round``); the decoders are the same for both, the truncated values
lie half a step (0.76 um of depth) low on average, far below the data's own accuracy.

Depth is decoded to z-depth in mm with 0 and 65535 marked invalid; normals to unit vectors in the
OpenCV camera frame (0 where the stored vector is not unit). Every error names the file and says what was expected and what came.
"""

from __future__ import annotations

import io
import json
import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import tifffile

from colonorm.files import atomic_write_bytes
from colonorm.cameras import C3VD_SIZE, Camera, CameraError, c3vd_camera, camera_from_meta

DEPTH_RANGE_MM = 100.0
VIEW_TYPES = ("barrel", "enface", "transition", "unknown")
REQUIRED_KINDS = ("color", "depth", "normals", "occlusion")
OPTIONAL_KINDS = ("specular",)
KIND_EXT = {"color": "png", "depth": "tiff", "normals": "tiff", "occlusion": "png", "specular": "png", "flow": "tiff"}
_FRAME_RE = re.compile(r"^(\d+)_(color|depth|normals|occlusion|specular|flow)\.(png|tiff|tif)$")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class DataError(ValueError):
    """A dataset file or folder cannot be read as asked; the message names the file and the problem."""


def frame_name(index: int, kind: str) -> str:
    """``NNNN_<kind>.<ext>``, e.g. ``frame_name(3, 'depth') == '0003_depth.tiff'``."""
    return f"{index:04d}_{kind}.{KIND_EXT[kind]}"


# -- decoders (pure) -------------------------------------------------------------------------------


def _describe(raw: np.ndarray) -> str:
    """e.g. ``'8-bit uint8 (48, 64, 3)'``: what a decoder got, for its error message."""
    raw = np.asarray(raw)
    return f"{8 * raw.dtype.itemsize}-bit {raw.dtype} {tuple(raw.shape)}"


def decode_depth(raw: np.ndarray, source: str = "depth") -> tuple[np.ndarray, np.ndarray]:
    """uint16 ``(H, W)`` C3VD depth -> (z-depth in mm ``(H, W)`` float32, 0 where invalid; valid mask).

    Valid means not 0 (no hit) and not 65535 (at or beyond 100 mm).
    """
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DataError(f"{source}: expected a 16-bit (uint16) single-channel (H, W) depth image, got {_describe(raw)}")
    valid = (raw > 0) & (raw < 65535)
    depth = np.where(valid, raw.astype(np.float32) * np.float32(DEPTH_RANGE_MM / 65535.0), np.float32(0.0))
    return depth, valid


def decode_normals(raw: np.ndarray, source: str = "normals") -> tuple[np.ndarray, np.ndarray]:
    """uint16 ``(H, W, 3)`` C3VD normals -> (unit normals ``(H, W, 3)`` float32, 0 where invalid; valid mask).

    ``n = 2 raw / 65535 - 1``; a pixel is valid when ``|n|`` is within 0.05 of 1 (the encoding's
    quantisation moves it by ~1e-5), and is then renormalised.
    """
    if raw.dtype != np.uint16 or raw.ndim != 3 or raw.shape[2] != 3:
        raise DataError(f"{source}: expected a 16-bit (uint16) 3-channel (H, W, 3) normal image, got {_describe(raw)}")
    n = raw.astype(np.float32)
    n *= np.float32(2.0 / 65535.0)
    n -= np.float32(1.0)
    norm = np.sqrt(np.einsum("...i,...i->...", n, n))
    valid = np.abs(norm - 1.0) < 0.05
    norm[~valid] = np.inf  # -> 0 where invalid
    n /= norm[..., None]
    return n, valid


def decode_mask(raw: np.ndarray, source: str = "mask") -> np.ndarray:
    """8-bit ``(H, W)`` mask (or identical channels) -> bool ``(H, W)``, True where > 0."""
    if raw.ndim == 3 and raw.shape[2] in (3, 4) and raw.dtype == np.uint8 and np.array_equal(raw[..., 0], raw[..., 1]):
        raw = raw[..., 0]
    if raw.dtype != np.uint8 or raw.ndim != 2:
        raise DataError(f"{source}: expected an 8-bit (uint8) single-channel (H, W) mask, got {_describe(raw)}")
    return raw > 0


def decode_color(raw: np.ndarray, source: str = "color") -> np.ndarray:
    """8-bit RGB ``(H, W, 3)`` (or RGBA, alpha dropped) -> float32 ``(H, W, 3)`` in [0, 1]."""
    if raw.dtype != np.uint8 or raw.ndim != 3 or raw.shape[2] not in (3, 4):
        raise DataError(f"{source}: expected an 8-bit (uint8) RGB (H, W, 3) image, got {_describe(raw)}")
    return raw[..., :3].astype(np.float32) * np.float32(1.0 / 255.0)


# -- encoders (pure; the inverse of the decoders, for writing predictions in the same layout) ---------


def encode_depth(depth_mm: np.ndarray) -> np.ndarray:
    """z-depth in mm ``(H, W)`` -> uint16 ``round(65535 clip(z / 100, 0, 1))`` (0 stays 0 = no hit)."""
    d = np.asarray(depth_mm, dtype=np.float64)
    if d.ndim != 2 or not np.all(np.isfinite(d)) or np.any(d < 0):
        raise ValueError(f"depth_mm: expected a finite (H, W) array >= 0, got {d.dtype} {d.shape}")
    return np.round(65535.0 * np.clip(d / DEPTH_RANGE_MM, 0.0, 1.0)).astype(np.uint16)


def encode_normals(normals_cam: np.ndarray) -> np.ndarray:
    """Unit normals ``(H, W, 3)`` -> uint16 x3 ``round(65535 (n + 1) / 2)``."""
    n = np.asarray(normals_cam, dtype=np.float64)
    if n.ndim != 3 or n.shape[2] != 3 or not np.all(np.isfinite(n)):
        raise ValueError(f"normals_cam: expected a finite (H, W, 3) array, got {n.dtype} {n.shape}")
    return np.round(65535.0 * (np.clip(n, -1.0, 1.0) + 1.0) / 2.0).astype(np.uint16)


def format_poses(world_T_cam: np.ndarray) -> str:
    """pose.txt text: one line per ``(4, 4)`` matrix, flattened column-major (translation at 12-14)."""
    m = np.asarray(world_T_cam, dtype=np.float64)
    if m.ndim != 3 or m.shape[1:] != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"world_T_cam: expected a finite (N, 4, 4) array, got {m.shape}")
    return "".join(",".join(f"{x:.10g}" for x in p.T.reshape(-1)) + "\n" for p in m)


# -- poses ----------------------------------------------------------------------------------------


def _pose_line_problems(m: np.ndarray, where: str, rigid_tol: float) -> list[str]:
    if not np.all(np.isfinite(m)):
        return [f"{where} has NaN/inf values"]
    out = []
    if np.max(np.abs(m[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-6:
        hint = " (a row-major line? C3VD stores the matrix column-major, translation in elements 12-14)" \
            if abs(m[3, 3] - 1.0) < 1e-6 else ""
        out.append(f"{where}: bottom row {np.round(m[3], 6).tolist()}, expected [0, 0, 0, 1]{hint}")
    R = m[:3, :3]
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries overflow R^T R to inf/NaN: not rigid
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        det = float(np.linalg.det(R))
    if not (err <= rigid_tol and det > 0):  # "not <=" so that NaN fails too
        out.append(f"{where}: the rotation is not orthonormal with det +1 (max |R^T R - I| = {err:.3g}, det {det:.4g})")
    return out


def read_pose_lines(text: str, source: str = "pose.txt", rigid_tol: float = 1e-3) -> tuple[list[np.ndarray | None], list[str]]:
    """Every pose line of ``text`` (None for a bad line) and every problem found (not just the first).

    A line holds 16 comma-separated floats (spaces allowed), ``world_T_cam`` column-major. Blank
    lines are skipped; line numbers in messages count every line of the file.
    """
    poses, problems = [], []
    for i, line in enumerate(text.splitlines()):
        if not line.strip():
            continue
        vals = [v.strip() for v in line.strip().rstrip(",").split(",")]
        if len(vals) != 16:
            problems.append(f"{source}: line {i + 1} has {len(vals)} values, expected 16")
            poses.append(None)
            continue
        try:
            m = np.array([float(v) for v in vals]).reshape(4, 4).T
        except ValueError:
            bad = next(v for v in vals if not _is_float(v))
            problems.append(f"{source}: line {i + 1}: {bad!r} is not a number")
            poses.append(None)
            continue
        found = _pose_line_problems(m, f"{source}: line {i + 1}", rigid_tol)
        problems += found
        poses.append(None if found else m)
    return poses, problems


def _is_float(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def parse_poses(text: str, source: str = "pose.txt") -> np.ndarray:
    """pose.txt text -> ``(N, 4, 4)`` float64 ``world_T_cam`` (mm); raises :class:`DataError` listing every bad line."""
    poses, problems = read_pose_lines(text, source)
    if problems:
        raise DataError("; ".join(problems))
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


# -- files ----------------------------------------------------------------------------------------


def png_size(path: Path) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's header, without decoding it.

    The IHDR chunk's CRC is checked, so a damaged header is a :class:`DataError`, not a wrong size.
    """
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(33)
    if len(head) < 33 or head[:8] != _PNG_SIGNATURE or head[8:16] != b"\0\0\0\x0dIHDR":
        raise DataError(f"{path.name}: not a PNG file (bad signature or header, {len(head)} bytes read)")
    if zlib.crc32(head[12:29]) != struct.unpack(">I", head[29:33])[0]:
        raise DataError(f"{path.name}: not a readable PNG (the header's checksum is wrong: truncated or corrupt)")
    w, h, depth, ctype = struct.unpack(">IIBB", head[16:26])
    if not (1 <= w < 2**31 and 1 <= h < 2**31):
        raise DataError(f"{path.name}: not a readable PNG (header says {w}x{h} pixels)")
    return w, h, depth, ctype


def _one_line(e: BaseException) -> str:
    """An exception's message on one line (library messages may span several)."""
    return " ".join(str(e).split()) or type(e).__name__


def _check_decoded(img, source: str, kind: str, nbytes: int) -> np.ndarray:
    if not isinstance(img, np.ndarray) or img.ndim < 2 or img.size == 0:
        shape = getattr(img, "shape", None)
        raise DataError(f"{source}: not a readable {kind} (no image in it: decoded shape {shape}, {nbytes} bytes)")
    return img


def read_png(path: Path, source: str | None = None) -> np.ndarray:
    """Decode a PNG as stored (colour converted to RGB order); DataError on a missing or corrupt file."""
    source = source or Path(path).name
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise DataError(f"{source}: missing") from None
    except OSError as e:
        raise DataError(f"{source}: cannot read ({e.strerror or e})") from None
    if data.size == 0:
        raise DataError(f"{source}: empty file")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError(f"{source}: not a readable PNG (truncated or corrupt, {data.size} bytes)")
    img = _check_decoded(img, source, "PNG", data.size)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return img


def read_tiff(path: Path, source: str | None = None) -> np.ndarray:
    """Decode a TIFF as stored (channels in file order, RGB); DataError on a missing or corrupt file.

    tifffile decodes uncompressed and zlib TIFFs by itself; LZW or PackBits (what many other tools
    write) need the optional ``imagecodecs`` package, so those fall back to OpenCV's libtiff.
    """
    source = source or Path(path).name
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise DataError(f"{source}: missing") from None
    except OSError as e:
        raise DataError(f"{source}: cannot read ({e.strerror or e})") from None
    if not data:
        raise DataError(f"{source}: empty file")
    try:
        img = tifffile.imread(io.BytesIO(data))
    except Exception as e:  # tifffile raises several types (ValueError, TiffFileError, struct.error, KeyError, ...)
        if "imagecodecs" in str(e):
            img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
            if img is not None and img.ndim >= 2 and img.size:
                return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 and img.shape[2] == 3 else img
            raise DataError(f"{source}: compressed TIFF that neither tifffile (without imagecodecs: {_one_line(e)}) nor "
                            "OpenCV could decode (truncated or corrupt?)") from None
        raise DataError(f"{source}: not a readable TIFF (truncated or corrupt: {_one_line(e)})") from None
    return _check_decoded(img, source, "TIFF", len(data))


def read_color(path: Path, source: str | None = None) -> np.ndarray:
    """``NNNN_color.png`` -> float32 ``(H, W, 3)`` RGB in [0, 1]."""
    return decode_color(read_png(path, source), source or Path(path).name)


def read_depth(path: Path, source: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``NNNN_depth.tiff`` -> (z-depth mm ``(H, W)`` float32, valid ``(H, W)`` bool)."""
    return decode_depth(read_tiff(path, source), source or Path(path).name)


def read_normals(path: Path, source: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``NNNN_normals.tiff`` -> (unit normals ``(H, W, 3)`` float32, valid ``(H, W)`` bool)."""
    return decode_normals(read_tiff(path, source), source or Path(path).name)


def read_mask(path: Path, source: str | None = None) -> np.ndarray:
    """``NNNN_occlusion.png`` / ``NNNN_specular.png`` -> bool ``(H, W)``."""
    return decode_mask(read_png(path, source), source or Path(path).name)


# -- frames and sequences -------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Frame:
    """One decoded frame in its camera's pixels (OpenCV camera frame, mm). Ground truth may be absent (None)."""

    index: int
    """Frame number in its sequence."""
    rgb: np.ndarray
    """(H, W, 3) float32 RGB in [0, 1], as stored (see the sequence's ``color_encoding``)."""
    fov_mask: np.ndarray
    """(H, W) bool: pixels inside the camera's field of view."""
    depth_mm: np.ndarray | None = None
    """(H, W) float32 z-depth in mm, 0 where invalid."""
    depth_valid: np.ndarray | None = None
    """(H, W) bool: depth known (not 0 = no hit, not 65535 = at or beyond 100 mm)."""
    normals_cam: np.ndarray | None = None
    """(H, W, 3) float32 unit normals, camera frame, facing the camera; 0 where invalid."""
    normals_valid: np.ndarray | None = None
    """(H, W) bool: a unit normal is stored here."""
    occlusion: np.ndarray | None = None
    """(H, W) bool: the surface here hides another one within 100 mm."""
    specular: np.ndarray | None = None
    """(H, W) bool ground-truth specular mask (simlab only)."""
    world_T_cam: np.ndarray | None = None
    """(4, 4) float64 camera-to-world pose (mm)."""
    view_type: str = "unknown"
    """'barrel', 'enface', 'transition' or 'unknown'."""

    @property
    def has_gt(self) -> bool:
        return self.depth_mm is not None


@dataclass
class _Scan:
    """What a look at a sequence folder found (cheap: file names, pose.txt, meta.json, one PNG header)."""

    root: Path
    files: dict = field(default_factory=dict)
    n_frames: int = 0
    kinds: tuple = ()
    size: tuple[int, int] | None = None
    poses: list = field(default_factory=list)
    meta: dict | None = None
    camera: Camera | None = None
    camera_source: str | None = None
    view_types: tuple = ()
    color_encoding: str = "unknown"
    problems: list = field(default_factory=list)
    warnings: list = field(default_factory=list)


def _list_names(names: list[str], limit: int = 6) -> str:
    return ", ".join(names[:limit]) + (f" (and {len(names) - limit} more)" if len(names) > limit else "")


def scan_sequence(root: str | Path, camera: Camera | None = None) -> _Scan:
    """Look at a sequence folder without decoding its images; every problem found is listed."""
    root = Path(root)
    s = _Scan(root=root)
    if not root.is_dir():
        s.problems.append(f"{root}: not a folder" if root.exists() else f"{root}: no such folder")
        return s
    names = sorted(p.name for p in root.iterdir())
    for name in names:
        m = _FRAME_RE.match(name)
        if not m:
            continue
        idx, kind, ext = int(m.group(1)), m.group(2), m.group(3)
        if ext.startswith("tif") != (KIND_EXT[kind] == "tiff"):
            s.problems.append(f"{name}: expected {frame_name(idx, kind)} (C3VD stores {kind} as {KIND_EXT[kind].upper()})")
            continue
        if (idx, kind) in s.files:
            s.problems.append(f"{name}: frame {idx} has two {kind} files ({s.files[idx, kind]} and {name})")
            continue
        s.files[idx, kind] = name

    # meta.json (simlab) -- optional
    meta_path = root / "meta.json"
    if meta_path.is_file():
        try:
            s.meta = json.loads(meta_path.read_bytes().decode("utf-8"))
            if not isinstance(s.meta, dict):
                raise ValueError(f"expected a JSON object, got {type(s.meta).__name__}")
        except OSError as e:
            s.problems.append(f"meta.json: cannot read ({e.strerror or e})")
            s.meta = None
        except UnicodeDecodeError as e:
            s.problems.append(f"meta.json: not UTF-8 text ({e.reason} at byte {e.start})")
            s.meta = None
        except (ValueError, RecursionError) as e:
            s.problems.append(f"meta.json: not readable JSON ({_one_line(e) if str(e) else 'nested too deeply'})")
            s.meta = None

    # pose.txt
    pose_path = root / "pose.txt"
    n_pose_lines = None
    if pose_path.is_file():
        try:
            s.poses, pose_problems = read_pose_lines(pose_path.read_bytes().decode("utf-8", errors="replace"))
            s.problems += pose_problems
            n_pose_lines = len(s.poses)
        except OSError as e:
            s.problems.append(f"pose.txt: cannot read ({e.strerror or e})")
    else:
        s.problems.append("pose.txt: missing (the C3VD layout has one world_T_cam line per frame)")

    indices = sorted({i for i, _ in s.files})
    if not any(k == "color" for _, k in s.files):
        s.problems.append("no NNNN_color.png frames found" + (f" (the folder holds {len(names)} entries)" if names else " (empty folder)"))
    # Frames are numbered from 0000 up to the highest number found; pose.txt must have one line each.
    n_files = (indices[-1] + 1) if indices else 0
    s.n_frames = n_files if n_files else (n_pose_lines or 0)
    N = s.n_frames
    if n_pose_lines is not None and n_files and n_pose_lines != n_files:
        s.problems.append(f"pose.txt: {n_pose_lines} pose{'s' if n_pose_lines != 1 else ''}, expected {n_files} "
                          f"(one line per frame, the frames are numbered 0000-{n_files - 1:04d})")

    # missing files: required kinds per frame; optional kinds all or none
    present = {k for _, k in s.files}
    for kind in REQUIRED_KINDS + OPTIONAL_KINDS:
        if kind in OPTIONAL_KINDS and kind not in present:
            continue
        missing = [frame_name(i, kind) for i in range(N) if (i, kind) not in s.files]
        if not missing:
            continue
        if len(missing) == N and kind != "color":
            s.problems.append(f"no NNNN_{kind}.{KIND_EXT[kind]} files ({kind} is part of the C3VD layout)")
        else:
            s.problems += [f"{name}: missing" for name in missing[:10]]
            if len(missing) > 10:
                s.problems.append(f"... and {len(missing) - 10} more {kind} files missing")
    s.kinds = tuple(k for k in REQUIRED_KINDS + OPTIONAL_KINDS if k in present)

    # image size from the first colour frame's header
    first = next((s.files[i, "color"] for i in range(N) if (i, "color") in s.files), None)
    if first is not None:
        try:
            w, h, depth, ctype = png_size(root / first)
            s.size = (w, h)
            if depth != 8 or ctype not in (2, 6):
                s.problems.append(f"{first}: expected an 8-bit RGB PNG, got bit depth {depth}, colour type {ctype}")
        except (DataError, OSError) as e:
            s.problems.append(str(e))

    # camera: given > meta.json > C3VD calibration
    if camera is not None:
        s.camera, s.camera_source = camera, "given"
    elif s.meta is not None:
        if "intrinsics" not in s.meta:
            s.problems.append("meta.json: no 'intrinsics' entry (expected the camera model and its parameters)")
        else:
            try:
                s.camera, s.camera_source = camera_from_meta(s.meta["intrinsics"], "meta.json"), "meta.json"
            except CameraError as e:
                s.problems.append(str(e))
    elif s.size is not None:
        s.camera = c3vd_camera(*s.size)
        s.camera_source = "C3VD calibration (Olympus CF-HQ190L, METHOD.md section 4; C3VD renderer's affine convention)"
        if s.size != C3VD_SIZE:
            s.camera_source += f", scaled from {C3VD_SIZE[0]}x{C3VD_SIZE[1]}"
            if abs(s.size[0] / s.size[1] - C3VD_SIZE[0] / C3VD_SIZE[1]) > 0.01:
                s.warnings.append(f"no meta.json and the frames are {s.size[0]}x{s.size[1]}, not the aspect of C3VD's "
                                  f"{C3VD_SIZE[0]}x{C3VD_SIZE[1]}: the calibration was scaled anisotropically")
    if s.camera is not None and s.size is not None and (s.camera.width, s.camera.height) != s.size:
        src = "meta.json: intrinsics are" if s.camera_source == "meta.json" else "the given camera is"
        s.problems.append(f"{src} for {s.camera.width}x{s.camera.height} images, the frames are {s.size[0]}x{s.size[1]} ({first})")

    # per-frame view type and colour encoding (simlab)
    s.view_types = ("unknown",) * N
    if s.meta is not None:
        vt = s.meta.get("view_type")
        if vt is not None:
            if not isinstance(vt, list) or len(vt) != N:
                s.problems.append(f"meta.json: view_type: expected a list of {N} labels (one per frame), got "
                                  f"{len(vt) if isinstance(vt, list) else type(vt).__name__}")
            elif any(v not in VIEW_TYPES for v in vt):
                bad = sorted({str(v) for v in vt if v not in VIEW_TYPES})
                s.problems.append(f"meta.json: view_type: unknown labels {bad} (expected {VIEW_TYPES})")
            else:
                s.view_types = tuple(vt)
        enc = s.meta.get("color_encoding", "linear")
        if enc not in ("linear", "srgb"):
            s.problems.append(f"meta.json: color_encoding: expected 'linear' or 'srgb', got {enc!r}")
        else:
            s.color_encoding = enc
    return s


class Sequence:
    """A sequence folder in the C3VD layout, opened with :func:`open_sequence`; frames decode on demand.

    Attributes: ``root``, ``name``, ``camera`` (native intrinsics), ``camera_source``, ``world_T_cam``
    ``(N, 4, 4)``, ``view_types`` (N labels), ``color_encoding`` ('linear', 'srgb' or 'unknown' for
    real C3VD), ``kinds`` (the per-frame files present), ``meta`` (meta.json or None), ``light``
    (meta.json's light entry or None).
    """

    def __init__(self, scan: _Scan):
        self.root = scan.root
        self.name = scan.root.name
        self.camera = scan.camera
        self.camera_source = scan.camera_source
        self.world_T_cam = np.stack(scan.poses) if scan.poses else np.zeros((0, 4, 4))
        self.view_types = scan.view_types
        self.color_encoding = scan.color_encoding
        self.kinds = scan.kinds
        self.meta = scan.meta
        self.light = scan.meta.get("light") if scan.meta else None
        self.size = scan.size
        self.warnings = list(scan.warnings)
        self._files = dict(scan.files)
        self._n = scan.n_frames
        self._fov = None

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        return f"Sequence({str(self.root)!r}, {self._n} frames, {self.size[0]}x{self.size[1]}, {self.camera.model})"

    @property
    def has_specular(self) -> bool:
        return "specular" in self.kinds

    def path(self, index: int, kind: str) -> Path:
        return self.root / self._files[index, kind]

    def fov_mask(self) -> np.ndarray:
        """(H, W) bool: the native camera's field of view (all True for a pinhole)."""
        if self._fov is None:
            self._fov = self.camera.pixel_rays()[1]
        return self._fov

    def read_frame(self, index: int, gt: bool = True) -> Frame:
        """Decode frame ``index``; ``gt=False`` reads the colour image only (faster)."""
        if not 0 <= index < self._n:
            raise IndexError(f"{self.name}: frame {index} out of range (0..{self._n - 1})")
        H, W = self.size[1], self.size[0]

        def src(kind):
            return f"{self.name}/{self._files[index, kind]}"

        def check(kind, arr):
            if arr.shape[:2] != (H, W):
                raise DataError(f"{src(kind)}: {arr.shape[1]}x{arr.shape[0]} pixels, expected {W}x{H} like the colour frames")
            return arr

        rgb = check("color", read_color(self.path(index, "color"), src("color")))
        out = {"index": index, "rgb": rgb, "fov_mask": self.fov_mask(), "world_T_cam": self.world_T_cam[index].copy(),
               "view_type": self.view_types[index]}
        if gt:
            depth, valid = read_depth(self.path(index, "depth"), src("depth"))
            normals, nvalid = read_normals(self.path(index, "normals"), src("normals"))
            out.update(depth_mm=check("depth", depth), depth_valid=valid, normals_cam=check("normals", normals),
                       normals_valid=nvalid, occlusion=check("occlusion", read_mask(self.path(index, "occlusion"), src("occlusion"))))
            if self.has_specular:
                out["specular"] = check("specular", read_mask(self.path(index, "specular"), src("specular")))
        return Frame(**out)


def _png(image: np.ndarray) -> bytes:
    img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise DataError("PNG encoding failed")
    return buf.tobytes()


def _tiff(image: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    tifffile.imwrite(buf, image, photometric="rgb" if image.ndim == 3 else "minisblack")
    return buf.getvalue()


def write_sequence(root: str | Path, rgb, world_T_cam, depth_mm=None, normals_cam=None, occlusion=None,
                   specular=None, camera: Camera | None = None, view_types=None, color_encoding: str = "linear") -> Path:
    """Write frames in the C3VD layout (e.g. predictions, or exported data) that :func:`open_sequence` reads back.

    ``rgb`` ``(N, H, W, 3)`` float in [0, 1]; ``world_T_cam`` ``(N, 4, 4)`` mm; optional ``depth_mm``
    ``(N, H, W)`` z-depth (0 = no hit), ``normals_cam`` ``(N, H, W, 3)``, ``occlusion`` / ``specular``
    ``(N, H, W)`` bool (occlusion defaults to all False: the layout requires the file). With
    ``camera``, a ``meta.json`` records its intrinsics (and ``view_types``, one label per frame).
    Every file is written atomically; the folder must not hold another sequence's frames.
    """
    root = Path(root)
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb: expected shape (N, H, W, 3), got {rgb.shape}")
    n, H, W = rgb.shape[:3]
    poses = np.asarray(world_T_cam, dtype=np.float64)
    if poses.shape != (n, 4, 4):
        raise ValueError(f"world_T_cam: expected shape ({n}, 4, 4), got {poses.shape}")
    if root.is_dir() and any(_FRAME_RE.match(p.name) for p in root.iterdir()):
        raise DataError(f"{root}: already holds frames; write to an empty folder")
    root.mkdir(parents=True, exist_ok=True)
    occlusion = np.zeros((n, H, W), dtype=bool) if occlusion is None else occlusion
    for i in range(n):
        files = {"color": _png(np.round(255.0 * np.clip(rgb[i], 0.0, 1.0)).astype(np.uint8))}
        if depth_mm is not None:
            files["depth"] = _tiff(encode_depth(depth_mm[i]))
        if normals_cam is not None:
            files["normals"] = _tiff(encode_normals(normals_cam[i]))
        files["occlusion"] = _png(np.where(np.asarray(occlusion[i], dtype=bool), 255, 0).astype(np.uint8))
        if specular is not None:
            files["specular"] = _png(np.where(np.asarray(specular[i], dtype=bool), 255, 0).astype(np.uint8))
        for kind in [k for k in files if k != "color"] + ["color"]:  # colour last: it marks a complete frame
            atomic_write_bytes(root / frame_name(i, kind), files[kind])
    atomic_write_bytes(root / "pose.txt", format_poses(poses).encode())
    if camera is not None:
        meta = {"format": "colonorm-c3vd", "n_frames": n, "intrinsics": camera.to_meta(), "color_encoding": color_encoding,
                "units": {"length": "mm", "depth": "z-depth, mm"}}
        if view_types is not None:
            meta["view_type"] = list(view_types)
        atomic_write_bytes(root / "meta.json", json.dumps(meta, indent=2).encode())
    return root


def open_sequence(root: str | Path, camera: Camera | None = None) -> Sequence:
    """Open a C3VD-layout sequence folder; raises :class:`DataError` listing the problems found.

    The camera comes from ``camera`` if given, else from ``meta.json`` (simlab), else the C3VD
    calibration rescaled to the images. Images are decoded lazily by :meth:`Sequence.read_frame`;
    ``colonorm inspect`` decodes every file.
    """
    scan = scan_sequence(root, camera)
    if scan.problems:
        n = len(scan.problems)
        shown = "; ".join(scan.problems[:8]) + (f"; ... ({n - 8} more)" if n > 8 else "")
        raise DataError(f"{scan.root}: {n} problem{'s' if n > 1 else ''}: {shown} (colonorm inspect {scan.root} lists all)")
    return Sequence(scan)


__all__ = [
    "DEPTH_RANGE_MM", "VIEW_TYPES", "DataError", "Frame", "Sequence", "decode_color", "decode_depth", "decode_mask",
    "decode_normals", "encode_depth", "encode_normals", "format_poses", "frame_name", "open_sequence", "parse_poses",
    "png_size", "read_color", "read_depth", "read_mask", "read_normals", "read_png", "read_pose_lines", "read_tiff",
    "scan_sequence", "write_sequence",
]
