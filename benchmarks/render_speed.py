"""Simulator speed at 320x256 with camera and light moving every frame (issue: simlab foundation).

Measures, side by side in one run on one scene (the ``barrel`` preset's colon):
  (a) ground truth only: depth, normals, face ids (one ray per pixel centre), and separately the
      full ground truth that ``simlab render`` writes (+ occlusion and specular: two more ray casts);
  (b) RGB, path traced at 16 spp with interreflections (max_depth from the preset);
  (c) the whole ``simlab render`` (colon, scene, ground truth, RGB, encoding, atomic writes).
First frame (includes kernel compilation) and steady state (median of the rest) are reported
separately. Writes ``OUT/render_speed.json`` and ``OUT/render_speed.md``.

    python benchmarks/render_speed.py --out benchmarks/results [--frames 20]
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import tyro

from colonorm.files import atomic_write_text
from simlab.backend import versions
from simlab.config import apply_overrides, load_scene, override, to_dict
from simlab.sequence import git_revision, render_sequence
from simlab.simulation import Simulation

ROOT = Path(__file__).resolve().parent.parent


def _timed(fn, poses):
    times = []
    for pose in poses:
        t = time.perf_counter()
        fn(pose)
        times.append(time.perf_counter() - t)
    return times


def _summary(times):
    steady = times[1:] or times
    return {"first_s": times[0], "steady_median_s": statistics.median(steady), "steady_fps": 1.0 / statistics.median(steady),
            "n": len(times)}


def main(out: Path = Path("benchmarks/results"), frames: int = 20, preset: Path = ROOT / "scenes" / "barrel.toml",
         width: int = 320, height: int = 256, spp: int = 16, depth_sweep_frames: int = 6) -> None:
    """Time the three rendering modes and write JSON + Markdown into OUT.

    Args:
        out: Folder for render_speed.json and render_speed.md.
        frames: Frames of the trajectory to time (the first is reported apart).
        preset: Scene preset.
        width: Image width.
        height: Image height.
        spp: Samples per pixel of the RGB image.
        depth_sweep_frames: Frames for the max_depth 2/3/4 comparison (0 skips it).
    """
    # plain path tracing, as labelled (the presets denoise 2 spp: benchmarks/denoise.py measures that)
    cfg = override(apply_overrides(load_scene(preset), frames=frames, resolution=(width, height), spp=spp), "render", denoise="off")
    t0 = time.perf_counter()
    sim = Simulation.from_config(cfg)  # the colon mesh, the camera path and the camera
    t_plan = time.perf_counter() - t0
    t1 = time.perf_counter()
    renderer = sim.renderer  # built on first use: texture, Mitsuba scene
    t_scene = time.perf_counter() - t1
    colon, poses = sim.colon, sim.trajectory.world_T_cam

    # Each mode runs over all poses as one block (a block right after a path-traced frame pays for
    # its cache misses); the blocks are repeated twice, A B C A B C, so drifting load from elsewhere
    # on the machine hits every mode alike. The first frame of the first block is reported apart.
    modes = {
        "ground_truth": lambda: renderer.ground_truth(extras=False),
        "ground_truth_full": lambda: renderer.ground_truth(extras=True),
        "rgb": lambda: renderer.rgb(seed=1),
    }
    times = {k: [] for k in modes}
    for _ in range(2):
        for name, fn in modes.items():
            for pose in poses:
                t = time.perf_counter()
                renderer.set_pose(pose)
                fn()
                times[name].append(time.perf_counter() - t)
    res = {k: _summary(v) for k, v in times.items()}

    # Where the RGB time goes: the same frames with max_depth 2 (direct light only), 3, 4.
    depth_sweep = {}
    if depth_sweep_frames > 0:
        sweep = {md: Simulation.from_config(override(cfg, "render", max_depth=md)).renderer for md in (2, 3, 4)}
        sweep_times = {md: [] for md in sweep}
        for _ in range(2):
            for md, rend in sweep.items():
                for pose in poses[:depth_sweep_frames]:
                    rend.set_pose(pose)
                    t = time.perf_counter()
                    img = rend.rgb(seed=1)
                    sweep_times[md].append(time.perf_counter() - t)
                depth_sweep[md] = {"steady_median_s": statistics.median(sweep_times[md][1:]), "mean_radiance": float(img.mean())}
        del sweep

    tmp = Path(tempfile.mkdtemp(prefix="simlab-bench-"))
    try:
        t2 = time.perf_counter()
        stats = render_sequence(cfg, tmp / "seq", progress=False)
        total = time.perf_counter() - t2
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    whole = _summary(stats.frame_s)
    whole.update({"total_s": total, "setup_s": stats.times["setup"], "ground_truth_s": stats.times["ground_truth"],
                  "rgb_s": stats.times["rgb"], "write_wait_s": stats.times["write"]})
    res["simlab_render"] = whole
    budget = res["ground_truth_full"]["steady_median_s"] + res["rgb"]["steady_median_s"]
    res["simlab_render"]["ratio_to_a_plus_b"] = whole["steady_median_s"] / budget

    report = {
        "benchmark": "render_speed",
        "settings": {"preset": str(preset.relative_to(ROOT)) if preset.is_relative_to(ROOT) else str(preset),
                     "width": width, "height": height, "spp": spp, "frames": frames, "max_depth": cfg.render.max_depth,
                     "faces": int(len(colon.faces))},
        "setup": {"colon_and_path_s": t_plan, "scene_build_s": t_scene},
        "results": res,
        "rgb_by_max_depth": depth_sweep,
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor()},
        "versions": versions(),
        "git_revision": git_revision(),
        "config": to_dict(cfg),
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "render_speed.json", json.dumps(report, indent=2))
    a, af, b, c = res["ground_truth"], res["ground_truth_full"], res["rgb"], res["simlab_render"]
    md = [
        f"# Render speed ({width}x{height}, {spp} spp, {len(colon.faces)} faces, {os.cpu_count()} cores, {versions()['variant']})",
        "",
        "| mode | first frame (s) | steady median (s) | steady frames/s |",
        "|---|---|---|---|",
        f"| (a) ground truth: depth, normals, face ids | {a['first_s']:.3f} | {a['steady_median_s']:.4f} | {a['steady_fps']:.1f} |",
        f"| (a') ground truth + occlusion + specular | {af['first_s']:.3f} | {af['steady_median_s']:.4f} | {af['steady_fps']:.1f} |",
        f"| (b) RGB {spp} spp, interreflections | {b['first_s']:.3f} | {b['steady_median_s']:.3f} | {b['steady_fps']:.2f} |",
        f"| (c) whole `simlab render` | {c['first_s']:.3f} | {c['steady_median_s']:.3f} | {c['steady_fps']:.2f} |",
        "",
        f"(c) / ((a') + (b)) steady = {c['ratio_to_a_plus_b']:.3f}. Setup: colon mesh and camera path {t_plan:.2f} s, scene build {t_scene:.2f} s;"
        f" whole run {c['total_s']:.1f} s = setup {c['setup_s']:.1f} + ground truth {c['ground_truth_s']:.1f}"
        f" + RGB {c['rgb_s']:.1f} + waiting for writes {c['write_wait_s']:.2f} (+ coverage and meta).",
    ]
    if depth_sweep:
        md += ["", "RGB time by path length (same frames, median):", "",
               "| max_depth | what it includes | median (s) | mean radiance |", "|---|---|---|---|"]
        what = {2: "direct light only", 3: "+ one interreflection bounce", 4: "+ two bounces"}
        for k, v in depth_sweep.items():
            md.append(f"| {k} | {what[k]} | {v['steady_median_s']:.3f} | {v['mean_radiance']:.4f} |")
    atomic_write_text(out / "render_speed.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    tyro.cli(main)
