"""Why NormDepth collapses when every loss term moves every network, and what keeps it learning.

Trains the same NormDepth (and Monodepth2 for reference) on the same small simulated set, changing
only where the gradients of the normal terms go (``InitLossWeights.consistency_to_pose`` and
``InitLossWeights.orthogonality_to_depth``):

  Monodepth2                       photometric + smoothness, no normal decoder;
  coupled                          every term reaches every network (the paper's L_init read literally);
  pose from L_photo                L_norm and L_depth do not move the pose network;
  L_orth -> N                      L_orth trains only the normals (and the shared encoder);
  pose from L_photo, L_orth -> N   as above, and L_orth trains only the normals (this project's default);
  coupled, earlier reading         coupled, with the mean over M's pixels and L_sm on the upsampled inverse depth
                                   (the objective this collapse was first found with).
Every variant starts from its preset's objective (``colonorm.train.PRESET_DEFAULTS``: Monodepth2's exactly,
and L_init as InitLossWeights reads it) and changes only the fields listed.

Reports the validation Abs Rel (held-out colons, median-scaled) during training, beside the score of a
constant depth (what a collapsed network gets), the spread of the predicted depth and how far the
predicted camera moves relative to the truth. Writes
OUT/normdepth_coupling.{md,json} and a plot. Seeds: the set is rendered and the networks trained at
``simset.COMMITTED_SEED_SCHEME``, the committed results' scheme.

    python benchmarks/normdepth_coupling.py --out benchmarks/results [--steps 300]
    python benchmarks/normdepth_coupling.py --out benchmarks/results --picture-only   # the plot from the JSON
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import dataclasses
import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from simset import COMMITTED_SEED_SCHEME, SimSetConfig, build  # noqa: E402

from colonorm.data.dataset import FrameTupleDataset, TupleConfig  # noqa: E402
from colonorm.data.regrid import ViewConfig  # noqa: E402
from colonorm.files import atomic_write_bytes, atomic_write_text, git_revision  # noqa: E402
from colonorm.metrics import MetricError, depth_metrics  # noqa: E402
from colonorm.run import read_log  # noqa: E402
from colonorm.train import PRESET_DEFAULTS, load_checkpoint, preset_config, train_nd  # noqa: E402

VARIANTS = {
    "Monodepth2": ("monodepth2", {}),
    "coupled": ("normdepth", {"consistency_to_pose": True, "orthogonality_to_depth": True}),
    "pose from L_photo": ("normdepth", {"consistency_to_pose": False, "orthogonality_to_depth": True}),
    "L_orth -> N": ("normdepth", {"consistency_to_pose": True, "orthogonality_to_depth": False}),
    "pose from L_photo, L_orth -> N": ("normdepth", {"consistency_to_pose": False, "orthogonality_to_depth": False}),
    "coupled, earlier reading": ("normdepth", {"consistency_to_pose": True, "orthogonality_to_depth": True, "photo_mean": "masked",
                                               "smoothness_scale": "full", "smoothness_of": "inverse_depth"}),
}


@dataclass(frozen=True)
class Size:
    sim: SimSetConfig = SimSetConfig(train_seeds=3, test_seeds=1, frames=24, width=128, height=96, spp=8, seed_scheme=COMMITTED_SEED_SCHEME)
    steps: int = 300
    batch_size: int = 4
    lr: float = 2e-4


@torch.no_grad()
def shape_and_motion(ckpt: Path, val: FrameTupleDataset, n: int = 16) -> dict:
    """Over ``n`` validation targets: the predicted depth's spread (p95 / p5) beside the ground truth's, and
    the scale-free motion ratio ``(|t| / median depth)_pred / (|t| / median depth)_gt`` of the pose to the
    previous frame (1: consistent with the truth; near 0: the pose network stopped moving the camera)."""
    model, _, _ = load_checkpoint(ckpt)
    idx = np.linspace(0, len(val) - 1, min(n, len(val))).round().astype(int)
    spread, gt_spread, motion = [], [], []
    for i in idx:
        it = val[int(i)]
        m = it["depth_valid"][0].numpy() & (it["depth_mm"][0].numpy() > 0)
        if m.sum() < 10:
            continue
        out = model(it["rgb"][None], it["K"][None], it["src_rgb"][None], val.offsets, source_geometry=False)
        p, g = out.depth_mm[0][0, 0].numpy()[m], it["depth_mm"][0].numpy()[m]
        spread.append(np.percentile(p, 95) / np.percentile(p, 5))
        gt_spread.append(np.percentile(g, 95) / np.percentile(g, 5))
        t_gt = float(it["src_T_tgt"][0][:3, 3].norm())
        if t_gt > 1e-6:
            t_pred = float(out.src_T_tgt[0][0, :3, 3].norm())
            motion.append((t_pred / np.median(p)) / (t_gt / np.median(g)))
    return {"depth_p95_over_p5": float(np.mean(spread)), "gt_p95_over_p5": float(np.mean(gt_spread)),
            "motion_ratio": float(np.median(motion)) if motion else float("nan")}


def constant_score(val: FrameTupleDataset, n: int = 16) -> float:
    """Mean Abs Rel of a constant depth (after median scaling) over the validation targets."""
    idx = np.linspace(0, len(val) - 1, min(n, len(val))).round().astype(int)
    scores = []
    for i in idx:
        it = val[int(i)]
        g, m = it["depth_mm"][0].numpy(), it["depth_valid"][0].numpy()
        try:
            scores.append(depth_metrics(np.ones_like(g), g, mask=m).abs_rel)
        except MetricError:
            continue
    return float(np.mean(scores))


def plot(rows: dict, const: float, path: Path) -> None:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.5, 4))
    for name, r in rows.items():
        ax.plot([v[0] for v in r["val"]], [v[1] for v in r["val"]], "o-", label=name)
    ax.axhline(const, color="k", ls=":", label="constant depth")
    ax.set(xlabel="training step", ylabel="validation Abs Rel (held-out colons)", title="NormDepth: where the normal terms' gradients go")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)  # beside the curves, not on them
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def main(out: Path = Path("benchmarks/results"), work: Path = Path("out/normdepth_coupling"), steps: int = 300, threads: int = 2,
         picture_only: bool = False) -> None:
    """Train every variant (resumable) and write OUT/normdepth_coupling.{md,json,png}.

    Args:
        out: Folder for the report.
        work: Folder for the data and the runs.
        steps: Training steps of every variant.
        threads: torch CPU threads.
        picture_only: Redraw OUT/normdepth_coupling.png from OUT/normdepth_coupling.json; nothing is trained.
    """
    if picture_only:
        result = json.loads((out / "normdepth_coupling.json").read_text())
        plot(result["rows"], result["constant_depth_abs_rel"], out / "normdepth_coupling.png")
        return
    size = Size(steps=steps)
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    data = work / "data"
    build(data, size.sim, progress=True)
    folds = data / "folds.json"
    view = ViewConfig(resolution=(size.sim.width, size.sim.height))
    val = FrameTupleDataset.from_folds(folds, 0, "test", data, TupleConfig(k=1, view=view, ground_truth=True, augment=False))
    const = constant_score(val)
    rows = {}
    for name, (preset, flags) in VARIANTS.items():
        run = work / name.replace(" ", "_").replace(",", "").replace(">", "")
        cfg = preset_config(preset, data=(data,), folds=folds, out=run, width=size.sim.width, height=size.sim.height,
                            batch_size=size.batch_size, steps=size.steps, lr=size.lr, num_workers=0, val_every=max(size.steps // 6, 1),
                            val_tuples=16, checkpoint_every=100, threads=threads, seed_scheme=size.sim.seed_scheme,
                            weights=dataclasses.replace(PRESET_DEFAULTS[preset][1], **flags), resume=(run / "checkpoint.pt").is_file())
        t = time.perf_counter()
        train_nd(cfg)
        log = read_log(run / "log.jsonl")
        last = [r for r in log if "loss" in r][-1]["loss"]
        rows[name] = {"preset": preset, "flags": flags, "final_loss": last, "seconds": time.perf_counter() - t,
                      "val": [(r["step"], r["val"]["abs_rel"]) for r in log if "abs_rel" in r.get("val", {})],
                      **shape_and_motion(run / "checkpoint.pt", val)}
        if not rows[name]["val"]:
            raise RuntimeError(f"{name}: no validation record with ground truth in {run / 'log.jsonl'}")
        print(f"{name}: {rows[name]['val'][-1]}, spread {rows[name]['depth_p95_over_p5']:.2f}, motion {rows[name]['motion_ratio']:.2f}",
              file=sys.stderr)
    result = {"rows": rows, "constant_depth_abs_rel": const, "size": {"steps": steps, "sim": vars(size.sim), "batch": size.batch_size,
              "lr": size.lr}, "threads": threads, "total_s": time.perf_counter() - t0, "git": git_revision(),
              "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "cuda": torch.cuda.is_available()}}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "normdepth_coupling.json", json.dumps(result, indent=2))
    plot(rows, const, out / "normdepth_coupling.png")
    gt_spread = next(iter(rows.values()))["gt_p95_over_p5"]
    lines = ["# NormDepth: where the normal terms' gradients go", "",
             f"Command: `python benchmarks/normdepth_coupling.py --out {out} --steps {steps}`. Machine: {os.cpu_count()} CPUs, "
             f"{platform.platform()}, torch {threads} threads; {result['total_s'] / 60:.1f} min; git {result['git']}. "
             f"{size.sim.train_seeds} training colons per view type, {size.sim.test_seeds} held out, {size.sim.frames} frames at "
             f"{size.sim.width}x{size.sim.height}; {steps} steps of batch {size.batch_size}, lr {size.lr}, ResNet-18 from scratch.", "",
             f"A constant depth scores Abs Rel {const:.3f}; the ground truth's depth spread (p95 / p5, mean over frames) is {gt_spread:.2f}.", "",
             "Motion ratio: the predicted translation over the predicted median depth, divided by the same for the truth "
             "(median over frames; 1 is consistent, near 0 the pose network has stopped moving the camera).", "",
             "| variant | L_norm, L_depth move the pose | L_orth moves the depth | val Abs Rel (last) | best | depth p95 / p5 | motion ratio | final L_orth |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        f = r["flags"]
        yn = lambda k: ("-" if not f else ("yes" if f[k] else "no"))  # noqa: E731
        name = name + (" (mean over M, L_sm at full resolution)" if "photo_mean" in f else "")
        lines.append(f"| {name} | {yn('consistency_to_pose')} | {yn('orthogonality_to_depth')} | {r['val'][-1][1]:.3f} | "
                     f"{min(v for _, v in r['val']):.3f} | {r['depth_p95_over_p5']:.2f} | {r['motion_ratio']:.2f} | "
                     f"{r['final_loss']['orthogonality']:.4f} |")
    lines += ["", "![validation Abs Rel during training](normdepth_coupling.png)", ""]
    atomic_write_text(out / "normdepth_coupling.md", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    tyro.cli(main)
