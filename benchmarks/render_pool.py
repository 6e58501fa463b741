"""Render many sequences side by side: a pool of spawned processes, each with its share of the cores.

A sequence of 160x128 frames keeps 2 cores only partly busy (scene setup, ground truth, denoising and the writes
run on one), so two processes rendering one sequence each finish a list sooner than one process rendering them in
turn, as ``simlab dataset``'s pool does. Each folder is rendered by :func:`simlab.sequence.render_sequence` as in
this process (locked, resumable, kept when complete), so a folder's bytes are those of a render in this process:
a power-of-two spp renders the same bytes with any thread count (:mod:`simlab.dataset.jobs`, *Same bytes*); a
list with another spp is rendered here, one folder at a time.

    from render_pool import render_many
    render_many([(cfg, folder), ...], workers=2)
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import sys
from pathlib import Path

from tqdm import tqdm


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _start_worker(parent_pid: int) -> None:
    import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)
    from simlab.dataset.runners import die_with_parent

    die_with_parent(parent_pid)


def _render(cfg, folder: str, threads: int) -> str:
    from simlab.dataset.worker import set_threads
    from simlab.sequence import render_sequence

    set_threads(threads)
    render_sequence(cfg, Path(folder), progress=False)
    return folder


def _power_of_two(n: int) -> bool:
    return n >= 1 and n & (n - 1) == 0


def render_many(jobs: list[tuple[object, Path]], workers: int = 2, desc: str = "rendering") -> None:
    """Render each ``(scene config, folder)`` of ``jobs`` (resuming; a complete folder of the same config is kept),
    ``workers`` processes side by side with ``cores // workers`` drjit threads each; ``workers`` 1, a single job or
    a spp that is not a power of two render here, in turn. A failed render stops the list (the others finished or
    being rendered are kept) and is raised here."""
    if workers < 1:
        raise ValueError(f"workers: expected >= 1, got {workers}")
    if not jobs:
        return
    if workers == 1 or len(jobs) == 1 or not all(_power_of_two(cfg.render.spp) for cfg, _ in jobs):
        from simlab.sequence import render_sequence

        for cfg, folder in tqdm(jobs, desc=desc, unit="sequence", file=sys.stderr):
            render_sequence(cfg, folder, progress=False)
        return
    threads = max(1, _cores() // workers)
    pool = cf.ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn"),
                                  initializer=_start_worker, initargs=(os.getpid(),))
    try:
        futures = [pool.submit(_render, cfg, str(folder), threads) for cfg, folder in jobs]
        for f in tqdm(cf.as_completed(futures), total=len(futures), desc=f"{desc} ({workers} processes)", unit="sequence",
                      file=sys.stderr):
            f.result()
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
