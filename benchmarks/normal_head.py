"""NormDepth's normal decoder: the paper's full second decoder against a shared head, speed and accuracy.

``ModelConfig.normal_head = 'decoder'`` (default, the paper) is a second full Monodepth2 decoder on the
encoder; ``'shared'`` is one 3x3 convolution on the depth decoder's full-resolution features. Measured:

(a) inference at 256x320, batch 1 (Monodepth2, NormDepth with either head), interleaved rounds, in the
    precision colonorm picks here (``colonorm.precision``);
(b) NormDepth with the shared head trained exactly as ``benchmarks/precision.py`` trains NormDepth in
    bfloat16 (same simulated set, steps, seeds, settings), then both heads' runs validated with the same
    code on the held-out colons: Abs Rel (median-scaled) and the mean normal angle. The decoder's runs
    are precision.py's (run it first, with the same ``--work``, ``--steps`` and ``--seeds``).

Writes OUT/normal_head.{json,md}. Resumable like precision.py. Seeds: the set is rendered and the networks trained at
``simset.COMMITTED_SEED_SCHEME``, the committed results' scheme (as precision.py's).

    python benchmarks/normal_head.py --out benchmarks/results [--steps 300 --seeds 3]
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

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
from precision import inference, interleaved  # noqa: E402
from simset import COMMITTED_SEED_SCHEME, SimSetConfig, build  # noqa: E402

from colonorm.data.dataset import FrameTupleDataset, TupleConfig  # noqa: E402
from colonorm.data.regrid import ViewConfig  # noqa: E402
from colonorm.files import atomic_write_text, git_revision, versions  # noqa: E402
from colonorm.models import ModelConfig  # noqa: E402
from colonorm.precision import choose_precision  # noqa: E402
from colonorm.train import load_checkpoint, preset_config, train_nd, validate  # noqa: E402


def inference_speed(rounds: int, per_round: int, threads: int) -> dict:
    torch.set_num_threads(threads)
    prec = choose_precision("cpu")
    nets = {"Monodepth2": ModelConfig(normals=False), "NormDepth, decoder": ModelConfig(), "NormDepth, shared": ModelConfig(normal_head="shared")}
    fns = {name: inference(name, prec, 256, 320, mc) for name, mc in nets.items()}
    for fn in fns.values():  # warm-up: oneDNN builds its kernels on the first calls
        fn()
        fn()
    med, _ = interleaved(fns, rounds, per_round)
    return {"median_s": med, "precision": prec.to_dict(), "threads": threads, "rounds": rounds, "per_round": per_round}


def main(out: Path = Path("benchmarks/results"), work: Path = Path("out/precision"), steps: int = 300, seeds: int = 3,
         threads: int = 2, rounds: int = 5, per_round: int = 3, width: int = 128, height: int = 96) -> None:
    """Measure and write OUT/normal_head.{json,md}.

    Args:
        out: Folder for the report.
        work: precision.py's work folder (its simulated set and NormDepth bfloat16 runs are reused).
        steps: Training steps (as precision.py's).
        seeds: Seeds (as precision.py's).
        threads: torch CPU threads.
        rounds: Interleaved speed rounds.
        per_round: Calls per stage and round.
        width: Training width.
        height: Training height.
    """
    t0 = time.perf_counter()
    speed = inference_speed(rounds, per_round, threads)
    sim = SimSetConfig(train_seeds=3, test_seeds=1, frames=24, width=width, height=height, spp=8, seed_scheme=COMMITTED_SEED_SCHEME)
    data = work / "data"
    build(data, sim, progress=False)
    folds = data / "folds.json"
    val = FrameTupleDataset.from_folds(folds, 0, "test", data, TupleConfig(k=1, view=ViewConfig(resolution=(width, height)),
                                                                          ground_truth=True, augment=False))
    rows = {}
    for head in ("decoder", "shared"):
        for seed in range(seeds):
            run = work / "runs" / (f"normdepth_bf16_s{seed}" if head == "decoder" else f"normdepth_shared_bf16_s{seed}")
            if head == "shared":
                cfg = preset_config("normdepth", data=(data,), folds=folds, out=run, width=width, height=height, batch_size=4,
                                  steps=steps, lr=2e-4, num_workers=0, val_every=steps, val_tuples=32, checkpoint_every=100,
                                  threads=threads, seed=seed, seed_scheme=sim.seed_scheme, model=ModelConfig(normal_head="shared"),
                                  resume=(run / "checkpoint.pt").is_file(), progress=False)
                train_nd(cfg)
            elif not (run / "checkpoint.pt").is_file():
                raise FileNotFoundError(f"{run / 'checkpoint.pt'}: run benchmarks/precision.py with --work {work} first")
            model, cfg_run, step = load_checkpoint(run / "checkpoint.pt")
            prec = choose_precision("cpu")
            prec.model(model)
            v = validate(model, val, torch.device("cpu"), 32, precision=prec)
            rows[f"{head}_s{seed}"] = {"head": head, "seed": seed, "step": step, **v}
            print(f"{head} seed {seed}: Abs Rel {v['abs_rel']:.4f}, normals {v.get('normal_deg', float('nan')):.2f} deg", file=sys.stderr)
    summary = {}
    for head in ("decoder", "shared"):
        r = [rows[f"{head}_s{s}"] for s in range(seeds)]
        summary[head] = {k: {"mean": float(np.mean([x[k] for x in r])), "std": float(np.std([x[k] for x in r], ddof=1)) if seeds > 1 else None}
                         for k in ("abs_rel", "normal_deg")}
    res = {"speed": speed, "rows": rows, "summary": summary, "steps": steps, "seeds": seeds, "git": git_revision(),
           "versions": versions(), "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform()},
           "total_s": time.perf_counter() - t0}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "normal_head.json", json.dumps(res, indent=2))
    med = speed["median_s"]
    p = speed["precision"]["networks"]
    lines = ["# NormDepth's normal head: full decoder vs shared trunk", "",
             f"Command: `python benchmarks/normal_head.py --out {out} --steps {steps} --seeds {seeds}`. Machine: {os.cpu_count()} CPUs, "
             f"{platform.platform()}; torch {threads} threads, networks in {p}; git {res['git']}.", "",
             f"Inference, 256x320, batch 1 (median of {rounds} interleaved rounds of {per_round}):", "",
             "| network | ms | / Monodepth2 |", "|---|---|---|"]
    for k, v in med.items():
        lines.append(f"| {k} | {1000 * v:.1f} | {v / med['Monodepth2']:.2f} |")
    lines += ["", f"Held-out colons after {steps} steps ({seeds} seeds, bfloat16, {width}x{height}; the decoder's runs are "
                  "benchmarks/precision.py's), mean +- std over seeds:", "",
              "| normal head | Abs Rel | normal angle (deg) |", "|---|---|---|"]
    for head, s in summary.items():
        lines.append(f"| {head} | {s['abs_rel']['mean']:.4f} +- {s['abs_rel']['std']:.4f} | "
                     f"{s['normal_deg']['mean']:.2f} +- {s['normal_deg']['std']:.2f} |")
    lines += ["", "| run | Abs Rel | normal angle (deg) |", "|---|---|---|"]
    for k, r in rows.items():
        lines.append(f"| {k} | {r['abs_rel']:.4f} | {r.get('normal_deg', float('nan')):.2f} |")
    atomic_write_text(out / "normal_head.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    tyro.cli(main)
