"""What fluid and bubbles cost a frame: the barrel preset alone, with a pool, and with a pool and bubbles.

Side by side in one run, on the same poses: for each scene variant, the Mitsuba scene is built once
(setup), then every frame is rendered as ``simlab render`` renders it (full ground truth, then RGB at
the preset's 2 spp + OIDN), interleaved variant by variant per frame so a load change on the machine
hits all of them alike. Reports the setup time and the median per-frame times (the first frame, which
compiles kernels, left out) and their ratios to the colon alone. Writes ``OUT/shapes_speed.json`` and
``OUT/shapes_speed.md``.

    python benchmarks/shapes_speed.py --out benchmarks/results [--frames 9]
"""

from __future__ import annotations

import json
import platform
import statistics
import sys
import time
from pathlib import Path

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from colonorm.files import atomic_write_text  # noqa: E402
from simlab.backend import versions  # noqa: E402
from simlab.config import apply_overrides, load_preset, override  # noqa: E402
from simlab.sequence import frame_seed, git_revision  # noqa: E402
from simlab.simulation import Simulation  # noqa: E402

VARIANTS = {"colon alone": {}, "+ fluid (fill 6 mm)": {"fluid": {"fill_mm": 6.0}},
            "+ fluid + 60 bubbles": {"fluid": {"fill_mm": 6.0}, "bubbles": {"count": 60}},
            "+ fluid + 600 bubbles": {"fluid": {"fill_mm": 6.0}, "bubbles": {"count": 600}}}
"""Scene variants: config sections overridden on the barrel preset."""


def _cpu() -> str:
    try:
        return next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or "unknown"


def main(out: Path = Path("benchmarks/results"), frames: int = 9, width: int = 320, height: int = 256) -> None:
    """Time every variant and write JSON + Markdown into OUT.

    Args:
        out: Folder for shapes_speed.json and shapes_speed.md.
        frames: Frames of the barrel trajectory timed per variant (the first is left out of the medians).
        width: Image width.
        height: Image height.
    """
    base = apply_overrides(load_preset("barrel"), resolution=(width, height))
    sims, setup = {}, {}
    for name, sections in VARIANTS.items():
        cfg = base
        for section, fields in sections.items():
            cfg = override(cfg, section, **fields)
        t = time.perf_counter()
        sims[name] = Simulation.from_config(cfg)
        sims[name].renderer
        setup[name] = time.perf_counter() - t
    poses = sims["colon alone"].trajectory.world_T_cam[:frames]
    times = {name: {"ground_truth": [], "rgb": []} for name in VARIANTS}
    for i, pose in enumerate(poses):
        for name, sim in sims.items():
            r = sim.renderer
            t0 = time.perf_counter()
            r.set_pose(pose)
            r.ground_truth()
            t1 = time.perf_counter()
            r.rgb(seed=frame_seed(sim.cfg.seed, i, sim.cfg.seed_scheme))
            t2 = time.perf_counter()
            times[name]["ground_truth"].append(t1 - t0)
            times[name]["rgb"].append(t2 - t1)
    med = {n: {k: statistics.median(v[1:] or v) for k, v in t.items()} for n, t in times.items()}
    ref = med["colon alone"]
    rows = {n: {"shapes": len(sims[n].shapes), "setup_s": round(setup[n], 3),
                "ground_truth_median_s": round(m["ground_truth"], 4), "rgb_median_s": round(m["rgb"], 4),
                "ground_truth_ratio": round(m["ground_truth"] / ref["ground_truth"], 2), "rgb_ratio": round(m["rgb"] / ref["rgb"], 2)}
            for n, m in med.items()}
    report = {"benchmark": "shapes_speed", "settings": {"preset": "barrel", "frames": frames, "resolution": [width, height],
                                                       "spp": base.render.spp, "denoise": base.render.denoise},
              "machine": {"cpu": _cpu(), "platform": platform.platform()}, "versions": versions(), "git_revision": git_revision(),
              "variants": rows, "times_s": times}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "shapes_speed.json", json.dumps(report, indent=2) + "\n")
    md = [f"# What fluid and bubbles cost ({width}x{height}, barrel, {base.render.spp} spp + {base.render.denoise}, "
          f"median of {frames - 1} frames)", "", f"CPU: {report['machine']['cpu']}", "",
          "| scene | shapes | setup (s) | ground truth (s) | x | RGB (s) | x |", "|---|---|---|---|---|---|---|"]
    md += [f"| {n} | {r['shapes']} | {r['setup_s']:.2f} | {r['ground_truth_median_s']:.4f} | {r['ground_truth_ratio']:.2f} | "
           f"{r['rgb_median_s']:.3f} | {r['rgb_ratio']:.2f} |" for n, r in rows.items()]
    atomic_write_text(out / "shapes_speed.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    tyro.cli(main)
