"""NormDepth vs Monodepth2 speed at 256x320 (issue: NormDepth networks and training).

Measures, side by side in one run on one device (CUDA when present, else CPU):
  (a) inference per frame (batch 1, eval mode, no grad): NormDepth's depth + normals vs
      Monodepth2's depth only (the same encoder; NormDepth adds the normal decoder), median over
      frames, and their ratio;
  (b) one training step (forward of depth/normal and pose networks, L_init, backward, Adam step)
      at batch B = 4 tuples of 3 frames, for the presets normdepth and monodepth2 (NormDepth also
      runs the depth network on the two sources, for L_depth and L_norm).
The inputs are random images (speed does not depend on content). Modes alternate in blocks,
A B A B, so drifting load from elsewhere on the machine hits both alike; the first call of each
mode is a warm-up and is not counted. Writes ``OUT/normdepth_speed.json`` and ``.md``.

    python benchmarks/normdepth_speed.py --out benchmarks/results [--frames 20] [--train-steps 4]
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch
import tyro

from colonorm.files import atomic_write_text, git_revision, versions
from colonorm.models import NormDepth
from colonorm.run import pick_device
from colonorm.train import batch_loss, preset_config


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _intrinsics(B, H, W, device):
    f = 0.5 * W / 0.839  # 100 degrees horizontal field of view (tan 50 deg = 1.19)
    return torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]], device=device).repeat(B, 1, 1)


def main(out: Path = Path("benchmarks/results"), frames: int = 20, train_steps: int = 4, width: int = 320, height: int = 256,
         batch_size: int = 4, blocks: int = 2, device: str = "auto", seed: int = 0, threads: int | None = None) -> None:
    """Time NormDepth and Monodepth2 inference and training steps; write JSON + Markdown into OUT.

    Args:
        out: Folder for normdepth_speed.json and normdepth_speed.md.
        frames: Timed inference frames per model and block.
        train_steps: Timed training steps per preset and block.
        width: Image width (a multiple of 32).
        height: Image height (a multiple of 32).
        batch_size: Tuples per training step.
        blocks: Repetitions of the alternating blocks.
        device: 'auto' (CUDA when present), 'cpu' or 'cuda'.
        seed: Seed of the weights and the random inputs.
        threads: torch CPU threads (default: torch's choice; on a shared machine 1 avoids oversubscription).
    """
    if threads is not None:
        torch.set_num_threads(threads)
    dev = pick_device(device)
    use_amp = dev.type == "cuda"
    torch.manual_seed(seed)
    presets = {name: preset_config(name, width=width, height=height, batch_size=batch_size)
               for name in ("normdepth", "monodepth2")}
    models = {name: NormDepth(cfg.model).to(dev) for name, cfg in presets.items()}
    g = torch.Generator().manual_seed(seed)
    frame = torch.rand(1, 3, height, width, generator=g).to(dev)
    K1 = _intrinsics(1, height, width, dev)
    KB = _intrinsics(batch_size, height, width, dev)
    rgb = torch.rand(batch_size, 3, height, width, generator=g).to(dev)
    src = torch.rand(batch_size, 2, 3, height, width, generator=g).to(dev)
    train_batch = {"rgb": rgb, "rgb_aug": rgb, "src_rgb": src, "src_rgb_aug": src, "K": KB}

    infer = {k: [] for k in models}
    train = {k: [] for k in models}
    opts = {k: torch.optim.Adam(m.parameters(), lr=1e-4, fused=True) for k, m in models.items()}
    for block in range(blocks):
        for name, model in models.items():
            model.eval()
            with torch.no_grad(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=use_amp):
                for i in range(frames + (1 if block == 0 else 0)):
                    _sync(dev)
                    t = time.perf_counter()
                    model.predict_depth(frame, K1)
                    _sync(dev)
                    if block > 0 or i > 0:
                        infer[name].append(time.perf_counter() - t)
        for name, model in models.items():
            model.train()
            w = presets[name].weights
            for i in range(train_steps + (1 if block == 0 else 0)):
                _sync(dev)
                t = time.perf_counter()
                terms, _ = batch_loss(model, train_batch, w, (-1, 1), use_amp)
                opts[name].zero_grad(set_to_none=True)
                terms.total.backward()
                opts[name].step()
                _sync(dev)
                if block > 0 or i > 0:
                    train[name].append(time.perf_counter() - t)

    def summary(times):
        return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "n": len(times)}

    res_inf = {k: summary(v) for k, v in infer.items()}
    res_train = {k: summary(v) for k, v in train.items()}
    params = {k: sum(p.numel() for p in m.parameters()) for k, m in models.items()}
    depth_params = {k: sum(p.numel() for n, p in m.named_parameters() if not n.startswith("pose_")) for k, m in models.items()}
    ratio_inf = res_inf["normdepth"]["median_s"] / res_inf["monodepth2"]["median_s"]
    ratio_train = res_train["normdepth"]["median_s"] / res_train["monodepth2"]["median_s"]
    report = {
        "benchmark": "normdepth_speed",
        "settings": {"width": width, "height": height, "batch_size": batch_size, "frames": frames, "train_steps": train_steps,
                     "blocks": blocks, "device": str(dev), "amp_bfloat16": use_amp, "torch_threads": torch.get_num_threads(), "seed": seed},
        "inference_per_frame": res_inf,
        "inference_ratio_normdepth_to_monodepth2": ratio_inf,
        "train_step": res_train,
        "train_step_ratio_normdepth_to_monodepth2": ratio_train,
        "parameters": params,
        "depth_network_parameters": depth_params,
        "loss_weights": {k: dataclasses.asdict(c.weights) for k, c in presets.items()},
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
                    "cuda": torch.cuda.get_device_name(dev) if dev.type == "cuda" else None,
                    "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None},
        "versions": versions(),
        "git_revision": git_revision(),
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "normdepth_speed.json", json.dumps(report, indent=2) + "\n")
    a, b = res_inf["normdepth"], res_inf["monodepth2"]
    c, d = res_train["normdepth"], res_train["monodepth2"]
    dev_text = report["machine"]["cuda"] or f"CPU, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads"
    md = [
        f"# NormDepth vs Monodepth2 speed ({width}x{height}, {dev_text}{', bfloat16 autocast' if use_amp else ''})",
        "",
        "| | NormDepth | Monodepth2 | ratio ND / MD2 |",
        "|---|---|---|---|",
        f"| inference per frame, median (ms), batch 1 | {1e3 * a['median_s']:.1f} | {1e3 * b['median_s']:.1f} | {ratio_inf:.2f} |",
        f"| training step, median (s), B = {batch_size} tuples | {c['median_s']:.2f} | {d['median_s']:.2f} | {ratio_train:.2f} |",
        f"| parameters, depth (+ normal) network | {depth_params['normdepth'] / 1e6:.2f} M | {depth_params['monodepth2'] / 1e6:.2f} M | |",
        f"| parameters, with the pose network | {params['normdepth'] / 1e6:.2f} M | {params['monodepth2'] / 1e6:.2f} M | |",
        "",
        f"Inference: depth + normals (NormDepth) or depth (Monodepth2) of one frame, {a['n']} timed frames each, in {blocks} "
        "alternating blocks after a warm-up call. Training step: depth/normal and pose networks on one batch of tuples "
        "(target + 2 sources), L_init of the preset, backward, fused Adam; NormDepth runs the depth network on the sources "
        f"as well (L_depth, L_norm need their depth and normals). {c['n']} timed steps each. Random input images.",
        "",
        f"git {report['git_revision']}, torch {report['versions']['torch']}, load average at the end "
        f"{', '.join(f'{x:.1f}' for x in report['machine']['load_average'] or [])}.",
        "",
    ]
    atomic_write_text(out / "normdepth_speed.md", "\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    tyro.cli(main)
