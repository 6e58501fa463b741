"""Denoised low-spp RGB against plain 16 spp (issue: render speed, part 6): speed and quality.

For a few frames of the ``barrel`` preset (and one en face frame of the ``enface`` preset) at
320x256, a 1024-spp reference is path traced (cached on disk: it takes about a minute a frame), then
each variant renders the same frames with the seed ``simlab render`` would use:

  plain N spp       ``Renderer.rgb(spp=N, denoise='off')``: today's image (16 spp is today's default);
  oidn N spp        ``Renderer.rgb(spp=N, denoise='oidn')``: N spp + albedo/normal AOVs (same N) + OIDN
                    at quality 'high' (on the CPU OIDN's 'balanced' is 'high', bit for bit);
  oidn N spp, fast  the same with OIDN quality 'fast';
  oidn 4, no guides OIDN on the 4-spp colour alone (what the albedo and normal AOVs add).

Times are medians over all timed frames; the variants are interleaved frame by frame (each frame
renders every variant, in an order that rotates from frame to frame), so load from elsewhere on
the machine hits every variant alike. Quality is PSNR and SSIM (``skimage.metrics``,
``data_range=1``, SSIM over the 3 channels) of the *linear* image clipped to [0, 1] -- the values a
linear-encoded ``NNNN_color.png`` holds -- against the reference clipped the same way; and the
mean radiance ratio to the reference (a denoiser may darken or brighten; the light-field model
fits absolute radiance). The reference's own noise is shown by the PSNR between its two 512-spp
halves (the 1024-spp reference is about 6 dB closer to the truth than either half is to the other).

Default rule: denoising goes on by default only if some denoised spp renders >= 2 frames/s (RGB
only, median) with mean PSNR and mean SSIM both >= plain 16 spp's, on the barrel frames and on the
en face frame; the fastest such spp is chosen.

    python benchmarks/denoise.py --out benchmarks/results [--frames 6] [--repeats 2]

Writes ``OUT/denoise.json`` and ``OUT/denoise.md``. Seeds: the scenes are built at ``simset.COMMITTED_SEED_SCHEME``, the
committed results' seed scheme.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from simset import committed  # noqa: E402

from colonorm.files import atomic_write_bytes, atomic_write_text  # noqa: E402
from simlab.backend import versions  # noqa: E402
from simlab.config import SceneConfig, apply_overrides, load_scene, to_dict  # noqa: E402
from simlab.render import Renderer, denoise_oidn  # noqa: E402
from simlab.sequence import frame_seed, git_revision  # noqa: E402
from simlab.simulation import Simulation  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TARGET_FPS = 2.0
BASELINE = "plain 16 spp"


@dataclass(frozen=True)
class Variant:
    """One way of rendering a frame's RGB image."""

    name: str
    """Row label in the report."""
    spp: int
    """Samples per pixel of the path-traced image."""
    denoise: str
    """'off' or 'oidn'."""
    quality: str = "high"
    """OIDN quality."""
    guides: bool = True
    """OIDN gets the albedo and normal AOVs (False: colour only)."""


def variants(plain_spp: tuple[int, ...], denoised_spp: tuple[int, ...]) -> list[Variant]:
    out = [Variant(f"plain {n} spp", n, "off") for n in plain_spp]
    out += [Variant(f"oidn {n} spp", n, "oidn") for n in denoised_spp]
    out += [Variant(f"oidn {n} spp, fast", n, "oidn", quality="fast") for n in denoised_spp]
    out += [Variant("oidn 4 spp, no guides", 4, "oidn", guides=False)]
    return out


def render_variant(r: Renderer, v: Variant, seed: int) -> np.ndarray:
    if v.denoise == "off":
        return r.rgb(seed=seed, spp=v.spp, denoise="off")
    if not v.guides:
        return denoise_oidn(r.rgb(seed=seed, spp=v.spp, denoise="off"), quality=v.quality)
    if v.quality != r.render_cfg.denoise_quality:
        color = r.rgb(seed=seed, spp=v.spp, denoise="off")
        albedo, normals = r.aux(seed=seed, spp=v.spp)
        return denoise_oidn(color, albedo, normals, v.quality)
    return r.rgb(seed=seed, spp=v.spp, denoise="oidn")


@dataclass
class Frame:
    preset: str
    index: int
    renderer: Renderer
    pose: np.ndarray
    seed: int
    reference: np.ndarray | None = None
    halves_psnr: float | None = None


def _reference(frame: Frame, cfg: SceneConfig, spp: int, chunk: int, cache_dir: Path) -> tuple[np.ndarray, float]:
    """Mean of ``spp / chunk`` independent renders (seeds far from any frame's), cached by content."""
    from skimage.metrics import peak_signal_noise_ratio

    n = max(2, spp // chunk)
    n += n % 2
    key_data = {"scene": reference_key_config(cfg), "frame": frame.index, "pose": frame.pose.round(9).tolist(), "spp": spp, "chunk": chunk,
                "versions": {k: versions()[k] for k in ("mitsuba", "drjit", "variant")}}
    key = hashlib.sha256(json.dumps(key_data, sort_keys=True).encode()).hexdigest()[:16]
    path = cache_dir / f"{frame.preset}_{frame.index:04d}_{spp}spp_{key}.npz"
    if path.exists():
        with np.load(path) as z:
            a, b = z["half_a"], z["half_b"]
    else:
        frame.renderer.set_pose(frame.pose)
        renders = [frame.renderer.rgb(seed=2**31 + 4096 * frame.index + k, spp=chunk, denoise="off") for k in range(n)]
        a = np.mean(renders[: n // 2], axis=0, dtype=np.float64).astype(np.float32)
        b = np.mean(renders[n // 2 :], axis=0, dtype=np.float64).astype(np.float32)
        buf = io.BytesIO()
        np.savez_compressed(buf, half_a=a, half_b=b)
        cache_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, buf.getvalue())
    halves = float(peak_signal_noise_ratio(np.clip(a, 0, 1), np.clip(b, 0, 1), data_range=1.0))
    return 0.5 * (a + b), halves


def reference_key_config(cfg: SceneConfig) -> dict:
    """What a reference image depends on: the scene and camera, and of the render section only max_depth."""
    d = to_dict(cfg)
    d["render"] = {"max_depth": cfg.render.max_depth}
    return d


def quality(img: np.ndarray, ref: np.ndarray) -> dict:
    """PSNR and SSIM of the linear image clipped to [0, 1] against the reference clipped alike."""
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    x, y = np.clip(img, 0.0, 1.0), np.clip(ref, 0.0, 1.0)
    return {"psnr_db": float(peak_signal_noise_ratio(y, x, data_range=1.0)),
            "ssim": float(structural_similarity(y, x, data_range=1.0, channel_axis=-1)),
            "mean_ratio": float(img.mean() / ref.mean())}


def _frames(preset: Path, n: int, width: int, height: int, view: str | None) -> tuple[SceneConfig, list[Frame]]:
    cfg = committed(apply_overrides(load_scene(preset), resolution=(width, height)))
    sim = Simulation.from_config(cfg)
    traj, r = sim.trajectory, sim.renderer
    pool = [i for i, v in enumerate(traj.view_type) if view is None or v == view] or list(range(len(traj.view_type)))
    picks = sorted({pool[int(round(k))] for k in np.linspace(0, len(pool) - 1, n + 2)[1:-1]}) if n > 0 else []
    return cfg, [Frame(cfg.name, i, r, traj.world_T_cam[i], frame_seed(cfg.seed, i, cfg.seed_scheme)) for i in picks]


def main(out: Path = Path("benchmarks/results"), frames: int = 6, enface_frames: int = 1, repeats: int = 2,
         width: int = 320, height: int = 256, reference_spp: int = 1024, reference_chunk: int = 64,
         plain_spp: tuple[int, ...] = (2, 4, 8, 16), denoised_spp: tuple[int, ...] = (2, 4, 8),
         cache: Path = Path.home() / ".cache" / "simlab" / "denoise_reference") -> None:
    """Time and score plain and denoised RGB renders; write denoise.json and denoise.md into OUT.

    Args:
        out: Folder for denoise.json and denoise.md.
        frames: Frames of the barrel preset (evenly spread over its trajectory).
        enface_frames: En face frames of the enface preset (0 skips it).
        repeats: Timed passes over all frames (after one untimed warm-up frame).
        width: Image width.
        height: Image height.
        reference_spp: Samples per pixel of the reference.
        reference_chunk: The reference is the mean of renders of this many spp each.
        plain_spp: Samples per pixel of the plain (not denoised) variants.
        denoised_spp: Samples per pixel of the OIDN variants.
        cache: Folder that caches the references (keyed by config, frame, spp and Mitsuba version).
    """
    if BASELINE not in [v.name for v in variants(plain_spp, denoised_spp)]:
        raise ValueError(f"plain_spp: must include 16 (the baseline), got {plain_spp}")
    groups = {}
    cfgs = {}
    for preset, n, view in (("barrel", frames, None), ("enface", enface_frames, "enface")):
        if n > 0:
            cfgs[preset], groups[preset] = _frames(ROOT / "scenes" / f"{preset}.toml", n, width, height, view)
    all_frames = [f for g in groups.values() for f in g]

    t0 = time.perf_counter()
    for f in all_frames:
        f.reference, f.halves_psnr = _reference(f, cfgs[f.preset], reference_spp, reference_chunk, cache)
        print(f"reference {f.preset} frame {f.index}: halves PSNR {f.halves_psnr:.2f} dB ({time.perf_counter() - t0:.0f} s)", flush=True)

    vs = variants(plain_spp, denoised_spp)
    # warm-up: every variant once on the first frame of each preset (kernel compilation, OIDN set-up)
    for g in groups.values():
        g[0].renderer.set_pose(g[0].pose)
        for v in vs:
            render_variant(g[0].renderer, v, g[0].seed)
    times = {(p, v.name): [] for p in groups for v in vs}
    scores = {(p, v.name): {} for p in groups for v in vs}
    step = 0
    for rep in range(repeats):
        for f in all_frames:
            f.renderer.set_pose(f.pose)
            order = vs[step % len(vs):] + vs[: step % len(vs)]
            step += 1
            for v in order:
                t = time.perf_counter()
                img = render_variant(f.renderer, v, f.seed)
                times[(f.preset, v.name)].append(time.perf_counter() - t)
                if rep == 0:
                    scores[(f.preset, v.name)][f.index] = quality(img, f.reference)

    results = {}
    for p in groups:
        base = statistics.median(times[(p, BASELINE)])
        rows = {}
        for v in vs:
            ts = times[(p, v.name)]
            per = scores[(p, v.name)]
            med = statistics.median(ts)
            rows[v.name] = {"spp": v.spp, "denoise": v.denoise, "quality": v.quality if v.denoise == "oidn" else None, "guides": v.guides,
                            "median_s": med, "fps": 1.0 / med, "time_ratio_to_plain16": med / base, "n_timed": len(ts),
                            "psnr_db": statistics.mean(q["psnr_db"] for q in per.values()),
                            "ssim": statistics.mean(q["ssim"] for q in per.values()),
                            "psnr_db_min": min(q["psnr_db"] for q in per.values()),
                            "mean_ratio": statistics.mean(q["mean_ratio"] for q in per.values()),
                            "per_frame": {str(k): q for k, q in per.items()}}
        results[p] = {"frames": [f.index for f in groups[p]], "reference_halves_psnr_db": [f.halves_psnr for f in groups[p]], "variants": rows}

    # the default rule
    def qualifies(name: str) -> dict:
        checks = {}
        for p, res in results.items():
            row, base = res["variants"][name], res["variants"][BASELINE]
            checks[p] = {"psnr": row["psnr_db"] >= base["psnr_db"], "ssim": row["ssim"] >= base["ssim"]}
        checks["fps"] = results["barrel"]["variants"][name]["fps"] >= TARGET_FPS
        checks["frames_both_at_least_plain16"] = sum(
            q["psnr_db"] >= res["variants"][BASELINE]["per_frame"][k]["psnr_db"] and q["ssim"] >= res["variants"][BASELINE]["per_frame"][k]["ssim"]
            for res in results.values() for k, q in res["variants"][name]["per_frame"].items())
        checks["frames"] = sum(len(res["frames"]) for res in results.values())
        return checks

    candidates = {v.name: qualifies(v.name) for v in vs if v.denoise == "oidn" and v.guides}
    passing = [name for name, c in candidates.items() if c["fps"] and all(c[p]["psnr"] and c[p]["ssim"] for p in results)]
    chosen = min(passing, key=lambda n: results["barrel"]["variants"][n]["median_s"]) if passing else None
    if chosen:
        row = results["barrel"]["variants"][chosen]
        decision = {"denoise": "oidn", "spp": row["spp"], "denoise_quality": row["quality"],
                    "reason": f"{chosen} renders {row['fps']:.2f} frames/s (>= {TARGET_FPS:g}) with PSNR and SSIM >= plain 16 spp's "
                              f"on every preset measured; the fastest that passes"}
    else:
        decision = {"denoise": "off", "spp": 16, "denoise_quality": None, "reason": "no denoised spp reaches >= 2 frames/s with PSNR and SSIM >= plain 16 spp's"}

    load = os.getloadavg()
    report = {
        "benchmark": "denoise",
        "settings": {"width": width, "height": height, "frames": {p: r["frames"] for p, r in results.items()}, "repeats": repeats,
                     "reference_spp": reference_spp, "reference_chunk": reference_chunk, "max_depth": cfgs["barrel"].render.max_depth,
                     "metric": "PSNR / SSIM (skimage.metrics, data_range 1) of the linear image clipped to [0, 1], vs the reference clipped alike",
                     "target_fps": TARGET_FPS},
        "results": results,
        "default_rule": "oidn on by default only if some denoised spp gives >= 2 frames/s (barrel, RGB median) and mean PSNR and SSIM >= plain 16 spp's on every preset measured",
        "candidates": candidates,
        "decision": decision,
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
                    "loadavg_at_end": [round(x, 2) for x in load]},
        "versions": {**versions(), "pyoidn": _pyoidn_version()},
        "git_revision": git_revision(),
        "config": {p: to_dict(c) for p, c in cfgs.items()},
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "denoise.json", json.dumps(report, indent=2))

    md = [f"# Denoised RGB vs plain 16 spp ({width}x{height}, max_depth {cfgs['barrel'].render.max_depth}, {os.cpu_count()} cores, "
          f"{versions()['variant']}, pyoidn {_pyoidn_version()})", "",
          f"Reference: {reference_spp} spp per frame. Quality: PSNR / SSIM of the linear image clipped to [0, 1] (as written) "
          f"vs the reference; time: RGB only (render + AOVs + OIDN), median over {repeats} interleaved passes; "
          f"load average at the end {load[0]:.2f}.", ""]
    for p, res in results.items():
        halves = ", ".join(f"{x:.1f}" for x in res["reference_halves_psnr_db"])
        md += [f"## {p}: frames {res['frames']} (reference halves agree to {halves} dB)", "",
               "| variant | median s/frame | frames/s | time / plain 16 | PSNR dB (mean, min) | SSIM | mean radiance / ref |",
               "|---|---|---|---|---|---|---|"]
        for name, row in res["variants"].items():
            md.append(f"| {name} | {row['median_s']:.3f} | {row['fps']:.2f} | {row['time_ratio_to_plain16']:.2f} | "
                      f"{row['psnr_db']:.2f}, {row['psnr_db_min']:.2f} | {row['ssim']:.4f} | {row['mean_ratio']:.4f} |")
        md.append("")
    setting = f"denoise = '{decision['denoise']}', spp = {decision['spp']}" + (f", denoise_quality = '{decision['denoise_quality']}'" if decision["denoise_quality"] else "")
    md += [f"Default: **{setting}**: {decision['reason']}."]
    atomic_write_text(out / "denoise.md", "\n".join(md) + "\n")
    print("\n".join(md))


def _pyoidn_version() -> str | None:
    import importlib.metadata as md

    try:
        return md.version("pyoidn")
    except md.PackageNotFoundError:
        return None


if __name__ == "__main__":
    tyro.cli(main)
