"""Loader throughput (issue: data loader): frame tuples per second at 320x256 from a C3VD-like sequence.

A ``c3vd_like`` sequence is rendered once with simlab at C3VD's 1350x1080 omnidirectional camera
(kept in ``--data`` and resumed/reused on later runs), then read by ``colonorm.data.FrameTupleDataset``
undistorted to a 320x256 pinhole (horizontal field of view ``--fov-deg``), each tuple a target with
ground truth (depth, normals, occlusion, specular) and two colour sources at -k, +k. Measured:

  (a) DataLoader with ``--workers`` worker processes, batch ``--batch``, shuffled: tuples per second over
      one pass of the dataset, repeated ``--runs`` times (median reported; the workers are started before
      timing, so the figure is steady-state throughput);
  (b) the same pass in the main process (0 workers), for reference; (a) and (b) alternate pass by pass;
  (c) where one tuple's time goes (main process, median per tuple): decoding the PNG/TIFF files, the
      re-gridding, and building the tensors.

Writes ``OUT/loader_speed.json`` and ``OUT/loader_speed.md``.

    python benchmarks/loader_speed.py --out benchmarks/results
"""

from __future__ import annotations

import simlab  # noqa: F401  (before any drjit/mitsuba import: chooses libLLVM)

import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch
import tyro

from torch.utils.data import DataLoader

from colonorm.files import atomic_write_text
from colonorm import __version__ as colonorm_version
from colonorm.data import FrameTupleDataset, TupleConfig, ViewConfig, open_sequence
from simlab.backend import versions
from simlab.config import apply_overrides, load_scene, to_dict
from simlab.sequence import OutputError, git_revision, render_sequence

ROOT = Path(__file__).resolve().parent.parent


def _pass(loader) -> tuple[float, int]:
    t = time.perf_counter()
    n = 0
    for batch in loader:
        n += batch["rgb"].shape[0]
    return time.perf_counter() - t, n


def _breakdown(ds: FrameTupleDataset, items: int, repeats: int = 2) -> dict:
    """Median per-tuple time of each stage, in the main process (``other`` = whole item - decode - regrid, per tuple)."""
    seq, view = ds.sources[0], ds.views[0]
    stages = {"decode_s": [], "regrid_s": [], "other_s": [], "total_s": []}
    for _ in range(repeats):
        for item in range(min(items, len(ds))):
            _, i = ds.index[item]
            t0 = time.perf_counter()
            frames = [seq.read_frame(i, gt=ds.cfg.ground_truth)] + [seq.read_frame(i + o, gt=False) for o in ds.offsets]
            t1 = time.perf_counter()
            [view.apply(f) for f in frames]
            t2 = time.perf_counter()
            ds[item]  # the whole item (decode + regrid + tensors)
            t3 = time.perf_counter()
            stages["decode_s"].append(t1 - t0)
            stages["regrid_s"].append(t2 - t1)
            stages["total_s"].append(t3 - t2)
            stages["other_s"].append((t3 - t2) - (t2 - t0))
    return {k: statistics.median(v) for k, v in stages.items()}


def main(out: Path = Path("benchmarks/results"), data: Path = ROOT / "out" / "bench" / "loader_c3vd_like",
         frames: int = 24, spp: int = 1, width: int = 320, height: int = 256, fov_deg: float = 100.0, k: int = 1,
         workers: int = 2, batch: int = 4, runs: int = 7, breakdown_items: int = 10) -> None:
    """Render (or reuse) the sequence, time the loader and write JSON + Markdown into OUT.

    Args:
        out: Folder for loader_speed.json and loader_speed.md.
        data: Where the rendered 1350x1080 sequence is kept (resumed or reused when it holds the same config).
        frames: Frames of the rendered sequence.
        spp: Samples per pixel of its RGB images (the loader's speed hardly depends on it).
        width: Output width of the pinhole view.
        height: Output height of the pinhole view.
        fov_deg: Horizontal field of view of the pinhole view, degrees.
        k: Sources at -k and +k.
        workers: DataLoader worker processes for (a).
        batch: Batch size.
        runs: Passes over the dataset per mode (median reported).
        breakdown_items: Tuples timed stage by stage for (c).
    """
    cfg = apply_overrides(load_scene(ROOT / "scenes" / "c3vd_like.toml"), frames=frames, spp=spp, resolution=(1350, 1080))
    t0 = time.perf_counter()
    try:
        render_sequence(cfg, data, progress=True)  # resumes or reuses the same sequence
    except OutputError:
        if not (data / "meta.json").is_file():
            raise
        render_sequence(cfg, data, overwrite=True, progress=True)  # our cache of another config: replace it
    render_s = time.perf_counter() - t0
    seq = open_sequence(data)
    sizes = {kind: os.path.getsize(seq.path(0, kind)) for kind in seq.kinds}

    tcfg = TupleConfig(k=k, view=ViewConfig(resolution=(width, height), fov_deg=fov_deg))
    t1 = time.perf_counter()
    ds = FrameTupleDataset(data, tcfg)
    setup_s = time.perf_counter() - t1
    item = ds[0]
    assert tuple(item["rgb"].shape) == (3, height, width)

    # The modes alternate, A B A B ..., so drifting load from elsewhere on the machine hits both alike.
    modes = {"workers": workers, "main_process": 0}
    loaders = {name: DataLoader(ds, batch_size=batch, shuffle=True, num_workers=nw, persistent_workers=nw > 0,
                                generator=torch.Generator().manual_seed(0)) for name, nw in modes.items()}
    for loader in loaders.values():
        _pass(loader)  # warm-up: starts the workers, fills the page cache
    rates = {name: [] for name in modes}
    for _ in range(runs):
        for name, loader in loaders.items():
            dt, n = _pass(loader)
            rates[name].append(n / dt)
    results = {name: {"num_workers": modes[name], "tuples_per_s_median": statistics.median(r), "tuples_per_s_runs": r,
                      "tuples_per_pass": len(ds)} for name, r in rates.items()}
    del loaders
    results["per_tuple_main_process"] = _breakdown(ds, breakdown_items)

    report = {
        "benchmark": "loader_speed",
        "settings": {"preset": "scenes/c3vd_like.toml", "source_resolution": [1350, 1080], "camera": "omni (C3VD calibration)",
                     "frames": frames, "spp": spp, "output_resolution": [width, height], "fov_deg": fov_deg, "k": k,
                     "workers": workers, "batch": batch, "runs": runs, "ground_truth": tcfg.ground_truth,
                     "depth_mode": tcfg.view.depth_mode, "color_prefilter": ds.views[0].regrid.prefilter,
                     "file_bytes_frame0": sizes, "data": str(data)},
        "setup": {"render_or_reuse_s": render_s, "dataset_setup_s": setup_s},
        "results": results,
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
                    "torch_threads": torch.get_num_threads(),
                    "load_average_1_5_15_min_at_end": list(os.getloadavg())},
        "versions": {"colonorm": colonorm_version, "torch": torch.__version__, **versions()},
        "git_revision": git_revision(),
        "config": to_dict(cfg),
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "loader_speed.json", json.dumps(report, indent=2))
    a, b, c = results["workers"], results["main_process"], results["per_tuple_main_process"]
    md = [
        f"# Loader speed ({width}x{height} pinhole from 1350x1080 omni, {os.cpu_count()} cores)",
        "",
        f"`FrameTupleDataset` on a rendered `c3vd_like` sequence ({frames} frames, {len(ds)} tuples of target + "
        f"sources at -{k}, +{k}), undistorted to a {fov_deg:g}-degree pinhole, target with ground truth; "
        f"batch {batch}, shuffled, median of {runs} passes.",
        "",
        "| mode | tuples/s (median) | runs |",
        "|---|---|---|",
        f"| (a) DataLoader, {a['num_workers']} workers | **{a['tuples_per_s_median']:.1f}** | "
        + ", ".join(f"{x:.1f}" for x in a["tuples_per_s_runs"]) + " |",
        f"| (b) main process | {b['tuples_per_s_median']:.1f} | " + ", ".join(f"{x:.1f}" for x in b["tuples_per_s_runs"]) + " |",
        "",
        f"(c) one tuple in the main process, medians: whole item {1000 * c['total_s']:.0f} ms; of it, decoding "
        f"(3 colour PNGs, depth and normal TIFFs, 2 masks) {1000 * c['decode_s']:.0f} ms, re-gridding the 3 frames "
        f"{1000 * c['regrid_s']:.0f} ms, tensors and the rest {1000 * c['other_s']:.0f} ms.",
        "",
        "Files of frame 0: " + ", ".join(f"{kind} {v / 1e6:.2f} MB" for kind, v in sizes.items()) + ".",
    ]
    atomic_write_text(out / "loader_speed.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    tyro.cli(main)
