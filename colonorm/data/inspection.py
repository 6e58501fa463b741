"""``colonorm inspect``: validate a sequence folder file by file and summarise it.

Unlike :func:`colonorm.data.open_sequence`, which stops at the structural problems, the inspection
decodes every file and collects every problem (missing or truncated files, wrong bit depths or
sizes, bad pose lines, an unknown camera model, ...), each naming its file.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from colonorm.layout.cameras import CAMERA_CLASSES, Camera
from colonorm.data.c3vd import (
    DEPTH_RANGE_MM,
    SENSOR_FRAMES_FILE,
    DataError,
    decode_color,
    decode_depth,
    decode_mask,
    decode_normals,
    read_png,
    read_sensor_frames,
    read_tiff,
    scan_sequence,
)
from colonorm.layout import decode_objects


@dataclass
class SequenceReport:
    """What :func:`inspect_sequence` found in one sequence folder."""

    path: str
    """The folder inspected."""
    n_frames: int = 0
    """Frames expected (from the file numbers and pose.txt)."""
    width: int | None = None
    """Image width in pixels (from the first colour frame)."""
    height: int | None = None
    """Image height in pixels."""
    camera_model: str | None = None
    """'pinhole' or 'omni'."""
    camera_source: str | None = None
    """Where the intrinsics came from ('meta.json', the C3VD calibration, ...)."""
    camera: dict | None = None
    """The intrinsics as meta.json would hold them."""
    color_encoding: str = "unknown"
    """'linear', 'srgb', 'gamma', 'table' (simlab) or 'unknown' (real C3VD)."""
    sensor: dict | None = None
    """simlab's camera pipeline (meta.json's ``sensor``): active, response, settings; None where none is recorded."""
    sensor_gain_range: list | None = None
    """Smallest and largest exposure gain recorded per frame (sensor_frames.jsonl)."""
    kinds: list = field(default_factory=list)
    """Per-frame files present (color, depth, normals, occlusion, specular, objects)."""
    depth_min_mm: float | None = None
    """Smallest valid depth over all frames (mm)."""
    depth_median_mm: float | None = None
    """Median valid depth over all frames (mm)."""
    depth_max_mm: float | None = None
    """Largest valid depth over all frames (mm)."""
    depth_valid_fraction: float | None = None
    """Fraction of pixels with valid depth (not 0, not 65535)."""
    normals_facing_fraction: float | None = None
    """Fraction of valid normals that face the camera (n . ray < 0), as the convention requires."""
    path_length_mm: float | None = None
    """Length of the camera path (sum of the steps between frames)."""
    median_step_mm: float | None = None
    """Median camera translation between consecutive frames."""
    view_types: dict = field(default_factory=dict)
    """Count of frames per view type."""
    problems: list = field(default_factory=list)
    """Every problem found, each naming its file; empty when the sequence is usable."""
    warnings: list = field(default_factory=list)
    """Things that look wrong but do not stop the loader."""

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict:
        return asdict(self)

    def format(self) -> str:
        """A human-readable summary, one field per line."""
        lines = [f"sequence   {self.path}"]
        if self.n_frames:
            lines.append(f"frames     {self.n_frames} (0000-{self.n_frames - 1:04d})"
                         + (f", {self.width}x{self.height}" if self.width else "") + f", colour {self.color_encoding}")
        if self.camera_model:
            lines.append(f"camera     {self.camera_model} ({self.camera_source}): {_camera_text(self.camera)}")
        lines.append(f"files      {', '.join(self.kinds) or 'none'}")
        lines.append(f"sensor     {sensor_text(self.sensor, self.sensor_gain_range)}")
        if self.depth_median_mm is not None:
            lines.append(f"depth      {self.depth_min_mm:.2f}-{self.depth_max_mm:.2f} mm (median {self.depth_median_mm:.2f}), "
                         f"valid {100 * self.depth_valid_fraction:.1f} % of pixels")
        if self.normals_facing_fraction is not None:
            lines.append(f"normals    {100 * self.normals_facing_fraction:.1f} % facing the camera")
        if self.path_length_mm is not None:
            lines.append(f"poses      path {self.path_length_mm:.1f} mm, median step {self.median_step_mm:.2f} mm")
        if self.view_types:
            lines.append("views      " + ", ".join(f"{k} {v}" for k, v in self.view_types.items()))
        for w in self.warnings:
            lines.append(f"warning    {w}")
        if self.problems:
            lines.append(f"problems   {len(self.problems)}:")
            lines += [f"  - {p}" for p in self.problems]
        else:
            lines.append("problems   none")
        return "\n".join(lines)


def sensor_text(sensor: dict | None, gains: list | None = None) -> str:
    """One line of a sequence's camera pipeline: the settings that change anything, and the recorded gains."""
    if not isinstance(sensor, dict):
        return "none recorded (values as stored)"
    s = sensor.get("settings") if isinstance(sensor.get("settings"), dict) else {}
    resp = sensor.get("response") if isinstance(sensor.get("response"), dict) else {}
    parts = [f"response {resp.get('curve', s.get('response', '?'))}" + (f" {resp['gamma']:g}" if "gamma" in resp else "")]
    if s.get("exposure") == "auto":
        parts.append(f"auto exposure ({s.get('agc_metric')} to {s.get('agc_target')}, time constant {s.get('agc_time_constant_frames')} "
                     f"frames, gain {s.get('agc_gain_min')}-{s.get('agc_gain_max')})")
    elif s.get("gain", 1.0) != 1.0:
        parts.append(f"gain {s.get('gain')}")
    if s.get("full_well_e"):
        parts.append(f"noise (full well {s['full_well_e']:g} e-, read {s.get('read_noise_e', 0):g} e-)")
    if s.get("vignetting", "none") != "none":
        parts.append(f"vignetting {s['vignetting']}" + (f" {s.get('vignetting_poly')}" if s["vignetting"] == "poly" else ""))
    if s.get("shutter"):
        parts.append(f"motion blur (shutter {s['shutter']:g}, {s.get('blur_samples')} sub-frames)")
    if s.get("light_rgb", [1, 1, 1]) != [1.0, 1.0, 1.0]:
        parts.append(f"light rgb {s['light_rgb']}")
    if s.get("flicker"):
        parts.append(f"flicker {s['flicker']:g}")
    text = ("active: " if sensor.get("active") else "off: ") + ", ".join(parts)
    if gains:
        text += f"; recorded gain {gains[0]:.3g}-{gains[1]:.3g}"
    return text


def _sensor_summary(scan, rep: "SequenceReport") -> None:
    """``rep.sensor`` and ``rep.sensor_gain_range`` from the scan's meta.json and sensor_frames.jsonl (problems named)."""
    sensor = scan.meta.get("sensor") if isinstance(scan.meta, dict) else None
    rep.sensor = sensor if isinstance(sensor, dict) else None
    if rep.sensor is None or not rep.sensor.get("active"):
        return
    path = scan.root / SENSOR_FRAMES_FILE
    if not path.is_file():
        rep.problems.append(f"{SENSOR_FRAMES_FILE}: missing (meta.json says the camera pipeline was active)")
        return
    try:
        gains = [r["gain"] for r in read_sensor_frames(path, scan.n_frames)]
    except DataError as e:
        rep.problems.append(str(e))
        return
    if gains:
        rep.sensor_gain_range = [float(min(gains)), float(max(gains))]


def _camera_text(c: dict | None) -> str:
    if not c:
        return ""
    return CAMERA_CLASSES[c["model"]].meta_text(c)


def inspect_sequence(root: str | Path, camera: Camera | None = None, decode: bool = True, progress: bool = False,
                     kinds: tuple[str, ...] | None = None) -> SequenceReport:
    """Check a sequence folder and summarise it; ``decode=False`` skips decoding the images, ``kinds`` decodes
    only the frames of those kinds (e.g. ``("depth",)``)."""
    scan = scan_sequence(root, camera)
    rep = SequenceReport(path=str(root), n_frames=scan.n_frames, problems=list(scan.problems), warnings=list(scan.warnings),
                         color_encoding=scan.color_encoding, kinds=list(scan.kinds))
    if scan.size:
        rep.width, rep.height = scan.size
    if scan.camera is not None:
        rep.camera_model, rep.camera_source, rep.camera = scan.camera.model, scan.camera_source, scan.camera.to_meta()
    rep.view_types = dict(Counter(scan.view_types))
    _sensor_summary(scan, rep)
    good = [p for p in scan.poses if p is not None]
    if len(good) >= 2 and len(good) == len(scan.poses):
        steps = np.linalg.norm(np.diff(np.stack(good)[:, :3, 3], axis=0), axis=1)
        rep.path_length_mm, rep.median_step_mm = float(steps.sum()), float(np.median(steps))
        if np.median(steps) < 1e-3:
            rep.warnings.append(f"the camera barely moves (median step {np.median(steps):.2g} mm): poses in metres?")
    if decode and scan.size is not None:
        _decode_all(scan, rep, progress, kinds)
    return rep


def depth_frame_problems(root: str | Path) -> list[str]:
    """What :func:`inspect_sequence` reports about the depth frames of a sequence folder (each decoded, its
    size compared with the colour frames'): one line per broken frame, empty when all read."""
    rep = inspect_sequence(root, decode=True, kinds=("depth",))
    return [p for p in rep.problems if "_depth." in p.split(":", 1)[0]]


def _decode_all(scan, rep: SequenceReport, progress: bool, kinds: tuple[str, ...] | None = None) -> None:
    from tqdm import tqdm

    W, H = scan.size
    rays = scan.camera.pixel_rays()[0].astype(np.float32) if scan.camera is not None and (scan.camera.width, scan.camera.height) == (W, H) else None
    hist = np.zeros(65536, dtype=np.int64)
    n_pixels = n_normals = n_facing = 0
    decoders = {
        "color": lambda name: decode_color(read_png(scan.root / name), name),
        "depth": lambda name: decode_depth(read_tiff(scan.root / name), name),
        "normals": lambda name: decode_normals(read_tiff(scan.root / name), name),
        "occlusion": lambda name: decode_mask(read_png(scan.root / name), name),
        "specular": lambda name: decode_mask(read_png(scan.root / name), name),
        "objects": lambda name: decode_objects(read_png(scan.root / name), name),
    }
    reported = {p.split(":", 1)[0] for p in rep.problems}  # one problem per file is enough
    for i in tqdm(range(scan.n_frames), desc=f"inspect {scan.root.name}", unit="frame", disable=not progress, dynamic_ncols=True):
        depth_valid = None
        for kind in scan.kinds:
            if kinds is not None and kind not in kinds:
                continue
            name = scan.files.get((i, kind))
            if name is None or name in reported:
                continue  # already reported (missing, or a bad header)
            try:
                if kind == "depth":
                    raw = read_tiff(scan.root / name)
                    decode_depth(raw, name)
                    out = raw
                else:
                    out = decoders[kind](name)
            except DataError as e:
                rep.problems.append(str(e))
                continue
            arr = out[0] if isinstance(out, tuple) else out
            if arr.shape[:2] != (H, W):
                rep.problems.append(f"{name}: {arr.shape[1]}x{arr.shape[0]} pixels, expected {W}x{H} like the colour frames")
                continue
            if kind == "depth":
                depth_valid = (arr > 0) & (arr < 65535)
                hist += np.bincount(arr[depth_valid], minlength=65536)
                n_pixels += arr.size
            elif kind == "normals" and rays is not None:
                n, nvalid = out
                m = nvalid if depth_valid is None else nvalid & depth_valid
                n_normals += int(m.sum())
                n_facing += int((np.sum(n[m] * rays[m], axis=-1) < 0).sum())
    total = int(hist.sum())
    if total:
        scale = DEPTH_RANGE_MM / 65535.0
        nz = np.flatnonzero(hist)
        cum = np.cumsum(hist)
        rep.depth_min_mm, rep.depth_max_mm = float(nz[0] * scale), float(nz[-1] * scale)
        rep.depth_median_mm = float(np.searchsorted(cum, (total + 1) // 2) * scale)
        rep.depth_valid_fraction = total / n_pixels
    elif n_pixels:
        rep.depth_valid_fraction = 0.0
        rep.warnings.append("no valid depth in any frame (all 0 or 65535)")
    if n_normals:
        rep.normals_facing_fraction = n_facing / n_normals
        if rep.normals_facing_fraction < 0.95:
            rep.warnings.append(f"only {100 * rep.normals_facing_fraction:.1f} % of the normals face the camera "
                                "(expected unit normals in the OpenCV camera frame, +z forward, facing the camera)")


def write_report(path: str | Path, report: SequenceReport) -> None:
    """The report as JSON, written atomically."""
    from colonorm.files import atomic_write_text

    atomic_write_text(path, json.dumps(report.to_dict(), indent=2, default=_json_default))


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    raise TypeError(type(x).__name__)
