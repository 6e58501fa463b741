"""Integration spikes of NR's analytic integrator, and the grazing guard that bounds them.

The set-up of ``tests/lab/test_integrate_renders.py``'s overfitting check: one rendered colon frame
(96x80, 90 deg, seed 3, frame 2 of a barrel trajectory), a smoothed and rescaled ground truth as the
initial depth, a small NR (coarsest 40, width 16, one residual block) with the analytic integrator,
Adam at 3e-4 on L_gt for ``steps`` steps, for each torch seed and each ``grazing_eps``
(:class:`colonorm.models.refine.RefineConfig`). Per optimiser step it records the largest jump of the
training forward (:attr:`colonorm.models.refine.Refinement.jumps`: the most a pixel's depth moved in
one refinement step) and that forward's Abs Rel; a step with a jump above
:data:`colonorm.models.refine.SPIKE_FACTOR` is a spike. At the last step the model is read once
(no gradients), as the test does. A last column integrates the rendered ground-truth normals with
each guard (median relative error after one scale factor, the lab test's oracle), so the guard's cost
on correct normals is beside its effect.

Seeds: the colon and its camera path are built at ``simset.COMMITTED_SEED_SCHEME``, the committed results' seed
scheme (the lab test builds them at the default scheme, so its frame is another colon's).

Writes ``OUT/nr_spikes.json`` (every step of every run) and ``OUT/nr_spikes.md``.

    python benchmarks/nr_spikes.py --out benchmarks/results [--seeds 0 1 2 3] [--eps 1e-3 0.05] [--steps 100]
"""

from __future__ import annotations

import dataclasses
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import numpy as np
import scipy.ndimage as ndi
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from simset import COMMITTED_SEED_SCHEME  # noqa: E402

from colonorm.files import atomic_write_text  # noqa: E402
from colonorm.integrate import integrate_normals  # noqa: E402
from colonorm.losses import gt_loss, median_scale  # noqa: E402
from colonorm.models.refine import SPIKE_FACTOR, NormalDepthRefiner, RefineConfig  # noqa: E402
from simlab.camera_config import CameraConfig, make_camera  # noqa: E402
from simlab.colon import ColonConfig, build_colon  # noqa: E402
from simlab.config import LightConfig, MaterialConfig, RenderConfig  # noqa: E402
from simlab.render import Renderer  # noqa: E402
from simlab.scene import Surface  # noqa: E402
from simlab.trajectory import TrajectoryConfig, make_trajectory  # noqa: E402


@dataclasses.dataclass
class Args:
    out: Path = Path("benchmarks/results")
    """Folder for nr_spikes.json and nr_spikes.md."""
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7)
    """torch seeds (network initialisation)."""
    eps: tuple[float, ...] = (1e-3, 0.01, 0.05, 0.2)
    """grazing_eps values to compare."""
    steps: int = 100
    """Optimiser steps per run."""
    threads: int = 1
    """torch threads."""


def to_torch(x, dtype=torch.float32):
    t = torch.as_tensor(np.asarray(x), dtype=dtype)
    return t[None, None] if t.ndim == 2 else t.permute(2, 0, 1)[None]


def colon_frame():
    """The lab test's rendered frame: ground truth, image and camera."""
    cam = make_camera(CameraConfig(width=96, height=80, fov_deg=90.0))
    colon = build_colon(ColonConfig(length_mm=120.0, n_bends=1), seed=3, seed_scheme=COMMITTED_SEED_SCHEME)
    traj = make_trajectory(TrajectoryConfig(kind="barrel", n_frames=8, start_mm=20.0, speed_mm_per_frame=2.0), colon, seed=3,
                           seed_scheme=COMMITTED_SEED_SCHEME)
    material = MaterialConfig(model="diffuse", albedo=(0.7, 0.4, 0.35), vessel_density=0.0)
    r = Renderer(Surface.from_mesh(colon), cam, material, LightConfig(mu=2.0, intensity=1000.0), RenderConfig(spp=16, max_depth=2))
    r.set_pose(traj.world_T_cam[2])
    return r.ground_truth(), r.rgb(seed=0), cam


def overfit(frame, seed: int, eps: float, steps: int) -> dict:
    """One overfitting run; per step the training forward's largest jump and Abs Rel, and the last step's reading."""
    gt, img, cam = frame
    torch.manual_seed(seed)
    mask = gt.valid & ~gt.occlusion & (gt.depth_mm < 100)
    depth_gt = torch.from_numpy(np.where(gt.valid, gt.depth_mm, 0.0)).float()[None, None]
    normals_gt = to_torch(gt.normals_cam)
    rgb = to_torch(np.clip(img, 0, 1))
    K = torch.tensor(cam.K, dtype=torch.float32)[None]
    m = torch.from_numpy(mask)[None, None]
    filled = np.where(gt.valid, gt.depth_mm, np.median(gt.depth_mm[gt.valid]))
    init = torch.from_numpy(ndi.gaussian_filter(filled, 8.0)).float()[None, None] * 0.7
    cfg = RefineConfig(iterations=1, coarsest=40, width=16, resblocks=1, integrator_width=8, integrator="analytic", grazing_eps=eps)
    model = NormalDepthRefiner(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=3e-4)
    depth_rel = depth_gt / depth_gt[m].median()

    def abs_rel(d):
        alpha = median_scale(d, depth_gt, m)
        return float(((alpha * d - depth_gt).abs() / depth_gt.clamp(min=1e-6))[m].mean())

    jumps, errors = [], []
    for _ in range(steps):
        out = model(rgb, K, mask=m, depth=init)
        loss = gt_loss(out.normals, out.depths, normals_gt, depth_rel, m)
        opt.zero_grad()
        loss.backward()
        opt.step()
        jumps.append(float(max(j.max() for j in out.jumps)))
        errors.append(abs_rel(out.depth.detach()))
    with torch.no_grad():
        last = abs_rel(model(rgb, K, mask=m, depth=init).depth)
    return {"seed": seed, "eps": eps, "initial": abs_rel(init), "jumps": jumps, "abs_rel": errors, "last_reading": last}


def gt_integration_error(frame, eps: float) -> float:
    """Median relative error of the integrated ground-truth normals on the frame's largest occlusion-free region."""
    gt, _, cam = frame
    near = gt.valid & (gt.depth_mm < 100)
    usable = near & ~ndi.binary_dilation(gt.occlusion | ~gt.valid, iterations=1)
    labels, _ = ndi.label(usable)
    largest = labels == (np.argmax(np.bincount(labels.ravel())[1:]) + 1)
    K = torch.tensor(cam.K, dtype=torch.float64)[None]
    d = integrate_normals(to_torch(gt.normals_cam, torch.float64), K, torch.from_numpy(largest)[None, None], eps=eps)[0, 0].numpy()
    g = gt.depth_mm[largest]
    alpha = np.median(g) / np.median(d[largest])
    return float(np.median(np.abs(alpha * d[largest] - g) / g))


def summary_rows(runs: list[dict], gt_err: dict[float, float]) -> list[dict]:
    """Per guard: spikes over all steps, the largest jump factor, the worst Abs Rel after half the steps,
    the median last reading and how many runs pass the lab test's bound (last reading < 0.6 x initial)."""
    rows = []
    for eps in sorted({r["eps"] for r in runs}):
        rs = [r for r in runs if r["eps"] == eps]
        half = len(rs[0]["jumps"]) // 2
        rows.append({
            "eps": eps, "runs": len(rs), "steps": sum(len(r["jumps"]) for r in rs),
            "spikes": sum(sum(j > math.log(SPIKE_FACTOR) for j in r["jumps"]) for r in rs),
            "max_jump_factor": math.exp(max(max(r["jumps"]) for r in rs)),
            "worst_abs_rel_2nd_half": max(max(r["abs_rel"][half:]) for r in rs),
            "median_last_reading": statistics.median(r["last_reading"] for r in rs),
            "pass": sum(r["last_reading"] < 0.6 * r["initial"] for r in rs),
            "gt_integration_median_rel": gt_err[eps],
        })
    return rows


def cpu_model() -> str:
    """The CPU's model name (Linux), else the platform's processor string."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def markdown(rows: list[dict], args: Args, seconds: float, cpu: str) -> str:
    lines = [
        "# NR integration spikes against the grazing guard",
        "",
        f"`python benchmarks/nr_spikes.py --out {args.out}` - seeds {list(args.seeds)}, {args.steps} steps each, "
        f"{args.threads} torch thread(s), {cpu}, torch {torch.__version__}, {seconds:.0f} s in all (shared machine).",
        f"A spike: a refinement step moved some pixel's depth by more than {SPIKE_FACTOR:g}x.",
        "",
        "| grazing_eps | runs | spikes / steps | largest jump | worst Abs Rel, 2nd half | median last reading | runs passing | GT normals integrated, median rel |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['eps']:g} | {r['runs']} | {r['spikes']} / {r['steps']} | {r['max_jump_factor']:.3g}x | "
                     f"{r['worst_abs_rel_2nd_half']:.3f} | {r['median_last_reading']:.4f} | {r['pass']} / {r['runs']} | "
                     f"{r['gt_integration_median_rel']:.5f} |")
    return "\n".join(lines) + "\n"


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    frame = colon_frame()
    runs = [overfit(frame, seed, eps, args.steps) for eps in args.eps for seed in args.seeds]
    gt_err = {eps: gt_integration_error(frame, eps) for eps in args.eps}
    rows = summary_rows(runs, gt_err)
    seconds = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    cpu = cpu_model()
    meta = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(args).items()}, "seconds": seconds, "cpu": cpu,
            "torch": torch.__version__, "spike_factor": SPIKE_FACTOR}
    atomic_write_text(args.out / "nr_spikes.json", json.dumps({**meta, "summary": rows, "runs": runs}, indent=1) + "\n")
    text = markdown(rows, args, seconds, cpu)
    atomic_write_text(args.out / "nr_spikes.md", text)
    print(text)


if __name__ == "__main__":
    main(tyro.cli(Args))
