"""The per-frame files of the C3VD layout: their names, the array codecs, image bytes and readers.

| file                 | encoding                                                                        |
|----------------------|---------------------------------------------------------------------------------|
| NNNN_color.png       | 8-bit RGB (``color_encoding`` in meta.json: a curve of :data:`RESPONSE_CURVES`; real C3VD: unknown) |
| NNNN_depth.tiff      | uint16 ``Q(65535 * clip(z_mm / 100, 0, 1))``; 0 = no hit, 65535 = >= 100 mm      |
| NNNN_normals.tiff    | uint16 x3 ``Q(65535 * (n + 1) / 2)``, camera frame, facing the camera            |
| NNNN_occlusion.png   | 8-bit mask, > 0 where the surface hides another surface within 100 mm           |
| NNNN_specular.png    | (simlab only, optional) 8-bit mask of the ground-truth specular highlight       |
| NNNN_objects.png     | (simlab only, optional) uint8 id of the shape seen first; 0 = no hit (meta.json ``objects``) |
| NNNN_flow.tiff       | (optional, not read) uint16 x3 optical flow                                     |

Frame numbers ``NNNN`` start at 0000; :func:`frame_name` takes the *kind* (``'depth'``) and adds
the extension the layout fixes for it, so no caller can pair a kind with the wrong format.

``Q`` is the quantiser: ``'round'`` (nearest step, simlab's default) or ``'truncate'`` (``floor``),
which is what C3VD's ground-truth renderer does: in DurrLab/C3VD ``render/Render.cu`` the float
``65535.f*(owl::clamp(depth / MAX_DEPTH,0.f,1.f))`` (``MAX_DEPTH`` 100) is assigned to the uint16
depth buffer, and each normal channel is cast ``(uint16_t)(65535.f*owl::clamp((normals.x + 1.f)/2.f,0.f,1.f))``;
a float-to-unsigned conversion drops the fraction. Both decode the same way (``raw * 100 / 65535``);
truncated values lie half a step (0.76 um of depth, 1.5e-5 per normal component) below the rounded
ones on average, far below the data's own accuracy. Both decode as stored by default, as C3VD's own
loader does (so truncated depth reads 0.5 code low on average); ``decode_depth(..., reading='half-code')``
adds the half step back (:data:`DEPTH_READINGS`).

Where a ray hits nothing, C3VD's renderer writes the normal ``vec3(-1)``, which encodes as 0 on all three
channels; simlab writes the zero vector there (32768 rounded, 32767 truncated) unless
``render.no_hit_normals = "c3vd"`` (the c3vd_like preset). Neither is a unit vector, so both decode as
"no normal" (0, invalid).

Decoding: depth to z-depth in mm with 0 and 65535 marked invalid and **set to 0** there (a reader
that ignores the mask sees "no depth", not a false 100 mm); normals to unit vectors, **renormalised**,
0 where the stored vector is not unit (no hit). Every reader's error is a :class:`DataError` that
names the file and says what was expected and what came.

The array codecs are pure numpy; the byte codecs and file readers import OpenCV / tifffile when
first called, so importing this module loads numpy alone.
"""

from __future__ import annotations

import io
import re
import struct
import zlib
from pathlib import Path

import numpy as np

DEPTH_RANGE_MM = 100.0
"""Depth is stored as a fraction of this range: 65535 = at or beyond 100 mm."""
QUANTIZERS = ("round", "truncate")
"""How depth and normals are quantised to uint16: nearest step, or ``floor`` (C3VD's renderer)."""
DEPTH_READINGS = ("as-stored", "half-code")
"""How stored depth codes become mm: as stored (``raw * 100 / 65535``, the default) or with the half-code
correction of truncated depth (``(raw + 0.5) * 100 / 65535``; :func:`decode_depth`)."""
COLOR_ENCODINGS = ("linear", "srgb")
"""What the 8-bit colour values are: linear radiance, or the sRGB curve of it."""
KIND_EXT = {"color": "png", "depth": "tiff", "normals": "tiff", "occlusion": "png", "specular": "png", "objects": "png",
            "flow": "tiff"}
"""The file format of each per-frame kind."""
REQUIRED_KINDS = ("color", "depth", "normals", "occlusion")
"""The per-frame files of every C3VD-layout sequence."""
OPTIONAL_KINDS = ("specular", "objects")
"""Per-frame files a sequence has for every frame or for none (simlab writes them; ``objects`` only for
scenes with shapes besides the colon)."""
FRAME_KINDS = REQUIRED_KINDS + ("specular",)
"""Every per-frame file simlab writes for every scene, in this order (the colour image is written last: it
marks a complete frame); a scene with fluid or bubbles adds ``objects``."""
FRAME_RE = re.compile(r"^(\d+)_(color|depth|normals|occlusion|specular|objects|flow)\.(png|tiff|tif)$")
"""``NNNN_<kind>.<ext>``: a per-frame file name (any extension of PNG or TIFF; :func:`parse_frame_name`)."""
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_Q_SCALE = 65535.0


class DataError(ValueError):
    """A dataset file or folder cannot be read (or written) as asked; the message names the file and the problem."""


# -- names -------------------------------------------------------------------------------------------


def frame_name(index: int, kind: str) -> str:
    """``NNNN_<kind>.<ext>``, e.g. ``frame_name(3, 'depth') == '0003_depth.tiff'`` (:data:`KIND_EXT`)."""
    if kind not in KIND_EXT:
        raise ValueError(f"kind: expected one of {tuple(KIND_EXT)}, got {kind!r}")
    return f"{index:04d}_{kind}.{KIND_EXT[kind]}"


def parse_frame_name(name: str) -> tuple[int, str, str] | None:
    """``(index, kind, extension)`` of a per-frame file name (extension as written: png, tiff or tif), else None."""
    m = FRAME_RE.match(name)
    return (int(m.group(1)), m.group(2), m.group(3)) if m else None


# -- array codecs (pure numpy) -------------------------------------------------------------------------


def _describe(raw: np.ndarray) -> str:
    """e.g. ``'8-bit uint8 (48, 64, 3)'``: what a decoder got, for its error message."""
    raw = np.asarray(raw)
    return f"{8 * raw.dtype.itemsize}-bit {raw.dtype} {tuple(raw.shape)}"


def _check_finite(name: str, x: np.ndarray) -> None:
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name}: expected finite values, got {int(np.sum(~np.isfinite(x)))} NaN/inf")


def _quantize(x: np.ndarray, quantize: str) -> np.ndarray:
    """``65535 x`` (x in [0, 1]) as uint16: nearest step (``'round'``) or ``floor`` (``'truncate'``, C3VD's renderer)."""
    if quantize == "round":
        return np.round(_Q_SCALE * x).astype(np.uint16)
    if quantize == "truncate":
        return np.floor(_Q_SCALE * x).astype(np.uint16)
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


def raw_depth_mm(raw: np.ndarray) -> np.ndarray:
    """uint16 depth values -> float32 mm as stored, ``raw * 100 / 65535`` (65535 -> 100 mm, no validity):
    the scale :func:`decode_depth` applies, for files whose 65535 means "saturated" (predictions)."""
    return raw.astype(np.float32) * np.float32(DEPTH_RANGE_MM / _Q_SCALE)


def decode_depth(raw: np.ndarray, source: str = "depth", reading: str = "as-stored") -> tuple[np.ndarray, np.ndarray]:
    """uint16 ``(H, W)`` C3VD depth -> (z-depth in mm ``(H, W)`` float32, 0 where invalid; valid mask).

    Valid means not 0 (no hit) and not 65535 (at or beyond 100 mm). ``reading`` (:data:`DEPTH_READINGS`):
    ``'as-stored'`` (the default, ``raw * 100 / 65535``, as C3VD's own loader reads it) or ``'half-code'``
    (``(raw + 0.5) * 100 / 65535``: the unbiased reading of *truncated* depth, whose stored code lies
    half a step, 0.76 um, below the true depth on average; for real C3VD and ``render.quantize = "truncate"``).
    """
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DataError(f"{source}: expected a 16-bit (uint16) single-channel (H, W) depth image, got {_describe(raw)}")
    if reading not in DEPTH_READINGS:
        raise ValueError(f"reading: expected one of {DEPTH_READINGS}, got {reading!r}")
    valid = (raw > 0) & (raw < 65535)
    depth = raw_depth_mm(raw)
    if reading == "half-code":
        depth += np.float32(0.5 * DEPTH_RANGE_MM / _Q_SCALE)
    return np.where(valid, depth, np.float32(0.0)), valid


def encode_normals(normals: np.ndarray, quantize: str = "round") -> np.ndarray:
    """Unit normals ``(H, W, 3)`` in [-1, 1] -> uint16 x3 ``Q(65535 (n + 1) / 2)``, ``Q`` = ``quantize``
    (``'round'``, or ``'truncate'`` = ``floor`` as C3VD's renderer)."""
    n = np.asarray(normals, dtype=np.float64)
    if n.ndim != 3 or n.shape[2] != 3:
        raise ValueError(f"normals: expected shape (H, W, 3), got {n.shape}")
    _check_finite("normals", n)
    return _quantize((np.clip(n, -1.0, 1.0) + 1.0) / 2.0, quantize)


def decode_normals(raw: np.ndarray, source: str = "normals") -> tuple[np.ndarray, np.ndarray]:
    """uint16 ``(H, W, 3)`` C3VD normals -> (unit normals ``(H, W, 3)`` float32, 0 where invalid; valid mask).

    ``n = 2 raw / 65535 - 1``; a pixel is valid when ``|n|`` is within 0.05 of 1 (the encoding's
    quantisation moves it by ~1e-5), and is then renormalised.
    """
    if raw.dtype != np.uint16 or raw.ndim != 3 or raw.shape[2] != 3:
        raise DataError(f"{source}: expected a 16-bit (uint16) 3-channel (H, W, 3) normal image, got {_describe(raw)}")
    n = raw.astype(np.float32)
    n *= np.float32(2.0 / _Q_SCALE)
    n -= np.float32(1.0)
    norm = np.sqrt(np.einsum("...i,...i->...", n, n))
    valid = np.abs(norm - 1.0) < 0.05
    norm[~valid] = np.inf  # -> 0 where invalid
    n /= norm[..., None]
    return n, valid


def srgb_encode(x: np.ndarray, dtype=np.float64) -> np.ndarray:
    """The sRGB curve of linear values in [0, 1] (float64, or ``dtype``)."""
    x = np.asarray(x, dtype=dtype)
    return np.where(x <= 0.0031308, x * x.dtype.type(12.92),
                    x.dtype.type(1.055) * np.power(x, x.dtype.type(1 / 2.4)) - x.dtype.type(0.055))


def srgb_decode(x: np.ndarray) -> np.ndarray:
    """Inverse of :func:`srgb_encode`: sRGB values in [0, 1] -> linear (float64)."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


RESPONSE_CURVES = ("linear", "srgb", "gamma", "table")
"""A camera's response curves (simlab's ``sensor.response``; meta.json's ``color_encoding``): the identity,
the sRGB curve, a power law ``x^(1/gamma)``, or a monotone table of values at equally spaced inputs."""


def response_encode(x: np.ndarray, curve: str = "linear", gamma: float = 2.2, table=(), dtype=np.float64) -> np.ndarray:
    """Linear values in [0, 1] -> encoded values in [0, 1] (float64, or ``dtype``) by the response ``curve``
    (:data:`RESPONSE_CURVES`): 'table' interpolates ``table`` (strictly increasing, its values at
    ``linspace(0, 1, len(table))``) linearly."""
    x = np.asarray(x, dtype=dtype)
    if curve == "linear":
        return x
    if curve == "srgb":
        return srgb_encode(x, dtype)
    if curve == "gamma":
        return np.power(np.maximum(x, 0), x.dtype.type(1.0 / gamma))
    if curve == "table":
        t = np.asarray(table, dtype=np.float64)
        return np.interp(x, np.linspace(0.0, 1.0, len(t)), t).astype(dtype, copy=False)
    raise ValueError(f"response: expected one of {RESPONSE_CURVES}, got {curve!r}")


def response_decode(y: np.ndarray, curve: str = "linear", gamma: float = 2.2, table=()) -> np.ndarray:
    """Inverse of :func:`response_encode`: encoded values -> linear values in [0, 1] (float64); a table's
    inverse clips to the table's range first."""
    y = np.asarray(y, dtype=np.float64)
    if curve == "linear":
        return y
    if curve == "srgb":
        return srgb_decode(y)
    if curve == "gamma":
        return np.power(np.maximum(y, 0.0), gamma)
    if curve == "table":
        t = np.asarray(table, dtype=np.float64)
        return np.interp(y, t, np.linspace(0.0, 1.0, len(t)))
    raise ValueError(f"response: expected one of {RESPONSE_CURVES}, got {curve!r}")


def _check_color_encoding(encoding: str, source: str = "color_encoding") -> None:
    if encoding not in COLOR_ENCODINGS:
        raise ValueError(f"{source}: expected 'linear' or 'srgb', got {encoding!r}")


def encode_color(rgb: np.ndarray, encoding: str = "linear") -> np.ndarray:
    """Linear radiance ``(H, W, 3)`` -> 8-bit RGB, clipped to [0, 1] (NaN -> 0); ``'srgb'`` applies the sRGB curve."""
    _check_color_encoding(encoding)
    x = np.clip(np.nan_to_num(np.asarray(rgb, dtype=np.float64), nan=0.0), 0.0, 1.0)
    if encoding == "srgb":
        x = srgb_encode(x)
    return np.round(255.0 * x).astype(np.uint8)


def decode_color(raw: np.ndarray, source: str = "color", encoding: str | None = None) -> np.ndarray:
    """8-bit RGB ``(H, W, 3)`` (or RGBA, alpha dropped) -> float32 ``(H, W, 3)`` in [0, 1].

    ``encoding`` None or ``'linear'``: the values as stored, ``raw / 255``; ``'srgb'``: linear
    radiance, the inverse of :func:`encode_color` (up to its clip and rounding).
    """
    if raw.dtype != np.uint8 or raw.ndim != 3 or raw.shape[2] not in (3, 4):
        raise DataError(f"{source}: expected an 8-bit (uint8) RGB (H, W, 3) image, got {_describe(raw)}")
    if encoding == "srgb":
        return srgb_decode(raw[..., :3].astype(np.float64) / 255.0).astype(np.float32)
    if encoding not in (None, "linear"):
        _check_color_encoding(encoding)
    return raw[..., :3].astype(np.float32) * np.float32(1.0 / 255.0)


def encode_mask(mask: np.ndarray) -> np.ndarray:
    """bool ``(H, W)`` -> uint8, 255 where True."""
    return np.where(np.asarray(mask, dtype=bool), 255, 0).astype(np.uint8)


def decode_objects(raw: np.ndarray, source: str = "objects") -> np.ndarray:
    """8-bit ``(H, W)`` object-id mask -> uint8 ``(H, W)`` ids as stored (0 = no hit)."""
    if raw.dtype != np.uint8 or raw.ndim != 2:
        raise DataError(f"{source}: expected an 8-bit (uint8) single-channel (H, W) object-id mask, got {_describe(raw)}")
    return raw


def decode_mask(raw: np.ndarray, source: str = "mask") -> np.ndarray:
    """8-bit ``(H, W)`` mask (or identical channels) -> bool ``(H, W)``, True where > 0."""
    if raw.ndim == 3 and raw.shape[2] in (3, 4) and raw.dtype == np.uint8 and np.array_equal(raw[..., 0], raw[..., 1]):
        raw = raw[..., 0]
    if raw.dtype != np.uint8 or raw.ndim != 2:
        raise DataError(f"{source}: expected an 8-bit (uint8) single-channel (H, W) mask, got {_describe(raw)}")
    return raw > 0


# -- image bytes ---------------------------------------------------------------------------------------


def png_bytes(image: np.ndarray) -> bytes:
    """PNG of an (H, W) or (H, W, 3) uint8 image in RGB order."""
    import cv2

    img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def tiff_bytes(image: np.ndarray) -> bytes:
    """A TIFF of ``image`` encoded in memory: (H, W, 3) as RGB, anything else as greyscale (any dtype
    tifffile writes: uint16 codes, float32 predicted depth)."""
    import tifffile

    buf = io.BytesIO()
    tifffile.imwrite(buf, image, photometric="rgb" if image.ndim == 3 and image.shape[2] == 3 else "minisblack")
    return buf.getvalue()


def frame_files(index: int, rgb, depth_mm=None, normals_cam=None, occlusion=None, specular=None,
                color_encoding: str = "linear", quantize: str = "round", objects=None) -> dict[str, bytes]:
    """One frame's encoded files, ``{file name: bytes}``, the colour image last (written last, it marks
    a complete frame). ``rgb`` ``(H, W, 3)`` linear radiance (:func:`encode_color` with ``color_encoding``);
    ``depth_mm`` / ``normals_cam`` (:func:`encode_depth` / :func:`encode_normals` with ``quantize``),
    ``occlusion`` / ``specular`` bool masks, ``objects`` uint8 object ids: each left out when None."""
    files = {}
    if depth_mm is not None:
        files["depth"] = tiff_bytes(encode_depth(depth_mm, quantize))
    if normals_cam is not None:
        files["normals"] = tiff_bytes(encode_normals(normals_cam, quantize))
    if occlusion is not None:
        files["occlusion"] = png_bytes(encode_mask(occlusion))
    if specular is not None:
        files["specular"] = png_bytes(encode_mask(specular))
    if objects is not None:
        ids = np.asarray(objects)
        if ids.dtype != np.uint8 or ids.ndim != 2:
            raise ValueError(f"objects: expected a (H, W) uint8 array of object ids, got {ids.dtype} {ids.shape}")
        files["objects"] = png_bytes(ids)
    files["color"] = png_bytes(encode_color(rgb, color_encoding))
    return {frame_name(index, kind): data for kind, data in files.items()}


# -- reading files -------------------------------------------------------------------------------------


def one_line(e: BaseException) -> str:
    """An exception's message on one line (library messages may span several)."""
    return " ".join(str(e).split()) or type(e).__name__


def read_bytes(path: Path, source: str | None = None) -> bytes:
    """A file's bytes; DataError naming ``source`` (default: the file name) when missing or unreadable."""
    source = source or Path(path).name
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise DataError(f"{source}: missing") from None
    except OSError as e:
        raise DataError(f"{source}: cannot read ({e.strerror or e})") from None


def read_text(path: Path, source: str | None = None) -> str:
    """A small UTF-8 text file (pose.txt, meta.json); DataError naming ``source`` when unreadable or not UTF-8."""
    source = source or Path(path).name
    try:
        return read_bytes(path, source).decode("utf-8")
    except UnicodeDecodeError as e:
        raise DataError(f"{source}: not UTF-8 text ({e.reason} at byte {e.start})") from None


def loads_json(text: str):
    """``json.loads`` that fails only with a one-line ValueError: nesting too deep for Python's parser (a
    ``[[[[...`` file) is "nested too deeply", never a RecursionError traceback."""
    import json

    try:
        return json.loads(text)
    except RecursionError:
        raise ValueError("nested too deeply") from None
    except ValueError as e:
        raise ValueError(one_line(e)) from None


def parse_json(text: str, source: str):
    """JSON text as Python objects; :class:`DataError` ``"SOURCE: not readable JSON (...)"`` otherwise."""
    try:
        return loads_json(text)
    except ValueError as e:
        raise DataError(f"{source}: not readable JSON ({e})") from None


def read_json(path: str | Path, source: str | None = None):
    """A JSON file, through the one reader every JSON file of the project goes through: :class:`DataError`
    naming ``source`` (default: the path) when missing, unreadable, not UTF-8, not JSON or nested too deeply."""
    source = source or str(path)
    return parse_json(read_text(Path(path), source), source)


def to_jsonable(x, finite: bool = False):
    """``x`` as plain JSON data, the one converter every JSON file the project writes goes through: a
    dataclass as the dict of its fields, dict keys as strings, tuples and lists as lists, paths as strings,
    numpy scalars as Python numbers and arrays as nested lists; with ``finite``, a non-finite Python float
    is None (JSON has no NaN). Everything else is returned as it is."""
    import dataclasses
    import math

    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: to_jsonable(getattr(x, f.name), finite) for f in dataclasses.fields(x)}
    if isinstance(x, dict):
        return {str(k): to_jsonable(v, finite) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v, finite) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if finite and isinstance(x, float) and not math.isfinite(x):
        return None
    return x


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


def _check_decoded(img, source: str, kind: str, nbytes: int) -> np.ndarray:
    if not isinstance(img, np.ndarray) or img.ndim < 2 or img.size == 0:
        shape = getattr(img, "shape", None)
        raise DataError(f"{source}: not a readable {kind} (no image in it: decoded shape {shape}, {nbytes} bytes)")
    return img


def read_png(path: Path, source: str | None = None) -> np.ndarray:
    """Decode a PNG as stored (colour converted to RGB order); DataError on a missing or corrupt file."""
    import cv2

    source = source or Path(path).name
    data = np.frombuffer(read_bytes(path, source), dtype=np.uint8)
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
    import tifffile

    source = source or Path(path).name
    data = read_bytes(path, source)
    if not data:
        raise DataError(f"{source}: empty file")
    try:
        img = tifffile.imread(io.BytesIO(data))
    except Exception as e:  # tifffile raises several types (ValueError, TiffFileError, struct.error, KeyError, ...)
        if "imagecodecs" in str(e):
            import cv2

            img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
            if img is not None and img.ndim >= 2 and img.size:
                return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 and img.shape[2] == 3 else img
            raise DataError(f"{source}: compressed TIFF that neither tifffile (without imagecodecs: {one_line(e)}) nor "
                            "OpenCV could decode (truncated or corrupt?)") from None
        raise DataError(f"{source}: not a readable TIFF (truncated or corrupt: {one_line(e)})") from None
    return _check_decoded(img, source, "TIFF", len(data))


def read_mesh(path: Path, source: str | None = None):
    """A triangle mesh file of a sequence (``coverage_mesh.obj``, simlab's ``colon.ply``) as a
    ``trimesh.Trimesh``, vertices as stored; DataError naming ``source`` (default: the path) when
    unreadable, empty or not triangles."""
    import trimesh

    source = source or str(path)
    try:
        m = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # noqa: BLE001 - trimesh raises many types on bad files
        raise DataError(f"{source}: not a readable mesh ({type(e).__name__}: {e})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise DataError(f"{source}: empty or not a triangle mesh")
    return m


def read_color(path: Path, source: str | None = None, encoding: str | None = None) -> np.ndarray:
    """``NNNN_color.png`` -> float32 ``(H, W, 3)`` RGB in [0, 1] (:func:`decode_color`: as stored, or linear for 'srgb')."""
    return decode_color(read_png(path, source), source or Path(path).name, encoding)


def read_depth(path: Path, source: str | None = None, reading: str = "as-stored") -> tuple[np.ndarray, np.ndarray]:
    """``NNNN_depth.tiff`` -> (z-depth mm ``(H, W)`` float32, valid ``(H, W)`` bool); ``reading``: :func:`decode_depth`."""
    return decode_depth(read_tiff(path, source), source or Path(path).name, reading)


def read_normals(path: Path, source: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``NNNN_normals.tiff`` -> (unit normals ``(H, W, 3)`` float32, valid ``(H, W)`` bool)."""
    return decode_normals(read_tiff(path, source), source or Path(path).name)


def read_mask(path: Path, source: str | None = None) -> np.ndarray:
    """``NNNN_occlusion.png`` / ``NNNN_specular.png`` -> bool ``(H, W)``."""
    return decode_mask(read_png(path, source), source or Path(path).name)


def read_objects(path: Path, source: str | None = None) -> np.ndarray:
    """``NNNN_objects.png`` -> uint8 ``(H, W)`` object ids (0 = no hit; meta.json ``objects`` names them)."""
    return decode_objects(read_png(path, source), source or Path(path).name)
