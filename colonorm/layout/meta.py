"""``meta.json``: what a sequence folder records besides the C3VD files (simlab writes it; real C3VD has none).

The entries every reader relies on (:func:`meta_entries` writes them, the ``meta_*`` readers read them):

| key               | value                                                                               |
|-------------------|-------------------------------------------------------------------------------------|
| ``n_frames``      | number of frames                                                                    |
| ``intrinsics``    | the camera, :meth:`colonorm.layout.cameras.Camera.to_meta` (``camera_from_meta``)    |
| ``color_encoding``| 'linear' or 'srgb': what the 8-bit colour values are (default 'linear')            |
| ``view_type``     | (optional) one label per frame from :data:`VIEW_TYPES`                               |
| ``light``         | (optional) :func:`light_entry`: profile, mu, intensity, offset_mm, cutoff_deg        |
| ``objects``       | (optional, with ``NNNN_objects.png``) id -> ``{"name", "tissue"}`` of each class of shape |
| ``units``, ``camera_frame``, ``pose_format``, ``depth_encoding``, ``normal_encoding`` | for people  |

A writer adds its own entries (simlab: ``format``, ``complete``, ``config``, ``seed``, versions, ...);
readers ignore what they do not know. Pure numpy / json; errors are :class:`DataError` naming the file.
"""

from __future__ import annotations

from pathlib import Path

from colonorm.layout.cameras import Camera, CameraError, camera_from_meta
from colonorm.layout.codecs import COLOR_ENCODINGS, DEPTH_RANGE_MM, DataError, parse_json, read_text

META_FILE = "meta.json"
KNOWN_VIEW_TYPES = ("barrel", "enface", "transition")
"""The view types simlab's trajectories label frames with."""
VIEW_TYPES = KNOWN_VIEW_TYPES + ("unknown",)
"""Every label a reader accepts ('unknown': real C3VD, or a sequence without labels)."""
LIGHT_PROFILES = ("cos", "exp")
"""The spot light's angular profiles (``light.profile``), with :data:`LIGHT_FORMULAS`."""
LIGHT_FORMULAS = {"cos": "cos(theta)^mu / d^2", "exp": "exp(-mu (1 - cos theta)) / d^2"}
FOLDS_FORMAT = "colonorm-folds"
"""The ``format`` of a ``folds.json`` (written by simlab's data sets and colonorm, read by colonorm)."""
UNITS = {"length": "mm", "depth": "z-depth, mm", "angles": "degrees in config, radians in code"}
CAMERA_FRAME = "OpenCV: +x right, +y down, +z forward; pixel centres at integer coordinates"
POSE_FORMAT = "pose.txt: world_T_cam (camera to world), 16 values column-major, translation at 12-14, mm"


def light_entry(profile: str, mu: float, intensity: float, offset_mm, cutoff_deg: float) -> dict:
    """``meta.json``'s ``light``: the spot light at the camera (plus ``offset_mm``), ``profile`` in :data:`LIGHT_PROFILES`."""
    return {"profile": profile, "mu": mu, "intensity": intensity, "offset_mm": list(offset_mm), "cutoff_deg": cutoff_deg,
            "formula": LIGHT_FORMULAS[profile]}


def meta_entries(camera: Camera, n_frames: int, color_encoding: str = "linear", view_types=None, quantize: str = "round",
                 normals: str | None = None, light: dict | None = None) -> dict:
    """The layout's entries of a ``meta.json``, in the order they are written (the module table).

    ``quantize`` ('round' or 'truncate') and ``normals`` (e.g. 'flat face') describe the encodings in
    words; ``view_types`` (one label per frame) and ``light`` (:func:`light_entry`) are written when given.
    """
    q = "floor" if quantize == "truncate" else "round"
    kind = f"{normals} normals, " if normals else ""
    out = {
        "n_frames": int(n_frames),
        "units": dict(UNITS),
        "camera_frame": CAMERA_FRAME,
        "pose_format": POSE_FORMAT,
        "depth_encoding": f"uint16 {q}(65535 * clip(z_mm / {DEPTH_RANGE_MM:g}, 0, 1)); 0 = no hit",
        "normal_encoding": f"uint16 x3 {q}(65535 * (n + 1) / 2), {kind}camera frame, facing the camera",
        "color_encoding": color_encoding,
        "intrinsics": camera.to_meta(),
    }
    if light is not None:
        out["light"] = light
    if view_types is not None:
        out["view_type"] = list(view_types)
    return out


def read_meta(path: str | Path, source: str = META_FILE) -> dict:
    """A ``meta.json`` as a dict; :class:`DataError` naming ``source`` when unreadable, not UTF-8, not JSON
    or not a JSON object."""
    meta = parse_json(read_text(Path(path), source), source)
    if not isinstance(meta, dict):
        raise DataError(f"{source}: expected a JSON object, got {type(meta).__name__}")
    return meta


def meta_color_encoding(meta: dict, source: str = META_FILE, default: str = "linear") -> str:
    """``color_encoding`` ('linear' or 'srgb'; ``default`` when absent); DataError naming ``source`` otherwise."""
    enc = meta.get("color_encoding", default)
    if enc not in COLOR_ENCODINGS:
        raise DataError(f"{source}: color_encoding: expected 'linear' or 'srgb', got {enc!r}")
    return enc


def meta_view_types(meta: dict, n_frames: int, source: str = META_FILE) -> tuple[str, ...]:
    """``view_type``: ``n_frames`` labels from :data:`VIEW_TYPES` ('unknown' each when absent)."""
    vt = meta.get("view_type")
    if vt is None:
        return ("unknown",) * n_frames
    if not isinstance(vt, list) or len(vt) != n_frames:
        raise DataError(f"{source}: view_type: expected a list of {n_frames} labels (one per frame), got "
                        f"{len(vt) if isinstance(vt, list) else type(vt).__name__}")
    if any(v not in VIEW_TYPES for v in vt):
        bad = sorted({str(v) for v in vt if v not in VIEW_TYPES})
        raise DataError(f"{source}: view_type: unknown labels {bad} (expected {VIEW_TYPES})")
    return tuple(vt)


def meta_camera(meta: dict, source: str = META_FILE) -> Camera:
    """The camera of ``intrinsics`` (:func:`camera_from_meta`); DataError naming ``source`` when absent or bad."""
    if "intrinsics" not in meta:
        raise DataError(f"{source}: no 'intrinsics' entry (expected the camera model and its parameters)")
    try:
        return camera_from_meta(meta["intrinsics"], source)
    except CameraError as e:
        raise DataError(str(e)) from None


COLON_OBJECT_ID = 1
"""The colon wall's id in ``NNNN_objects.png``: the tissue when meta.json has no ``objects`` entry."""


def meta_tissue_ids(meta: dict | None, source: str = META_FILE) -> tuple[int, ...]:
    """The object ids that are tissue: the ``objects`` entries with ``"tissue": true`` (without the entry,
    or without meta.json: the colon's id 1 alone); DataError naming ``source`` when the entry is malformed."""
    objects = (meta or {}).get("objects")
    if objects is None:
        return (COLON_OBJECT_ID,)
    ok = isinstance(objects, dict) and all(
        isinstance(k, str) and k.isdigit() and 1 <= int(k) <= 255 and isinstance(v, dict) and isinstance(v.get("tissue"), bool)
        for k, v in objects.items())
    if not ok:
        raise DataError(f"{source}: objects: expected {{id (1-255): {{\"name\": ..., \"tissue\": true or false}}}}, got "
                        f"{json.dumps(objects)[:120]}")
    return tuple(sorted(int(k) for k, v in objects.items() if v["tissue"]))
