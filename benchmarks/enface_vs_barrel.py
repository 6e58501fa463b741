"""En face vs down-the-barrel: the six rows of the paper's Table 1 on held-out simulated colons.

One command, each stage resumable (rerunning skips what is done):
  1. render the simulated set (``benchmarks/simset.py``): barrel, en face and transition sequences of
     several colons; the test colons' seeds are never used for training;
  2. train Monodepth2, NormDepth - L_norm and NormDepth self-supervised on the training sequences
     (``colonorm train-nd`` presets);
  3. train NR (three phases, ``colonorm train-nr``) supervised on the training sequences with the
     NormDepth init;
  4. predict the test sequences with every method: the three networks, ND init + 1xNR,
     ND init + 4xNR, flat init + 4xNR, and the ground-truth depth itself (the fusion floor);
  5. score them with ``colonorm evaluate`` (depth metrics with median scaling, fused meshes, Chamfer
     after Procrustes + scale), overall and per view type.
Depth is fused with the ground-truth poses for every method **(choice)**, so the Chamfer distance
measures depth, not pose drift. Writes OUT/enface_vs_barrel.{md,json} and the evaluation under
OUT/eval/ (meshes, figures). The default size fits 2 CPU cores (about 1.3 hours: ~25 minutes per
NormDepth network, ~12 for Monodepth2); ``--full`` is the size for a GPU.

    python benchmarks/enface_vs_barrel.py --out benchmarks/results [--work out/enface_vs_barrel] [--full]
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
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from simset import SimSetConfig, build  # noqa: E402

from colonorm.files import atomic_write_text, atomic_write_tiff  # noqa: E402
from colonorm.data import open_sequence  # noqa: E402
from colonorm.data.folds import load_folds  # noqa: E402
from colonorm.data.regrid import View, ViewConfig  # noqa: E402
from colonorm.evaluate import EvalSettings, evaluate  # noqa: E402
from colonorm.metrics import ChamferConfig  # noqa: E402
from colonorm.models.refine import refine  # noqa: E402
from colonorm.train import TrainConfig, load_checkpoint, train_nd  # noqa: E402
from colonorm.train_nr import TrainNRConfig, fit_nr, load_refiner  # noqa: E402
from colonorm.data.dataset import TupleConfig  # noqa: E402

ND_PRESETS = ("monodepth2", "normdepth-no-lnorm", "normdepth")
ROWS = ("Monodepth2", "NormDepth - L_norm", "NormDepth", "ND init + 1xNR", "ND init + 4xNR", "flat init + 4xNR")


@dataclass(frozen=True)
class Size:
    """How big the experiment is."""

    sim: SimSetConfig = SimSetConfig(train_seeds=3, test_seeds=2, frames=24, width=160, height=128, spp=8)
    """The simulated set (the networks see it at its render resolution)."""
    nd_steps: int = 1000
    """Training steps of each NormDepth / Monodepth2 run."""
    nr_steps: tuple[int, int, int] = (300, 150, 150)
    """Steps of the three NR phases."""
    batch_size: int = 4
    """Tuples per step."""
    lr: float = 2e-4
    """Learning rate of the self-supervised networks."""


SMALL = Size()
FULL = Size(sim=SimSetConfig(train_seeds=12, test_seeds=3, frames=80, width=320, height=256, spp=32),
            nd_steps=20000, nr_steps=(4000, 2000, 2000), batch_size=8, lr=1e-4)


def train_all(work: Path, data: Path, size: Size, threads: int) -> dict[str, Path]:
    ckpts = {}
    folds = data / "folds.json"
    for preset in ND_PRESETS:
        out = work / "train" / preset
        cfg = TrainConfig(data=(data,), folds=folds, out=out, preset=preset, width=size.sim.width, height=size.sim.height,
                          batch_size=size.batch_size, steps=size.nd_steps, lr=size.lr, num_workers=0, val_every=max(size.nd_steps // 4, 1),
                          val_tuples=16, checkpoint_every=100, threads=threads, resume=(out / "checkpoint.pt").is_file())
        t = time.perf_counter()
        train_nd(cfg)
        print(f"{preset}: trained in {time.perf_counter() - t:.0f} s", file=sys.stderr)
        ckpts[preset] = out / "checkpoint.pt"
    out = work / "train" / "nr"
    view = ViewConfig(resolution=(size.sim.width, size.sim.height))
    nr = TrainNRConfig(folds=folds, data_root=data, out=out, tuples=TupleConfig(k=1, view=view), steps=size.nr_steps,
                       batch_size=size.batch_size, init=f"normdepth:{ckpts['normdepth']}", checkpoint_every=50)
    t = time.perf_counter()
    fit_nr(nr)
    print(f"NR: trained in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    ckpts["nr"] = out / "model.pt"
    return ckpts


@torch.no_grad()
def predict_all(work: Path, data: Path, ckpts: dict[str, Path]) -> dict[str, Path]:
    """Every method's depth for every test frame, as PRED/<sequence>/NNNN_depth.tiff (float32)."""
    folds = load_folds(data / "folds.json")
    tests = [s for f in range(folds.k) for s in folds.split(f, "test")]
    nets = {p: load_checkpoint(ckpts[p])[0] for p in ND_PRESETS}
    refiner = load_refiner(ckpts["nr"]).eval()
    cfg = refiner.cfg
    variants = {"ND init + 1xNR": ("normdepth", 1), "ND init + 4xNR": ("normdepth", 4), "flat init + 4xNR": (None, 4)}
    dirs = {name: work / "pred" / name.replace(" ", "_").replace("+", "plus") for name in (*ROWS, "ground truth")}
    for seq_name in tests:
        seq = open_sequence(data / seq_name)
        view = View(seq.camera, ViewConfig(resolution=(seq.camera.width, seq.camera.height)))
        K = torch.from_numpy(view.camera.K.astype(np.float32))[None]
        for d in dirs.values():
            (d / seq_name).mkdir(parents=True, exist_ok=True)
        for i in tqdm(range(len(seq)), desc=f"predict {seq_name}", file=sys.stderr):
            name = f"{i:04d}_depth.tiff"
            if all((d / seq_name / name).is_file() for d in dirs.values()):
                continue
            frame = view.apply(seq.read_frame(i, gt=True))
            rgb = torch.from_numpy(np.ascontiguousarray(frame.rgb)).permute(2, 0, 1)[None]
            mask = torch.from_numpy(np.ascontiguousarray(frame.fov_mask))[None, None] if frame.fov_mask is not None else None
            out = {"ground truth": frame.depth_mm}
            nd = {}
            for preset, row in zip(ND_PRESETS, ROWS[:3]):
                depth, normals = nets[preset].predict_depth(rgb, K)
                nd[preset] = (depth[0], normals[0] if normals else None)
                out[row] = depth[0][0, 0].numpy()
            for row, (init, n) in variants.items():
                d0, n0 = nd[init] if init else (None, None)
                r = refine(rgb, K, refiner.normal_net, refiner.integrator, dataclasses.replace(cfg, iterations=n),
                           mask=mask, depth=d0, normals=n0)
                out[row] = r.depth[0, 0].numpy()
            for row, d in out.items():
                atomic_write_tiff(dirs[row] / seq_name / name, np.ascontiguousarray(d, dtype=np.float32))  # any unit
    return dirs


def copy_headline_pictures(figures: Path, out: Path) -> dict[str, str]:
    """The first depth/error figure of NormDepth per view type and the mesh pictures of NormDepth and of
    ground-truth fusion (coverage-coloured) on the barrel test colon, copied to OUT."""
    import shutil

    picks = {}
    for preset in ("barrel", "enface"):
        found = sorted((figures / "NormDepth").glob(f"{preset}_*_depth.png"))
        if found:
            picks[f"NormDepth depth and error, {preset}"] = found[len(found) // 2]
    for method in ("NormDepth", "ground truth"):
        found = sorted((figures / method).glob("barrel_*_mesh.png"))
        if found:
            picks[f"{method} fused mesh beside the coverage-coloured ground truth"] = found[0]
    copied = {}
    for k, src in picks.items():
        dst = out / ("enface_vs_barrel_" + src.parent.name.replace(" ", "_") + "_" + src.name)
        shutil.copyfile(src, dst)
        copied[k] = str(dst)
    return copied


def main(out: Path = Path("benchmarks/results"), work: Path = Path("out/enface_vs_barrel"), full: bool = False,
         size: Size = SMALL, threads: int = 2) -> None:
    """Render, train, predict and evaluate; write OUT/enface_vs_barrel.{md,json}.

    Args:
        out: Folder for the report.
        work: Folder for the data, checkpoints, predictions and evaluation (resumable).
        full: The GPU size (more colons, longer sequences, 320x256, full training); replaces --size.
        size: The experiment's size (the default fits 2 CPU cores).
        threads: torch CPU threads.
    """
    size = FULL if full else size
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    times = {}
    data = work / "data"
    sim_info = build(data, size.sim, progress=True)
    times["render_s"] = time.perf_counter() - t0
    ckpts = train_all(work, data, size, threads)
    times["train_s"] = time.perf_counter() - t0 - times["render_s"]
    dirs = predict_all(work, data, ckpts)
    t1 = time.perf_counter()
    names = (*ROWS, "ground truth")
    # sparser surface samples than the library's defaults: the poorly trained small-size networks fuse large,
    # noisy surfaces whose nearest-neighbour queries dominate otherwise (the floor moves by < 0.05 mm)
    chamfer = ChamferConfig() if full else ChamferConfig(gt_points=30_000, density_per_mm2=4.0, max_target_points=300_000)
    res = evaluate(data, data / "folds.json", tuple(dirs[n] for n in names), work / "eval", names=names,
                   settings=EvalSettings(chamfer=chamfer), figures=True, progress=True)
    times["evaluate_s"] = time.perf_counter() - t1
    times["total_s"] = time.perf_counter() - t0
    table = (work / "eval" / "table1.md").read_text()
    pictures = copy_headline_pictures(work / "eval" / "figures", out)
    info = {"size": dataclasses.asdict(size), "full": full, "threads": threads, "simset": sim_info, "times": times,
            "checkpoints": {k: str(v) for k, v in ckpts.items()},
            "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "cuda": torch.cuda.is_available()},
            "evaluation": str(work / "eval" / "results.json")}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "enface_vs_barrel.json", json.dumps({**info, "results": res}, indent=2, default=str))
    s = size
    md = ["# En face vs down-the-barrel (simulated, held-out colons)", "",
          f"Command: `python benchmarks/enface_vs_barrel.py --out {out}{' --full' if full else ''}`. Machine: {os.cpu_count()} CPUs, "
          f"{platform.platform()}, CUDA {torch.cuda.is_available()}, torch {threads} threads. Total {times['total_s'] / 60:.1f} min "
          f"(render {times['render_s'] / 60:.1f}, train {times['train_s'] / 60:.1f}, evaluate {times['evaluate_s'] / 60:.1f}).", "",
          f"Data: {len(sim_info['train'])} training and {len(sim_info['test'])} test sequences ({s.sim.frames} frames, "
          f"{s.sim.width}x{s.sim.height}, {s.sim.spp} spp; test colons never seen in training). NormDepth / Monodepth2: "
          f"{s.nd_steps} steps, batch {s.batch_size}, lr {s.lr}, ResNet-18 from scratch. NR: phases {list(s.nr_steps)} steps, ND init. "
          "Every method's depth is fused with the ground-truth poses.", ""]
    md += [f"![{k}]({Path(v).name})" for k, v in pictures.items()] + ["", table]
    atomic_write_text(out / "enface_vs_barrel.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    tyro.cli(main)
