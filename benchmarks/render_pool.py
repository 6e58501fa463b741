"""Render many sequences side by side: a pool of spawned processes, each with its share of the cores.

A sequence of 160x128 frames keeps 2 cores only partly busy (scene setup, ground truth, denoising and the writes
run on one), so two processes rendering one sequence each finish a list sooner than one process rendering them in
turn, as ``simlab dataset``'s pool does. Each folder is rendered by :func:`simlab.sequence.render_sequence` as in
this process (locked, resumable, kept when complete), with the drjit threads ``simlab dataset``'s pool gives it
(:func:`simlab.dataset.jobs.render_threads`): a power-of-two spp renders the same bytes with any thread count,
another spp renders with one thread (see *Same bytes* in :mod:`simlab.dataset`).

Ctrl-C: the sequences being rendered stop after their frame (each folder resumes), the others are not started.

    from render_pool import render_many
    render_many([(cfg, folder), ...], workers=2)
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import signal
import sys
from pathlib import Path

from tqdm import tqdm

from colonorm.files import Interrupted


def _start_worker(parent_pid: int) -> None:
    import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)
    from simlab.dataset.runners import die_with_parent

    die_with_parent(parent_pid)
    # an idle worker ignores Ctrl-C (the terminal sends it to every process of the group); a rendering one stops
    # after its frame: render_sequence installs its own handler while it renders
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _render(cfg, folder: str, threads: int | None) -> str:
    from simlab.dataset.worker import set_threads
    from simlab.sequence import render_sequence

    set_threads(threads)
    render_sequence(cfg, Path(folder), progress=False)
    return folder


def render_many(jobs: list[tuple[object, Path]], workers: int = 2, desc: str = "rendering") -> None:
    """Render each ``(scene config, folder)`` of ``jobs`` (resuming; a complete folder of the same config is kept),
    ``workers`` processes side by side (``workers`` 1 or a single job: here, in turn). A failed render stops the list
    (the folders finished or being rendered are kept) and is raised here with its folder's name."""
    if workers < 1:
        raise ValueError(f"workers: expected >= 1, got {workers}")
    if not jobs:
        return
    if workers == 1 or len(jobs) == 1:
        from simlab.sequence import render_sequence

        for cfg, folder in tqdm(jobs, desc=desc, unit="sequence", file=sys.stderr):
            render_sequence(cfg, folder, progress=False)
        return
    from simlab.dataset.jobs import render_threads
    from simlab.dataset.records import cores

    n = min(workers, len(jobs))
    pool = cf.ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                                  initializer=_start_worker, initargs=(os.getpid(),))
    try:
        futures = {pool.submit(_render, cfg, str(folder), render_threads(cfg.render.spp, None, max(1, cores() // n))[0]): folder
                   for cfg, folder in jobs}
        for f in tqdm(cf.as_completed(futures), total=len(futures), desc=f"{desc} ({n} processes)", unit="sequence",
                      file=sys.stderr):
            try:
                f.result()
            except (Exception, KeyboardInterrupt) as e:
                if isinstance(e, (KeyboardInterrupt, Interrupted)):
                    raise
                raise RuntimeError(f"{futures[f]}: rendering failed: {type(e).__name__}: {e}") from e
    except BaseException as e:
        pool.shutdown(wait=True, cancel_futures=True)
        if isinstance(e, KeyboardInterrupt):
            raise Interrupted(f"{desc}: interrupted; every folder keeps its finished frames: run the same command "
                              "again to render the rest") from None
        raise
    pool.shutdown(wait=True)
