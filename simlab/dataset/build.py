"""Building a data set (:func:`build_dataset`): options checked, the mode chosen, the folder opened."""

from __future__ import annotations

import datetime
import time
from pathlib import Path

from colonorm.files import FolderError, OwnedFolder
from simlab.validation import check_fits, is_int
from simlab.dataset.jobs import plan_jobs, with_run
from simlab.dataset.reconcile import _reconcile
from simlab.dataset.records import DatasetResult, _RunSettings, cores, render_variant
from simlab.dataset.rendering import _build
from simlab.dataset.runners import _PoolRunner, _RayRunner, _SerialRunner
from simlab.dataset.spec import TOOL, DatasetSpec, SpecError, with_root_scheme
from simlab.dataset.worker import renderer_here


def _check_run_options(retries, workers, threads, ray) -> None:
    """Raise ``ValueError`` (one line) for a bad ``retries``, ``workers`` or ``threads``, or ``workers`` with Ray."""
    if not (is_int(retries) and retries >= 0):
        raise ValueError(f"retries: expected an integer >= 0, got {retries!r}")
    if workers is not None and not (is_int(workers) and workers >= 1):
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
    if threads is not None and not (is_int(threads) and threads >= 1):
        raise ValueError(f"threads: expected an integer >= 1, got {threads!r}")
    if ray is not None and workers is not None:
        raise ValueError("workers: not used with --ray (Ray runs as many tasks at once as the cluster has CPUs for "
                         "--threads each); give one of them")


def _dispatch(variant: str, workers: int | None, ray: str | None,
              gpus_per_task: float | None) -> tuple[str, int | None, int, float | None]:
    """The mode ('serial', 'pool' or 'ray'), its worker processes (None with Ray), the drjit threads of a
    sequence when ``threads`` is not given, and the GPUs of a Ray task (None without Ray); see
    :func:`build_dataset`."""
    cuda = variant.startswith("cuda")
    if ray is not None:
        return "ray", None, 1, float(gpus_per_task) if gpus_per_task is not None else (1.0 if cuda else 0.0)
    n_workers = workers or (1 if cuda else cores())
    mode = "serial" if n_workers == 1 else "pool"
    return mode, n_workers, cores() if mode == "serial" else max(1, cores() // n_workers), None


def build_dataset(spec: DatasetSpec, root: str | Path, workers: int | None = None, threads: int | None = None,
                  ray: str | None = None, gpus_per_task: float | None = None, retries: int = 2,
                  progress: bool = True, prune: bool = False, overwrite: bool = False) -> DatasetResult:
    """Render every sequence of ``spec`` into ``root`` (resuming), then write folds.json, the contact
    sheets and dataset.json; see the module docstring.

    Args:
        spec: The resolved spec (:func:`load_spec`).
        root: The data set folder (an owned folder of ``simlab dataset``).
        workers: Worker processes (default: the cores; 1 with a CUDA variant); 1 renders in this process.
            Not used with ``ray``.
        threads: drjit threads of every sequence, in every mode (default: for a power-of-two spp, the
            cores serially, cores // workers in a pool, 1 per Ray task; for any other spp 1, which keeps
            the bytes the same in every mode).
        ray: Run the jobs as Ray tasks: an address for ``ray.init`` ('auto', 'ray://HOST:10001', ...) or
            'default' (Ray's default: RAY_ADDRESS, a running local cluster, or a new local instance).
            An already initialised Ray is used as it is. Ray is started (or reached) before anything is written.
        gpus_per_task: GPUs each Ray task requests (default: 1 when simlab renders with a CUDA variant here, else 0).
        retries: Further attempts for a sequence whose worker died or whose renderer crashed.
        progress: One progress bar over all frames, with an ETA.
        prune: Remove the sequence folders in ``root`` that the spec no longer names (only files simlab
            wrote; without it such a folder is refused before anything is written).
        overwrite: Render again the sequences whose folder holds another config, or was rendered by another
            Mitsuba variant or version or drjit thread count (only files simlab wrote are removed; without
            it such a folder is refused before anything is written), and replace a ``folds.json`` or
            ``dataset.json`` edited since simlab wrote it (without it, such a file is refused, kept).

    Raises :class:`DatasetError` (after writing dataset.json) when a sequence fails, and
    :class:`colonorm.files.Interrupted` when Ctrl-C stopped the run (a rerun continues).
    """
    t_start = time.perf_counter()
    started = datetime.datetime.now().isoformat(timespec="seconds")
    _check_run_options(retries, workers, threads, ray)
    variant = render_variant()
    mode, n_workers, mode_threads, gpus = _dispatch(variant, workers, ray, gpus_per_task)
    root = Path(root).absolute()
    spec = with_root_scheme(spec, root)
    renderer = renderer_here(variant)
    jobs = [with_run(j, threads, mode_threads, renderer) for j in plan_jobs(spec, root)]
    try:  # before anything is written: a spec this machine cannot render leaves no ROOT behind
        check_fits([(j.cfg.camera.width, j.cfg.camera.height, j.n_frames) for j in jobs], root)
    except ValueError as e:
        raise SpecError(f"{Path(spec.source).name if spec.source else 'spec'}: {e}") from None
    settings = _RunSettings(mode, n_workers, threads or mode_threads, gpus, ray, variant, started, t_start)

    # the runner first (Ray connects here): a Ray that is missing or cannot be reached leaves no folder behind
    runner = _SerialRunner() if mode == "serial" else _PoolRunner(n_workers) if mode == "pool" else _RayRunner(ray, gpus)
    try:
        folder = OwnedFolder(root, TOOL).open()
        try:
            folder.refuse_foreign("simlab dataset writes only into an empty folder or one it wrote itself")
            if folder.manifest_tool not in (None, TOOL):
                raise FolderError(f"out: {root} was written by {folder.manifest_tool}, not {TOOL}; choose another folder")
            folder.replace_changed = overwrite  # an edited folds.json or dataset.json is the user's: refused before rendering
            folder.protect(["folds.json", "dataset.json"], "pass --overwrite to replace it")
            _reconcile(spec, folder, jobs, prune, overwrite)
            return _build(spec, folder, jobs, settings, runner, retries, progress, prune)
        finally:
            folder.close()
    finally:
        runner.close()
