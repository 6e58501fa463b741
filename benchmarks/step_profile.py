"""Where a training step's time goes on this CPU, and how far its convolutions are from this CPU's own limit.

One NormDepth (or Monodepth2) training step at Table 1's size (160x128, batch 4, 2 sources, every L_init term,
float32, ``--threads`` threads), taken apart:
  - each network pass, forward + backward, in isolation with the step's own shapes: the depth encoder on the
    12 frames, the depth decoder, the normal decoder, the pose encoder + decoder on the 8 frame pairs;
  - L_init forward + backward on its own (the networks' outputs as leaves), and each term's marginal cost (L_init
    without that term, against L_init);
  - the optimiser (fused Adam over every parameter) and data loading (one collated batch of 4 tuples from a
    sequence on disk at 160x128);
  - the whole step, timed the same way: the parts are measured alone, so their sum is compared with it.
All of these run in interleaved rounds (A B C ... A B C ...) and the medians are reported. A profile of whole
steps (torch.profiler) gives the operators that take the time, and the convolutions' share.

The convolutions' achieved rate: the floating-point operations of every convolution of one step (counted from
the layers' shapes: 2 Cout Cin/groups kh kw Hout Wout per image forward, twice that backward for the input and
the weight gradients) over the time the profile puts in the convolution operators, against this CPU's own
float32 matrix-multiply rate (torch.mm of 2048 x 2048 matrices, same threads, same run). Two small errors, both
under 2 %: SSIM's box filter (a depthwise ``F.conv2d``, no module) adds its time but not its work, and the first
layers' backward is counted with an input gradient they do not need. Last, the inference
work (convolution GFLOP) and time in float32 at 320x256 of Monodepth2, NormDepth and 1xNR alone, as
``benchmarks/speed.py`` times them.

    python benchmarks/step_profile.py --out benchmarks/results [--preset normdepth] [--rounds 5] [--threads 2]
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import dataclasses
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
import machine  # noqa: E402
from precision import _K, inference, interleaved  # noqa: E402
from simset import committed  # noqa: E402

from colonorm.files import atomic_write_text, git_revision, versions  # noqa: E402
from colonorm.losses import TERMS, InitLossWeights, init_loss  # noqa: E402
from colonorm.models import ModelConfig, NormDepth  # noqa: E402
from colonorm.precision import FLOAT32  # noqa: E402
from colonorm.train import batch_loss, preset_config  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
H, W, B, S = 128, 160, 4, 2
CONV_OPS = ("aten::mkldnn_convolution", "aten::convolution_backward", "aten::_convolution", "aten::convolution",
            "aten::conv2d", "aten::_slow_conv2d_forward", "aten::_slow_conv2d_backward")


def conv_flops(model: torch.nn.Module, run) -> dict[str, float]:
    """Forward floating-point operations of every ``Conv2d`` and ``ConvTranspose2d`` of ``model`` during ``run()``, per
    top-level child (encoder, depth_decoder, ...), counted from the layers' shapes: a multiply and an add per weight
    and output pixel (a transposed convolution: per weight and input pixel)."""
    flops: dict[str, float] = {}
    hooks = []
    for name, mod in model.named_modules():
        if isinstance(mod, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
            part = name.split(".")[0]

            def hook(m, inputs, output, part=part):
                kh, kw = m.kernel_size
                if isinstance(m, torch.nn.ConvTranspose2d):
                    n = 2.0 * inputs[0].numel() * (m.out_channels // m.groups) * kh * kw
                else:
                    n = 2.0 * output.numel() * (m.in_channels // m.groups) * kh * kw
                flops[part] = flops.get(part, 0.0) + n
            hooks.append(mod.register_forward_hook(hook))
    try:
        run()
    finally:
        for h in hooks:
            h.remove()
    return flops


def inference_flops(h: int = 256, w: int = 320) -> dict[str, float]:
    """Convolution GFLOP of one batch-1 inference at ``w`` x ``h``: Monodepth2's depth, NormDepth's depth + normals and
    1xNR's refinement alone (neural integrator, from NormDepth's output), as ``benchmarks/speed.py`` times them."""
    from colonorm.models import NormalDepthRefiner, RefineConfig

    torch.manual_seed(0)
    x, K = torch.rand(1, 3, h, w), _K(1, h, w)
    out = {}
    with torch.no_grad():
        for name, normals in (("Monodepth2", False), ("NormDepth", True)):
            net = NormDepth(ModelConfig(normals=normals)).eval()
            out[name] = sum(conv_flops(net, lambda: net.predict_depth(x, K)).values()) / 1e9
        d, n = net.predict_depth(x, K)
        nr = NormalDepthRefiner(RefineConfig(iterations=1, integrator="neural")).eval()
        out["1xNR"] = sum(conv_flops(nr, lambda: nr(x, K, depth=d[0], normals=n[0])).values()) / 1e9
    return out


def matmul_rate(threads: int, n: int = 2048, repeats: int = 10) -> tuple[float, float]:
    """This CPU's float32 matrix-multiply rate, GFLOP/s: (median, best) of ``repeats`` products of two n x n matrices
    (the best is the nearer estimate of the limit on a machine that others share)."""
    torch.set_num_threads(threads)
    a, b = torch.rand(n, n), torch.rand(n, n)
    torch.mm(a, b)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        torch.mm(a, b)
        times.append(time.perf_counter() - t)
    return 2.0 * n**3 / statistics.median(times) / 1e9, 2.0 * n**3 / min(times) / 1e9


def _leaves(t):
    return t.detach().clone().requires_grad_(True)


def parts(preset: str, data_dir: Path) -> tuple[dict, NormDepth, dict]:
    """The stages to time ({name: function}), the model, and the step's batch."""
    torch.manual_seed(0)
    cfg = preset_config(preset)
    model = NormDepth(cfg.model)
    FLOAT32.model(model)
    weights = cfg.weights
    opt = torch.optim.Adam(model.parameters(), 1e-4, fused=True)
    g = torch.Generator().manual_seed(1)
    rgb, src = torch.rand(B, 3, H, W, generator=g), torch.rand(B, S, 3, H, W, generator=g)
    batch = {"rgb": rgb, "rgb_aug": rgb, "src_rgb": src, "src_rgb_aug": src, "K": _K(B, H, W)}
    with torch.no_grad():
        terms, out = batch_loss(model, batch, weights, (-1, 1), FLOAT32)
    stages = {}

    def step():
        terms, _ = batch_loss(model, batch, weights, (-1, 1), FLOAT32)
        opt.zero_grad(set_to_none=True)
        terms.total.backward()
        opt.step()
    stages["whole step"] = step
    frames = torch.cat([rgb] + [src[:, i] for i in range(S)], 0) if out.source_depth_mm is not None else rgb
    frames = frames.contiguous(memory_format=torch.channels_last)
    feats = [f.detach() for f in model.encoder(frames)]

    def backward_of(outputs):
        sum(o.float().sum() for o in outputs).backward()

    stages[f"depth encoder ({frames.shape[0]} frames)"] = lambda: backward_of(model.encoder(frames))
    stages["depth decoder"] = lambda: backward_of(model.depth_decoder([_leaves(f) for f in feats]))
    if model.normal_decoder is not None:
        stages["normal decoder"] = lambda: backward_of(model.normal_decoder([_leaves(f) for f in feats]))
    pairs = torch.cat([torch.cat([src[:, 0], rgb], 1), torch.cat([rgb, src[:, 1]], 1)], 0).contiguous(memory_format=torch.channels_last)
    stages[f"pose encoder + decoder ({pairs.shape[0]} pairs)"] = lambda: backward_of(model.pose_decoder(model.pose_encoder(pairs)[-1]))

    def loss_call(w: InitLossWeights):
        def run():
            nt = _leaves(out.normals_cam[0]) if out.normals_cam is not None else None
            ds = [_leaves(d) for d in out.source_depth_mm] if out.source_depth_mm is not None else None
            ns = [_leaves(n) for n in out.source_normals_cam] if out.source_normals_cam is not None else None
            init_loss(rgb, [src[:, i] for i in range(S)], [_leaves(d) for d in out.depth_mm], [_leaves(T) for T in out.src_T_tgt],
                      batch["K"], nt, ds, ns, w).total.backward()
        return run
    stages["L_init (every term on)"] = loss_call(weights)
    for term in TERMS:
        if term.weighted and term.on(weights):
            stages[f"L_init without {term.name}"] = loss_call(dataclasses.replace(weights, **{term.name: 0.0}))
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    stages["optimiser (fused Adam)"] = opt.step
    stages["data loading (1 batch of 4 tuples)"] = _loader(data_dir)
    return stages, model, batch


def _loader(root: Path):
    """One collated batch of 4 training tuples (augmented, no ground truth) at 160x128 from a barrel sequence that
    simlab renders into ``root`` (12 frames, 1 spp)."""
    from torch.utils.data import default_collate

    from colonorm.data import FrameTupleDataset, TupleConfig
    from colonorm.data.regrid import ViewConfig
    from simlab.config import apply_overrides, load_scene
    from simlab.sequence import render_sequence

    cfg = apply_overrides(load_scene(ROOT / "scenes" / "barrel.toml"), frames=12, spp=1, resolution=(W, H))
    render_sequence(committed(cfg), root / "barrel", progress=False)
    ds = FrameTupleDataset([root / "barrel"], TupleConfig(k=1, view=ViewConfig(resolution=(W, H)), ground_truth=False, augment=True))
    return lambda: default_collate([ds[i] for i in range(1, 5)])


def profile_step(step, steps: int = 5) -> tuple[list[dict], float]:
    """Operators of ``steps`` whole steps by self CPU time (the top 12), and the time in convolution operators (s per step)."""
    from torch.profiler import ProfilerActivity, profile

    step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            step()
    rows = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in rows) / 1e6 / steps
    conv = sum(e.self_cpu_time_total for e in rows if e.key in CONV_OPS) / 1e6 / steps
    top = [{"op": e.key, "self_s_per_step": e.self_cpu_time_total / 1e6 / steps, "calls_per_step": e.count / steps,
            "share": e.self_cpu_time_total / 1e6 / steps / total} for e in rows[:12]]
    return top, conv


def main(out: Path = Path("benchmarks/results"), preset: str = "normdepth", rounds: int = 5, per_round: int = 2, threads: int = 2) -> None:
    """Time the parts of one training step and write OUT/step_profile_<preset>.{json,md}.

    Args:
        out: Output folder (relative to the current folder).
        preset: 'normdepth' or 'monodepth2'.
        rounds: Interleaved rounds over every part.
        per_round: Calls of each part per round.
        threads: torch CPU threads.
    """
    if preset not in ("normdepth", "monodepth2"):
        raise ValueError(f"preset: expected 'normdepth' or 'monodepth2', got {preset!r}")
    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as tmp:
        stages, model, batch = parts(preset, Path(tmp))
        for fn in stages.values():  # warm-up: oneDNN builds its kernels for each shape on the first calls
            fn()
        med, allt = interleaved(stages, rounds, per_round)
        top, conv_s = profile_step(stages["whole step"])
        weights = preset_config(preset).weights
        fwd = conv_flops(model, lambda: batch_loss(model, batch, weights, (-1, 1), FLOAT32)[0].total.backward())
    rate, best = matmul_rate(threads)
    inf = inference_flops()
    runs = {kind: inference(kind, FLOAT32, 256, 320) for kind in ("Monodepth2", "NormDepth", "ND + 1xNR")}
    for fn in runs.values():
        fn()
    inf_s, _ = interleaved(runs, 2 * rounds, 5)
    conv_gflop = 3.0 * sum(fwd.values()) / 1e9  # forward, and twice that backward (input and weight gradients)
    res = {"preset": preset, "size": {"width": W, "height": H, "batch": B, "sources": S}, "threads": threads, "rounds": rounds,
           "per_round": per_round, "median_s": med, "all_s": allt, "profile_top": top, "conv_s_per_step": conv_s,
           "conv_gflop_per_step": conv_gflop, "conv_forward_gflop_by_part": {k: v / 1e9 for k, v in fwd.items()},
           "conv_gflops_achieved": conv_gflop / conv_s if conv_s else None, "matmul_gflops": rate, "matmul_gflops_best": best, "inference_conv_gflop_256x320": inf,
           "inference_s_256x320": inf_s,
           "machine": machine.describe(), "versions": versions(), "git": git_revision()}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / f"step_profile_{preset}.json", json.dumps(res, indent=2))
    md = markdown(res)
    atomic_write_text(out / f"step_profile_{preset}.md", md + "\n")
    print(md)
    print(f"step_profile: wrote {out / f'step_profile_{preset}.md'} and .json", file=sys.stderr)


def markdown(res: dict) -> str:
    med = res["median_s"]
    whole = med["whole step"]
    alone = [k for k in med if k != "whole step" and not k.startswith("L_init without")]
    md = [f"# Where a {res['preset']} training step's time goes", "",
          f"`python benchmarks/step_profile.py --preset {res['preset']} --threads {res['threads']}`. Machine: "
          f"{machine.one_line(res['machine'])}; float32, {res['threads']} threads, {res['size']['width']}x{res['size']['height']}, "
          f"batch {res['size']['batch']}, {res['size']['sources']} sources; medians of {res['rounds']} interleaved rounds of "
          f"{res['per_round']} calls. GFLOP/s: the part's convolution work (forward, and twice that backward) over its "
          "whole time, every operator included.", "", "| part | ms | share of the whole step | GFLOP/s |", "|---|---|---|---|",
          f"| whole step | {whole * 1e3:.0f} | 100 % | {res['conv_gflop_per_step'] / whole:.0f} |"]
    fwd = res["conv_forward_gflop_by_part"]
    nets = {"depth encoder": ("encoder",), "depth decoder": ("depth_decoder",), "normal decoder": ("normal_decoder",),
            "pose encoder": ("pose_encoder", "pose_decoder")}
    for k in alone:
        work = next((3.0 * sum(fwd.get(n, 0.0) for n in v) for key, v in nets.items() if k.startswith(key)), None)
        md.append(f"| {k} | {med[k] * 1e3:.0f} | {med[k] / whole:.0%} | {f'{work / med[k]:.0f}' if work else '-'} |")
    md.append(f"| sum of the parts above | {sum(med[k] for k in alone) * 1e3:.0f} | {sum(med[k] for k in alone) / whole:.0%} | - |")
    lo = med["L_init (every term on)"]
    md += ["", "Marginal cost of each L_init term (L_init minus L_init without it, forward + backward):", "",
           "| term | ms |", "|---|---|"]
    md += [f"| {k[len('L_init without '):]} | {(lo - v) * 1e3:+.0f} |" for k, v in med.items() if k.startswith("L_init without")]
    md += ["", "Operators by self time (torch.profiler, whole steps):", "", "| operator | ms per step | calls per step | share |",
           "|---|---|---|---|"]
    md += [f"| {r['op']} | {r['self_s_per_step'] * 1e3:.0f} | {r['calls_per_step']:.0f} | {r['share']:.0%} |" for r in res["profile_top"]]
    ach = res["conv_gflops_achieved"]
    md += ["", f"Convolutions: {res['conv_gflop_per_step']:.1f} GFLOP per step (forward by network: "
           + ", ".join(f"{k} {v:.2f}" for k, v in res["conv_forward_gflop_by_part"].items())
           + f"), {res['conv_s_per_step'] * 1e3:.0f} ms per step in the convolution operators: "
           + (f"{ach:.0f} GFLOP/s achieved" if ach else "no convolution time recorded")
           + f", against {res['matmul_gflops']:.0f} GFLOP/s (median; best {res['matmul_gflops_best']:.0f}) for a float32 "
           "2048 x 2048 matrix product on the same threads"
           + (f" ({ach / res['matmul_gflops']:.0%} of the median, {ach / res['matmul_gflops_best']:.0%} of the best)." if ach else "."),
           "", f"At the best matrix-product rate for all of its convolution work and nothing else, the step would take "
           f"{res['conv_gflop_per_step'] / res['matmul_gflops_best'] * 1e3:.0f} ms "
           f"({whole / (res['conv_gflop_per_step'] / res['matmul_gflops_best']):.2f}x less than now)."]
    inf = res["inference_conv_gflop_256x320"]
    md += ["", f"Inference at 320x256, batch 1, convolution GFLOP per frame: Monodepth2 {inf['Monodepth2']:.2f}, NormDepth "
           f"{inf['NormDepth']:.2f} (ratio {inf['NormDepth'] / inf['Monodepth2']:.2f}), 1xNR alone {inf['1xNR']:.2f} "
           f"(1xNR / NormDepth {inf['1xNR'] / inf['NormDepth']:.2f}): at an equal rate for every convolution, these are the "
           "time ratios the networks' work sets."]
    t = res["inference_s_256x320"]
    nr = t["ND + 1xNR"] - t["NormDepth"]
    md += [f"Measured in float32 in the same run (medians of {2 * res['rounds']} interleaved rounds of 5 frames): Monodepth2 "
           f"{t['Monodepth2'] * 1e3:.0f} ms, NormDepth {t['NormDepth'] * 1e3:.0f} ms (ratio {t['NormDepth'] / t['Monodepth2']:.2f}), "
           f"1xNR alone {nr * 1e3:.0f} ms (ND + 1xNR minus NormDepth; 1xNR / NormDepth {nr / t['NormDepth']:.2f})."]
    return "\n".join(md)


if __name__ == "__main__":
    tyro.cli(main)
