"""Rendering one sequence, in a pool worker, a Ray task or this process (:func:`run_job`)."""

from __future__ import annotations

import os
import platform
import time

from colonorm.files import FolderError, Interrupted
from simlab.config import ConfigError
from simlab.dataset.jobs import SequenceJob


def set_threads(threads: int | None) -> int | None:
    """Set drjit's (and Mitsuba's: they share it), OpenCV's and OIDN's (:func:`simlab.render.set_oidn_threads`)
    thread counts to ``threads``; returns drjit's previous count (None: ``threads`` is None, nothing changed)."""
    if not threads:
        return None
    from simlab.backend import mitsuba

    mitsuba()
    import cv2
    import drjit as dr

    from simlab.render import set_oidn_threads

    old = dr.thread_count()
    dr.set_thread_count(int(threads))
    cv2.setNumThreads(int(threads))
    set_oidn_threads(int(threads))
    return old


def renderer_here(variant: str) -> tuple:
    """``(("variant", variant), ("mitsuba", VERSION), ("drjit", VERSION))``: what :attr:`SequenceJob.renderer`
    asks of the worker (the versions installed here, read without importing Mitsuba)."""
    import importlib.metadata as md

    def version(pkg):
        try:
            return md.version(pkg)
        except md.PackageNotFoundError:
            return None

    return (("variant", variant), ("mitsuba", version("mitsuba")), ("drjit", version("drjit")))


def use_renderer(renderer: tuple) -> str | None:
    """Make this process render with ``renderer``'s variant (when Mitsuba has none set yet); why it cannot
    (another variant set already, other Mitsuba or drjit versions), or None."""
    want = dict(renderer)
    if not want:
        return None
    from simlab.backend import mitsuba, select_libllvm

    select_libllvm()  # before drjit is imported (a no-op after)
    import mitsuba as mi_module

    if mi_module.variant() is None and want.get("variant") in mi_module.variants():
        try:
            mi_module.set_variant(want["variant"])
        except Exception as e:  # noqa: BLE001 - e.g. a CUDA variant on a node without a GPU
            first = (str(e).strip().splitlines() or [type(e).__name__])[0]
            return f"{platform.node()} cannot render with variant {want['variant']} ({first[:160]})"
    mi = mitsuba()
    import drjit as dr

    have = {"variant": mi.variant(), "mitsuba": mi.__version__, "drjit": dr.__version__}
    diff = [k for k in want if want[k] != have.get(k)]
    if not diff:
        return None
    return (f"{platform.node()} renders with {', '.join(f'{k} {have.get(k)}' for k in diff)}, the data set with "
            f"{', '.join(f'{k} {want[k]}' for k in diff)}: install the same Mitsuba and drjit everywhere (a process "
            "keeps the variant it set first)")


def run_job(job: SequenceJob) -> dict:
    """Render one sequence with :func:`render_sequence` (resuming per frame), with the job's threads and
    renderer; a result dict with ``status`` 'complete', 'unplannable' (its colon or trajectory cannot be
    planned: nothing was written), 'failed' (``retry``: whether another attempt could succeed) or 'interrupted'."""
    import simlab  # noqa: F401  (points drjit at a usable libLLVM before anything imports it)
    from simlab.config import ConfigError
    from simlab.sequence import OutputError, render_sequence
    from simlab.simulation import planning_error

    t0 = time.perf_counter()
    base = {"name": job.name, "worker": f"pid {os.getpid()} on {platform.node()}"}
    old = None
    try:
        problem = use_renderer(job.renderer)
        if problem is not None:
            return {**base, "status": "failed", "error": problem, "retry": False}
        old = set_threads(job.threads)
        stats = render_sequence(job.cfg, job.path, progress=False)
    except Interrupted as e:
        return {**base, "status": "interrupted", "error": str(e)}
    except (OutputError, FolderError, ConfigError) as e:
        return {**base, "status": "failed", "error": str(e), "retry": False}
    except ValueError as e:
        reason = planning_error(job.cfg)
        if reason is not None:
            return {**base, "status": "unplannable", "error": reason}
        return {**base, "status": "failed", "error": str(e), "retry": False}
    except Exception as e:  # noqa: BLE001 - a crash of the renderer: another attempt may succeed
        return {**base, "status": "failed", "error": f"{type(e).__name__}: {e}", "retry": True}
    finally:
        if old is not None:
            set_threads(old)
    return {**base, "status": "complete", "frames_rendered": stats.frames_rendered, "frames_resumed": stats.frames_resumed,
            "threads": job.threads,
            "timing_s": {**{k: round(v, 3) for k, v in stats.times.items()}, "job": round(time.perf_counter() - t0, 3)}}
