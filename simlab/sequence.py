"""Rendering a whole sequence into a C3VD-layout folder (what ``simlab render`` runs).

The folder gets, besides the C3VD files of :mod:`simlab.c3vd`: ``meta.json`` (intrinsics, camera
model, light incl. mu, view type per frame, seed, preset, resolved config, versions, units),
``colon.ply`` (the full procedural mesh, world frame = pose frame), ``coverage_mesh.obj`` (the faces
seen within 100 mm in at least one frame) and ``face_seen_count.npy`` (per face of ``colon.ply``,
in how many frames it was seen). A scene with fluid or bubbles also gets ``NNNN_objects.png`` per
frame (uint8 object ids of the first surface hit, 0 = none; meta.json's ``objects`` names them and
says which are tissue); coverage counts the colon's faces seen first, never those behind fluid or a
bubble. With an active camera pipeline (``[sensor]``, :mod:`simlab.sensor`) it also gets
``sensor_frames.jsonl``: per frame its gain, brightness, flicker factor and noise seed.

Safety: nothing is written until the whole configuration has been validated. The folder is locked
while simlab writes it, and every file simlab writes is first recorded in its ``manifest.jsonl``
(size, SHA-256; :class:`colonorm.files.OwnedFolder`). A non-empty folder is only reused when every
file in it is listed there: with the same config, rendering resumes (frames whose files still match
their hashes are kept, the rest rendered again); with ``overwrite``, simlab removes what it listed
and starts afresh. A folder holding any other file is refused.
"""

from __future__ import annotations

import io
import json
import math
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from simlab import __version__
from colonorm.files import FolderError, Interruptible, Interrupted, OwnedFolder
from colonorm.layout import light_entry, meta_entries
from colonorm.layout.codecs import read_json
from colonorm.layout.seeds import LEGACY_SEED_SCHEME, SEED_SCHEME, seed_int
from simlab.c3vd import DEPTH_RANGE_MM, FRAME_FILES, format_poses, frame_name, write_frame
from simlab.camera_config import LEGACY_CAMERA_KEYS, MODEL_SECTIONS, upgrade_camera_dict
from simlab.config import SceneConfig, SensorConfig, to_dict
from simlab.objects import has_extras, object_table
from simlab.sensor import SENSOR_FRAMES_FILE, Sensor, effective_response
from simlab.sensor import meta_entry as sensor_entry
from simlab.simulation import Simulation
from simlab.validation import check_fits

META_VERSION = 1
TOOL = "simlab render"


class OutputError(ValueError):
    """The output folder cannot be used as asked (not empty, not writable, another sequence, in use)."""


@dataclass
class SequenceStats:
    """What a render run did and how long each part took (seconds)."""

    frames_rendered: int = 0
    frames_resumed: int = 0
    frame_s: list = field(default_factory=list)
    """Wall time of each rendered frame (ground truth + RGB + handing off the write)."""
    times: dict = field(default_factory=lambda: {"setup": 0.0, "ground_truth": 0.0, "rgb": 0.0, "write": 0.0, "total": 0.0})


def git_revision() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _config_json(cfg: SceneConfig) -> dict:
    return json.loads(json.dumps(to_dict(cfg)))


# config fields added after sequences were first rendered, with the value those renders had
_LEGACY_CONFIG = {"render": {"normals": "shading", "quantize": "round", "denoise": "off", "denoise_quality": "high",
                             "no_hit_normals": "zero-vector"}}
# camera fields added while the camera section was flat (simlab.camera_config.LEGACY_CAMERA_KEYS), with that value
_LEGACY_FLAT_CAMERA = {"omni_affine_convention": "c3vd-python-loader"}
# config sections added after sequences were first rendered: absent, they had their defaults (off)
_LEGACY_SECTIONS = ("fluid", "bubbles", "mucus", "sensor")


def _upgraded_camera(camera):
    """A meta.json ``config.camera`` in today's layout (flat legacy keys into their sub-section); one that
    cannot be read so comes back as it is (and so differs from any config)."""
    try:
        return upgrade_camera_dict(camera)
    except ValueError:
        return camera


def with_legacy_sections(saved):
    """A meta.json ``config`` in today's layout: with the sections it predates (:data:`_LEGACY_SECTIONS`) at
    their defaults and a flat camera section's keys in their sub-sections (anything but a dict comes back as it is)."""
    if not isinstance(saved, dict):
        return saved
    defaults = _config_json(SceneConfig())
    out = {**{k: defaults[k] for k in _LEGACY_SECTIONS}, **saved}
    if "camera" in out:
        out["camera"] = _upgraded_camera(out["camera"])
    return out


def same_config(saved, cfg: SceneConfig) -> bool:
    """True when a meta.json's ``config`` renders what ``cfg`` renders: fields it predates count with the value
    they had then, and a pinhole camera's parameters of other models are ignored."""
    if not isinstance(saved, dict):
        return False
    now = _config_json(cfg)
    camera = saved.get("camera")
    if isinstance(camera, dict) and any(k in LEGACY_CAMERA_KEYS for k in camera):
        saved = {**saved, "camera": {**_LEGACY_FLAT_CAMERA, **camera}}
    saved = with_legacy_sections(saved)
    saved = {k: ({**_LEGACY_CONFIG[k], **v} if k in _LEGACY_CONFIG and isinstance(v, dict) else v) for k, v in saved.items()}
    if now["camera"].get("model") == "pinhole" and isinstance(saved.get("camera"), dict):
        saved["camera"] = {k: v for k, v in saved["camera"].items() if k not in MODEL_SECTIONS.values()}
        now["camera"] = {k: v for k, v in now["camera"].items() if k not in MODEL_SECTIONS.values()}
    return saved == now


def prepare_output(folder: OwnedFolder, cfg: SceneConfig, overwrite: bool) -> bool:
    """Check (and if asked, clear) the locked output folder; True when a run of the same ``cfg`` is resumed.

    Only files that ``folder``'s manifest says simlab wrote are ever replaced or removed: a folder
    holding anything else (a user's files, real C3VD data, a sequence written before manifests) is
    refused, with or without ``overwrite``."""
    out = folder.path
    if not folder.entries and not folder.foreign():
        return False
    folder.refuse_foreign("simlab renders only into an empty folder or one it rendered itself")
    if folder.manifest_tool not in (None, TOOL):
        raise OutputError(f"out: {out} was written by {folder.manifest_tool}, not {TOOL}; choose another folder")
    if overwrite:
        folder.remove_owned()
        return False
    if not folder.verified("meta.json"):
        raise OutputError(f"out: {out / 'meta.json'} is missing or was changed since simlab wrote it; pass --overwrite to "
                          "render the sequence afresh")
    try:
        meta = read_json(out / "meta.json")
    except (OSError, ValueError):
        meta = None
    if isinstance(meta, dict) and same_config(meta.get("config"), cfg):
        return True
    raise OutputError(f"out: {out} holds another sequence (different config); pass --overwrite to replace it")


def frame_kinds(cfg: SceneConfig) -> tuple[str, ...]:
    """The per-frame files of ``cfg``'s sequences: the five of every scene, plus ``objects`` when it has fluid or bubbles."""
    return FRAME_FILES + ("objects",) if has_extras(cfg) else FRAME_FILES


def frame_verified(folder: OwnedFolder, index: int, kinds: tuple[str, ...] = FRAME_FILES) -> bool:
    """True when every file of frame ``index`` (of ``kinds``) is on disk exactly as simlab wrote it (size and SHA-256)."""
    return all(folder.verified(frame_name(index, k)) for k in kinds)


def frame_seed(seed: int, index: int, seed_scheme: int = SEED_SCHEME) -> int:
    """Seed of frame ``index``'s RGB render (the sampler takes it modulo 2^32, see :func:`simlab.render.sampler_seed`):
    the ``frame`` component of :mod:`colonorm.layout.seeds`; seed scheme 1: ``seed * 100003 + index``, which is
    also that scheme's sensor noise seed (:func:`noise_seed`)."""
    if seed_scheme == LEGACY_SEED_SCHEME:
        return seed * 100003 + index
    return seed_int(seed, "frame", index)


def noise_seed(seed: int, index: int, seed_scheme: int = SEED_SCHEME) -> int:
    """Seed of frame ``index``'s sensor noise and flicker (:meth:`simlab.sensor.Sensor.process`): the ``sensor.noise``
    component; seed scheme 1: the frame's render seed (:func:`frame_seed`)."""
    if seed_scheme == LEGACY_SEED_SCHEME:
        return frame_seed(seed, index, seed_scheme)
    return seed_int(seed, "sensor.noise", index)


def build_meta(cfg: SceneConfig, camera, trajectory, versions: dict, complete: bool, stats: SequenceStats | None = None) -> dict:
    """meta.json: the encodings written (``render.quantize``: round or floor; ``render.normals``: shading or
    flat face normals), the camera (with its omni ``affine_convention``), light, view types, config, versions."""
    normals = "flat face" if cfg.render.normals == "face" else "interpolated shading"
    light = light_entry(cfg.light.profile, cfg.light.mu, cfg.light.intensity, cfg.light.offset_mm, cfg.light.cutoff_deg)
    meta = {
        "format": "simlab-c3vd",
        "format_version": META_VERSION,
        "complete": complete,
        "preset": cfg.name,
        "seed": cfg.seed,
        **meta_entries(camera, len(trajectory.view_type), effective_response(cfg), trajectory.view_type,
                       cfg.render.quantize, normals, light),
        "sensor": sensor_entry(cfg, Sensor.is_active(cfg)),
        **({"objects": object_table(cfg)} if has_extras(cfg) else {}),
        "config": _config_json(cfg),
        "versions": {"simlab": __version__, **versions},
        "git_revision": git_revision(),
    }
    if stats is not None:
        meta["timing_s"] = {k: round(v, 3) for k, v in stats.times.items()}
    return meta


def render_sequence(cfg: SceneConfig, out: str | Path, overwrite: bool = False, progress: bool = True) -> SequenceStats:
    """Render ``cfg`` into ``out``; resumes an interrupted run of the same config.

    The folder is locked while rendering (a second run into it is refused with :class:`OutputError`).
    A resumed run keeps each frame whose files match the manifest's hashes and renders the others.
    Ctrl-C stops after the frame being rendered (:class:`colonorm.files.Interrupted`; a rerun resumes).
    """
    out = Path(out)
    check_fits([(cfg.camera.width, cfg.camera.height, cfg.trajectory.n_frames)], out)  # before anything is written
    try:
        with OwnedFolder(out, TOOL) as folder, Interruptible() as stop:
            return _render_into(folder, cfg, overwrite, progress, stop)
    except FolderError as e:
        raise OutputError(str(e)) from None


def _render_into(folder: OwnedFolder, cfg: SceneConfig, overwrite: bool, progress: bool, stop: Interruptible) -> SequenceStats:
    """Render ``cfg`` into the locked ``folder``: colon.ply, pose.txt and an incomplete meta.json, the
    frames (those that verify are kept when resuming), then the coverage files and the complete meta.json."""
    from simlab.backend import versions

    t_start = time.perf_counter()
    resume = prepare_output(folder, cfg, overwrite)
    stats = SequenceStats()

    sim = Simulation.from_config(cfg)
    vers = versions()
    _write_scene(folder, cfg, sim, vers, resume)
    stats.times["setup"] = time.perf_counter() - t_start

    log = _SensorLog(folder, Sensor(cfg, sim.camera), resume, cfg.sensor.gain)
    seen = _render_frames(folder, cfg, sim, resume, stats, progress, stop, log)
    if stop.requested:
        done = stats.frames_rendered + stats.frames_resumed
        raise Interrupted(f"{folder.path}: interrupted after {done} of {len(sim.trajectory.view_type)} frames (each "
                          "written completely); run the same command again to render the rest")
    _write_coverage(folder, sim.colon, seen)
    stats.times["total"] = time.perf_counter() - t_start
    folder.write_text("meta.json", json.dumps(build_meta(cfg, sim.camera, sim.trajectory, vers, complete=True, stats=stats),
                                              indent=2))
    return stats


def _write_scene(folder: OwnedFolder, cfg: SceneConfig, sim: Simulation, vers: dict, resume: bool) -> None:
    """colon.ply (unless a resumed run finds it verified), pose.txt and meta.json with ``complete`` false."""
    if not (resume and folder.verified("colon.ply")):
        folder.write_bytes("colon.ply", sim.colon.to_trimesh().export(file_type="ply"))
    folder.write_text("pose.txt", format_poses(sim.trajectory.world_T_cam))
    folder.write_text("meta.json", json.dumps(build_meta(cfg, sim.camera, sim.trajectory, vers, complete=False), indent=2))


class _FrameWriter:
    """Writes frames (:func:`write_frame`) in this thread (``workers`` 0) or on ``workers`` threads, at
    most 4 waiting; a failed write is raised by the next call."""

    def __init__(self, workers: int):
        self.pool = ThreadPoolExecutor(max_workers=workers) if workers > 0 else None
        self.pending = []

    def write(self, *args) -> None:
        if self.pool is None:
            write_frame(*args)
            return
        while len(self.pending) >= 4 or (self.pending and self.pending[0].done()):
            self.pending.pop(0).result()  # bounded queue; re-raises a failed write at once
        self.pending.append(self.pool.submit(write_frame, *args))

    def wait(self) -> None:
        """Wait for every write handed off (raising the first that failed)."""
        for f in self.pending:
            f.result()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True)


def _render_frames(folder: OwnedFolder, cfg: SceneConfig, sim: Simulation, resume: bool, stats: SequenceStats,
                   progress: bool, stop: Interruptible, log: "_SensorLog") -> np.ndarray:
    """Every frame of ``sim``'s trajectory into ``folder``, in order, until ``stop`` is requested.

    Returns per face of the mesh in how many frames it was seen within ``DEPTH_RANGE_MM`` ((n_faces,)
    uint32); the counts and times go into ``stats``.
    """
    from tqdm import tqdm

    seen = np.zeros(sim.renderer.n_faces, dtype=np.uint32)
    writer = _FrameWriter(cfg.render.write_workers)
    bar = tqdm(total=len(sim.trajectory.view_type), unit="frame", desc=f"simlab {cfg.name}", disable=not progress,
               dynamic_ncols=True)
    try:
        for i, pose in enumerate(sim.trajectory.world_T_cam):
            if stop.requested:
                break
            _render_frame(folder, cfg, sim.renderer, i, sim.trajectory.world_T_cam, resume, seen, stats, writer, log)
            bar.update(1)
        t3 = time.perf_counter()
        writer.wait()
        stats.times["write"] += time.perf_counter() - t3
    finally:
        bar.close()
        writer.close()
    return seen


def _render_frame(folder: OwnedFolder, cfg: SceneConfig, renderer, i: int, poses: np.ndarray, resume: bool,
                  seen: np.ndarray, stats: SequenceStats, writer: _FrameWriter, log: "_SensorLog") -> None:
    """Frame ``i`` at ``poses[i]`` (4, 4): its ground truth adds to ``seen``; its files are kept when resuming
    and they verify (and so does its sensor record), else its RGB is rendered (:func:`frame_rgb`), put through
    the camera pipeline and the frame handed to ``writer``."""
    t0 = time.perf_counter()
    renderer.set_pose(poses[i])
    gt = renderer.ground_truth()
    t1 = time.perf_counter()
    stats.times["ground_truth"] += t1 - t0
    faces = gt.face_id[(gt.face_id >= 0) & (gt.depth_mm < DEPTH_RANGE_MM)]
    seen[np.unique(faces)] += 1
    extras = has_extras(cfg)
    if resume and frame_verified(folder, i, frame_kinds(cfg)) and log.kept(i):
        stats.frames_resumed += 1
        return
    rgb = frame_rgb(renderer, poses, i, cfg.seed, cfg.sensor, cfg.seed_scheme)
    t2 = time.perf_counter()
    stats.times["rgb"] += t2 - t1
    normals = gt.normals_cam
    if cfg.render.no_hit_normals == "c3vd":  # C3VD's renderer writes vec3(-1) where a ray misses: 0 on all channels
        normals = np.where(gt.valid[..., None], normals, np.float32(-1.0))
    rgb, encoding = log.process(rgb, i, noise_seed(cfg.seed, i, cfg.seed_scheme), cfg.render.color_encoding)
    writer.write(folder, i, rgb, gt.depth_mm, normals, gt.occlusion, gt.specular > cfg.render.specular_threshold,
                 encoding, cfg.render.quantize, gt.object_id if extras else None)
    stats.times["write"] += time.perf_counter() - t2
    stats.frame_s.append(time.perf_counter() - t0)
    stats.frames_rendered += 1


def subframe_times(i: int, shutter: float, k: int) -> np.ndarray:
    """Times (in frames) of frame ``i``'s ``k`` sub-frames: spread evenly over the open shutter, centred on ``i``
    (their mean is ``i``: the mid-exposure pose is the frame's own pose, where its ground truth is)."""
    return i + shutter * ((np.arange(k) + 0.5) / k - 0.5)


def pose_at(poses: np.ndarray, t: float) -> np.ndarray:
    """The pose at time ``t`` (frames) along ``poses`` ``(N, 4, 4)``: position linear and rotation geodesic between
    the two frames around ``t``, continued from the first or last pair before 0 or after N - 1."""
    from scipy.spatial.transform import Rotation

    n = len(poses)
    if n == 1:
        return poses[0].copy()
    a = int(min(max(math.floor(t), 0), n - 2))
    f = t - a
    A, B = poses[a], poses[a + 1]
    rel = Rotation.from_matrix(A[:3, :3].T @ B[:3, :3]).as_rotvec()
    out = np.eye(4)
    out[:3, :3] = A[:3, :3] @ Rotation.from_rotvec(f * rel).as_matrix()
    out[:3, 3] = A[:3, 3] + f * (B[:3, 3] - A[:3, 3])
    return out


def subframe_poses(poses: np.ndarray, i: int, shutter: float, k: int) -> list[np.ndarray]:
    """The poses of frame ``i``'s ``k`` sub-frame renders (:func:`subframe_times`, :func:`pose_at`)."""
    return [pose_at(poses, t) for t in subframe_times(i, shutter, k)]


def subframe_seed(seed: int, i: int, j: int, k: int, seed_scheme: int = SEED_SCHEME) -> int:
    """Seed of sub-frame ``j`` of ``k`` of frame ``i``'s motion-blurred RGB: the ``subframe`` component at
    ``(i, j)``; seed scheme 1: ``frame_seed(seed, i) * k + j``."""
    if seed_scheme == LEGACY_SEED_SCHEME:
        return frame_seed(seed, i, seed_scheme) * k + j
    return seed_int(seed, "subframe", i, j)


def frame_rgb(renderer, poses: np.ndarray, i: int, seed: int, sensor: SensorConfig, seed_scheme: int = SEED_SCHEME) -> np.ndarray:
    """Frame ``i``'s linear radiance: one render at ``poses[i]`` (the current pose), or with an open shutter
    (``sensor.shutter`` > 0) the mean of ``sensor.blur_samples`` renders at the sub-frame poses (k renders'
    cost); the renderer is left at ``poses[i]``."""
    if sensor.shutter == 0:
        return renderer.rgb(seed=frame_seed(seed, i, seed_scheme))
    k = sensor.blur_samples
    total = None
    for j, pose in enumerate(subframe_poses(poses, i, sensor.shutter, k)):
        renderer.set_pose(pose)
        img = renderer.rgb(seed=subframe_seed(seed, i, j, k, seed_scheme)).astype(np.float64)
        total = img if total is None else total + img
    renderer.set_pose(poses[i])
    return (total / k).astype(np.float32)


class _SensorLog:
    """The camera pipeline of a render run and its per-frame record (``sensor_frames.jsonl``, rewritten
    after each frame): the AGC's gain carries from frame to frame, and a resumed run keeps a frame only when
    its record is there too (so the gain chain continues as it was)."""

    def __init__(self, folder: OwnedFolder, sensor: Sensor, resume: bool, first_gain: float):
        self.folder, self.sensor, self.first_gain = folder, sensor, first_gain
        self.records: dict[int, dict] = {}
        if sensor.active and resume and folder.verified(SENSOR_FRAMES_FILE):
            for line in (folder.path / SENSOR_FRAMES_FILE).read_text().splitlines():
                rec = json.loads(line)
                self.records[int(rec["frame"])] = rec

    def kept(self, i: int) -> bool:
        return not self.sensor.active or i in self.records

    def process(self, rgb: np.ndarray, i: int, noise_seed: int, encoding: str) -> tuple[np.ndarray, str]:
        """Frame ``i``'s radiance -> (what the writer encodes, with which colour encoding); records the frame."""
        if not self.sensor.active:
            return rgb, encoding
        previous = self.records[i - 1]["gain"] if i > 0 and i - 1 in self.records else self.first_gain
        out, rec = self.sensor.process(rgb, noise_seed, previous)
        self.records[i] = {"frame": i, **rec}
        self.folder.write_text(SENSOR_FRAMES_FILE, "".join(json.dumps(self.records[j]) + "\n" for j in sorted(self.records)))
        return out, "linear"  # the curve is applied: the writer only quantises


def _write_coverage(folder: OwnedFolder, colon, seen: np.ndarray) -> None:
    """coverage_mesh.obj (the faces of ``colon`` seen at least once; empty when none) and face_seen_count.npy (``seen``)."""
    seen_faces = np.flatnonzero(seen > 0)
    if len(seen_faces):
        coverage = colon.to_trimesh().submesh([seen_faces], append=True)
    else:
        coverage = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
    folder.write_bytes("coverage_mesh.obj", coverage.export(file_type="obj").encode())
    buf = io.BytesIO()
    np.save(buf, seen)
    folder.write_bytes("face_seen_count.npy", buf.getvalue())
