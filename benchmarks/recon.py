"""Reconstruction: TSDF fusion speed at 320x256 and the ground-truth-fusion floor of the Chamfer distance.

For each preset, simlab's exact ground truth (depth from one ray per pixel centre, as ``simlab render``
writes it, rounded through the C3VD uint16 encoding) and the true poses are fused by
:func:`colonorm.recon.fuse`. Reported per preset and voxel size:

* fusion time per frame (median of the integrations; the first frame apart), marching cubes time;
* the Chamfer distance from the surface seen within 100 mm (the faces hit by a pixel, = the sequence's
  ``coverage_mesh.obj``) to the fused mesh, raw and after the paper's protocol (Procrustes on the
  camera points + 1-D scale search): the floor any predicted depth is measured against;
* symmetric Chamfer, F-score at 1 and 2 mm, and the hole recall / precision of the fused mesh
  against simlab's seen counts (the floor of hole detection).

Fusion timing is repeated with torch's default intra-op threads and with one thread (a small shared
machine is faster with one), interleaved, ``repeats`` times each; frame times are medians over all runs. Writes ``OUT/recon.json`` and ``OUT/recon.md``.
Seeds: the scenes are built at ``simset.COMMITTED_SEED_SCHEME``, the committed results' seed scheme (:func:`scene`).

    python benchmarks/recon.py --out benchmarks/results [--frames 60] [--voxels 0.5 1 2]
"""

from __future__ import annotations

import simlab  # noqa: F401  (before drjit / mitsuba: picks the libLLVM)

import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from simset import committed  # noqa: E402

from colonorm.files import atomic_write_text  # noqa: E402
from simlab.backend import versions as simlab_versions  # noqa: E402
from simlab.config import apply_overrides, load_scene, to_dict  # noqa: E402
from simlab.sequence import git_revision  # noqa: E402
from simlab.simulation import Simulation  # noqa: E402

from colonorm.evaluate import versions as colonorm_versions  # noqa: E402
from colonorm.metrics import ChamferConfig, CoverageConfig, align_and_chamfer, coverage, surface_distance  # noqa: E402
from colonorm.recon import FusionConfig, fuse  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def scene(preset: Path, frames: int, width: int, height: int):
    """The scene config of ``preset`` at ``frames`` frames and ``width`` x ``height``, at the committed seed scheme."""
    return committed(apply_overrides(load_scene(preset), frames=frames, resolution=(width, height)))


def ground_truth(preset: Path, frames: int, width: int, height: int):
    cfg = scene(preset, frames, width, height)
    sim = Simulation.from_config(cfg)
    colon, traj, cam, r = sim.colon, sim.trajectory, sim.camera, sim.renderer
    depths, seen = [], np.zeros(len(colon.faces), dtype=np.int64)
    for T in traj.world_T_cam:
        r.set_pose(T)
        gt = r.ground_truth(extras=False)
        z = np.where(gt.valid, gt.depth_mm, 0.0)
        raw = np.round(65535 * np.clip(z / 100.0, 0, 1))  # the C3VD encoding, as the evaluation reads it
        depths.append(np.where((raw > 0) & (raw < 65535), raw * (100.0 / 65535.0), 0.0).astype(np.float32))
        seen[np.unique(gt.face_id[(gt.face_id >= 0) & (gt.depth_mm < 100)])] += 1
    mesh = colon.to_trimesh()
    return cfg, np.stack(depths), traj.world_T_cam, cam.K, mesh, seen, traj.view_type


def main(out: Path = Path("benchmarks/results"), presets: tuple[str, ...] = ("barrel", "enface", "transition"),
         frames: int = 60, width: int = 320, height: int = 256, voxels: tuple[float, ...] = (0.5, 1.0, 2.0),
         trunc_voxels: float = 3.0, device: str = "auto", gt_points: int = 100_000, repeats: int = 2) -> None:
    """Time TSDF fusion and measure the ground-truth-fusion Chamfer floor; write recon.json and recon.md into OUT.

    Args:
        out: Folder for recon.json and recon.md.
        presets: Scene presets (names in scenes/).
        frames: Frames of each trajectory.
        width: Image width.
        height: Image height.
        voxels: Voxel sizes (mm) to fuse at.
        trunc_voxels: Truncation distance in voxels.
        device: Fusion device ('auto', 'cpu', 'cuda').
        gt_points: Ground-truth samples of the Chamfer distance.
        repeats: Fusion runs per thread setting (interleaved); frame times are the median over all of them.
    """
    default_threads = torch.get_num_threads()
    thread_modes = [None] if default_threads == 1 else [None, 1]
    rows = []
    for name in presets:
        cfg, depths, poses, K, mesh, seen, view_types = ground_truth(ROOT / "scenes" / f"{name}.toml", frames, width, height)
        seen_mesh = mesh.submesh([np.flatnonzero(seen > 0)], append=True)
        for vox in voxels:
            # the thread modes are interleaved (A B A B ...) so that load from elsewhere on the machine hits both alike
            runs = {("default" if t is None else f"{t}"): [] for t in thread_modes}
            result = None
            for _ in range(repeats):
                for threads in thread_modes:
                    fcfg = FusionConfig(voxel_mm=vox, trunc_mm=trunc_voxels * vox, device=device, cpu_threads=threads)
                    t0 = time.perf_counter()
                    result = fuse(depths, poses, K, fcfg, progress=False)
                    runs["default" if threads is None else f"{threads}"].append((result, time.perf_counter() - t0))
            timing = {}
            for key, rs in runs.items():
                frames_s = [t for r, _ in rs for t in r.integrate_s[1:]]
                ns_vox = [1e9 * t / b for r, _ in rs for t, b in zip(r.integrate_s[1:], r.box_voxels[1:]) if b > 0]
                timing[key] = {"min_frame_s": min(frames_s or rs[0][0].integrate_s),
                               "ns_per_voxel_best": min(ns_vox) if ns_vox else None,
                               "ns_per_voxel_median": statistics.median(ns_vox) if ns_vox else None,
                               "box_voxels_median": int(statistics.median(rs[0][0].box_voxels)),"threads": default_threads if key == "default" else int(key), "first_frame_s": rs[0][0].integrate_s[0],
                               "median_frame_s": statistics.median(frames_s or rs[0][0].integrate_s),
                               "marching_cubes_s": statistics.median(r.extract_s for r, _ in rs),
                               "total_s": statistics.median(t for _, t in rs), "repeats": len(rs)}
            ch = ChamferConfig(gt_points=gt_points)
            raw = surface_distance(seen_mesh, result.mesh, ch)
            proto = align_and_chamfer(seen_mesh, result.mesh, poses, None, ch)
            cov = coverage(mesh, seen, result.mesh, poses, CoverageConfig())
            rows.append({
                "preset": name, "voxel_mm": vox, "trunc_mm": trunc_voxels * vox, "volume_shape": list(result.shape),
                "device": result.device, "faces": int(len(result.mesh.faces)), "timing": timing,
                "chamfer_mm": raw.chamfer_mm, "chamfer_protocol_mm": proto.distance.chamfer_mm,
                "protocol_scale_factor": proto.scale_factor, "symmetric_mm": raw.symmetric_mm,
                "recon_to_gt_mm": raw.recon_to_gt_mm, "fscore_1mm": raw.fscore["1"], "fscore_2mm": raw.fscore["2"],
                "sample_spacing_mm": raw.sample_spacing_mm, "hole_recall": cov.hole_recall, "hole_precision": cov.hole_precision,
                "seen_covered_fraction": cov.seen_covered_fraction, "view_types": sorted(set(view_types)),
            })
            print(f"{name} voxel {vox} mm: {timing}, chamfer {raw.chamfer_mm:.3f} mm", flush=True)

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    report = {
        "benchmark": "recon",
        "settings": {"presets": list(presets), "frames": frames, "width": width, "height": height, "voxels_mm": list(voxels),
                     "trunc_voxels": trunc_voxels, "device": device, "gt_points": gt_points, "repeats": repeats,
                     "depth": "simlab exact ground truth, rounded through the C3VD uint16 encoding; true poses",
                     "gt_surface": "faces hit by a pixel within 100 mm (= coverage_mesh.obj)",
                     "coverage": json.loads(json.dumps(CoverageConfig().__dict__))},
        "results": rows,
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
                    "torch_threads_default": default_threads, "gpu": gpu},
        "versions": {**simlab_versions(), **colonorm_versions()},
        "git_revision": git_revision(),
        "config": {p: to_dict(scene(ROOT / "scenes" / f"{p}.toml", frames, width, height)) for p in presets},
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "recon.json", json.dumps(report, indent=2))
    where = gpu or f"{os.cpu_count()} CPU cores"
    md = [f"# Reconstruction: TSDF fusion speed and the ground-truth-fusion floor ({width}x{height}, {frames} frames, {where})", "",
          "Exact ground-truth depth (through the uint16 encoding) and true poses, fused by `colonorm.recon.fuse` "
          f"(truncation {trunc_voxels:g} voxels); Chamfer = mean distance from the surface seen within 100 mm to the fused mesh.", "",
          "| preset | voxel (mm) | volume | voxels / frame | ms / frame, median (default threads) | ms / frame, median (1 thread) | "
          "ms / frame, best (1 thread) | ns / voxel, best | marching cubes (s) | "
          "Chamfer (mm) | after protocol (mm) | symmetric (mm) | F@1mm | F@2mm | hole recall | hole precision |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        t = r["timing"]
        one = t.get("1", t["default"])
        best = one["ns_per_voxel_best"]
        md.append(f"| {r['preset']} | {r['voxel_mm']:g} | {'x'.join(map(str, r['volume_shape']))} | {one['box_voxels_median'] / 1e3:,.0f} k | "
                  f"{1000 * t['default']['median_frame_s']:.1f} | {1000 * one['median_frame_s']:.1f} | {1000 * one['min_frame_s']:.1f} | "
                  f"{'-' if best is None else f'{best:.1f}'} | {t['default']['marching_cubes_s']:.2f} | "
                  f"{r['chamfer_mm']:.3f} | {r['chamfer_protocol_mm']:.3f} | {r['symmetric_mm']:.3f} | {r['fscore_1mm']:.3f} | "
                  f"{r['fscore_2mm']:.3f} | {r['hole_recall']:.3f} | {r['hole_precision']:.3f} |")
    md += ["", f"Default torch threads here: {default_threads}; device {rows[0]['device'] if rows else device}. "
           "Each frame visits only the box around its back-projected points (voxels / frame). On this shared machine "
           "the frame times are noisy (scheduler stalls of ~40 ms appear in many frames); the best frame and ns / voxel are the "
           "least disturbed estimates. "
           "Distances are between point samples (spacing ~0.25 mm: they read about 0.1 mm high). Hole recall/precision: "
           "area-weighted, holes = faces within 50 mm of a camera that no pixel saw (dilated by 1 mm), detected = "
           "not within 2 mm of the fused mesh."]
    atomic_write_text(out / "recon.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    tyro.cli(main)
