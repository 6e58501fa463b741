"""One run of :func:`simlab.dataset.build.build_dataset` in its open folder: the jobs rendered on a runner,
replacement seeds, retries, and the records of folds.json and dataset.json.
"""

from __future__ import annotations

import hashlib
import json
import platform
import time
from collections import deque
from pathlib import Path

from colonorm.files import Interrupted, OwnedFolder
from colonorm.layout.codecs import read_json
from simlab.dataset.jobs import SequenceJob, config_json, replacement, sequence_problems
from simlab.dataset.progress import _Progress
from simlab.dataset.reconcile import _listing, _remove_sequences, _sequence_folders
from simlab.dataset.records import DatasetResult, _RunSettings, _ray_version, _versions, contact_sheet, folds_dict
from simlab.dataset.runners import _Stop
from simlab.dataset.spec import FORMAT, FORMAT_VERSION, MAX_REPLACEMENTS, TOOL, DatasetError, DatasetSpec


def _rendered_by(path: Path) -> dict | None:
    """simlab, Mitsuba and drjit versions and the variant from a sequence's meta.json (None: unreadable)."""
    try:
        v = read_json(Path(path) / "meta.json").get("versions", {})
    except (OSError, ValueError, AttributeError):
        return None
    return {k: v.get(k) for k in ("simlab", "mitsuba", "drjit", "variant")} if isinstance(v, dict) else None


def _sweep_json(variant) -> dict:
    """A sweep value as dataset.json writes it (tuples as lists)."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in variant}


def _build(spec: DatasetSpec, folder: OwnedFolder, jobs: list[SequenceJob], settings: _RunSettings, runner, retries: int,
           progress: bool, prune: bool) -> DatasetResult:
    """Render ``jobs`` into the open data set ``folder`` on ``runner`` (a serial, pool or Ray runner),
    then write the contact sheets and the final folds.json and dataset.json; see :func:`build_dataset`."""
    run = _DatasetRun(spec, folder, jobs, settings)
    run.start()
    stopped = run.render(runner, retries, progress)
    wall = time.perf_counter() - settings.t_start
    leftover = run.finish(wall, prune)
    run.raise_unless_complete(stopped, leftover)
    return run.result(wall)


class _DatasetRun:
    """One run of :func:`build_dataset` in its open data set folder: per slot of the spec (preset, seed,
    sweep value, in spec order) the sequence that fills it after replacements, the records dataset.json
    lists, and the jobs still to render."""

    def __init__(self, spec: DatasetSpec, folder: OwnedFolder, jobs: list[SequenceJob], settings: _RunSettings):
        from simlab.sequence import TOOL as RENDER_TOOL

        for job in jobs:
            folder.own_subfolder(job.name, RENDER_TOOL)
        self.spec, self.folder, self.root, self.jobs, self.settings = spec, folder, folder.path, jobs, settings
        self.records: dict[str, dict] = {}  # sequence name -> its record in dataset.json
        self.order = [(j.preset_index, j.slot_seed, j.variant) for j in jobs]  # the slots of the spec, in spec order
        self.current: dict[tuple, SequenceJob] = dict(zip(self.order, jobs))  # slot -> the sequence that fills it
        self.replaced: list[dict] = []  # dataset.json's "unplannable"
        self.unplannable: dict[tuple[int, int], str] = {}  # (preset index, seed) -> why it cannot be planned
        self.spec_sha = hashlib.sha256(json.dumps(spec.to_dict(), sort_keys=True).encode()).hexdigest()
        self.extra_run: dict = {}
        self.todo: deque[SequenceJob] = deque()
        self.kept_names: set[str] = set()
        self.attempts: dict[str, int] = {}
        self.errors: dict[str, str] = {}  # the error of a failed attempt that was retried
        self.failed: list[str] = []
        self.interrupted: str | None = None
        self.stopping = False
        self.bar: _Progress | None = None
        self.revision: str | None = None

    # -- the records ---------------------------------------------------------------------------

    def record(self, job: SequenceJob, status: str, run: dict | None = None, error: str | None = None) -> None:
        """Set ``job``'s record in dataset.json: ``status`` ('complete', 'pending', 'failed', 'interrupted'),
        what this run did with it (``run``) and its last error."""
        rec = {"name": job.name, "preset": job.preset, "view_type": job.view_type, "seed": job.seed, "split": job.split,
               "sweep": _sweep_json(job.variant), "replaces": list(job.replaces), "n_frames": job.n_frames,
               "status": status, "drjit_threads": job.pinned_threads,
               "rendered_by": _rendered_by(Path(job.path)) if status == "complete" else None}
        if error:
            rec["error"] = error
        rec["run"] = run or {}
        self.records[job.name] = rec

    def _keep_if_complete(self, job: SequenceJob) -> bool:
        """Record ``job`` complete and kept when its folder already holds it, verified (True), else pending."""
        if not sequence_problems(Path(job.path), config_json(job.cfg)):
            self.kept_names.add(job.name)
            self.record(job, "complete", {"attempts": 0, "kept": "complete and verified before this run"})
            return True
        self.record(job, "pending")
        return False

    def sequences(self) -> list[dict]:
        """The records of the sequences filling the spec's slots, in spec order."""
        return [self.records[self.current[k].name] for k in self.order]

    def write_meta(self, final: bool, wall: float | None = None) -> None:
        """folds.json (when its text changed), then dataset.json."""
        seqs = self.sequences()
        doc = self._document(seqs, final, wall)
        # folds.json first, from the same records: the two never name different sequences or splits
        folds = folds_dict([r["name"] for r in seqs if r["split"] == "train"], [r["name"] for r in seqs if r["split"] == "test"])
        folds["written_by"] = f"{TOOL} {_versions(self.settings.variant)['simlab']}"
        text = json.dumps(folds, indent=2) + "\n"
        if not (self.folder.verified("folds.json") and (self.root / "folds.json").read_text() == text):
            self.folder.write_text("folds.json", text)
        self.folder.write_text("dataset.json", json.dumps(doc, indent=2) + "\n")

    def _document(self, seqs: list[dict], final: bool, wall: float | None) -> dict:
        """dataset.json's content for the records ``seqs``."""
        spec = self.spec
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": spec.name,
            "complete": all(r["status"] == "complete" for r in seqs),
            "spec_file": {"name": Path(spec.source).name if spec.source else None, "sha256": spec.sha256},
            "spec_sha256": self.spec_sha,
            "spec": spec.to_dict(),
            "counts": {"sequences": len(seqs), "train": sum(r["split"] == "train" for r in seqs),
                       "test": sum(r["split"] == "test" for r in seqs),
                       "frames": sum(r["n_frames"] for r in seqs),
                       "by_status": {s: sum(r["status"] == s for r in seqs) for s in sorted({r["status"] for r in seqs})}},
            "files": {"folds": "folds.json", "contact_sheets": "contact_sheets/<name>.png", "sequence": "<name>/ (C3VD layout)"},
            "sequences": seqs,
            "unplannable": self.replaced,
            "versions": _versions(self.settings.variant),
            "run": self._run_entry(seqs, final, wall),
        }

    def _run_entry(self, seqs: list[dict], final: bool, wall: float | None) -> dict:
        """dataset.json's ``run``: how this run rendered, and how much (``wall``: its wall time so far, s)."""
        s = self.settings
        n_rendered = sum(1 for r in seqs if r["run"].get("attempts"))
        frames = sum(r["run"].get("frames_rendered", 0) for r in seqs)
        return {"mode": s.mode, "workers": s.workers, "threads_per_worker": s.threads, "gpus_per_task": s.gpus,
                "ray_address": s.ray, "ray_version": _ray_version() if s.mode == "ray" else None,
                "git_revision": self.revision, "host": platform.node(), "root": str(self.root),
                "spec_path": self.spec.source, "started": s.started, "final": final,
                "wall_s": round(wall, 3) if wall is not None else None,
                "sequences_rendered": n_rendered, "frames_rendered": frames,
                "sequences_per_hour": round(3600 * n_rendered / wall, 2) if wall and n_rendered else None,
                **self.extra_run}

    # -- rendering -----------------------------------------------------------------------------

    def start(self) -> None:
        """Record every sequence kept (complete and verified already) or pending, then write folds.json and
        dataset.json."""
        from simlab.sequence import git_revision

        for job in self.jobs:
            if not self._keep_if_complete(job):
                self.todo.append(job)
        self.revision = git_revision()
        self.write_meta(False)

    def render(self, runner, retries: int, progress: bool) -> bool:
        """Run the pending jobs on ``runner`` until none is left, or until a stop (Ctrl-C, SIGTERM, a job
        interrupted) lets the running ones end; True when the run stopped. Closes ``runner``."""
        n_total_frames = sum(j.n_frames for j in self.jobs)
        done_frames = sum(j.n_frames for j in self.jobs if j.name in self.kept_names)
        self.bar = _Progress(n_total_frames, done_frames, len(self.jobs), len(self.kept_names), progress)
        try:
            with _Stop() as stop:
                while self.todo or runner.busy:
                    if stop.requested and not self.stopping:
                        self.stopping = True
                        runner.stop(stop.signum)
                    self._submit(runner)
                    for job, res in runner.poll(0.25):
                        self._take(job, res, retries, stop)
                    if self.settings.mode == "serial" and stop.requested:
                        self.stopping = True
                    if self.stopping and not runner.busy:
                        break
                return stop.requested or self.stopping
        finally:
            self.bar.close()
            runner.close()

    def _submit(self, runner) -> None:
        """Hand pending jobs to ``runner`` while it has room and the run is not stopping."""
        while self.todo and not self.stopping and runner.has_capacity():
            job = self.todo.popleft()
            key = (job.preset_index, job.seed)
            if key in self.unplannable:  # another sweep value of this colon found it cannot be planned
                self._replace(job, self.unplannable[key])
                continue
            self.attempts[job.name] = self.attempts.get(job.name, 0) + 1
            self.bar.watch(job)
            runner.submit(job)

    def _take(self, job: SequenceJob, res: dict, retries: int, stop: _Stop) -> None:
        """Record what a job's attempt returned (:func:`run_job`): complete; unplannable (its slot goes to a
        replacement seed); interrupted (the run stops); crashed (retried first while attempts <= 1 +
        ``retries`` and no stop is asked); else failed, or interrupted when stopping."""
        status = res.get("status")
        run = {"attempts": self.attempts.get(job.name, 0), "worker": res.get("worker"), "threads": job.threads}
        if job.name in self.errors:
            run["last_error"] = self.errors[job.name]
        if status == "complete":
            run.update(frames_rendered=res["frames_rendered"], frames_resumed=res["frames_resumed"], timing_s=res["timing_s"])
            self.record(job, "complete", run)
            self.bar.finish(job, True)
            self.write_meta(False)
        elif status == "unplannable":
            self.bar.finish(job, False)
            self.unplannable[(job.preset_index, job.seed)] = res["error"]
            self._replace(job, res["error"], front=True)
        elif status == "interrupted":
            self.bar.finish(job, False)
            self.record(job, "interrupted", run, res.get("error"))
            self.interrupted = res.get("error")
            self.stopping = True
        elif res.get("retry") and self.attempts.get(job.name, 0) <= retries and not self.stopping and not stop.requested:
            self.bar.finish(job, False)
            self.errors[job.name] = run["last_error"] = res.get("error")
            self.record(job, "pending", run)
            self.todo.appendleft(job)  # the retry resumes per frame
        else:
            self.bar.finish(job, False)
            if self.stopping or stop.requested:
                self.record(job, "interrupted", run, res.get("error"))
            else:
                self.record(job, "failed", run, res.get("error"))
                self.failed.append(job.name)

    def _replace(self, job: SequenceJob, reason: str, front: bool = False) -> None:
        """``job``'s seed cannot be planned: put the job of its replacement seed in its slot (first in the
        queue when ``front``)."""
        from simlab.sequence import TOOL as RENDER_TOOL

        slot = (job.preset_index, job.slot_seed, job.variant)
        self.records.pop(job.name, None)
        nxt = replacement(self.spec, job, self.root)
        self.replaced.append({"preset": job.preset, "seed": job.seed, "split": job.split, "sweep": _sweep_json(job.variant),
                              "replaced_by": nxt.seed if nxt else None, "reason": reason})
        self.replaced.sort(key=lambda e: (e["preset"], e["seed"], json.dumps(e["sweep"])))
        if nxt is None:
            self.current[slot] = job
            self.record(job, "failed", {"attempts": 0}, f"seed {job.slot_seed} and its {MAX_REPLACEMENTS} replacements "
                                                        f"cannot be planned (last: {reason})")
            self.failed.append(job.name)
            self.bar.finish(job, False)
            return
        self.current[slot] = nxt
        self.folder.own_subfolder(nxt.name, RENDER_TOOL)
        self.bar.add(nxt.n_frames - job.n_frames)
        if self._keep_if_complete(nxt):
            self.bar.finish(nxt, True)
        else:
            (self.todo.appendleft if front else self.todo.append)(nxt)

    # -- the end -------------------------------------------------------------------------------

    def finish(self, wall: float, prune: bool) -> list[str]:
        """Remove (``prune``) the sequence folders of the spec's slots that another choice of seed left (only
        after a change in planning), write the contact sheets and the final dataset.json (``wall``: s);
        returns the leftover folders not removed."""
        names = {r["name"] for r in self.sequences()}
        leftover = [n for n in _sequence_folders(self.folder) if n not in names]
        if leftover and prune:
            _remove_sequences(self.folder, leftover)
            leftover = []
        self._write_contact_sheets()
        self.write_meta(True, wall)
        return leftover

    def _write_contact_sheets(self) -> None:
        """The contact sheet of every complete sequence, in spec order (a kept one's verified sheet stays)."""
        t_sheets = time.perf_counter()
        for r in self.sequences():
            if r["status"] != "complete":
                continue
            name = f"contact_sheets/{r['name']}.png"
            if r["name"] in self.kept_names and self.folder.verified(name):
                continue
            data = contact_sheet(self.root / r["name"])
            if not (self.folder.verified(name) and (self.root / name).read_bytes() == data):
                self.folder.write_bytes(name, data)
        self.extra_run["contact_sheets_s"] = round(time.perf_counter() - t_sheets, 3)

    def raise_unless_complete(self, stopped: bool, leftover: list[str]) -> None:
        """:class:`Interrupted` when the run stopped; :class:`DatasetError` when a sequence is not complete,
        or ``leftover`` sequence folders stay."""
        root, seqs = self.root, self.sequences()
        complete = [r for r in seqs if r["status"] == "complete"]
        if stopped or self.interrupted:
            raise Interrupted(f"{root}: stopped with {len(complete)} of {len(seqs)} sequences complete (each frame written "
                              "completely); run the same command again to render the rest")
        if self.failed or len(complete) != len(seqs):
            bad = [r for r in seqs if r["status"] != "complete"]
            shown = "; ".join(f"{r['name']}: {r.get('error', r['status'])}" for r in bad[:3])
            more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
            raise DatasetError(f"{len(bad)} of {len(seqs)} sequences failed ({shown}{more}); {root / 'dataset.json'} lists "
                               "them; run the command again to retry")
        if leftover:
            raise DatasetError(f"out: {root} holds {len(leftover)} sequence folder{'s' if len(leftover) > 1 else ''} the spec "
                               f"no longer chose ({_listing(leftover)}); pass --prune to remove them (only files simlab wrote)")

    def result(self, wall: float) -> DatasetResult:
        seqs = self.sequences()
        return DatasetResult(str(self.root), tuple(r["name"] for r in seqs),
                             tuple(sorted(r["name"] for r in seqs if r["split"] == "train")),
                             tuple(sorted(r["name"] for r in seqs if r["split"] == "test")),
                             sum(1 for r in seqs if r["run"].get("attempts")),
                             sum(1 for r in seqs if r["name"] in self.kept_names),
                             sum(r["run"].get("frames_rendered", 0) for r in seqs), tuple(self.replaced), wall,
                             self.settings.mode)
