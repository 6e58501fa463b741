"""Reading sequences in the C3VD layout (post 05/2023 revision): real C3VD and simlab output alike.

One flat folder per sequence: ``NNNN_color.png``, ``NNNN_depth.tiff``, ``NNNN_normals.tiff``,
``NNNN_occlusion.png`` (and simlab's optional ``NNNN_specular.png`` and ``NNNN_objects.png``),
``pose.txt`` and simlab's optional ``meta.json``. A sequence with ``NNNN_objects.png`` (a scene with
fluid or bubbles) gives each frame its object ids and a tissue mask (the ids that meta.json's
``objects`` marks as tissue; the colon's id 1 without it); without the file every hit is tissue. The files, their encodings, naming, the codecs and readers, ``pose.txt``,
``meta.json`` and the cameras are the format layer's (:mod:`colonorm.layout`, the one implementation
simlab writes with); this module re-exports those names and adds the sequence reader
(:func:`scan_sequence`, :func:`open_sequence`, :class:`Sequence`, :class:`Frame`) and a writer
(:func:`write_sequence`, e.g. for predictions).

Real C3VD has no ``meta.json``: its camera is then the Olympus CF-HQ190L calibration (docs/METHOD.md
section 6; 1350 x 1080), rescaled to the images' size, with the stretch matrix read as C3VD's
ground-truth renderer reads it (``affine_convention='c3vd-renderer'``, see :mod:`colonorm.layout.cameras`):
read from C3VD's published values file when the sequence folder, its parent (the data root) or
``cfhq190l_omnidirectional_params/`` beside it holds one (:func:`c3vd_calibration_path`), else the same
values built in.
That renderer (DurrLab/C3VD ``render/Render.cu``) stores flat face normals and truncates depth and
normals to uint16 (``floor``, not ``round``); the decoders are the same for both, the truncated values
lie half a step (0.76 um of depth) low on average, far below the data's own accuracy (the
``'half-code'`` depth reading of :func:`colonorm.layout.codecs.decode_depth` adds it back). Where a ray
hits nothing it writes the normal ``vec3(-1)`` (0 on all channels), which reads as "no normal".

Depth is decoded to z-depth in mm with 0 and 65535 marked invalid (and 0 there); normals to unit
vectors in the OpenCV camera frame (0 where the stored vector is not unit). Every error names the
file and says what was expected and what came.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colonorm.files import atomic_write_bytes
from colonorm.layout import (  # noqa: F401  (the format layer; re-exported under colonorm.data's names)
    DEPTH_RANGE_MM,
    DEPTH_READINGS,
    FRAME_RE,
    KIND_EXT,
    OPTIONAL_KINDS,
    REQUIRED_KINDS,
    SENSOR_FRAMES_FILE,
    VIEW_TYPES,
    DataError,
    decode_color,
    decode_depth,
    decode_mask,
    decode_normals,
    encode_depth,
    encode_normals,
    format_poses,
    frame_files,
    frame_name,
    meta_camera,
    meta_color_encoding,
    meta_entries,
    meta_response,
    meta_tissue_ids,
    meta_view_types,
    parse_frame_name,
    parse_poses,
    png_size,
    read_color,
    read_depth,
    read_mask,
    read_meta,
    read_normals,
    read_objects,
    read_png,
    read_pose_lines,
    read_sensor_frames,
    read_text,
    read_tiff,
)
from colonorm.layout.cameras import C3VD_CALIBRATION_FILE, Camera, c3vd_camera, parse_c3vd_calibration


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
    objects: np.ndarray | None = None
    """(H, W) uint8 object id of the first surface hit, 0 = none (simlab scenes with fluid or bubbles only)."""
    tissue: np.ndarray | None = None
    """(H, W) bool: the first surface hit is tissue (with ``objects``; None: every hit is tissue)."""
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
    response: dict = field(default_factory=lambda: {"curve": "unknown"})
    problems: list = field(default_factory=list)
    warnings: list = field(default_factory=list)


def _list_names(names: list[str], limit: int = 6) -> str:
    return ", ".join(names[:limit]) + (f" (and {len(names) - limit} more)" if len(names) > limit else "")


def _scan_files(s: _Scan, names: list[str]) -> None:
    """Record the frame files among ``names`` (sorted) in ``s.files[index, kind]``; wrong extensions and duplicates are problems."""
    for name in names:
        parsed = parse_frame_name(name)
        if parsed is None:
            continue
        idx, kind, ext = parsed
        if ext.startswith("tif") != (KIND_EXT[kind] == "tiff"):
            s.problems.append(f"{name}: expected {frame_name(idx, kind)} (C3VD stores {kind} as {KIND_EXT[kind].upper()})")
            continue
        if (idx, kind) in s.files:
            s.problems.append(f"{name}: frame {idx} has two {kind} files ({s.files[idx, kind]} and {name})")
            continue
        s.files[idx, kind] = name


def _scan_meta(s: _Scan) -> None:
    """Read simlab's optional ``meta.json`` into ``s.meta``."""
    if (s.root / "meta.json").is_file():
        try:
            s.meta = read_meta(s.root / "meta.json")
        except DataError as e:
            s.problems.append(str(e))


def _scan_poses(s: _Scan) -> int | None:
    """Read ``pose.txt`` into ``s.poses``; returns its number of pose lines (None when missing or unreadable)."""
    pose_path = s.root / "pose.txt"
    n_pose_lines = None
    if pose_path.is_file():
        try:
            s.poses, pose_problems = read_pose_lines(read_text(pose_path))
            s.problems += pose_problems
            n_pose_lines = len(s.poses)
        except DataError as e:
            s.problems.append(str(e))
    else:
        s.problems.append("pose.txt: missing (the C3VD layout has one world_T_cam line per frame)")
    return n_pose_lines


def _scan_frame_count(s: _Scan, names: list[str], n_pose_lines: int | None) -> None:
    """Set ``s.n_frames``: frames are numbered from 0000 up to the highest number found (else as many as pose.txt
    has lines), and pose.txt must have one line each."""
    indices = sorted({i for i, _ in s.files})
    if not any(k == "color" for _, k in s.files):
        s.problems.append("no NNNN_color.png frames found" + (f" (the folder holds {len(names)} entries)" if names else " (empty folder)"))
    n_files = (indices[-1] + 1) if indices else 0
    s.n_frames = n_files if n_files else (n_pose_lines or 0)
    if n_pose_lines is not None and n_files and n_pose_lines != n_files:
        s.problems.append(f"pose.txt: {n_pose_lines} pose{'s' if n_pose_lines != 1 else ''}, expected {n_files} "
                          f"(one line per frame, the frames are numbered 0000-{n_files - 1:04d})")


def _scan_missing(s: _Scan) -> None:
    """List missing files (the required kinds for every frame, an optional kind for all frames or none) and set ``s.kinds``."""
    N = s.n_frames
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


def _scan_size(s: _Scan) -> str | None:
    """Set ``s.size`` ``(W, H)`` from the first colour frame's PNG header; returns that file's name (None if no frame)."""
    first = next((s.files[i, "color"] for i in range(s.n_frames) if (i, "color") in s.files), None)
    if first is not None:
        try:
            w, h, depth, ctype = png_size(s.root / first)
            s.size = (w, h)
            if depth != 8 or ctype not in (2, 6):
                s.problems.append(f"{first}: expected an 8-bit RGB PNG, got bit depth {depth}, colour type {ctype}")
        except (DataError, OSError) as e:
            s.problems.append(str(e))
    return first


def _scan_camera(s: _Scan, camera: Camera | None, first: str | None) -> None:
    """Set ``s.camera`` and ``s.camera_source``: the given camera, else meta.json's, else the C3VD calibration scaled
    to the frames; a camera for another image size than the frames' (``first``, the first colour frame) is a problem."""
    if camera is not None:
        s.camera, s.camera_source = camera, "given"
    elif s.meta is not None:
        try:
            s.camera, s.camera_source = meta_camera(s.meta), "meta.json"
        except DataError as e:
            s.problems.append(str(e))
    elif s.size is not None:
        calib = c3vd_calibration_path(s.root)
        if calib is None:
            native = c3vd_camera()
            s.camera_source = ("C3VD calibration (Olympus CF-HQ190L, built in: docs/METHOD.md section 6; "
                               "C3VD renderer's affine convention)")
        else:
            try:
                native = parse_c3vd_calibration(read_text(calib, str(calib)), str(calib))
            except (DataError, ValueError) as e:
                s.problems.append(str(e))
                return
            s.camera_source = f"C3VD calibration file {calib} (C3VD renderer's affine convention, a1 dropped)"
        s.camera = native if (native.width, native.height) == s.size else native.resized(*s.size)
        if s.size != (native.width, native.height):
            s.camera_source += f", scaled from {native.width}x{native.height}"
            if abs(s.size[0] / s.size[1] - native.width / native.height) > 0.01:
                s.warnings.append(f"no meta.json and the frames are {s.size[0]}x{s.size[1]}, not the aspect of C3VD's "
                                  f"{native.width}x{native.height}: the calibration was scaled anisotropically")
    if s.camera is not None and s.size is not None and (s.camera.width, s.camera.height) != s.size:
        src = "meta.json: intrinsics are" if s.camera_source == "meta.json" else "the given camera is"
        s.problems.append(f"{src} for {s.camera.width}x{s.camera.height} images, the frames are {s.size[0]}x{s.size[1]} ({first})")


C3VD_CALIBRATION_FOLDER = "cfhq190l_omnidirectional_params"
"""The folder C3VD's calibration download (``cfhq190l_omnidirectional_params.zip``) unpacks to."""


def c3vd_calibration_path(root: Path) -> Path | None:
    """C3VD's calibration values file for the sequence folder ``root`` (which has no meta.json): the first of
    ``root/``, ``root/../`` and ``root/../cfhq190l_omnidirectional_params/`` that holds
    :data:`~colonorm.layout.cameras.C3VD_CALIBRATION_FILE`, else None (the built-in calibration is used)."""
    root = Path(root)
    for folder in (root, root.parent, root.parent / C3VD_CALIBRATION_FOLDER):
        if (folder / C3VD_CALIBRATION_FILE).is_file():
            return folder / C3VD_CALIBRATION_FILE
    return None


def _scan_frame_labels(s: _Scan) -> None:
    """Set the per-frame ``s.view_types`` ('unknown' without meta.json) and ``s.color_encoding`` from meta.json (simlab)."""
    s.view_types = ("unknown",) * s.n_frames
    if s.meta is not None:
        try:
            s.view_types = meta_view_types(s.meta, s.n_frames)
        except DataError as e:
            s.problems.append(str(e))
        try:
            s.color_encoding = meta_color_encoding(s.meta)
            s.response = meta_response(s.meta)
        except DataError as e:
            s.problems.append(str(e))
        if "objects" in s.kinds:
            try:
                meta_tissue_ids(s.meta)
            except DataError as e:
                s.problems.append(str(e))


def scan_sequence(root: str | Path, camera: Camera | None = None) -> _Scan:
    """Look at a sequence folder without decoding its images; every problem found is listed."""
    root = Path(root)
    s = _Scan(root=root)
    if not root.is_dir():
        s.problems.append(f"{root}: not a folder" if root.exists() else f"{root}: no such folder")
        return s
    names = sorted(p.name for p in root.iterdir())
    _scan_files(s, names)
    _scan_meta(s)
    n_pose_lines = _scan_poses(s)
    _scan_frame_count(s, names, n_pose_lines)
    _scan_missing(s)
    first = _scan_size(s)
    _scan_camera(s, camera, first)
    _scan_frame_labels(s)
    return s


class Sequence:
    """A sequence folder in the C3VD layout, opened with :func:`open_sequence`; frames decode on demand.

    Attributes: ``root``, ``name``, ``camera`` (native intrinsics), ``camera_source``, ``world_T_cam``
    ``(N, 4, 4)``, ``view_types`` (N labels), ``color_encoding`` ('linear', 'srgb', 'gamma', 'table' or
    'unknown' for real C3VD) with ``response`` (the curve and its parameters, :func:`meta_response`),
    ``kinds`` (the per-frame files present), ``meta`` (meta.json or None), ``light`` (meta.json's light
    entry or None), ``sensor`` (meta.json's camera pipeline entry or None; :meth:`frame_gains`).
    """

    def __init__(self, scan: _Scan, depth_reading: str = "as-stored"):
        if depth_reading not in DEPTH_READINGS:
            raise ValueError(f"depth_reading: expected one of {DEPTH_READINGS}, got {depth_reading!r}")
        self.depth_reading = depth_reading
        self.root = scan.root
        self.name = scan.root.name
        self.camera = scan.camera
        self.camera_source = scan.camera_source
        self.world_T_cam = np.stack(scan.poses) if scan.poses else np.zeros((0, 4, 4))
        self.view_types = scan.view_types
        self.color_encoding = scan.color_encoding
        self.response = scan.response
        self.sensor = scan.meta.get("sensor") if scan.meta else None
        self.kinds = scan.kinds
        self.meta = scan.meta
        self.light = scan.meta.get("light") if scan.meta else None
        self.tissue_ids = meta_tissue_ids(scan.meta) if self.has_objects else None
        self.size = scan.size
        self.warnings = list(scan.warnings)
        self._files = dict(scan.files)
        self._n = scan.n_frames
        self._fov = None

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        return f"Sequence({str(self.root)!r}, {self._n} frames, {self.size[0]}x{self.size[1]}, {self.camera.model})"

    def sensor_frames(self) -> list[dict] | None:
        """simlab's per-frame camera records (gain, brightness, flicker, noise seed; ``sensor_frames.jsonl``), or
        None when the sequence has none (an inactive pipeline, real C3VD, older renders: gain 1 throughout)."""
        entry = self.sensor if isinstance(self.sensor, dict) else {}
        if not entry.get("active") or not (self.root / SENSOR_FRAMES_FILE).is_file():
            return None
        return read_sensor_frames(self.root / SENSOR_FRAMES_FILE, self._n, f"{self.name}/{SENSOR_FRAMES_FILE}")

    def frame_gains(self) -> np.ndarray:
        """``(N,)`` float64: the exposure gain each frame was taken with (1 where none was recorded)."""
        recs = self.sensor_frames()
        return np.ones(self._n) if recs is None else np.array([r["gain"] for r in recs], dtype=np.float64)

    @property
    def has_specular(self) -> bool:
        return "specular" in self.kinds

    @property
    def has_objects(self) -> bool:
        """True when every frame has an object-id mask (``NNNN_objects.png``)."""
        return "objects" in self.kinds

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
            depth, valid = read_depth(self.path(index, "depth"), src("depth"), self.depth_reading)
            normals, nvalid = read_normals(self.path(index, "normals"), src("normals"))
            out.update(depth_mm=check("depth", depth), depth_valid=valid, normals_cam=check("normals", normals),
                       normals_valid=nvalid, occlusion=check("occlusion", read_mask(self.path(index, "occlusion"), src("occlusion"))))
            if self.has_specular:
                out["specular"] = check("specular", read_mask(self.path(index, "specular"), src("specular")))
            if self.has_objects:
                out["objects"] = check("objects", read_objects(self.path(index, "objects"), src("objects")))
                out["tissue"] = np.isin(out["objects"], self.tissue_ids)
        return Frame(**out)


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
    if root.is_dir() and any(FRAME_RE.match(p.name) for p in root.iterdir()):
        raise DataError(f"{root}: already holds frames; write to an empty folder")
    root.mkdir(parents=True, exist_ok=True)
    occlusion = np.zeros((n, H, W), dtype=bool) if occlusion is None else occlusion
    for i in range(n):
        files = frame_files(i, rgb[i], None if depth_mm is None else depth_mm[i], None if normals_cam is None else normals_cam[i],
                            occlusion[i], None if specular is None else specular[i])  # rgb as stored: "linear" writes it as is
        for name, data in files.items():  # colour last: it marks a complete frame
            atomic_write_bytes(root / name, data)
    atomic_write_bytes(root / "pose.txt", format_poses(poses).encode())
    if camera is not None:
        meta = {"format": "colonorm-c3vd", **meta_entries(camera, n, color_encoding, view_types)}
        atomic_write_bytes(root / "meta.json", json.dumps(meta, indent=2).encode())
    return root


def open_sequence(root: str | Path, camera: Camera | None = None, depth_reading: str = "as-stored") -> Sequence:
    """Open a C3VD-layout sequence folder; raises :class:`DataError` listing the problems found.

    The camera comes from ``camera`` if given, else from ``meta.json`` (simlab), else the C3VD
    calibration rescaled to the images. Images are decoded lazily by :meth:`Sequence.read_frame`;
    ``colonorm inspect`` decodes every file. ``depth_reading``: how depth codes become mm
    (:func:`colonorm.layout.codecs.decode_depth`: ``'as-stored'``, the default, or ``'half-code'``,
    the unbiased reading of truncated depth such as real C3VD's).
    """
    scan = scan_sequence(root, camera)
    if scan.problems:
        n = len(scan.problems)
        shown = "; ".join(scan.problems[:8]) + (f"; ... ({n - 8} more)" if n > 8 else "")
        raise DataError(f"{scan.root}: {n} problem{'s' if n > 1 else ''}: {shown} (colonorm inspect {scan.root} lists all)")
    return Sequence(scan, depth_reading)


__all__ = [
    "DEPTH_RANGE_MM", "VIEW_TYPES", "DataError", "Frame", "Sequence", "decode_color", "decode_depth", "decode_mask",
    "decode_normals", "encode_depth", "encode_normals", "format_poses", "frame_name", "open_sequence", "parse_poses",
    "png_size", "read_color", "read_depth", "read_mask", "read_normals", "read_png", "read_pose_lines", "read_tiff",
    "scan_sequence", "write_sequence",
]
