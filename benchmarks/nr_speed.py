"""NR inference speed at 256x320 (issue 6): 1x and 4x NR with the neural integrator, the same with
the analytic integrator, and the analytic integration alone (first call, which factorises the
sparse system, and later calls with a cached factorisation).

Input is a random image and a smooth bowl-shaped initial depth (speed does not depend on the
content). Each timing is the median of ``repeats`` runs after one warm-up run, under
``torch.no_grad``. Writes ``OUT/nr_speed.json`` and ``OUT/nr_speed.md``.

    python benchmarks/nr_speed.py --out benchmarks/results [--repeats 5] [--threads 2] [--device cpu]
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import time
from pathlib import Path

import torch
import tyro

from colonorm.files import atomic_write_text
from colonorm.geometry import normals_from_depth, rays
from colonorm.integrate import FactorCache, integrate_normals
from colonorm.models.refine import NormalDepthRefiner, RefineConfig, scale_sizes

ROOT = Path(__file__).resolve().parent.parent


def _git_revision() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _median_time(fn, repeats: int, device: torch.device) -> dict:
    fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    return {"median_s": statistics.median(times), "min_s": min(times), "n": repeats}


def bowl_depth(K: torch.Tensor, h: int, w: int) -> torch.Tensor:
    c = torch.tensor([3.0, -2.0, 40.0], device=K.device).view(1, 3, 1, 1)
    r = rays(K, h, w)
    rn = r / r.norm(dim=1, keepdim=True)
    b = (rn * c).sum(1, keepdim=True)
    t = b + (b**2 - (c * c).sum(1, keepdim=True) + 55.0**2).sqrt()
    return (t * rn)[:, 2:3]


def main(out: Path = Path("benchmarks/results"), width: int = 320, height: int = 256, repeats: int = 5,
         threads: int = 0, device: str = "cpu") -> None:
    """Time NR and the analytic integration and write JSON + Markdown into OUT.

    Args:
        out: Folder for nr_speed.json and nr_speed.md.
        width: Image width.
        height: Image height.
        repeats: Timed runs per mode (after one warm-up).
        threads: torch CPU threads (0 keeps torch's default).
        device: Torch device of the networks (the analytic solve runs on the CPU).
    """
    if threads > 0:
        torch.set_num_threads(threads)
    dev = torch.device(device)
    torch.manual_seed(0)
    f = 0.6 * width
    K = torch.tensor([[[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]]], device=dev)
    rgb = torch.rand(1, 3, height, width, device=dev)
    depth = bowl_depth(K, height, width)
    results = {}
    with torch.no_grad():
        for n in (1, 4):
            for kind in ("neural", "analytic"):
                model = NormalDepthRefiner(RefineConfig(iterations=n, integrator=kind)).to(dev).eval()
                results[f"{n}x_nr_{kind}"] = _median_time(lambda: model(rgb, K, depth=depth), repeats, dev)
                results[f"{n}x_nr_{kind}"]["steps"] = len(model(rgb, K, depth=depth).depths)
        normals = normals_from_depth(depth, K)
        t = time.perf_counter()
        integrate_normals(normals, K)
        first = time.perf_counter() - t
        cache = FactorCache()
        results["analytic_integration_cached"] = _median_time(lambda: integrate_normals(normals, K, cache=cache), repeats, dev)
        results["analytic_integration_uncached"] = _median_time(lambda: integrate_normals(normals, K), repeats, dev)
        results["analytic_integration_uncached"]["first_s"] = first
    params = NormalDepthRefiner(RefineConfig())
    report = {
        "benchmark": "nr_speed",
        "settings": {"width": width, "height": height, "repeats": repeats, "device": device,
                     "threads": torch.get_num_threads(), "config": {k: v for k, v in vars(RefineConfig()).items()}},
        "parameters": {"normal_net": sum(p.numel() for p in params.normal_net.parameters()),
                       "integrator": sum(p.numel() for p in params.integrator.parameters())},
        "results": results,
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
                    "cuda_device": torch.cuda.get_device_name(0) if dev.type == "cuda" else None},
        "versions": {"torch": torch.__version__, "python": platform.python_version()},
        "git_revision": _git_revision(),
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "nr_speed.json", json.dumps(report, indent=2))
    dev_name = report["machine"]["cuda_device"] or f"CPU, {torch.get_num_threads()} threads of {os.cpu_count()} cores"
    md = [
        f"# NR speed ({width}x{height}, {dev_name}, torch {torch.__version__})",
        "",
        "Median of {} runs after a warm-up, batch 1, no gradients. Scales {}; the analytic solve runs on the CPU in float64.".format(
            repeats, " -> ".join(f"{w}x{h}" for h, w in scale_sizes(height, width))),
        "",
        "| mode | steps | median (s) | min (s) |",
        "|---|---|---|---|",
    ]
    for name, r in results.items():
        md.append(f"| {name.replace('_', ' ')} | {r.get('steps', '')} | {r['median_s']:.4f} | {r['min_s']:.4f} |")
    md += ["", f"First uncached integration call: {results['analytic_integration_uncached']['first_s']:.4f} s. "
           f"Parameters: normal net {report['parameters']['normal_net']}, integrator {report['parameters']['integrator']}.",
           "", f"git {report['git_revision'][:12]}, {platform.platform()}", ""]
    atomic_write_text(out / "nr_speed.md", "\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    tyro.cli(main)
