"""Where jobs run: this process, a pool of spawned worker processes, or Ray tasks; and the stop
request (Ctrl-C, SIGTERM) that reaches them.
"""

from __future__ import annotations

import os
import platform
import signal
import sys
import threading
import time

from colonorm.files import Interruptible
from simlab.dataset.jobs import SequenceJob
from simlab.dataset.spec import DatasetError
from simlab.dataset.worker import run_job


class _SerialRunner:
    """Jobs in this process, one at a time."""

    mode = "serial"

    def __init__(self):
        self.job = None

    def has_capacity(self) -> bool:
        return self.job is None

    @property
    def busy(self) -> int:
        return int(self.job is not None)

    def submit(self, job: SequenceJob) -> None:
        self.job = job

    def poll(self, timeout: float) -> list[tuple[SequenceJob, dict]]:
        job, self.job = self.job, None
        return [(job, run_job(job))] if job is not None else []

    def stop(self, signum: int | None) -> None:
        pass

    def close(self) -> None:
        pass


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(parent_pid: int) -> None:
    """On Linux, have the kernel SIGKILL this process when its parent dies (``prctl(PR_SET_PDEATHSIG)``, through
    ctypes; elsewhere nothing), and exit now if ``parent_pid`` is no longer the parent (it died first)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:
        os._exit(1)


class _StopWatcher(threading.Thread):
    """In a pool worker: once the parent sets ``event``, ask the sequence being rendered to stop after its
    frame, by one SIGTERM to this process, sent only while render_sequence's handler
    (:class:`colonorm.files.Interruptible`) is installed and has no stop request yet: a second signal would
    interrupt the frame itself."""

    def __init__(self, event):
        super().__init__(name="simlab-dataset-stop", daemon=True)
        self.event = event
        self.rendering = threading.Event()  # set by the worker around each job

    def run(self) -> None:
        self.event.wait()
        while True:
            if self.rendering.is_set():
                owner = getattr(signal.getsignal(signal.SIGTERM), "__self__", None)
                if isinstance(owner, Interruptible):
                    if not owner.requested:
                        os.kill(os.getpid(), signal.SIGTERM)
                    return  # the worker starts no job once the event is set
            time.sleep(0.02)


_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _no_process_locks() -> None:
    """tqdm's bars take a thread lock in a worker, not the multiprocessing lock they create by default: a named
    semaphore that the resource tracker (shared with the parent) reports as leaked when the worker is killed."""
    from tqdm import tqdm

    tqdm.set_lock(threading.RLock())


def _pool_worker(conn, stop, parent_pid: int) -> None:
    """A worker process: render the jobs it is sent until None; once ``stop`` is set, the sequence being
    rendered stops after its frame (:class:`_StopWatcher`) and no other one starts."""
    # its own process group: a Ctrl-C or a SIGTERM to the command's process group reaches only the parent, which
    # sets ``stop``; outside a render the signals are ignored, and during one render_sequence's own handler takes
    # the one SIGTERM the watcher sends
    try:
        os.setpgid(0, 0)
    except OSError:
        pass
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)  # held since the start (_PoolRunner._start): now ignored
    _no_process_locks()
    watcher = _StopWatcher(stop)
    watcher.start()
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        watcher.rendering.set()
        try:
            if stop.is_set():
                result = {"name": job.name, "worker": f"pid {os.getpid()} on {platform.node()}", "status": "interrupted",
                          "error": "stopped before it started"}
            else:
                result = run_job(job)
        finally:
            watcher.rendering.clear()
        conn.send(result)


class _PoolRunner:
    """Jobs in ``workers`` spawned processes (reused; a dead one is replaced and its job reported as crashed)."""

    mode = "pool"
    join_s = 10.0
    """How long :meth:`close` waits for a worker to exit, then again after SIGTERM, before it SIGKILLs it."""

    def __init__(self, workers: int):
        import multiprocessing as mp

        self.ctx = mp.get_context("spawn")  # a fresh interpreter: no drjit/LLVM state copied from this process
        self.stop_event = self.ctx.Event()
        self.slots: list[dict | None] = [None] * workers

    def _start(self, k: int) -> dict:
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=_pool_worker, args=(child, self.stop_event, os.getpid()),
                                name=f"simlab-dataset-worker-{k}", daemon=True)
        # the worker starts with Ctrl-C and SIGTERM blocked (the mask survives exec): one sent to the command's process
        # group while the new interpreter is still importing, before the worker has left the group and ignores them,
        # stays pending and is dropped, instead of killing the worker with the default action
        old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
        try:
            proc.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
        child.close()
        return {"proc": proc, "conn": parent, "job": None}

    def has_capacity(self) -> bool:
        return any(s is None or s["job"] is None for s in self.slots)

    @property
    def busy(self) -> int:
        return sum(1 for s in self.slots if s is not None and s["job"] is not None)

    def submit(self, job: SequenceJob) -> None:
        k = next(i for i, s in enumerate(self.slots) if s is None or s["job"] is None)
        slot = self.slots[k]
        if slot is None or not slot["proc"].is_alive():
            if slot is not None:
                slot["conn"].close()
            slot = self.slots[k] = self._start(k)
        slot["conn"].send(job)
        slot["job"] = job

    @staticmethod
    def _end(proc, wait_s: float) -> None:
        """Wait ``wait_s`` for ``proc`` to exit, then SIGTERM it and wait again, then SIGKILL it."""
        proc.join(timeout=wait_s)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=wait_s)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=wait_s)

    def poll(self, timeout: float) -> list[tuple[SequenceJob, dict]]:
        from multiprocessing.connection import wait

        busy = [s for s in self.slots if s is not None and s["job"] is not None]
        if not busy:
            return []
        ready = set(wait([s["conn"] for s in busy] + [s["proc"].sentinel for s in busy], timeout))
        out = []
        for k, slot in enumerate(self.slots):
            if slot is None or slot["job"] is None or not ({slot["conn"], slot["proc"].sentinel} & ready):
                continue
            job, result = slot["job"], None
            try:
                if slot["conn"].poll():
                    result = slot["conn"].recv()
            except (EOFError, OSError):
                result = None
            if result is None:  # the worker died while rendering (or closed its end: it is ended here)
                self._end(slot["proc"], min(5.0, self.join_s))
                code = slot["proc"].exitcode
                why = f"killed by signal {-code}" if code is not None and code < 0 else f"exit status {code}"
                result = {"name": job.name, "status": "failed", "retry": True, "crashed": True,
                          "error": f"worker pid {slot['proc'].pid} died ({why})"}
                slot["conn"].close()
                self.slots[k] = None
            else:
                slot["job"] = None
            out.append((job, result))
        return out

    def stop(self, signum: int | None) -> None:
        self.stop_event.set()  # each worker stops after its frame, asked once (_StopWatcher)

    def close(self) -> None:
        for s in self.slots:
            if s is None:
                continue
            try:
                s["conn"].send(None)
            except (OSError, ValueError):
                pass
        for s in self.slots:
            if s is None:
                continue
            self._end(s["proc"], self.join_s)
            s["conn"].close()
        self.slots = [None] * len(self.slots)


class _RayRunner:
    """Jobs as Ray tasks (``num_cpus`` = the job's threads, ``num_gpus = gpus``); Ray's own retries are off: a
    task whose worker died comes back as crashed and is retried like a pool job."""

    mode = "ray"

    def __init__(self, address: str | None, gpus: float):
        try:
            import ray
        except ImportError:
            raise DatasetError("ray: --ray needs the ray package: pip install 'colonorm-lab[cluster]'") from None
        self.ray = ray
        self.own = not ray.is_initialized()
        if self.own:
            try:
                ray.init(address=None if address in (None, "default") else address, logging_level="WARNING",
                         log_to_driver=False)
            except Exception as e:  # noqa: BLE001 - Ray raises ConnectionError, RuntimeError, ValueError, ...
                first = (str(e).strip().splitlines() or [type(e).__name__])[0]
                raise DatasetError(f"ray: cannot start or reach Ray at {address!r} ({type(e).__name__}: {first[:200]})") from None
        self.task = ray.remote(num_gpus=gpus, max_retries=0)(run_job)
        self.refs: dict = {}
        self.closed = False

    def has_capacity(self) -> bool:
        return True  # Ray queues what the cluster cannot run yet

    @property
    def busy(self) -> int:
        return len(self.refs)

    def submit(self, job: SequenceJob) -> None:
        self.refs[self.task.options(num_cpus=job.threads or 1).remote(job)] = job

    def poll(self, timeout: float) -> list[tuple[SequenceJob, dict]]:
        if not self.refs:
            return []
        ready, _ = self.ray.wait(list(self.refs), num_returns=len(self.refs), timeout=timeout)
        out = []
        for ref in ready:
            job = self.refs.pop(ref)
            try:
                result = self.ray.get(ref)
            except self.ray.exceptions.RayError as e:  # the worker died, or the task was cancelled
                first = (str(e).strip().splitlines() or [type(e).__name__])[0]
                result = {"name": job.name, "status": "failed", "retry": True, "crashed": True,
                          "error": f"Ray task failed ({type(e).__name__}: {first[:200]})"}
            out.append((job, result))
        return out

    def stop(self, signum: int | None) -> None:
        for ref in self.refs:  # once each: Ray delivers it to a running task as a Ctrl-C (it stops after its frame)
            self.ray.cancel(ref)

    def close(self) -> None:
        if self.own and not self.closed:
            self.ray.shutdown()
        self.closed = True


class _Stop(Interruptible):
    """:class:`Interruptible` that remembers which signal asked to stop."""

    signum: int | None = None

    def _handler(self, signum, frame):
        self.signum = signum
        super()._handler(signum, frame)
