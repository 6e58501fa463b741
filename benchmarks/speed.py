"""Every stage's speed at 256x320, side by side in one run: what share of a 30 frames/s budget each takes.

Stages (each timed per frame, batch 1, after a warm-up):
  render GT  simlab ground truth only (depth, normals, face ids), camera moving every frame;
  render RGB simlab's RGB as the preset renders it (2 spp denoised by OIDN, max_depth 3: benchmarks/denoise.py);
  Monodepth2 / NormDepth  depth (+ normal) network inference (untrained weights: the cost is the same);
  1xNR / 4xNR  the refinement from an ND-init depth (neural integrator);
  each network stage twice: in float32 and in the precision colonorm picks on this device
  (bfloat16 + channels_last where the CPU has bfloat16 units: colonorm.precision);
  TSDF       fusion of one 256x320 depth map into a 1 mm volume (per frame of a 20-frame fusion);
  loader     one frame tuple (target + 2 sources, with ground truth) from a rendered 320x256 sequence.
The stages run in interleaved rounds (A B C ... A B C ...), so a change of load on the shared machine
hits all alike; medians over rounds are reported, with the ratios NormDepth / Monodepth2 and
NR / NormDepth. Writes OUT/speed.{json,md}.

    python benchmarks/speed.py --out benchmarks/results [--rounds 3 --per-round 5 --threads 2]
    python benchmarks/speed.py --full    # GPU size: 10 rounds x 20 frames; networks and fusion on CUDA when present
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import copy
import dataclasses
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import tyro

from colonorm.files import atomic_write_text
from colonorm.data import FrameTupleDataset, TupleConfig
from colonorm.data.regrid import ViewConfig
from colonorm.models import ModelConfig, NormalDepthRefiner, NormDepth, RefineConfig
from colonorm.precision import FLOAT32, choose_precision
from colonorm.recon import FusionConfig, fuse
from simlab.backend import versions
from simlab.config import apply_overrides, load_scene
from simlab.sequence import git_revision, render_sequence
from simlab.simulation import Simulation

ROOT = Path(__file__).resolve().parent.parent
W, H = 320, 256
BUDGET_S = 1.0 / 30.0


def main(out: Path = Path("benchmarks/results"), rounds: int = 3, per_round: int = 5, threads: int = 2, full: bool = False,
         device: str = "auto") -> None:
    """Time every stage and write OUT/speed.json and OUT/speed.md.

    Args:
        out: Output folder.
        rounds: Interleaved rounds over all stages.
        per_round: Frames timed per stage per round.
        threads: torch CPU threads.
        full: The GPU size: 10 rounds x 20 frames (overrides rounds and per_round).
        device: Device of the networks and the fusion: 'auto' (CUDA when present), 'cpu' or 'cuda'.
    """
    if full:
        rounds, per_round = 10, 20
    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else ("cpu" if device == "auto" else device))
    torch.set_num_threads(threads)
    cfg = apply_overrides(load_scene(ROOT / "scenes" / "barrel.toml"), frames=per_round * rounds + 2, resolution=(W, H))
    sim = Simulation.from_config(cfg)
    traj, renderer = sim.trajectory, sim.renderer
    poses = traj.world_T_cam

    tmp = Path(tempfile.mkdtemp(prefix="colonorm_speed_"))
    seq_cfg = apply_overrides(cfg, frames=12, spp=2)
    render_sequence(seq_cfg, tmp / "seq", progress=False)
    loader = FrameTupleDataset([tmp / "seq"], TupleConfig(k=1, view=ViewConfig(resolution=(W, H)), ground_truth=True))
    K = torch.from_numpy(loader.cameras[0].K.astype(np.float32))[None].to(dev)

    fast = choose_precision(dev)
    md2 = NormDepth(ModelConfig(normals=False)).eval().to(dev)
    nd = NormDepth(ModelConfig()).eval().to(dev)
    nr = NormalDepthRefiner(RefineConfig()).eval().to(dev)
    nets = {"float32": (md2, nd, nr)}
    if fast.name != "float32":
        nets[fast.name] = tuple(fast.model(copy.deepcopy(m)) for m in (md2, nd, nr))
    nr4 = dataclasses.replace(nr.cfg, iterations=4)
    image = loader[0]["rgb"][None].to(dev)
    with torch.no_grad():
        d0, n0 = nd.predict_depth(image, K)
    gt_depths, gt_poses = [], []
    for p in poses[:20]:
        renderer.set_pose(p)
        gt_depths.append(renderer.ground_truth(extras=False).depth_mm)
        gt_poses.append(p)
    fusion_cfg = FusionConfig(voxel_mm=1.0, device=str(dev))

    from colonorm.models.refine import refine

    state = {"k": 0}

    def next_pose():
        state["k"] = (state["k"] + 1) % len(poses)
        return poses[state["k"]]

    def net_stages(name: str, prec) -> dict:
        m2, n_d, r = nets[name]
        suffix = "" if name == "float32" else f" | {name}"

        @torch.no_grad()
        def depth(net):
            with prec.context():
                net.predict_depth(prec.images(image), K)

        @torch.no_grad()
        def run_nr(cfg_nr):
            refine(image, K, r.normal_net, r.integrator, cfg_nr, depth=d0[0], normals=n0[0], precision=prec)

        return {f"Monodepth2{suffix}": lambda: depth(m2), f"NormDepth{suffix}": lambda: depth(n_d),
                f"1xNR{suffix}": lambda: run_nr(r.cfg), f"4xNR{suffix}": lambda: run_nr(nr4)}

    stages = {
        "render GT": lambda: (renderer.set_pose(next_pose()), renderer.ground_truth(extras=False)),
        f"render RGB ({cfg.render.spp} spp, denoise {cfg.render.denoise})": lambda: (renderer.set_pose(next_pose()),
                                                                                     renderer.rgb(seed=state["k"])),
        **net_stages("float32", FLOAT32),
        **(net_stages(fast.name, fast) if fast.name != "float32" else {}),
        "TSDF (per frame)": None,
        "loader": lambda: loader[state["k"] % len(loader)],
    }
    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    times = {k: [] for k in stages}
    for name, fn in stages.items():  # warm-up (kernel compilation, allocator)
        if fn is not None:
            fn()
        else:
            fuse(gt_depths[:2], np.stack(gt_poses[:2]), renderer.camera.K, fusion_cfg, progress=False)
    for _ in range(rounds):
        for name, fn in stages.items():
            for _ in range(per_round):
                if fn is None:
                    sync()
                    t = time.perf_counter()
                    fuse(gt_depths, np.stack(gt_poses), renderer.camera.K, fusion_cfg, progress=False)
                    sync()
                    times[name].append((time.perf_counter() - t) / len(gt_depths))
                    break
                sync()
                t = time.perf_counter()
                fn()
                sync()
                times[name].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    ratios = {}
    for name in nets:
        sx = "" if name == "float32" else f" | {name}"
        ratios.update({f"NormDepth / Monodepth2 ({name})": med[f"NormDepth{sx}"] / med[f"Monodepth2{sx}"],
                       f"1xNR / NormDepth ({name})": med[f"1xNR{sx}"] / med[f"NormDepth{sx}"],
                       f"4xNR / NormDepth ({name})": med[f"4xNR{sx}"] / med[f"NormDepth{sx}"]})
        if sx:
            for k in ("Monodepth2", "NormDepth", "1xNR", "4xNR"):
                ratios[f"{k}: float32 / {name}"] = med[k] / med[f"{k}{sx}"]
    result = {"median_s": med, "samples_s": times, "ratios": ratios, "precision": fast.to_dict(), "budget_s": BUDGET_S, "size": [W, H], "threads": threads, "device": str(dev),
              "rounds": rounds, "per_round": per_round,
              "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "cuda": torch.cuda.is_available()},
              "versions": {**versions(), "torch": torch.__version__}, "git": git_revision()}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "speed.json", json.dumps(result, indent=2))
    lines = ["# Speed of every stage (320x256, batch 1)", "",
             f"Machine: {os.cpu_count()} CPUs, {platform.platform()}, CUDA {torch.cuda.is_available()}; torch {torch.__version__}, "
             f"{threads} threads, networks and fusion on {dev}; git {result['git']}. {rounds} interleaved rounds x {per_round} frames, medians. "
             f"Command: `python benchmarks/speed.py --out {out} --rounds {rounds} --per-round {per_round} --threads {threads} --device {device}`.", "",
             "| stage | median (ms) | share of a 30 frames/s budget (33 ms) |", "|---|---|---|"]
    for k, v in med.items():
        lines.append(f"| {k.replace(' | ', ', ')} | {1000 * v:.1f} | {v / BUDGET_S:.2f}x |")
    lines += ["", "| ratio | value |", "|---|---|"] + [f"| {k} | {v:.2f} |" for k, v in ratios.items()] + [""]
    atomic_write_text(out / "speed.md", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    tyro.cli(main)
