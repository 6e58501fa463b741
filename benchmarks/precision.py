"""bfloat16 + channels_last against float32 on this machine: speed side by side, and what is learned.

(a) Speed, interleaved rounds (A B C ... A B C ...; medians over rounds), torch ``--threads`` threads:
    a training step (forward, L_init, backward, Adam) of NormDepth and Monodepth2 at 160x128, batch 4;
    inference (batch 1, 256x320) of Monodepth2, NormDepth and ND + 1xNR; each in float32 and in the
    precision ``colonorm.precision.choose_precision`` picks here (bfloat16 + channels_last on a CPU with
    AVX-512 BF16 / AMX, else float32 again).
(b) Learning: NormDepth and Monodepth2 trained ``--steps`` steps on the same small simulated set
    (``benchmarks/simset.py``: held-out colons for validation) with ``--seeds`` seeds, each in float32 and
    in bfloat16. The question: do the two precisions differ by less than the seed-to-seed spread?
    Reported: validation Abs Rel per run, mean and std over seeds per precision, and the paired
    difference (bfloat16 - float32, same seed) beside the seed std. Runs are resumable: rerun the same
    command (``--skip-speed`` to go straight to the training) and finished runs are reused.

Seeds: the set is rendered and the networks trained at ``simset.COMMITTED_SEED_SCHEME``, the committed results' scheme.

Writes OUT/precision.{json,md}.

    python benchmarks/precision.py --out benchmarks/results [--steps 300 --seeds 3 --threads 2]
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import dataclasses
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
from simset import COMMITTED_SEED_SCHEME, SimSetConfig, build  # noqa: E402

from colonorm.files import atomic_write_text, git_revision, versions  # noqa: E402
from colonorm.losses import InitLossWeights  # noqa: E402
from colonorm.models import ModelConfig, NormalDepthRefiner, NormDepth, RefineConfig  # noqa: E402
from colonorm.precision import FLOAT32, Precision, choose_precision, cpu_has_bf16  # noqa: E402
from colonorm.run import read_log  # noqa: E402
from colonorm.train import batch_loss, preset_config, train_nd  # noqa: E402


def _K(b, h, w):
    return torch.tensor([[0.8 * w, 0.0, w / 2 - 0.5], [0.0, 0.8 * w, h / 2 - 0.5], [0.0, 0.0, 1.0]]).expand(b, 3, 3).contiguous()


def _patched(fn, kernels: dict | None):
    """``fn`` run with ``kernels`` ({(module, name): function}) in place of the current ones."""
    if not kernels:
        return fn

    def run():
        saved = {k: getattr(*k) for k in kernels}
        for (mod, name), f in kernels.items():
            setattr(mod, name, f)
        try:
            fn()
        finally:
            for (mod, name), f in saved.items():
                setattr(mod, name, f)
    return run


def _train_step(normals: bool, precision: Precision, b: int, h: int, w: int):
    torch.manual_seed(0)
    model = NormDepth(ModelConfig(normals=normals))
    precision.model(model)
    opt = torch.optim.Adam(model.parameters(), 1e-4, fused=True)
    weights = InitLossWeights() if normals else InitLossWeights(normal=0.0, depth=0.0, orthogonality=0.0)
    g = torch.Generator().manual_seed(1)
    rgb, src = torch.rand(b, 3, h, w, generator=g), torch.rand(b, 2, 3, h, w, generator=g)
    batch = {"rgb": rgb, "rgb_aug": rgb, "src_rgb": src, "src_rgb_aug": src, "K": _K(b, h, w)}

    def step():
        terms, _ = batch_loss(model, batch, weights, (-1, 1), precision)
        opt.zero_grad(set_to_none=True)
        terms.total.backward()
        opt.step()
    return step


def interleaved(stages: dict, rounds: int, per_round: int) -> tuple[dict, dict]:
    """Time every stage in interleaved rounds (A B C ... A B C ...): (median seconds per call, all samples)."""
    times = {k: [] for k in stages}
    for _ in range(rounds):
        for k, fn in stages.items():
            t = time.perf_counter()
            for _ in range(per_round):
                fn()
            times[k].append((time.perf_counter() - t) / per_round)
    return {k: statistics.median(v) for k, v in times.items()}, times


def inference(kind: str, precision: Precision, h: int, w: int, model: ModelConfig | None = None):
    """Batch-1 inference of Monodepth2, NormDepth or ND + 1xNR (``model`` overrides the depth network's config)."""
    torch.manual_seed(0)
    nd = NormDepth(model or ModelConfig(normals=kind != "Monodepth2")).eval()
    precision.model(nd)
    x, K = torch.rand(1, 3, h, w), _K(1, h, w)
    nr = None
    if kind == "ND + 1xNR":
        nr = NormalDepthRefiner(RefineConfig(iterations=1, integrator="neural")).eval()
        precision.model(nr)

    @torch.no_grad()
    def run():
        with precision.context():
            d, n = nd.predict_depth(precision.images(x), K)
        if nr is not None:
            nr(x, K, depth=d[0], normals=n[0], precision=precision)
    return run


def _previous_kernels():
    """The kernels L_init used before this benchmark's change, to time against side by side: F.normalize,
    SSIM's 3x3 average pooling and the element-wise finite check (same values, up to rounding)."""
    import torch.nn.functional as F

    import colonorm.geometry as geometry
    import colonorm.losses as losses
    import colonorm.models.normdepth as normdepth

    def ssim_avgpool(x, y, c1=0.01**2, c2=0.03**2):
        C = x.shape[1]
        xp, yp = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
        mx, my, sxx, syy, sxy = F.avg_pool2d(torch.cat([xp, yp, xp * xp, yp * yp, xp * yp], 1), 3, 1).split(C, 1)
        var_x, var_y, cov = sxx - mx * mx, syy - my * my, sxy - mx * my
        return ((2 * mx * my + c1) * (2 * cov + c2) / ((mx * mx + my * my + c1) * (var_x + var_y + c2))).clamp(-1.0, 1.0)

    def check_elementwise(name, x, channels=None, ndim=4, finite=True):
        geometry.check_tensor(name, x, channels, ndim, finite=False)
        if finite and not torch.isfinite(x).all():
            raise ValueError(f"{name}: expected finite values")

    def normalize(v, dim=1, eps=1e-12):
        return F.normalize(v, dim=dim, eps=eps)

    return {(losses, "ssim"): ssim_avgpool, (losses, "unit"): normalize, (normdepth, "unit"): normalize,
            (losses, "check_tensor"): check_elementwise}


def _init_loss_call(b: int, h: int, w: int, kernels: dict | None, compiled: bool = False):
    """L_init forward + backward on random frames (2 sources, 4 scales, every term), with ``kernels``
    patched in for the duration of each call (None: the current ones)."""
    import colonorm.losses as losses

    g = torch.Generator().manual_seed(0)
    K = _K(b, h, w)
    target = torch.rand(b, 3, h, w, generator=g)
    sources = [torch.rand(b, 3, h, w, generator=g) for _ in range(2)]
    T = torch.eye(4).repeat(b, 1, 1)
    T[:, 2, 3] = 1.0
    base = 20.0 + 40.0 * torch.rand(b, 1, h, w, generator=g)
    normals = torch.nn.functional.normalize(torch.randn(b, 3, h, w, generator=g) + torch.tensor([0, 0, -3.0]).view(1, 3, 1, 1), dim=1)
    fn = torch.compile(losses.init_loss, dynamic=False) if compiled else losses.init_loss

    def run():
        saved = {k: getattr(*k) for k in (kernels or {})}
        for (mod, name), f in (kernels or {}).items():
            setattr(mod, name, f)
        try:
            poses = [T.clone().requires_grad_(True), T.clone().requires_grad_(True)]
            depths = [base[..., :: 2**s, :: 2**s].clone().requires_grad_(True) for s in range(4)]  # each scale at its own size
            n = normals.clone().requires_grad_(True)
            ds = [base.clone().requires_grad_(True) for _ in range(2)]
            ns = [normals.clone().requires_grad_(True) for _ in range(2)]
            fn(target, sources, depths, poses, K, n, ds, ns, InitLossWeights()).total.backward()
        finally:
            for (mod, name), f in saved.items():
                setattr(mod, name, f)
    return run


def speed(rounds: int, per_round: int, threads: int) -> dict:
    torch.set_num_threads(threads)
    fast = choose_precision("cpu")
    stages = {}
    previous = _previous_kernels()
    for name, normals in (("NormDepth", True), ("Monodepth2", False)):
        stages[f"train step {name} 160x128 B4, float32 with the previous kernels (before this change)"] = _patched(
            _train_step(normals, FLOAT32, 4, 128, 160), previous)
        stages[f"train step {name} 160x128 B4 | float32"] = _train_step(normals, FLOAT32, 4, 128, 160)
        stages[f"train step {name} 160x128 B4 | {fast.name}"] = _train_step(normals, fast, 4, 128, 160)
    for kind in ("Monodepth2", "NormDepth", "ND + 1xNR"):
        stages[f"inference {kind} 256x320 B1 | float32"] = inference(kind, FLOAT32, 256, 320)
        stages[f"inference {kind} 256x320 B1 | {fast.name}"] = inference(kind, fast, 256, 320)
    for h, w in ((256, 320), (128, 160)):
        stages[f"L_init fwd+bwd {w}x{h} B4, previous kernels"] = _init_loss_call(4, h, w, previous)
        stages[f"L_init fwd+bwd {w}x{h} B4"] = _init_loss_call(4, h, w, None)
    stages["L_init fwd+bwd 320x256 B4, torch.compile"] = _init_loss_call(4, 256, 320, None, compiled=True)
    compile_s = {}
    for k, fn in stages.items():  # warm-up: first calls build oneDNN kernels for each shape (and compile)
        t = time.perf_counter()
        fn()
        compile_s[k] = time.perf_counter() - t
        fn()
    med, times = interleaved(stages, rounds, per_round)
    return {"median_s": med, "all_s": times, "rounds": rounds, "per_round": per_round, "threads": threads,
            "fast": fast.to_dict(), "first_call_s": compile_s}


def learning(work: Path, steps: int, seeds: int, threads: int, width: int, height: int) -> dict:
    sim = SimSetConfig(train_seeds=3, test_seeds=1, frames=24, width=width, height=height, spp=8, seed_scheme=COMMITTED_SEED_SCHEME)
    data = work / "data"
    build(data, sim, progress=True)
    folds = data / "folds.json"
    runs = {}
    for preset in ("normdepth", "monodepth2"):
        for amp in (False, True):
            for seed in range(seeds):
                name = f"{preset}_{'bf16' if amp else 'f32'}_s{seed}"
                run = work / "runs" / name
                cfg = preset_config(preset, data=(data,), folds=folds, out=run, width=width, height=height, batch_size=4,
                                  steps=steps, lr=2e-4, num_workers=0, val_every=steps, val_tuples=32, checkpoint_every=100,
                                  threads=threads, seed=seed, seed_scheme=sim.seed_scheme, amp=amp, amp_cpu=amp, channels_last=amp,
                                  resume=(run / "checkpoint.pt").is_file(), progress=False)
                t = time.perf_counter()
                train_nd(cfg)
                log = read_log(run / "log.jsonl")
                val = [r["val"] for r in log if "abs_rel" in r.get("val", {})]
                info = json.loads((run / "config.json").read_text())
                steps_per_s = [r["steps_per_s"] for r in log if "steps_per_s" in r]
                runs[name] = {"preset": preset, "amp": amp, "seed": seed, "abs_rel": val[-1]["abs_rel"], "val": val[-1],
                              "precision": info["precision"]["networks"], "seconds_this_call": time.perf_counter() - t,
                              "median_steps_per_s": statistics.median(steps_per_s) if steps_per_s else None}
                print(f"{name}: Abs Rel {val[-1]['abs_rel']:.4f} ({info['precision']['networks']})", file=sys.stderr)
    summary = {}
    for preset in ("normdepth", "monodepth2"):
        f32 = [runs[f"{preset}_f32_s{s}"]["abs_rel"] for s in range(seeds)]
        bf = [runs[f"{preset}_bf16_s{s}"]["abs_rel"] for s in range(seeds)]
        diff = [b - a for a, b in zip(f32, bf)]
        spread = float(np.std(f32, ddof=1)) if seeds > 1 else float("nan")
        summary[preset] = {"float32": {"mean": float(np.mean(f32)), "std": spread, "values": f32},
                           "bfloat16": {"mean": float(np.mean(bf)), "std": float(np.std(bf, ddof=1)) if seeds > 1 else float("nan"),
                                        "values": bf},
                           "paired_diff": {"mean": float(np.mean(diff)), "values": diff},
                           "within_seed_spread": bool(abs(np.mean(diff)) < spread)}
    return {"runs": runs, "summary": summary, "steps": steps, "seeds": seeds, "sim": dataclasses.asdict(sim)}


def _markdown(res: dict, out: Path, cmd: str) -> list[str]:
    m = res["machine"]
    lines = ["# bfloat16 + channels_last vs float32", "",
             f"Command: `{cmd}`. Machine: {m['cpu_count']} CPUs ({m['cpu']}), bfloat16 units: {m['cpu_bf16']}; {m['platform']}; "
             f"torch {res['versions'].get('torch')}; git {res['git']}.", ""]
    sp = res.get("speed")
    if sp:
        fast = sp["fast"]["networks"]
        lines += [f"## Speed ({sp['threads']} threads; median of {sp['rounds']} interleaved rounds of {sp['per_round']})", "",
                  f"| stage | float32 (ms) | {fast} + channels_last (ms) | speed-up |", "|---|---|---|---|"]
        med = sp["median_s"]
        for k in med:
            if not k.endswith(" | float32"):
                continue
            base = k.rsplit(" | ", 1)[0]
            a, b = med[k], med.get(f"{base} | {fast}")
            if b is None:
                continue
            lines.append(f"| {base} | {1000 * a:.0f} | {1000 * b:.0f} | {a / b:.2f}x |")
        lines += ["", "L_init forward + backward (2 sources, 4 scales, every term; float32 as always):", "",
                  "| size | previous kernels (ms) | now (ms) | speed-up |", "|---|---|---|---|"]
        for size in ("320x256", "160x128"):
            a, b = med[f"L_init fwd+bwd {size} B4, previous kernels"], med[f"L_init fwd+bwd {size} B4"]
            lines.append(f"| {size}, B 4 | {1000 * a:.0f} | {1000 * b:.0f} | {a / b:.2f}x |")
        c = med["L_init fwd+bwd 320x256 B4, torch.compile"]
        lines += ["", f"With `torch.compile` (inductor, C++ on the CPU): {1000 * c:.0f} ms at 320x256, after a first call of "
                      f"{sp['first_call_s']['L_init fwd+bwd 320x256 B4, torch.compile']:.0f} s."]
        lines += ["", "Training step against the step before this change (float32 networks, previous L_init kernels), same run:", "",
                  f"| network | before (ms) | now, {fast} (ms) | speed-up |", "|---|---|---|---|"]
        for name in ("NormDepth", "Monodepth2"):
            a = med[f"train step {name} 160x128 B4, float32 with the previous kernels (before this change)"]
            b = med[f"train step {name} 160x128 B4 | {fast}"]
            lines.append(f"| {name}, 160x128, B 4 | {1000 * a:.0f} | {1000 * b:.0f} | {a / b:.2f}x |")
        nd, md = med.get(f"inference NormDepth 256x320 B1 | {fast}"), med.get(f"inference Monodepth2 256x320 B1 | {fast}")
        nr = med.get(f"inference ND + 1xNR 256x320 B1 | {fast}")
        if nd and md and nr:
            lines += ["", f"Ratios in {fast}: NormDepth / Monodepth2 inference {nd / md:.2f}; ND + 1xNR / NormDepth "
                          f"{nr / nd:.2f} (1xNR alone / NormDepth {(nr - nd) / nd:.2f})."]
        lines.append("")
    ln = res.get("learning")
    if ln:
        lines += [f"## What is learned ({ln['steps']} steps, {ln['seeds']} seeds, {ln['sim']['width']}x{ln['sim']['height']}, "
                  f"{ln['sim']['train_seeds']} training colons per view type, {ln['sim']['test_seeds']} held out)", "",
                  "Validation Abs Rel (median-scaled, held-out colons) after the same steps with the same seed:", "",
                  "| network | float32 (mean +- std over seeds) | bfloat16 | paired bf16 - f32 (mean) | seed std (f32) | within the spread |",
                  "|---|---|---|---|---|---|"]
        for preset, s in ln["summary"].items():
            lines.append(f"| {preset} | {s['float32']['mean']:.4f} +- {s['float32']['std']:.4f} | {s['bfloat16']['mean']:.4f} +- "
                         f"{s['bfloat16']['std']:.4f} | {s['paired_diff']['mean']:+.4f} | {s['float32']['std']:.4f} | "
                         f"{'yes' if s['within_seed_spread'] else '**no**'} |")
        lines += ["", "| run | Abs Rel | precision | steps/s |", "|---|---|---|---|"]
        for name, r in ln["runs"].items():
            sps = f"{r['median_steps_per_s']:.2f}" if r["median_steps_per_s"] else "-"
            lines.append(f"| {name} | {r['abs_rel']:.4f} | {r['precision']} | {sps} |")
        lines.append("")
    return lines


def main(out: Path = Path("benchmarks/results"), work: Path = Path("out/precision"), steps: int = 300, seeds: int = 3,
         threads: int = 2, rounds: int = 5, per_round: int = 2, width: int = 128, height: int = 96, skip_speed: bool = False,
         skip_learning: bool = False) -> None:
    """Measure and write OUT/precision.{json,md} (the training runs resume from WORK).

    Args:
        out: Folder for the report.
        work: Folder for the simulated set and the training runs (reused by a rerun).
        steps: Training steps of each run.
        seeds: Seeds per network and precision.
        threads: torch CPU threads.
        rounds: Interleaved speed rounds.
        per_round: Calls of each stage per round.
        width: Training width (multiple of 32).
        height: Training height (multiple of 32).
        skip_speed: Leave out (a) (keeps an earlier report's numbers).
        skip_learning: Leave out (b) (keeps an earlier report's numbers).
    """
    t0 = time.perf_counter()
    earlier = {}
    if (out / "precision.json").is_file():
        earlier = json.loads((out / "precision.json").read_text())
    res = {"machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "cpu": platform.processor() or platform.machine(),
                       "cpu_bf16": cpu_has_bf16()}, "versions": versions(), "git": git_revision()}
    res["speed"] = speed(rounds, per_round, threads) if not skip_speed else earlier.get("speed")
    if res["speed"]:
        print(json.dumps({k: round(v * 1000) for k, v in res["speed"]["median_s"].items()}, indent=1), file=sys.stderr)
    res["learning"] = learning(work, steps, seeds, threads, width, height) if not skip_learning else earlier.get("learning")
    res["total_s"] = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "precision.json", json.dumps(res, indent=2))
    cmd = f"python benchmarks/precision.py --out {out} --steps {steps} --seeds {seeds} --threads {threads}"
    text = "\n".join(_markdown(res, out, cmd)) + "\n"
    atomic_write_text(out / "precision.md", text)
    print(text)


if __name__ == "__main__":
    tyro.cli(main)
