"""The mu sweep: what a wrong angular attenuation costs, and whether it can be measured.

The same held-out colons and trajectories rendered with the light's mu in MU (0, 0.5, 1, 2, 4, 8):
  (a) the light-field model's shading error when the assumed mu differs from the true one
      (diffuse colon, direct light; from ``benchmarks/lightfield.py``);
  (b) NR trained at mu = 2 (the networks of ``benchmarks/enface_vs_barrel.py``, trained there or
      here if missing), tested across mu: Abs Rel of NormDepth alone and of ND init + 1xNR per true
      mu, so one reads how wrong mu may be before refinement stops helping;
  (c) ``simlab calibrate`` on two frames of each mu's barrel sequence, started 1.0 above the true
      mu: the recovered mu and intensity against the truth;
  (d) the light the lab knows against the assumed one, on the same data: the training and held-out
      colons re-rendered with the light's mu = ``--light-mu``; ``simlab calibrate`` on two frames of a
      training barrel sequence (started at its default mu 1, the truth unused) writes calibration.json;
      NR trained twice with the same data, seed, steps and ND init, ``train-nr --light
      calibration.json`` (the calibrated mu) and ``--light assumed`` (mu 2); both tested on the
      held-out colons at that mu (NormDepth alone and ND init + 1xNR, mean Abs Rel over frames).
Writes OUT/mu_sweep.{md,json} and OUT/mu_sweep.png. ``--parts`` runs a subset; the data set and the
networks come from ``benchmarks/enface_vs_barrel.py``'s work folder (rendered and trained here when
missing, at ``--size``). Seeds: renders, calibrations and trainings at ``simset.COMMITTED_SEED_SCHEME`` (the
committed results' scheme; a re-rendered sequence keeps the scheme its meta.json records); (d)'s calibration is
``simlab calibrate``'s (:func:`simlab.calibrate.calibrate_folder`, its default start) at that scheme.

    python benchmarks/mu_sweep.py --out benchmarks/results [--work out/enface_vs_barrel] [--light-mu 4]
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import dataclasses
import inspect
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
from simset import build, committed  # noqa: E402

from colonorm.files import atomic_write_text  # noqa: E402
from colonorm.data import open_sequence  # noqa: E402
from colonorm.data.regrid import View, ViewConfig  # noqa: E402
from colonorm.metrics import MetricError, depth_metrics  # noqa: E402
from colonorm.data.dataset import TupleConfig  # noqa: E402
from colonorm.models.refine import refine  # noqa: E402
from colonorm.train import load_checkpoint  # noqa: E402
from colonorm.train_nr import TrainNRConfig, fit_nr, load_refiner  # noqa: E402
from colonorm.data.folds import load_folds, write_folds  # noqa: E402
from simlab.calibrate import CalibrationConfig, calibrate_folder, calibrate_sequence  # noqa: E402
from simlab.config import override, scene_from_dict  # noqa: E402
from simlab.sequence import render_sequence  # noqa: E402
from simlab.sequence import git_revision  # noqa: E402

MU = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0)
PARTS = ("shading", "refinement", "calibration", "light")


def networks(work: Path, size: Size, threads: int) -> dict:
    """The NormDepth and NR networks of ``benchmarks/enface_vs_barrel.py`` (its seed 0), trained here if
    missing (resumes: nothing to do after enface_vs_barrel); its seeded work layout (WORK/seed0/train)
    or the earlier unseeded one (WORK/train)."""
    if "seed" in inspect.signature(train_all).parameters:
        return train_all(work / "seed0", work / "data", size, threads, seed=0)[0]
    return train_all(work, work / "data", size, threads)


def rerender(work: Path, names, mu: float) -> Path:
    """The sequences ``names`` of WORK/data rendered again with the light's mu = ``mu`` (same colon,
    trajectory, seed) into WORK/mu_sweep/mu<mu>/ (resumes); returns that folder."""
    root = work / "mu_sweep" / f"mu{mu:g}"
    for name in names:
        meta = json.loads((work / "data" / name / "meta.json").read_text())
        render_sequence(override(scene_from_dict(meta["config"]), "light", mu=mu), root / name, progress=False)
    return root


def split(work: Path, which: str) -> list[str]:
    folds = load_folds(work / "data" / "folds.json")
    return [s for f in range(folds.k) for s in folds.split(f, which)]


@torch.no_grad()
def score_tests(root: Path, tests, nd, refiners: dict) -> tuple[dict, dict]:
    """Abs Rel (median-scaled) of every test frame under ``root``: NormDepth alone and, for each
    ``name: refiner``, ND init + 1xNR; (per method, per (view type, method)) lists of values."""
    per = {"NormDepth": [], **{name: [] for name in refiners}}
    by_view = {}
    for name in tests:
        seq = open_sequence(root / name)
        view = View(seq.camera, ViewConfig(resolution=(seq.camera.width, seq.camera.height)))
        K = torch.from_numpy(view.camera.K.astype(np.float32))[None]
        for i in range(len(seq)):
            f = view.apply(seq.read_frame(i, gt=True))
            rgb = torch.from_numpy(np.ascontiguousarray(f.rgb)).permute(2, 0, 1)[None]
            d, n = nd.predict_depth(rgb, K)
            preds = [("NormDepth", d[0])]
            for method, refiner in refiners.items():
                cfg1 = dataclasses.replace(refiner.cfg, iterations=1)
                r = refine(rgb, K, refiner.normal_net, refiner.integrator, cfg1, depth=d[0], normals=n[0] if n else None)
                preds.append((method, r.depth))
            for method, pred in preds:
                try:
                    m = depth_metrics(pred[0, 0].numpy(), f.depth_mm).abs_rel
                except MetricError:
                    continue
                per[method].append(m)
                by_view.setdefault((f.view_type, method), []).append(m)
    return per, by_view


def refinement_across_mu(work: Path, size: Size, ckpts: dict) -> tuple[list[dict], dict]:
    """(b): rows per true mu, and the light the NR model records (its assumed mu)."""
    nd = load_checkpoint(ckpts["normdepth"])[0]
    refiner = load_refiner(ckpts["nr"]).eval()
    rows = []
    tests = split(work, "test")
    for mu in MU:
        root = rerender(work, tests, mu)  # the held-out colons and trajectories, re-rendered with this mu
        per, by_view = score_tests(root, tests, nd, {"ND init + 1xNR": refiner})
        row = {"mu": mu, **{f"abs_rel {k}": float(np.mean(v)) for k, v in per.items()},
               "by_view": {f"{vt} / {m}": float(np.mean(v)) for (vt, m), v in sorted(by_view.items())}}
        row["nr_gain"] = row["abs_rel NormDepth"] - row["abs_rel ND init + 1xNR"]
        rows.append(row)
        print(f"mu {mu}: {row}", file=sys.stderr)
    return rows, refiner.light.to_dict()


def light_paths(work: Path, size: Size, ckpts: dict, true_mu: float, calibration_iterations: int) -> dict:
    """(d): the path simlab calibrate -> train-nr --light calibration.json beside --light assumed, on
    the same data re-rendered at ``true_mu`` (see the module docstring)."""
    train, tests = split(work, "train"), split(work, "test")
    root = rerender(work, train + tests, true_mu)
    if not (root / "folds.json").is_file():  # the same split; kept as written, so the NR runs resume on it
        write_folds(root / "folds.json", load_folds(work / "data" / "folds.json"), data_root=str(root))
    barrel = next((s for s in train if s.startswith("barrel")), train[0])
    cal_dir = root / "calibration"
    t = time.perf_counter()
    if not (cal_dir / "calibration.json").is_file():  # `simlab calibrate SEQUENCE --out DIR --frames 0 1`, its default start
        calibrate_folder(root / barrel, cal_dir, frames=(0, 1), config=committed(CalibrationConfig(iterations=calibration_iterations)))
    calibrate_s = time.perf_counter() - t
    cal = json.loads((cal_dir / "calibration.json").read_text())
    view = ViewConfig(resolution=(size.sim.width, size.sim.height))
    arms = {"assumed": "assumed", "calibrated": str(cal_dir / "calibration.json")}
    refiners, seconds = {}, {}
    for arm, light in arms.items():  # as enface_vs_barrel's NR (seed 0), only the light differs
        out = work / "mu_sweep" / f"nr_mu{true_mu:g}_{arm}"
        t = time.perf_counter()
        fit_nr(TrainNRConfig(folds=root / "folds.json", data=(root,), out=out, tuples=TupleConfig(k=1, view=view),
                             steps=size.nr_steps, batch_size=size.batch_size, init=f"normdepth:{ckpts['normdepth']}",
                             checkpoint_every=50, seed=0, seed_scheme=size.sim.seed_scheme, light=light, resume=True))
        seconds[arm] = time.perf_counter() - t
        refiners[arm] = load_refiner(out / "model.pt").eval()
    per, by_view = score_tests(root, tests, load_checkpoint(ckpts["normdepth"])[0], refiners)
    rows = []
    for arm, refiner in refiners.items():
        rows.append({"arm": arm, "light": refiner.light.to_dict(), "abs_rel NormDepth": float(np.mean(per["NormDepth"])),
                     "abs_rel ND init + 1xNR": float(np.mean(per[arm])),
                     "nr_gain": float(np.mean(per["NormDepth"]) - np.mean(per[arm])), "frames": len(per[arm]),
                     "by_view": {vt: float(np.mean(v)) for (vt, m), v in sorted(by_view.items()) if m == arm},
                     "train_s": seconds[arm]})
        print(f"light {arm}: {rows[-1]}", file=sys.stderr)
    return {"true_mu": true_mu, "calibration": {"sequence": barrel, "frames": [0, 1], "mu": cal["mu"], "intensity": cal["intensity"],
                                                "mu_error": cal["mu"] - true_mu, "seconds": calibrate_s,
                                                "path": str(cal_dir / "calibration.json")},
            "rows": rows, "train_sequences": len(train), "test_sequences": len(tests)}


def calibration_across_mu(work: Path, iterations: int) -> list[dict]:
    """(c): the first held-out barrel sequence at each mu (rendered as in (b) when missing)."""
    rows = []
    tests = split(work, "test")
    barrel = next(s for s in tests if s.startswith("barrel"))
    for mu in MU:
        seq = rerender(work, [barrel], mu) / barrel
        meta = json.loads((seq / "meta.json").read_text())
        cfg = committed(CalibrationConfig(init_mu=mu + 1.0, iterations=iterations))
        t = time.perf_counter()
        res, _ = calibrate_sequence(seq, frames=(0, 1), config=cfg)
        true_i = meta["light"]["intensity"]
        rows.append({"mu": mu, "init_mu": mu + 1.0, "recovered_mu": res.mu, "mu_error": res.mu - mu,
                     "intensity_rel_error": res.intensity / true_i - 1.0, "seconds": time.perf_counter() - t,
                     "pixels": res.n_pixels, "saturated": res.n_saturated})
        print(f"calibration mu {mu}: {rows[-1]}", file=sys.stderr)
    return rows


def _plot(shading: dict | None, refine_rows: list[dict] | None, nr_mu: float, calib: list[dict] | None, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [p for p, v in (("a", shading), ("b", refine_rows), ("c", calib)) if v]
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4), squeeze=False)
    ax = dict(zip(panels, axes[0]))
    if shading:
        for mu, row in shading["median_rel_error_intensity_refit"].items():
            ax["a"].plot([float(a) for a in row], [100 * v for v in row.values()], marker="o", label=f"true {mu}")
        ax["a"].set(xlabel="assumed mu", ylabel="median shading error after intensity refit (%)", title="(a) light-field model")
        ax["a"].legend(fontsize=7)
    if refine_rows:
        mus = [r["mu"] for r in refine_rows]
        ax["b"].plot(mus, [r["abs_rel NormDepth"] for r in refine_rows], "o-", label="NormDepth")
        ax["b"].plot(mus, [r["abs_rel ND init + 1xNR"] for r in refine_rows], "s-", label=f"ND init + 1xNR (assumes mu = {nr_mu:g})")
        ax["b"].axvline(nr_mu, color="grey", ls=":")
        ax["b"].set(xlabel="true mu of the test renders", ylabel="Abs Rel", title=f"(b) refinement trained at mu = {nr_mu:g}")
        ax["b"].legend(fontsize=8)
    if calib:
        ax["c"].plot([r["mu"] for r in calib], [r["recovered_mu"] for r in calib], "o", label="recovered")
        ax["c"].plot([0, 8], [0, 8], "k:", label="truth")
        ax["c"].set(xlabel="true mu", ylabel="recovered mu", title="(c) simlab calibrate (start: true + 1)")
        ax["c"].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(out: Path = Path("benchmarks/results"), work: Path = Path("out/enface_vs_barrel"), size: Size = SMALL,
         calibration_iterations: int = 150, threads: int = 2, parts: tuple[str, ...] = PARTS, light_mu: float = 4.0) -> None:
    """Run the parts of the mu sweep and write OUT/mu_sweep.{md,json,png}.

    Args:
        out: Report folder.
        work: Work folder of benchmarks/enface_vs_barrel.py (its data and trained networks are reused; rendered
            and trained here at --size when missing).
        size: Sizes (must match the enface_vs_barrel run whose networks are reused).
        calibration_iterations: Adam steps of each calibration.
        threads: torch CPU threads.
        parts: Which parts to run: shading (a), refinement (b), calibration (c), light (d).
        light_mu: True mu of the light in part (d)'s re-rendered training and test colons.
    """
    unknown = [p for p in parts if p not in PARTS]
    if unknown or not parts:
        raise ValueError(f"parts: expected some of {PARTS}, got {list(parts)}")
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    shading = shading_sweep("barrel", (5, 25, 45), (160, 128), 16) if "shading" in parts else None
    refine_rows = calib = light = None
    nr_light = {"mu": 2.0}
    if {"refinement", "calibration", "light"} & set(parts):
        build(work / "data", size.sim, progress=True)  # resumes: nothing to do after enface_vs_barrel
        ckpts = networks(work, size, threads)
        if "refinement" in parts:
            refine_rows, nr_light = refinement_across_mu(work, size, ckpts)
        if "calibration" in parts:
            calib = calibration_across_mu(work, calibration_iterations)
        if "light" in parts:
            light = light_paths(work, size, ckpts, light_mu, calibration_iterations)
    result = {"mu": list(MU), "parts": list(parts), "shading": shading, "refinement": refine_rows, "refinement_nr_light": nr_light,
              "calibration": calib, "light": light, "elapsed_s": time.perf_counter() - t0, "size": dataclasses.asdict(size),
              "git": git_revision(), "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "cuda": torch.cuda.is_available()}}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "mu_sweep.json", json.dumps(result, indent=2))
    _plot(shading, refine_rows, nr_light["mu"], calib, out / "mu_sweep.png")
    command = f"python benchmarks/mu_sweep.py --out {out}" + (f" --parts {' '.join(parts)}" if tuple(parts) != PARTS else "")
    lines = ["# The mu sweep", "",
             f"Command: `{command}`. Machine: {os.cpu_count()} CPUs, {platform.platform()}, "
             f"CUDA {torch.cuda.is_available()}; {result['elapsed_s'] / 60:.1f} min; git {result['git']}.", ""]
    if shading:
        assumed = list(next(iter(shading["median_rel_error_intensity_refit"].values())))
        lines += ["## (a) Shading error of the light-field model vs assumed mu (median %, after refitting the intensity)", "",
                  "| true \\ assumed | " + " | ".join(assumed) + " |", "|---|" + "---|" * len(assumed)]
        for mu, row in shading["median_rel_error_intensity_refit"].items():
            lines.append(f"| {mu} | " + " | ".join(f"{100 * v:.1f}" for v in row.values()) + " |")
        lines.append("")
    if refine_rows:
        lines += [f"## (b) NR trained at mu = {nr_light['mu']:g}, tested across mu (held-out colons, {size.sim.width}x{size.sim.height}, "
                  f"{size.sim.frames} frames per sequence, mean Abs Rel over frames)", "",
                  f"The NR model records its light: mu {nr_light['mu']:g} ({nr_light.get('source', 'assumed')}).", "",
                  "| true mu | NormDepth | ND init + 1xNR | NR gain (Abs Rel) |", "|---|---|---|---|"]
        for r in refine_rows:
            lines.append(f"| {r['mu']:g} | {r['abs_rel NormDepth']:.4f} | {r['abs_rel ND init + 1xNR']:.4f} | {r['nr_gain']:+.4f} |")
        lines.append("")
    if calib:
        lines += ["## (c) Light calibration by differentiable rendering (barrel sequence, frames 0-1, start = true mu + 1)", "",
                  "| true mu | recovered mu | mu error | intensity error | time (s) |", "|---|---|---|---|---|"]
        for r in calib:
            lines.append(f"| {r['mu']:g} | {r['recovered_mu']:.3f} | {r['mu_error']:+.3f} | {100 * r['intensity_rel_error']:+.2f} % | "
                         f"{r['seconds']:.0f} |")
        lines.append("")
    if light:
        c = light["calibration"]
        lines += [f"## (d) The calibrated light against the assumed one (true mu = {light['true_mu']:g}; {light['train_sequences']} training "
                  f"and {light['test_sequences']} held-out colons re-rendered at it)", "",
                  f"`simlab calibrate` on {c['sequence']} frames 0-1 (start mu 1): mu {c['mu']:.3f} (error {c['mu_error']:+.3f}), "
                  f"{c['seconds']:.0f} s. NR trained twice on the same data, seed, steps {list(size.nr_steps)} and ND init; only "
                  "`train-nr --light` differs. Mean Abs Rel over the held-out frames.", "",
                  "| train-nr --light | mu NR assumed | NormDepth | ND init + 1xNR | NR gain (Abs Rel) |", "|---|---|---|---|---|"]
        for r in light["rows"]:
            src = "calibration.json" if r["arm"] == "calibrated" else "assumed"
            lines.append(f"| {src} | {r['light']['mu']:.3f} | {r['abs_rel NormDepth']:.4f} | {r['abs_rel ND init + 1xNR']:.4f} | "
                         f"{r['nr_gain']:+.4f} |")
        lines.append("")
    if shading or refine_rows or calib:
        lines += ["![mu sweep](mu_sweep.png)", ""]
    atomic_write_text(out / "mu_sweep.md", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    tyro.cli(main)
