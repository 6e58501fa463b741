"""Rendering a whole sequence into a C3VD-layout folder (what ``simlab render`` runs).

The folder gets, besides the C3VD files of :mod:`simlab.c3vd`: ``meta.json`` (intrinsics, camera
model, light incl. mu, view type per frame, seed, preset, resolved config, versions, units),
``colon.ply`` (the full procedural mesh, world frame = pose frame), ``coverage_mesh.obj`` (the faces
seen within 100 mm in at least one frame) and ``face_seen_count.npy`` (per face of ``colon.ply``,
in how many frames it was seen).

Safety: nothing is written until the whole configuration has been validated; a non-empty folder
is only reused when it holds the same sequence (then rendering resumes after the last complete
frame) or when ``overwrite`` is given, and even then only files simlab writes are removed.
"""

from __future__ import annotations

import io
import json
import os
import re
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from simlab import __version__
from simlab.c3vd import (
    DEPTH_RANGE_MM,
    atomic_write_bytes,
    atomic_write_text,
    format_poses,
    frame_complete,
    write_frame,
)
from simlab.cameras import make_camera
from simlab.colon import build_colon
from simlab.config import SceneConfig, to_dict
from simlab.scene import Surface
from simlab.trajectory import make_trajectory

META_VERSION = 1
_OWN_FILES = re.compile(
    r"^(\d{4}_(color\.png|depth\.tiff|normals\.tiff|occlusion\.png|specular\.png|flow\.tiff)|pose\.txt|meta\.json|"
    r"colon\.ply|coverage_mesh\.obj|face_seen_count\.npy|strip\.png|\..*\.tmp)$"
)


class OutputError(ValueError):
    """The output folder cannot be used as asked (not empty, not writable, another sequence)."""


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


def prepare_output(out: Path, cfg: SceneConfig, overwrite: bool) -> bool:
    """Check (and if asked, clear) the output folder; True when an unfinished run of ``cfg`` is resumed."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"out: {str(out)!r} exists and is not a folder")
    parent = out if out.exists() else next((p for p in out.parents if p.exists()), Path("."))
    if not parent.is_dir():
        raise OutputError(f"out: {str(parent)!r} is not a folder")
    if not _writable(parent):
        raise OutputError(f"out: {str(parent)!r} is not writable")
    entries = sorted(p.name for p in out.iterdir()) if out.exists() else []
    if not entries:
        return False
    meta_path = out / "meta.json"
    if not overwrite:
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text())
            except (OSError, json.JSONDecodeError):
                meta = {}
            if meta.get("config") == _config_json(cfg):
                return not meta.get("complete", False) or not all(frame_complete(out, i) for i in range(cfg.trajectory.n_frames))
            raise OutputError(f"out: {str(out)!r} holds another sequence (different config); pass --overwrite to replace it")
        raise OutputError(f"out: {str(out)!r} is not empty; pass --overwrite to replace its contents")
    foreign = [e for e in entries if not _OWN_FILES.match(e)]
    if foreign:
        raise OutputError(f"out: {str(out)!r} holds files simlab did not write ({', '.join(foreign[:3])}...); refusing to overwrite")
    for e in entries:
        (out / e).unlink()
    return False


def _writable(path: Path) -> bool:
    return os.access(path, os.W_OK | os.X_OK)


def build_meta(cfg: SceneConfig, camera, trajectory, versions: dict, complete: bool, stats: SequenceStats | None = None) -> dict:
    meta = {
        "format": "simlab-c3vd",
        "format_version": META_VERSION,
        "complete": complete,
        "preset": cfg.name,
        "seed": cfg.seed,
        "n_frames": len(trajectory.view_type),
        "units": {"length": "mm", "depth": "z-depth, mm", "angles": "degrees in config, radians in code"},
        "camera_frame": "OpenCV: +x right, +y down, +z forward; pixel centres at integer coordinates",
        "pose_format": "pose.txt: world_T_cam (camera to world), 16 values column-major, translation at 12-14, mm",
        "depth_encoding": f"uint16 round(65535 * clip(z_mm / {DEPTH_RANGE_MM:g}, 0, 1)); 0 = no hit",
        "normal_encoding": "uint16 x3 round(65535 * (n + 1) / 2), camera frame, facing the camera",
        "color_encoding": cfg.render.color_encoding,
        "intrinsics": camera.to_meta(),
        "light": {
            "profile": cfg.light.profile,
            "mu": cfg.light.mu,
            "intensity": cfg.light.intensity,
            "offset_mm": list(cfg.light.offset_mm),
            "cutoff_deg": cfg.light.cutoff_deg,
            "formula": "cos(theta)^mu / d^2" if cfg.light.profile == "cos" else "exp(-mu (1 - cos theta)) / d^2",
        },
        "view_type": list(trajectory.view_type),
        "config": _config_json(cfg),
        "versions": {"simlab": __version__, **versions},
        "git_revision": git_revision(),
    }
    if stats is not None:
        meta["timing_s"] = {k: round(v, 3) for k, v in stats.times.items()}
    return meta


def render_sequence(cfg: SceneConfig, out: str | Path, overwrite: bool = False, progress: bool = True) -> SequenceStats:
    """Render ``cfg`` into ``out``; resumes an interrupted run of the same config."""
    from tqdm import tqdm

    from simlab.backend import versions
    from simlab.render import Renderer

    t_start = time.perf_counter()
    out = Path(out)
    resume = prepare_output(out, cfg, overwrite)
    stats = SequenceStats()

    colon = build_colon(cfg.colon, cfg.seed)
    trajectory = make_trajectory(cfg.trajectory, colon, cfg.seed)
    camera = make_camera(cfg.camera)
    renderer = Renderer(Surface.from_mesh(colon), camera, cfg.material, cfg.light, cfg.render, cfg.seed)
    vers = versions()

    out.mkdir(parents=True, exist_ok=True)
    if not resume or not (out / "colon.ply").is_file():
        atomic_write_bytes(out / "colon.ply", colon.to_trimesh().export(file_type="ply"))
    atomic_write_text(out / "pose.txt", format_poses(trajectory.world_T_cam))
    atomic_write_text(out / "meta.json", json.dumps(build_meta(cfg, camera, trajectory, vers, complete=False), indent=2))
    stats.times["setup"] = time.perf_counter() - t_start

    seen = np.zeros(renderer.n_faces, dtype=np.uint32)
    n = len(trajectory.view_type)
    pool = ThreadPoolExecutor(max_workers=cfg.render.write_workers) if cfg.render.write_workers > 0 else None
    pending = []
    bar = tqdm(total=n, unit="frame", desc=f"simlab {cfg.name}", disable=not progress, dynamic_ncols=True)
    try:
        for i, pose in enumerate(trajectory.world_T_cam):
            t0 = time.perf_counter()
            renderer.set_pose(pose)
            gt = renderer.ground_truth()
            t1 = time.perf_counter()
            stats.times["ground_truth"] += t1 - t0
            faces = gt.face_id[(gt.face_id >= 0) & (gt.depth_mm < DEPTH_RANGE_MM)]
            seen[np.unique(faces)] += 1
            if frame_complete(out, i):
                stats.frames_resumed += 1
                bar.update(1)
                continue
            rgb = renderer.rgb(seed=cfg.seed * 100003 + i)
            t2 = time.perf_counter()
            stats.times["rgb"] += t2 - t1
            args = (out, i, rgb, gt.depth_mm, gt.normals_cam, gt.occlusion, gt.specular > cfg.render.specular_threshold, cfg.render.color_encoding)
            if pool is None:
                write_frame(*args)
            else:
                while len(pending) >= 4 or (pending and pending[0].done()):
                    pending.pop(0).result()  # bounded queue; re-raises a failed write at once
                pending.append(pool.submit(write_frame, *args))
            stats.times["write"] += time.perf_counter() - t2
            stats.frame_s.append(time.perf_counter() - t0)
            stats.frames_rendered += 1
            bar.update(1)
        t3 = time.perf_counter()
        for f in pending:
            f.result()
        stats.times["write"] += time.perf_counter() - t3
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(wait=True)

    mesh = colon.to_trimesh()
    seen_faces = np.flatnonzero(seen > 0)
    if len(seen_faces):
        coverage = mesh.submesh([seen_faces], append=True)
    else:
        coverage = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
    atomic_write_bytes(out / "coverage_mesh.obj", coverage.export(file_type="obj").encode())
    buf = io.BytesIO()
    np.save(buf, seen)
    atomic_write_bytes(out / "face_seen_count.npy", buf.getvalue())
    stats.times["total"] = time.perf_counter() - t_start
    atomic_write_text(out / "meta.json", json.dumps(build_meta(cfg, camera, trajectory, vers, complete=True, stats=stats), indent=2))
    return stats
