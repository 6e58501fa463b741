"""The light-field model and the losses, measured (issue: light field, geometry and losses).

1. Shading error when the assumed mu differs from the true one: frames of a diffuse colon rendered
   with direct light only (max_depth 2) at true mu in MU_TRUE, predicted with the light field
   ``I0 rho / pi * A * max(0, N . F)`` from the rendered ground-truth depth and normals at every
   assumed mu in MU_ASSUMED; median relative error over usable pixels (hit within 100 mm, not
   occluding). A table, a plot, and the same with the best global intensity refit (how much of the
   error is only a brightness scale).
2. The specular mask (colonorm.losses.specular_mask) on rendered mucus frames of the presets:
   recall of simlab's ground-truth specular pixels and false-positive rate.
3. Time of the light field and of L_init forward + backward at 256x320, B=4, 2 sources, 4 scales
   (median of repeated runs, torch on the CPU threads given).

Seeds: the colons, camera paths and vessel textures are built at ``simset.COMMITTED_SEED_SCHEME``, the committed
results' seed scheme.

Writes OUT/lightfield.json, OUT/lightfield.md and OUT/lightfield_mu_mismatch.png.

    python benchmarks/lightfield.py --out benchmarks/results
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from simset import committed  # noqa: E402

from colonorm.files import atomic_write_text  # noqa: E402
from colonorm.lightfield import lambertian_shading, light_field  # noqa: E402
from colonorm.losses import InitLossWeights, init_loss, specular_mask  # noqa: E402
from simlab.backend import versions  # noqa: E402
from simlab.camera_config import CameraConfig  # noqa: E402
from simlab.config import LightConfig, MaterialConfig, RenderConfig, load_scene  # noqa: E402
from simlab.render import Renderer  # noqa: E402
from simlab.scene import Surface, tissue_shape  # noqa: E402
from simlab.sequence import git_revision  # noqa: E402
from simlab.simulation import Simulation  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MU_TRUE = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0)
MU_ASSUMED = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0)
ALBEDO = (0.7, 0.4, 0.35)


def _torch(x, dtype=torch.float64):
    t = torch.as_tensor(np.asarray(x), dtype=dtype)
    return t[None, None] if t.ndim == 2 else t.permute(2, 0, 1)[None]


def shading_sweep(preset: str, frames: tuple[int, ...], size: tuple[int, int], spp: int) -> dict:
    cfg = committed(load_scene(ROOT / "scenes" / f"{preset}.toml"))
    sim = Simulation.from_config(cfg, camera=CameraConfig(width=size[0], height=size[1], fov_deg=100.0))
    colon, traj, cam = sim.colon, sim.trajectory, sim.camera
    K = torch.tensor(cam.K, dtype=torch.float64)[None]
    albedo = torch.tensor(ALBEDO, dtype=torch.float64).view(1, 3, 1, 1)
    surface = Surface.from_mesh(colon)
    mat = MaterialConfig(model="diffuse", albedo=ALBEDO, vessel_density=0.0)
    raw = {m: {a: [] for a in MU_ASSUMED} for m in MU_TRUE}
    refit = {m: {a: [] for a in MU_ASSUMED} for m in MU_TRUE}
    for mu in MU_TRUE:
        r = Renderer(surface, cam, mat, LightConfig(mu=mu, intensity=cfg.light.intensity), RenderConfig(spp=spp, max_depth=2))
        for i in frames:
            r.set_pose(traj.world_T_cam[i])
            gt = r.ground_truth()
            img = r.rgb(seed=i)
            use = gt.valid & ~gt.occlusion & (gt.depth_mm < 100)
            depth = _torch(np.where(gt.valid, gt.depth_mm, 1.0))
            normals = _torch(gt.normals_cam)
            for a in MU_ASSUMED:
                Fdir, A = light_field(depth, K, a)
                pred = lambertian_shading(normals, Fdir, A, albedo, cfg.light.intensity)[0].permute(1, 2, 0).numpy()
                p, t = pred[use], img[use]
                raw[mu][a].append(float(np.median(np.abs(p - t) / np.maximum(t, 1e-6))))
                s = float(np.median(t / np.maximum(p, 1e-9)))  # best global brightness (robust)
                refit[mu][a].append(float(np.median(np.abs(s * p - t) / np.maximum(t, 1e-6))))
    med = lambda d: {str(m): {str(a): statistics.median(v) for a, v in row.items()} for m, row in d.items()}  # noqa: E731
    return {"preset": preset, "frames": list(frames), "size": list(size), "spp": spp, "median_rel_error": med(raw),
            "median_rel_error_intensity_refit": med(refit)}


def specular_detection(preset: str, frames: tuple[int, ...], size: tuple[int, int], spp: int) -> dict:
    cfg = committed(load_scene(ROOT / "scenes" / f"{preset}.toml"))
    sim = Simulation.from_config(cfg, camera=CameraConfig(width=size[0], height=size[1], fov_deg=100.0))
    colon, traj, cam = sim.colon, sim.trajectory, sim.camera
    tissue = tissue_shape(Surface.from_mesh(colon), cfg.material, 0, seed_scheme=cfg.seed_scheme)  # Renderer's texture of seed 0
    r = Renderer([tissue], cam, cfg.material, cfg.light, RenderConfig(spp=spp, max_depth=cfg.render.max_depth))
    tp = pos = fp = neg = 0
    frames = tuple(i for i in frames if i < len(traj.world_T_cam))
    for i in frames:
        r.set_pose(traj.world_T_cam[i])
        gt = r.ground_truth()
        img = np.clip(r.rgb(seed=i), 0.0, 1.0)
        truth = gt.specular > cfg.render.specular_threshold
        found = specular_mask(_torch(img, torch.float32))[0, 0].numpy() > 0.5
        tp, pos = tp + int((found & truth).sum()), pos + int(truth.sum())
        fp, neg = fp + int((found & ~truth & gt.valid).sum()), neg + int((~truth & gt.valid).sum())
    return {"preset": preset, "frames": list(frames), "specular_pixels": pos, "recall": tp / max(pos, 1),
            "false_positive_rate": fp / max(neg, 1)}


def _median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def loss_timing(batch: int, height: int, width: int, scales: int, repeats: int) -> dict:
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[0.8 * width, 0.0, width / 2 - 0.5], [0.0, 0.8 * width, height / 2 - 0.5], [0.0, 0.0, 1.0]]).expand(batch, 3, 3)
    target = torch.rand(batch, 3, height, width, generator=g)
    sources = [torch.rand(batch, 3, height, width, generator=g) for _ in range(2)]
    T = torch.eye(4).repeat(batch, 1, 1)
    T[:, 2, 3] = 1.0
    poses = [T, T.clone()]
    base = 20.0 + 40.0 * torch.rand(batch, 1, height, width, generator=g)
    normals = torch.nn.functional.normalize(torch.randn(batch, 3, height, width, generator=g) + torch.tensor([0, 0, -3.0]).view(1, 3, 1, 1), dim=1)

    def run_loss():
        depths = [base[..., :: 2**s, :: 2**s].clone().requires_grad_(True) for s in range(scales)]  # each scale at its own size
        n = normals.clone().requires_grad_(True)
        terms = init_loss(target, sources, depths, poses, K, n, [base, base], [normals, normals], InitLossWeights())
        terms.total.backward()

    def run_field():
        d = base.clone().requires_grad_(True)
        Fdir, A = light_field(d, K, 2.0)
        (Fdir.sum() + A.sum()).backward()

    from colonorm.geometry import reproject, sample
    from colonorm.losses import orthogonality, photometric_error, smoothness

    def part(fn):
        def run():
            d = base.clone().requires_grad_(True)
            n = normals.clone().requires_grad_(True)
            fn(d, n).sum().backward()
        return _median_time(run, repeats)

    def warp(d, n):
        pix, computed = reproject(d, K, T)
        return sample(sources[0], pix)[0].sum() + computed.sum()

    # where the time goes: one call of each piece (forward + backward); L_init makes 2 identity +
    # scales x 2 photometric calls, scales x 2 warps, scales x (orthogonality + smoothness)
    parts = {"photometric (SSIM + L1), one call": part(lambda d, n: photometric_error(sources[0] * d.mean() / d.mean().detach(), target)),
             "warp (reproject + bilinear sample), one call": part(warp),
             "orthogonality, one call": part(lambda d, n: orthogonality(n, d, K)),
             "smoothness, one call": part(lambda d, n: smoothness(d, target)),
             "specular mask, one call": part(lambda d, n: specular_mask(target) * d.mean())}
    return {"batch": batch, "height": height, "width": width, "sources": 2, "scales": scales, "repeats": repeats,
            "torch_threads": torch.get_num_threads(), "light_field_fwd_bwd_s": _median_time(run_field, repeats),
            "init_loss_fwd_bwd_s": _median_time(run_loss, repeats), "parts_s": parts}


def _plot(sweep: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, key, title in ((axes[0], "median_rel_error", "absolute (known I0 and albedo)"),
                           (axes[1], "median_rel_error_intensity_refit", "after refitting the intensity")):
        for mu, row in sweep[key].items():
            ax.plot([float(a) for a in row], [100 * v for v in row.values()], marker="o", label=f"true mu = {mu}")
        ax.set_xlabel("assumed mu")
        ax.set_title(title)
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("median relative shading error (%)")
    axes[1].legend(fontsize=8)
    fig.suptitle(f"Light-field shading error vs mu mismatch ({sweep['preset']} colon, diffuse, direct light)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(out: Path = Path("benchmarks/results"), width: int = 160, height: int = 128, spp: int = 16,
         frames: tuple[int, ...] = (5, 25, 45), repeats: int = 7, loss_batch: int = 4) -> None:
    """Shading error vs mu mismatch, specular mask recall, loss timing; JSON + Markdown + plot into OUT.

    Args:
        out: Output folder.
        width: Render width for the shading and specular parts.
        height: Render height.
        spp: Samples per pixel.
        frames: Trajectory frames used (of the barrel preset and the others).
        repeats: Timed repetitions of the loss (median reported).
        loss_batch: Batch size of the loss timing (at 256x320).
    """
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    sweep = shading_sweep("barrel", frames, (width, height), spp)
    spec = [specular_detection(p, frames, (width, height), spp) for p in ("barrel", "enface", "transition")]
    timing = loss_timing(loss_batch, 256, 320, 4, repeats)
    result = {"shading": sweep, "specular": spec, "timing": timing, "elapsed_s": time.perf_counter() - t0,
              "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor()},
              "versions": {**versions(), "torch": torch.__version__}, "git": git_revision()}
    atomic_write_text(out / "lightfield.json", json.dumps(result, indent=2))
    _plot(sweep, out / "lightfield_mu_mismatch.png")

    lines = ["# Light field and losses", "",
             f"Machine: {os.cpu_count()} CPUs, {platform.platform()}; torch {torch.__version__} ({timing['torch_threads']} threads); "
             f"git {result['git']}. Command: `python benchmarks/lightfield.py --out {out}`.", "",
             f"## Shading error vs assumed mu ({sweep['preset']} colon, diffuse, direct light, {width}x{height}, {spp} spp, "
             f"frames {list(frames)}; median relative error, %)", "",
             "| true mu \\ assumed | " + " | ".join(str(a) for a in MU_ASSUMED) + " |",
             "|---|" + "---|" * len(MU_ASSUMED)]
    for mu, row in sweep["median_rel_error"].items():
        lines.append(f"| {mu} | " + " | ".join(f"{100 * v:.1f}" for v in row.values()) + " |")
    lines += ["", "Same, after refitting one global intensity per frame (what remains is the shape of the shading):", "",
              "| true mu \\ assumed | " + " | ".join(str(a) for a in MU_ASSUMED) + " |", "|---|" + "---|" * len(MU_ASSUMED)]
    for mu, row in sweep["median_rel_error_intensity_refit"].items():
        lines.append(f"| {mu} | " + " | ".join(f"{100 * v:.1f}" for v in row.values()) + " |")
    lines += ["", "![shading error vs mu](lightfield_mu_mismatch.png)", "",
              f"## Specular mask on rendered mucus ({width}x{height}, frames {list(frames)})", "",
              "| preset | GT specular pixels | recall | false-positive rate |", "|---|---|---|---|"]
    for s in spec:
        lines.append(f"| {s['preset']} | {s['specular_pixels']} | {s['recall']:.3f} | {s['false_positive_rate']:.3f} |")
    lines += ["", f"## Timing (256x320, B={timing['batch']}, 2 sources, 4 scales, median of {repeats})", "",
              "| forward + backward | ms |", "|---|---|",
              f"| light field (F, A) | {1000 * timing['light_field_fwd_bwd_s']:.1f} |",
              f"| L_init (all terms, masks) | {1000 * timing['init_loss_fwd_bwd_s']:.1f} |"]
    lines += [f"| {k} | {1000 * v:.1f} |" for k, v in timing["parts_s"].items()] + [""]
    atomic_write_text(out / "lightfield.md", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    tyro.cli(main)
