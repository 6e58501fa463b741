"""`simlab dataset` throughput on this machine: sequences per hour in this process (serial), with a
pool of 2 worker processes, and as Ray tasks on a local Ray instance of 2 CPUs, for one small spec.

Each mode renders the same spec into a fresh, empty folder (the modes run one after the other, in the
order given, on an otherwise idle machine for numbers worth comparing; ``--keep`` refuses a folder
that exists already, so no mode ever times a resume). The pool's workers and the Ray tasks get the same
drjit threads each (``cores // workers``), and Ray as many CPUs as the pool uses (``workers x threads``).
Reported per mode: wall time, sequences/hour, frames/s, and where the time went, summed over the
sequences from their meta.json (``timing_s``: scene build = colon + trajectory + Mitsuba scene, incl.
the first kernels' compilation; per-frame ground truth and RGB; waiting for the frame writes), the
contact sheets (as the run timed them, in the driver: the workers wait meanwhile, so they count
``workers`` times in ``wall x workers``), and what is left of ``wall x workers`` (process start and
imports, idle workers at the end, checking and bookkeeping). The outputs of the modes are compared
file by file (timings removed). Writes ``OUT/dataset_speed.json`` and ``OUT/dataset_speed.md``.

    python benchmarks/dataset_speed.py --out benchmarks/results
    python benchmarks/dataset_speed.py --smoke --out /tmp/dataset_speed   # a tiny spec, to check the script
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import hashlib
import json
import os
import platform
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import tyro

from colonorm.files import atomic_write_text
from simlab.dataset import build_dataset, cores, load_spec, verify_dataset
from simlab.sequence import git_revision


@dataclass(frozen=True)
class SpeedConfig:
    """The spec every mode renders, and which modes run."""

    presets: tuple[str, ...] = ("barrel", "enface", "transition")
    """Scene presets (their own spp and denoising: 2 spp + OIDN)."""
    seeds: int = 4
    """Seeds per preset (the last one is the test seed)."""
    frames: int = 12
    """Frames per sequence."""
    width: int = 160
    """Image width (pixels)."""
    height: int = 128
    """Image height (pixels)."""
    spp: int | None = None
    """Samples per pixel (None: the presets' 2, denoised)."""
    denoise: bool = True
    """Keep the presets' OIDN denoising (False: plain path tracing at spp)."""
    modes: tuple[str, ...] = ("serial", "pool", "ray")
    """Modes to time: 'serial' (workers = 1, this process), 'pool' (2 worker processes), 'ray' (local Ray, 2 CPUs)."""
    workers: int = 2
    """Workers of the pool and CPUs of the local Ray instance."""


SMOKE = SpeedConfig(presets=("barrel", "enface"), seeds=2, frames=2, width=64, height=48, spp=2, denoise=False)


def spec_text(cfg: SpeedConfig) -> str:
    lines = ['name = "dataset_speed"', f"presets = {json.dumps(list(cfg.presets))}",
             f"seeds = {{first = 100, count = {cfg.seeds}, test = 1}}", f"frames = {cfg.frames}",
             f"resolution = [{cfg.width}, {cfg.height}]"]
    if cfg.spp is not None:
        lines.append(f"spp = {cfg.spp}")
    if not cfg.denoise:
        lines.append('override = {render = {denoise = "off"}}')
    return "\n".join(lines) + "\n"


def _data_digest(root: Path) -> str:
    """SHA-256 over every file of a data set, timings removed (meta.json's timing_s and git_revision,
    dataset.json's run keys; manifests and lock files left out: they record those)."""

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k != "run"}
        return [strip(v) for v in x] if isinstance(x, list) else x

    h = hashlib.sha256()
    for p in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = p.relative_to(root).as_posix()
        if p.name in ("manifest.jsonl", ".colonorm.lock"):
            continue
        if p.name == "meta.json":
            d = json.loads(p.read_text())
            d.pop("timing_s", None), d.pop("git_revision", None)
            data = json.dumps(d, sort_keys=True).encode()
        elif p.name == "dataset.json":
            data = json.dumps(strip(json.loads(p.read_text())), sort_keys=True).encode()
        else:
            data = p.read_bytes()
        h.update(rel.encode() + b"\0" + hashlib.sha256(data).digest())
    return h.hexdigest()


def threads_per_worker(workers: int) -> int:
    """drjit threads of each pool worker and each Ray task: the pool's default, ``cores // workers``."""
    return max(1, cores() // workers)


def run_mode(mode: str, spec_path: Path, root: Path, workers: int) -> dict:
    if root.exists():
        raise ValueError(f"{root}: exists; each mode renders into a fresh folder (a second run would time a resume)")
    spec = load_spec(spec_path)
    threads = threads_per_worker(workers)
    t0 = time.perf_counter()
    if mode == "serial":
        build_dataset(spec, root, workers=1, progress=False)
    elif mode == "pool":
        build_dataset(spec, root, workers=workers, threads=threads, progress=False)
    elif mode == "ray":
        import ray

        t_init = time.perf_counter()
        ray.init(num_cpus=workers * threads, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
        t_init = time.perf_counter() - t_init
        try:
            build_dataset(spec, root, ray="default", threads=threads, progress=False)
        finally:
            ray.shutdown()
    else:
        raise ValueError(f"modes: expected 'serial', 'pool' or 'ray', got {mode!r}")
    wall = time.perf_counter() - t0
    problems = verify_dataset(root)
    doc = json.loads((root / "dataset.json").read_text())
    parts = {"scene_build": 0.0, "ground_truth": 0.0, "rgb": 0.0, "write_wait": 0.0, "sequence_total": 0.0}
    for s in doc["sequences"]:
        t = json.loads((root / s["name"] / "meta.json").read_text())["timing_s"]
        parts["scene_build"] += t["setup"]
        parts["ground_truth"] += t["ground_truth"]
        parts["rgb"] += t["rgb"]
        parts["write_wait"] += t["write"]
        parts["sequence_total"] += t["total"]
    parts["contact_sheets"] = doc["run"]["contact_sheets_s"]  # the driver's seconds, as the run timed them
    parallel = 1 if mode == "serial" else workers
    # every worker slot waits while the driver writes the contact sheets: they take contact_sheets x parallel of
    # wall x parallel
    parts["other"] = wall * parallel - parts["sequence_total"] - parts["contact_sheets"] * parallel
    n = len(doc["sequences"])
    frames = sum(s["n_frames"] for s in doc["sequences"])
    out = {"mode": mode, "workers": parallel, "threads_per_worker": doc["run"]["threads_per_worker"], "wall_s": round(wall, 2),
           "sequences": n, "frames": frames, "sequences_per_hour": round(3600 * n / wall, 1), "frames_per_s": round(frames / wall, 3),
           "seconds": {k: round(v, 2) for k, v in parts.items()}, "verified": not problems, "problems": problems[:5],
           "digest": _data_digest(root)}
    if mode == "ray":
        out["ray_init_s"] = round(t_init, 2)
    return out


def _machine() -> dict:
    model = None
    try:
        model = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                      if ln.startswith("model name")), None)
    except OSError:
        pass
    return {"cpu": model or platform.processor(), "cores": cores(), "platform": platform.platform(),
            "load_average_at_start": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None}


def main(out: Path = Path("benchmarks/results"), cfg: SpeedConfig = SpeedConfig(), smoke: bool = False,
         keep: Path | None = None) -> None:
    """Time `simlab dataset` serial vs a pool of workers vs Ray on one spec; write OUT/dataset_speed.{json,md}.

    Args:
        out: Folder for dataset_speed.json and dataset_speed.md.
        cfg: The spec and the modes.
        smoke: A tiny spec (2 presets x 2 seeds x 2 frames, 64x48, 2 spp, no denoising) to check the script.
        keep: Render into KEEP/<mode>/ and keep it (default: a temporary folder, removed at the end); KEEP/<mode>
            must not exist yet (a second run would time a resume).
    """
    cfg = SMOKE if smoke else cfg
    from simlab.backend import versions

    machine = _machine()
    if keep is not None:
        taken = [str(Path(keep) / m) for m in cfg.modes if (Path(keep) / m).exists()]
        if taken:
            raise SystemExit(f"dataset_speed: error: keep: {', '.join(taken)} exist{'s' if len(taken) == 1 else ''}; "
                             "each mode renders into a fresh folder (a second run would time a resume): choose another KEEP")
    work = Path(tempfile.mkdtemp(prefix="dataset_speed_")) if keep is None else Path(keep)
    try:
        spec_path = work / "spec.toml"
        work.mkdir(parents=True, exist_ok=True)
        spec_path.write_text(spec_text(cfg))
        runs = []
        for mode in cfg.modes:
            print(f"{mode} ...", flush=True)
            runs.append(run_mode(mode, spec_path, work / mode, cfg.workers))
            r = runs[-1]
            print(f"  {r['wall_s']} s, {r['sequences_per_hour']} sequences/hour, verified: {r['verified']}", flush=True)
    finally:
        if keep is None:
            shutil.rmtree(work, ignore_errors=True)
    identical = len({r["digest"] for r in runs}) == 1
    report = {"settings": {**asdict(cfg), "spec": spec_text(cfg), "smoke": smoke}, "machine": machine, "runs": runs,
              "identical_outputs": identical, "versions": versions(), "git_revision": git_revision()}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "dataset_speed.json", json.dumps(report, indent=2) + "\n")

    base = next((r for r in runs if r["mode"] == "serial"), runs[0])
    n_seq, n_frames = base["sequences"], base["frames"]
    md = [f"# `simlab dataset` speed ({n_seq} sequences x {cfg.frames} frames, {cfg.width}x{cfg.height}, "
          f"{'spp ' + str(cfg.spp) if cfg.spp else 'presets spp'}{' + OIDN' if cfg.denoise else ''}; {machine['cores']} cores, "
          f"{versions()['variant']})",
          "",
          f"Machine: {machine['cpu']}, {machine['cores']} cores; load average at start {machine['load_average_at_start']}. "
          f"Spec: presets {', '.join(cfg.presets)}, {cfg.seeds} seeds each (1 held out), {n_frames} frames in all.",
          "",
          "| mode | workers x threads | wall (s) | sequences/hour | frames/s | speed-up | verified |",
          "|---|---|---|---|---|---|---|"]
    for r in runs:
        md.append(f"| {r['mode']} | {r['workers']} x {r['threads_per_worker'] or 'all'} | {r['wall_s']} | {r['sequences_per_hour']} "
                  f"| {r['frames_per_s']} | {base['wall_s'] / r['wall_s']:.2f}x | {'yes' if r['verified'] else 'NO'} |")
    md += ["", "Where the time goes (seconds summed over the sequences; contact sheets: the driver's wall seconds, during "
           "which every worker waits, so they count workers times below; `other` = wall x workers minus the rest: process "
           "start and imports, workers idle at the end, checking and bookkeeping):", "",
           "| mode | scene build | ground truth | RGB | waiting for writes | contact sheets | other |", "|---|---|---|---|---|---|---|"]
    for r in runs:
        s = r["seconds"]
        md.append(f"| {r['mode']} | {s['scene_build']} | {s['ground_truth']} | {s['rgb']} | {s['write_wait']} | "
                  f"{s['contact_sheets']} | {s['other']} |")
    for r in runs:
        s, total = r["seconds"], r["wall_s"] * r["workers"]
        share = {k: 100 * s[k] / total for k in ("rgb", "ground_truth", "scene_build", "write_wait", "other")}
        share["contact_sheets"] = 100 * s["contact_sheets"] * r["workers"] / total  # every worker waits meanwhile
        md.append(f"- {r['mode']}: RGB rendering {share['rgb']:.0f} %, scene build {share['scene_build']:.0f} %, ground truth "
                  f"{share['ground_truth']:.0f} %, waiting for writes {share['write_wait']:.0f} %, contact sheets "
                  f"{share['contact_sheets']:.0f} %, other {share['other']:.0f} % of {r['workers']} x {r['wall_s']} s.")
    md += ["", f"Outputs of all modes identical (every file, timings removed): {'yes' if identical else 'NO'}."]
    if smoke:
        md += ["", "**Smoke run** (a tiny spec to check the script, on a busy machine): not a measurement."]
    atomic_write_text(out / "dataset_speed.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    tyro.cli(main)
