"""What a run records: its result and settings, the versions, the fold of folds.json, contact sheets."""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass
from pathlib import Path

from colonorm.layout import FOLDS_FORMAT
from simlab.dataset.spec import CONTACT_FRAMES


@dataclass(frozen=True)
class DatasetResult:
    """What :func:`build_dataset` did."""

    root: str
    """The data set folder."""
    sequences: tuple[str, ...]
    """Every sequence of the spec (after replacements), in spec order."""
    train: tuple[str, ...]
    """Training sequences (sorted)."""
    test: tuple[str, ...]
    """Test sequences (sorted)."""
    rendered: int
    """Sequences dispatched to a renderer in this run."""
    kept: int
    """Sequences that were complete and verified already (not dispatched)."""
    frames_rendered: int
    """Frames rendered in this run."""
    replaced: tuple[dict, ...]
    """Seeds that could not be planned, with their replacements."""
    seconds: float
    """Wall time of the run."""
    mode: str
    """'serial', 'pool' or 'ray'."""


def cores() -> int:
    """CPU cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def render_variant() -> str:
    """The Mitsuba variant simlab renders with here (``SIMLAB_VARIANT``, else CUDA when drjit sees a device)."""
    forced = os.environ.get("SIMLAB_VARIANT")
    if forced:
        return forced
    import simlab  # noqa: F401
    from simlab.backend import choose_variant, select_libllvm

    select_libllvm()
    import drjit as dr

    return choose_variant(dr)


def _versions(variant: str) -> dict:
    import importlib.metadata as md

    from simlab import __version__

    out = {"simlab": __version__, "python": platform.python_version(), "variant": variant,
           "libllvm": os.path.basename(os.environ.get("DRJIT_LIBLLVM_PATH", "")) or None}
    for pkg in ("mitsuba", "drjit", "numpy", "trimesh", "opencv-python-headless", "tifffile"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def _ray_version() -> str | None:
    import importlib.metadata as md

    try:
        return md.version("ray")
    except md.PackageNotFoundError:
        return None


def folds_dict(train: list[str], test: list[str]) -> dict:
    """One fold in colonorm's folds format (:meth:`colonorm.data.folds.Folds.to_dict`): test = the held-out seeds' sequences."""
    train, test = sorted(train), sorted(test)
    return {
        "format": FOLDS_FORMAT,
        "rule": "one fold: the test sequences are those of the spec's held-out seeds (seeds.test, every preset and "
                "sweep value), the train sequences all others; no shuffle",
        "seed": 0,
        "k": 1,
        "k_requested": 1,
        "test_per_fold": len(test),
        "test_requested": len(test),
        "sequences": sorted(train + test),
        "folds": [{"fold": 0, "train": train, "test": test}],
        "never_tested": train,
        "notes": ["one fold: the test sequences are held-out colons (seeds never used for training, per view type)",
                  f"{len(train)} sequences are never in a test set: the training sequences"],
    }


def contact_sheet(seq: Path, n: int = CONTACT_FRAMES) -> bytes:
    """PNG of ``n`` evenly spaced frames of a sequence: :func:`simlab.strips.sequence_strip`."""
    from simlab.strips import sequence_strip

    return sequence_strip(seq, n)


@dataclass(frozen=True)
class _RunSettings:
    """How one run of :func:`build_dataset` renders (dataset.json's ``run`` keys)."""

    mode: str
    """'serial', 'pool' or 'ray'."""
    workers: int | None
    """Worker processes (None with Ray)."""
    threads: int
    """drjit threads of each worker (``threads`` if given, else the mode's)."""
    gpus: float | None
    """GPUs each Ray task requests (None without Ray)."""
    ray: str | None
    """The Ray address asked for (None without Ray)."""
    variant: str
    """The Mitsuba variant simlab renders with here."""
    started: str
    """When the run started (ISO date and time, seconds)."""
    t_start: float
    """``time.perf_counter()`` at the start (s)."""
