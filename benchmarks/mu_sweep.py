"""The mu sweep: what a wrong angular attenuation costs, and whether it can be measured.

The same held-out colons and trajectories rendered with the light's mu in MU (0, 0.5, 1, 2, 4, 8):
  (a) the light-field model's shading error when the assumed mu differs from the true one
      (diffuse colon, direct light; from ``benchmarks/lightfield.py``);
  (b) NR trained at mu = 2 (the networks of ``benchmarks/enface_vs_barrel.py``, trained there or
      here if missing), tested across mu: Abs Rel of NormDepth alone and of ND init + 1xNR per true
      mu, so one reads how wrong mu may be before refinement stops helping;
  (c) ``simlab calibrate`` on two frames of each mu's barrel sequence, started 1.0 above the true
      mu: the recovered mu and intensity against the truth.
Writes OUT/mu_sweep.{md,json} and OUT/mu_sweep.png.

    python benchmarks/mu_sweep.py --out benchmarks/results [--work out/enface_vs_barrel]
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from enface_vs_barrel import SMALL, Size, train_all  # noqa: E402
from lightfield import shading_sweep  # noqa: E402

from colonorm.files import atomic_write_text  # noqa: E402
from colonorm.data import open_sequence  # noqa: E402
from colonorm.data.regrid import View, ViewConfig  # noqa: E402
from colonorm.metrics import MetricError, depth_metrics  # noqa: E402
from colonorm.models.refine import refine  # noqa: E402
from colonorm.train import load_checkpoint  # noqa: E402
from colonorm.train_nr import load_refiner  # noqa: E402
from colonorm.data.folds import load_folds  # noqa: E402
from simlab.calibrate import CalibrationConfig, calibrate_sequence  # noqa: E402
from simlab.config import override, scene_from_dict  # noqa: E402
from simlab.sequence import render_sequence  # noqa: E402
from simlab.sequence import git_revision  # noqa: E402

MU = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0)


@torch.no_grad()
def refinement_across_mu(work: Path, size: Size, ckpts: dict) -> list[dict]:
    nd = load_checkpoint(ckpts["normdepth"])[0]
    refiner = load_refiner(ckpts["nr"]).eval()
    cfg1 = dataclasses.replace(refiner.cfg, iterations=1)
    rows = []
    tests = [s for f in range(load_folds(work / "data" / "folds.json").k) for s in load_folds(work / "data" / "folds.json").split(f, "test")]
    for mu in MU:
        root = work / "mu_sweep" / f"mu{mu:g}"
        for name in tests:  # the held-out colons and trajectories, re-rendered with this mu
            meta = json.loads((work / "data" / name / "meta.json").read_text())
            render_sequence(override(scene_from_dict(meta["config"]), "light", mu=mu), root / name, progress=False)
        per = {"NormDepth": [], "ND init + 1xNR": []}
        by_view = {}
        for name in tests:
            seq = open_sequence(root / name)
            view = View(seq.camera, ViewConfig(resolution=(seq.camera.width, seq.camera.height)))
            K = torch.from_numpy(view.camera.K.astype(np.float32))[None]
            for i in range(len(seq)):
                f = view.apply(seq.read_frame(i, gt=True))
                rgb = torch.from_numpy(np.ascontiguousarray(f.rgb)).permute(2, 0, 1)[None]
                d, n = nd.predict_depth(rgb, K)
                r = refine(rgb, K, refiner.normal_net, refiner.integrator, cfg1, depth=d[0], normals=n[0] if n else None)
                for method, pred in (("NormDepth", d[0]), ("ND init + 1xNR", r.depth)):
                    try:
                        m = depth_metrics(pred[0, 0].numpy(), f.depth_mm).abs_rel
                    except MetricError:
                        continue
                    per[method].append(m)
                    by_view.setdefault((f.view_type, method), []).append(m)
        row = {"mu": mu, **{f"abs_rel {k}": float(np.mean(v)) for k, v in per.items()},
               "by_view": {f"{vt} / {m}": float(np.mean(v)) for (vt, m), v in sorted(by_view.items())}}
        row["nr_gain"] = row["abs_rel NormDepth"] - row["abs_rel ND init + 1xNR"]
        rows.append(row)
        print(f"mu {mu}: {row}", file=sys.stderr)
    return rows


def calibration_across_mu(work: Path, iterations: int) -> list[dict]:
    rows = []
    for mu in MU:
        seq = next((work / "mu_sweep" / f"mu{mu:g}").glob("barrel_*"))
        meta = json.loads((seq / "meta.json").read_text())
        cfg = CalibrationConfig(init_mu=mu + 1.0, iterations=iterations)
        t = time.perf_counter()
        res, _ = calibrate_sequence(seq, frames=(0, 1), config=cfg)
        true_i = meta["light"]["intensity"]
        rows.append({"mu": mu, "init_mu": mu + 1.0, "recovered_mu": res.mu, "mu_error": res.mu - mu,
                     "intensity_rel_error": res.intensity / true_i - 1.0, "seconds": time.perf_counter() - t,
                     "pixels": res.n_pixels, "saturated": res.n_saturated})
        print(f"calibration mu {mu}: {rows[-1]}", file=sys.stderr)
    return rows


def _plot(shading: dict, refine_rows: list[dict], calib: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    for mu, row in shading["median_rel_error_intensity_refit"].items():
        ax[0].plot([float(a) for a in row], [100 * v for v in row.values()], marker="o", label=f"true {mu}")
    ax[0].set(xlabel="assumed mu", ylabel="median shading error after intensity refit (%)", title="(a) light-field model")
    ax[0].legend(fontsize=7)
    mus = [r["mu"] for r in refine_rows]
    ax[1].plot(mus, [r["abs_rel NormDepth"] for r in refine_rows], "o-", label="NormDepth")
    ax[1].plot(mus, [r["abs_rel ND init + 1xNR"] for r in refine_rows], "s-", label="ND init + 1xNR (assumes mu = 2)")
    ax[1].axvline(2.0, color="grey", ls=":")
    ax[1].set(xlabel="true mu of the test renders", ylabel="Abs Rel", title="(b) refinement trained at mu = 2")
    ax[1].legend(fontsize=8)
    ax[2].plot([r["mu"] for r in calib], [r["recovered_mu"] for r in calib], "o", label="recovered")
    ax[2].plot([0, 8], [0, 8], "k:", label="truth")
    ax[2].set(xlabel="true mu", ylabel="recovered mu", title="(c) simlab calibrate (start: true + 1)")
    ax[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(out: Path = Path("benchmarks/results"), work: Path = Path("out/enface_vs_barrel"), size: Size = SMALL,
         calibration_iterations: int = 150, threads: int = 2) -> None:
    """Run the three parts of the mu sweep and write OUT/mu_sweep.{md,json,png}.

    Args:
        out: Report folder.
        work: Work folder of benchmarks/enface_vs_barrel.py (its trained networks are reused).
        size: Sizes (must match the enface_vs_barrel run whose networks are reused).
        calibration_iterations: Adam steps of each calibration.
        threads: torch CPU threads.
    """
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    shading = shading_sweep("barrel", (5, 25, 45), (160, 128), 16)
    ckpts = train_all(work, work / "data", size, threads)  # resumes: nothing to do after enface_vs_barrel
    refine_rows = refinement_across_mu(work, size, ckpts)
    calib = calibration_across_mu(work, calibration_iterations)
    result = {"mu": list(MU), "shading": shading, "refinement": refine_rows, "calibration": calib,
              "elapsed_s": time.perf_counter() - t0, "size": dataclasses.asdict(size), "git": git_revision(),
              "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "cuda": torch.cuda.is_available()}}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "mu_sweep.json", json.dumps(result, indent=2))
    _plot(shading, refine_rows, calib, out / "mu_sweep.png")
    assumed = list(next(iter(shading["median_rel_error_intensity_refit"].values())))
    lines = ["# The mu sweep", "",
             f"Command: `python benchmarks/mu_sweep.py --out {out}`. Machine: {os.cpu_count()} CPUs, {platform.platform()}, "
             f"CUDA {torch.cuda.is_available()}; {result['elapsed_s'] / 60:.1f} min; git {result['git']}.", "",
             "## (a) Shading error of the light-field model vs assumed mu (median %, after refitting the intensity)", "",
             "| true \\ assumed | " + " | ".join(assumed) + " |", "|---|" + "---|" * len(assumed)]
    for mu, row in shading["median_rel_error_intensity_refit"].items():
        lines.append(f"| {mu} | " + " | ".join(f"{100 * v:.1f}" for v in row.values()) + " |")
    lines += ["", f"## (b) NR trained at mu = 2, tested across mu (held-out colons, {size.sim.width}x{size.sim.height}, "
              f"{size.sim.frames} frames per sequence, mean Abs Rel over frames)", "",
              "| true mu | NormDepth | ND init + 1xNR | NR gain (Abs Rel) |", "|---|---|---|---|"]
    for r in refine_rows:
        lines.append(f"| {r['mu']:g} | {r['abs_rel NormDepth']:.4f} | {r['abs_rel ND init + 1xNR']:.4f} | {r['nr_gain']:+.4f} |")
    lines += ["", "## (c) Light calibration by differentiable rendering (barrel sequence, frames 0-1, start = true mu + 1)", "",
              "| true mu | recovered mu | mu error | intensity error | time (s) |", "|---|---|---|---|---|"]
    for r in calib:
        lines.append(f"| {r['mu']:g} | {r['recovered_mu']:.3f} | {r['mu_error']:+.3f} | {100 * r['intensity_rel_error']:+.2f} % | "
                     f"{r['seconds']:.0f} |")
    lines += ["", "![mu sweep](mu_sweep.png)", ""]
    atomic_write_text(out / "mu_sweep.md", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    tyro.cli(main)
