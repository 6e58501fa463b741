"""Does ``torch.compile`` pay for a training step on this CPU? The eager step against the compiled one, side by side.

One NormDepth (or Monodepth2) training step at Table 1's size (160x128, batch 4, 2 sources, every L_init term,
float32), eager and with the networks compiled (``torch.compile(model)``, inductor), from the same weights:
  - the values: L_init and every parameter's gradient of one step, compiled against eager (largest difference
    relative to the gradient's scale);
  - the time: the first call (the compilation; with inductor's on-disk cache warm it is shorter), then medians of
    interleaved rounds (eager, compiled, eager, ...).
Inductor keeps its compiled kernels in ``--cache`` (TORCHINDUCTOR_CACHE_DIR; default out/torch_compile_cache): run
the command twice to see the first call with a warm cache. Writes OUT/compile_step_<preset>.{json,md}.

    python benchmarks/compile_step.py --out benchmarks/results [--preset normdepth] [--rounds 5] [--threads 2]
"""

from __future__ import annotations

import copy
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else 0


def main(out: Path = Path("benchmarks/results"), preset: str = "normdepth", rounds: int = 5, per_round: int = 2, threads: int = 2,
         cache: Path = ROOT / "out" / "torch_compile_cache") -> None:
    """Time and compare the eager and the compiled training step; write OUT/compile_step_<preset>.{json,md}.

    Args:
        out: Output folder (relative to the current folder).
        preset: 'normdepth' or 'monodepth2'.
        rounds: Interleaved rounds.
        per_round: Steps of each variant per round.
        threads: torch CPU threads.
        cache: Inductor's on-disk cache (TORCHINDUCTOR_CACHE_DIR).
    """
    if preset not in ("normdepth", "monodepth2"):
        raise ValueError(f"preset: expected 'normdepth' or 'monodepth2', got {preset!r}")
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(cache.resolve())
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import machine
    from precision import _K, interleaved

    from colonorm.files import atomic_write_text, git_revision, versions
    from colonorm.models import NormDepth
    from colonorm.precision import FLOAT32
    from colonorm.train import batch_loss, preset_config

    torch.set_num_threads(threads)
    cfg = preset_config(preset)
    torch.manual_seed(0)
    eager = NormDepth(cfg.model)
    FLOAT32.model(eager)
    compiled_model = copy.deepcopy(eager)
    compiled = torch.compile(compiled_model)
    g = torch.Generator().manual_seed(1)
    B, H, W = 4, 128, 160
    rgb, src = torch.rand(B, 3, H, W, generator=g), torch.rand(B, 2, 3, H, W, generator=g)
    batch = {"rgb": rgb, "rgb_aug": rgb, "src_rgb": src, "src_rgb_aug": src, "K": _K(B, H, W)}

    def grads(net, params):
        terms, _ = batch_loss(net, batch, cfg.weights, (-1, 1), FLOAT32)
        for p in params:
            p.grad = None
        terms.total.backward()
        return float(terms.total), [p.grad.clone() if p.grad is not None else None for p in params]

    cache_before = folder_bytes(cache)
    t = time.perf_counter()
    loss_c, grad_c = grads(compiled, list(compiled_model.parameters()))
    first_call_s = time.perf_counter() - t
    loss_e, grad_e = grads(eager, list(eager.parameters()))
    rel = [float((a - b).abs().max() / b.abs().max().clamp_min(1e-30)) for a, b in zip(grad_c, grad_e) if a is not None and b is not None]
    opts = {n: torch.optim.Adam(m.parameters(), 1e-4, fused=True) for n, m in (("eager", eager), ("compiled", compiled_model))}

    def step(net, opt):
        def run():
            terms, _ = batch_loss(net, batch, cfg.weights, (-1, 1), FLOAT32)
            opt.zero_grad(set_to_none=True)
            terms.total.backward()
            opt.step()
        return run
    stages = {"eager": step(eager, opts["eager"]), "torch.compile": step(compiled, opts["compiled"])}
    for fn in stages.values():
        fn()
    med, allt = interleaved(stages, rounds, per_round)
    res = {"preset": preset, "threads": threads, "rounds": rounds, "per_round": per_round, "median_s": med, "all_s": allt,
           "first_call_s": first_call_s, "cache": str(cache), "cache_bytes_before": cache_before, "cache_bytes_after": folder_bytes(cache),
           "loss_eager": loss_e, "loss_compiled": loss_c, "grad_max_rel_diff": max(rel), "grad_median_rel_diff": sorted(rel)[len(rel) // 2],
           "machine": machine.describe(), "versions": versions(), "git": git_revision()}
    speed = med["eager"] / med["torch.compile"]
    md = [f"# torch.compile of the {preset} training step", "",
          f"`python benchmarks/compile_step.py --preset {preset} --threads {threads}`. Machine: {machine.one_line(res['machine'])}; "
          f"float32, {threads} threads, 160x128, batch 4, 2 sources; medians of {rounds} interleaved rounds of {per_round} steps.", "",
          "| step | ms |", "|---|---|", f"| eager | {med['eager'] * 1e3:.0f} |", f"| torch.compile | {med['torch.compile'] * 1e3:.0f} |", "",
          f"Compiled / eager: {speed:.2f}x faster. First compiled call {first_call_s:.0f} s with the cache at "
          f"{cache_before / 1e6:.1f} MB ({'warm' if cache_before else 'empty'}); the cache holds {res['cache_bytes_after'] / 1e6:.1f} MB "
          f"after, in {cache}.", "",
          f"Values from the same weights: L_init {loss_e:.9g} eager, {loss_c:.9g} compiled; the largest gradient difference is "
          f"{res['grad_max_rel_diff']:.1e} of its parameter's largest gradient (median over parameters {res['grad_median_rel_diff']:.1e})."]
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / f"compile_step_{preset}.json", json.dumps(res, indent=2))
    atomic_write_text(out / f"compile_step_{preset}.md", "\n".join(md) + "\n")
    print("\n".join(md))
    print(f"compile_step: wrote {out / f'compile_step_{preset}.md'} and .json", file=sys.stderr)


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
