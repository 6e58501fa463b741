"""A simulated data set for the lab's benchmarks: down-the-barrel, en face and transition sequences
of several procedural colons, with disjoint training and held-out test colons.

Each sequence is ``ROOT/<preset>_s<seed>`` in the C3VD layout (``simlab render``); ``ROOT/folds.json``
holds one fold whose test sequences are the held-out seeds (never seen in training), in the format
of ``colonorm folds``. Rendering resumes: an existing complete sequence of the same config is kept.

    python benchmarks/simset.py --root out/simset [--train-seeds 3 --test-seeds 1 --frames 24]
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import contextlib
import dataclasses
import fcntl
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

from colonorm.data.folds import Folds, write_folds
from colonorm.layout.seeds import SEED_SCHEME
from simlab.config import apply_overrides, load_scene, override, short_transition
from simlab.simulation import planning_error
from simlab.sequence import render_sequence

ROOT = Path(__file__).resolve().parent.parent
PRESETS = ("barrel", "enface", "transition")

COMMITTED_SEED_SCHEME = 1
"""The seed scheme (:mod:`colonorm.layout.seeds`) the committed results of benchmarks/results/ were rendered and
trained with: every benchmark whose numbers come from renders or trainings builds its scenes, calibrations and
trainings at it (:func:`committed`), so that a rerun reproduces its committed numbers and resumes its work folder.
A benchmark moves to scheme 2 when its results are rerun at scheme 2 and committed."""


def committed(cfg):
    """``cfg`` (a scene, calibration or training config) at :data:`COMMITTED_SEED_SCHEME`."""
    return dataclasses.replace(cfg, seed_scheme=COMMITTED_SEED_SCHEME)


@dataclass(frozen=True)
class SimSetConfig:
    """Size of the simulated set (the defaults fit 2 CPU cores; ``--full`` sizes are for a GPU)."""

    train_seeds: int = 3
    """Training colons per preset."""
    test_seeds: int = 1
    """Held-out colons per preset (seeds never used for training)."""
    frames: int = 24
    """Frames per sequence."""
    width: int = 160
    """Render width (pixels)."""
    height: int = 128
    """Render height (pixels)."""
    spp: int = 8
    """Samples per pixel."""
    mu: float | None = None
    """Override the presets' light attenuation (None: the presets' mu = 2)."""
    first_seed: int = 100
    """Seeds are first_seed, first_seed + 1, ...; the last test_seeds of each preset are held out."""
    seed_scheme: int = SEED_SCHEME
    """Seed scheme of the renders (colonorm.layout.seeds; 1: the formulas before the registry)."""


def sequence_name(preset: str, seed: int, mu: float | None) -> str:
    return f"{preset}_s{seed}" + (f"_mu{mu:g}" if mu is not None else "")


@contextlib.contextmanager
def holding(folder: Path, waiting: str | None = None):
    """Hold ``folder`` (an advisory ``flock`` on it) for the block, waiting for a process that holds it; ``waiting``,
    when given, is said on stderr before waiting. Benchmark processes started side by side share their data set and
    their per-frame result files this way."""
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if waiting:
                print(f"{folder}: {waiting}", file=sys.stderr, flush=True)
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError as e:
            raise OSError(f"{folder}: cannot lock the folder ({e.strerror}; a network file system without flock); "
                          "choose a folder on a local disk") from None
        yield
    finally:
        os.close(fd)


def building(root: Path):
    """Hold the set's folder while it is built (:func:`holding`): processes of several seeds of one benchmark, started
    side by side, share one set; the first renders it, the others wait and then find it complete."""
    return holding(root, "another process is building this set; waiting for it")


def build(root: Path, cfg: SimSetConfig = SimSetConfig(), progress: bool = True) -> dict:
    """Render every sequence of the set into ``root`` (resuming) and write ``root/folds.json``.

    A seed whose trajectory cannot be planned in its colon (simlab refuses it with a clearance
    error) is replaced by the next seed; the replacements are listed in the result. A process that finds another
    one building the same folder waits for it (:func:`building`).
    """
    with building(root):
        return _build(root, cfg, progress)


def _build(root: Path, cfg: SimSetConfig, progress: bool) -> dict:
    train, test, skipped = [], [], []
    for preset in PRESETS:
        base = load_scene(ROOT / "scenes" / f"{preset}.toml")
        seed, made = cfg.first_seed, []
        while len(made) < cfg.train_seeds + cfg.test_seeds:
            scene = base
            if preset == "transition":  # keep the change of view a third of the sequence at any length
                scene = override(scene, "trajectory", n_frames=cfg.frames, transition_frames=short_transition(cfg.frames))
            scene = apply_overrides(scene, frames=cfg.frames, resolution=(cfg.width, cfg.height), spp=cfg.spp, seed=seed, mu=cfg.mu)
            scene = dataclasses.replace(scene, seed_scheme=cfg.seed_scheme)
            name = sequence_name(preset, seed, cfg.mu)
            # only a colon the trajectory cannot be planned in moves on to the next seed; any other error (a
            # folder locked by a concurrent run, a changed config) stops, or the set would silently change
            reason = planning_error(scene)
            if reason is None:
                render_sequence(scene, root / name, progress=progress)
                made.append(name)
            else:
                skipped.append({"sequence": name, "reason": reason})
            seed += 1
            if seed > cfg.first_seed + 10 * (cfg.train_seeds + cfg.test_seeds):
                raise RuntimeError(f"{preset}: could not plan enough trajectories; last errors: {skipped[-3:]}")
        train += made[: cfg.train_seeds]
        test += made[cfg.train_seeds:]
    folds = Folds(seed=cfg.first_seed, test_per_fold=len(test), sequences=tuple(sorted(train + test)), train=(tuple(sorted(train)),),
                  test=(tuple(sorted(test)),), k_requested=1,
                  notes=("one fold: the test sequences are held-out colons (seeds never used for training)",))
    write_folds(root / "folds.json", folds, data_root=str(root))
    return {"root": str(root), "train": train, "test": test, "skipped": skipped}


def main(root: Path = Path("out/simset"), cfg: SimSetConfig = SimSetConfig()) -> None:
    """Render the simulated benchmark set into ROOT."""
    info = build(root, cfg)
    print(json.dumps(info, indent=2))


if __name__ == "__main__":
    tyro.cli(main)
