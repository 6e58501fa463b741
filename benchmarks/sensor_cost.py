"""What the camera pipeline (``[sensor]``, simlab.sensor) adds to a frame's time, side by side.

On one scene (the ``barrel`` preset's colon at 320x256, 2 spp denoised by OIDN 'fast', the presets'
RGB setting), each frame of the trajectory is timed, in turn and interleaved so that the shared
machine's load hits every part alike:
  (a) the RGB frame: ``Renderer.rgb`` (path tracing + OIDN) and the 8-bit colour encoding;
  (b) the pipeline on that radiance: response curve (sRGB) + Poisson-Gaussian noise (5000 e- full well,
      3 e- read noise) + cos^4 vignetting, then automatic exposure on top (the clinical_like levels);
  (c) motion blur: ``frame_rgb`` with a shutter of 0.5 and k = 3 sub-frame renders (on fewer frames).
Reports medians over the frames (the first, which compiles kernels, left out) and the ratios
(b) / (a) and (c) / one render. Writes ``OUT/sensor_cost.json`` and ``OUT/sensor_cost.md``.

    python benchmarks/sensor_cost.py --out benchmarks/results [--frames 20]
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import tyro

from colonorm.files import atomic_write_text
from colonorm.layout import encode_color
from simlab.backend import versions
from simlab.config import apply_overrides, load_scene, override, to_dict
from simlab.sensor import Sensor
from simlab.sequence import frame_rgb, frame_seed, git_revision
from simlab.simulation import Simulation

ROOT = Path(__file__).resolve().parent.parent


def _machine() -> dict:
    info = {"cpu": platform.processor(), "cpu_count": os.cpu_count(), "platform": platform.platform()}
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        info["cpu"] = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), info["cpu"])
        flags = next((ln.split(":", 1)[1].split() for ln in lines if ln.startswith("flags")), [])
        info["vector_units"] = [f for f in ("avx2", "avx512f") if f in flags]
    except OSError:
        pass
    if hasattr(os, "getloadavg"):
        info["load_average_at_start"] = [round(x, 2) for x in os.getloadavg()]
    return info


def _clock(fn, cpu: dict | None = None, key: str = ""):
    """``fn()`` and its wall time; its CPU time (every thread of this process) is added to ``cpu[key]``."""
    c, t = time.process_time(), time.perf_counter()
    out = fn()
    wall = time.perf_counter() - t
    if cpu is not None:
        cpu.setdefault(key, []).append(time.process_time() - c)
    return out, wall


def main(out: Path = Path("benchmarks/results"), frames: int = 20, blur_frames: int = 6,
         preset: Path = ROOT / "scenes" / "barrel.toml", width: int = 320, height: int = 256) -> None:
    """Time the RGB frame, the pipeline on it, and motion blur; write OUT/sensor_cost.{json,md}.

    Args:
        out: Folder for sensor_cost.json and sensor_cost.md.
        frames: Frames timed for (a) and (b) (the first is left out of the medians).
        blur_frames: Frames timed for (c).
        preset: Scene preset (its render section: spp, denoiser).
        width: Image width.
        height: Image height.
    """
    cfg = apply_overrides(load_scene(preset), frames=max(frames, blur_frames), resolution=(width, height))
    basic = override(cfg, "sensor", response="srgb", full_well_e=5000.0, read_noise_e=3.0, vignetting="cos4")
    agc = override(basic, "sensor", exposure="auto", agc_target=0.18, agc_time_constant_frames=3.0, agc_gain_min=0.125)
    blur = override(cfg, "sensor", shutter=0.5, blur_samples=3)
    sim = Simulation.from_config(cfg)
    r, poses = sim.renderer, sim.trajectory.world_T_cam
    s_basic, s_agc = Sensor(basic, sim.camera), Sensor(agc, sim.camera)
    rows = {"rgb_encode": [], "response_noise_vignetting": [], "with_auto_exposure": []}
    gain = agc.sensor.gain
    cpu: dict = {}
    for i in range(frames):
        r.set_pose(poses[i])
        rgb, t_rgb = _clock(lambda: r.rgb(seed=frame_seed(cfg.seed, i, cfg.seed_scheme)), cpu, "rgb")
        _, t_enc = _clock(lambda: encode_color(rgb, "linear"), cpu, "encode")
        (y, _), t_basic = _clock(lambda: s_basic.process(rgb, frame_seed(cfg.seed, i, cfg.seed_scheme), 1.0), cpu, "response_noise_vignetting")
        (y2, rec), t_agc = _clock(lambda: s_agc.process(rgb, frame_seed(cfg.seed, i, cfg.seed_scheme), gain), cpu, "with_auto_exposure")
        gain = rec["gain"]
        rows["rgb_encode"].append(t_rgb + t_enc)
        rows["response_noise_vignetting"].append(t_basic)
        rows["with_auto_exposure"].append(t_agc)
    blur_rows = {"one_render": [], "blur_k3": []}
    for i in range(blur_frames):
        r.set_pose(poses[i])
        _, t1 = _clock(lambda: r.rgb(seed=frame_seed(cfg.seed, i, cfg.seed_scheme)))
        _, t3 = _clock(lambda: frame_rgb(r, poses, i, cfg.seed, blur.sensor, cfg.seed_scheme))
        blur_rows["one_render"].append(t1)
        blur_rows["blur_k3"].append(t3)

    def med(xs):
        return statistics.median(xs[1:] or xs)

    base = med(rows["rgb_encode"])
    cpu_frame = [a + b for a, b in zip(cpu["rgb"], cpu["encode"])]
    result = {
        "settings": {"preset": preset.name, "resolution": [width, height], "spp": cfg.render.spp, "denoise": cfg.render.denoise,
                     "denoise_quality": cfg.render.denoise_quality, "frames": frames, "blur_frames": blur_frames,
                     "sensor_basic": to_dict(basic.sensor), "sensor_agc": to_dict(agc.sensor), "sensor_blur": to_dict(blur.sensor)},
        "median_s": {k: round(med(v), 5) for k, v in {**rows, **blur_rows}.items()},
        "ratio_to_rgb_frame": {"response_noise_vignetting": round(med(rows["response_noise_vignetting"]) / base, 4),
                               "with_auto_exposure": round(med(rows["with_auto_exposure"]) / base, 4)},
        "per_frame_ratio_median": {k: round(statistics.median([a / b for a, b in zip(rows[k][1:], rows["rgb_encode"][1:])]), 4)
                                   for k in ("response_noise_vignetting", "with_auto_exposure")},
        "cpu_median_s": {"rgb_encode": round(med(cpu_frame), 5),
                         **{k: round(med(cpu[k]), 5) for k in ("response_noise_vignetting", "with_auto_exposure")}},
        "cpu_ratio_to_rgb_frame": {k: round(med(cpu[k]) / med(cpu_frame), 4) for k in ("response_noise_vignetting", "with_auto_exposure")},
        "blur_k3_over_one_render": round(med(blur_rows["blur_k3"]) / med(blur_rows["one_render"]), 3),
        "machine": _machine(),
        "versions": versions(),
        "git_revision": git_revision(),
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "sensor_cost.json", json.dumps(result, indent=2))
    m, q = result["median_s"], result["ratio_to_rgb_frame"]
    cm, cq = result["cpu_median_s"], result["cpu_ratio_to_rgb_frame"]
    md = "\n".join([
        "# Camera pipeline cost",
        "",
        f"`python benchmarks/sensor_cost.py --out {out} --frames {frames}`; {preset.name} at {width}x{height}, "
        f"{cfg.render.spp} spp + OIDN '{cfg.render.denoise_quality}', medians over {max(frames - 1, 1)} frames (the first left out), "
        f"interleaved per frame. Machine: {result['machine'].get('cpu')} ({', '.join(result['machine'].get('vector_units', [])) or 'no AVX'}), "
        f"{result['machine']['cpu_count']} cores, load at start {result['machine'].get('load_average_at_start')}.",
        "",
        "| part | median wall s | x RGB frame | median CPU s (all threads) | x RGB frame |",
        "|---|---|---|---|---|",
        f"| RGB frame (path tracing + OIDN + 8-bit encoding) | {m['rgb_encode']:.4f} | 1 | {cm['rgb_encode']:.4f} | 1 |",
        f"| + response (sRGB) + noise (5000 e-, 3 e-) + cos^4 vignetting | {m['response_noise_vignetting']:.4f} | "
        f"{q['response_noise_vignetting']:.3f} | {cm['response_noise_vignetting']:.4f} | {cq['response_noise_vignetting']:.3f} |",
        f"| + the same with automatic exposure | {m['with_auto_exposure']:.4f} | {q['with_auto_exposure']:.3f} | "
        f"{cm['with_auto_exposure']:.4f} | {cq['with_auto_exposure']:.3f} |",
        "",
        "Wall time is what a render waits; CPU time (this process, every thread) is the work, less moved by the other",
        "jobs on the shared machine. The pipeline runs on one thread, the path tracer and OIDN on all cores.",
        "",
        f"Motion blur (shutter 0.5, k = 3 sub-frames): {m['blur_k3']:.4f} s against {m['one_render']:.4f} s for one render, "
        f"x {result['blur_k3_over_one_render']:.2f} (k renders), over {blur_frames} frames.",
        "",
    ])
    atomic_write_text(out / "sensor_cost.md", md)
    print(md)


if __name__ == "__main__":
    tyro.cli(main)
