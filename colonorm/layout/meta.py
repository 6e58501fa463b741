"""``meta.json``: what a sequence folder records besides the C3VD files (simlab writes it; real C3VD has none).

The entries every reader relies on (:func:`meta_entries` writes them, the ``meta_*`` readers read them):

| key               | value                                                                               |
|-------------------|-------------------------------------------------------------------------------------|
| ``n_frames``      | number of frames                                                                    |
| ``intrinsics``    | the camera, :meth:`colonorm.layout.cameras.Camera.to_meta` (``camera_from_meta``)    |
| ``color_encoding``| what the 8-bit colour values are: a curve of :data:`RESPONSE_CURVES` or 'unknown' (default 'linear') |
| ``sensor``        | (optional) simlab's camera pipeline: ``active``, ``response`` (the curve and its parameters), ``settings``, ``frames_file`` |
| ``view_type``     | (optional) one label per frame from :data:`VIEW_TYPES`                               |
| ``light``         | (optional) :func:`light_entry`: profile, mu, intensity, offset_mm, cutoff_deg        |
| ``objects``       | (optional, with ``NNNN_objects.png``) id -> ``{"name", "tissue"}`` of each class of shape |
| ``units``, ``camera_frame``, ``pose_format``, ``depth_encoding``, ``normal_encoding`` | for people  |

A writer adds its own entries (simlab: ``format``, ``complete``, ``config``, ``seed``, versions, ...);
readers ignore what they do not know. Pure numpy / json; errors are :class:`DataError` naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colonorm.layout.cameras import Camera, CameraError, camera_from_meta
from colonorm.layout.codecs import DEPTH_RANGE_MM, RESPONSE_CURVES, DataError, loads_json, parse_json, read_text, response_decode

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


COLOR_READINGS = RESPONSE_CURVES + ("unknown",)
"""Every ``color_encoding`` a reader accepts: a response curve, or 'unknown' (real C3VD, clinical video)."""
SENSOR_FRAMES_FILE = "sensor_frames.jsonl"
"""simlab's per-frame camera record (``sensor.frames_file``): one JSON object a line, ``frame``, ``gain``, ..."""


def meta_color_encoding(meta: dict, source: str = META_FILE, default: str = "linear") -> str:
    """``color_encoding`` (one of :data:`COLOR_READINGS`; ``default`` when absent); DataError naming ``source`` otherwise."""
    enc = meta.get("color_encoding", default)
    if enc not in COLOR_READINGS:
        raise DataError(f"{source}: color_encoding: expected one of {', '.join(COLOR_READINGS)}, got {enc!r}")
    return enc


def meta_response(meta: dict, source: str = META_FILE, default: str = "linear") -> dict:
    """The curve of the colour values, ``{"curve": ..., "gamma": ..., "table": [...]}`` (the parameters a curve
    needs, from ``sensor.response``); ``curve`` is :func:`meta_color_encoding`'s; DataError when a parameter is bad."""
    enc = meta_color_encoding(meta, source, default)
    out = {"curve": enc}
    if enc not in ("gamma", "table"):
        return out
    entry = meta.get("sensor", {}).get("response", {}) if isinstance(meta.get("sensor"), dict) else {}
    key = enc
    value = entry.get(key) if isinstance(entry, dict) else None
    if enc == "gamma" and not (isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0):
        raise DataError(f"{source}: sensor.response.gamma: expected a number > 0 for color_encoding 'gamma', got {value!r}")
    if enc == "table" and not (isinstance(value, list) and len(value) >= 2 and all(isinstance(v, (int, float)) for v in value)
                               and all(b > a for a, b in zip(value, value[1:]))):
        raise DataError(f"{source}: sensor.response.table: expected a strictly increasing list of >= 2 numbers, got {value!r}")
    out[key] = value
    return out


def linearize_color(rgb, response: dict, unknown: str = "linear"):
    """Colour values in [0, 1] (``(..., 3)``, as stored) -> linear values (float32) by ``response``
    (:func:`meta_response`); 'unknown' is read as the curve ``unknown`` (its parameters' defaults)."""
    curve = response["curve"] if response["curve"] != "unknown" else unknown
    if curve == "linear":
        return np.asarray(rgb, dtype=np.float32)
    return response_decode(rgb, curve, response.get("gamma", 2.2), response.get("table", ())).astype(np.float32)


def read_sensor_frames(path: str | Path, n_frames: int, source: str = SENSOR_FRAMES_FILE) -> list[dict]:
    """The per-frame camera records of ``path`` (``sensor_frames.jsonl``), one dict per frame in order;
    DataError naming ``source`` when unreadable, a frame is missing, or a ``gain`` is not a number > 0."""
    recs = {}
    for k, line in enumerate(read_text(Path(path), source).splitlines()):
        try:
            rec = loads_json(line)
        except ValueError as e:
            raise DataError(f"{source}: line {k + 1}: not JSON ({e})") from None
        if not isinstance(rec, dict) or not isinstance(rec.get("frame"), int):
            raise DataError(f"{source}: line {k + 1}: expected an object with an integer 'frame'")
        g = rec.get("gain")
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not g > 0:
            raise DataError(f"{source}: line {k + 1}: gain: expected a number > 0, got {g!r}")
        recs[rec["frame"]] = rec
    missing = [i for i in range(n_frames) if i not in recs]
    if missing:
        raise DataError(f"{source}: no record of frame {missing[0]} ({len(missing)} of {n_frames} frames missing)")
    return [recs[i] for i in range(n_frames)]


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
                        f"{str(objects)[:120]}")
    return tuple(sorted(int(k) for k, v in objects.items() if v["tissue"]))
