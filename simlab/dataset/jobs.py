"""The sequences of a spec as jobs (:func:`plan_jobs`), seed replacements, drjit
threads, and whether a sequence folder already holds a sequence (:func:`sequence_problems`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from colonorm.files import MANIFEST, OwnedFolder
from colonorm.layout.codecs import read_json
from simlab.validation import is_int
from simlab.dataset.spec import MAX_REPLACEMENTS, DatasetSpec, sequence_config, sequence_name


@dataclass(frozen=True)
class SequenceJob:
    """One sequence to render (what a worker gets)."""

    name: str
    """Folder name under ROOT."""
    path: str
    """The sequence folder (absolute)."""
    preset_index: int
    """Index into the spec's presets."""
    preset: str
    """Preset name."""
    slot_seed: int
    """The seed the spec asked for."""
    seed: int
    """The seed rendered (``slot_seed`` unless it was replaced)."""
    split: str
    """'train' or 'test'."""
    variant: tuple = ()
    """Sweep values ``((key, value), ...)``."""
    replaces: tuple[int, ...] = ()
    """Seeds tried before this one that could not be planned."""
    cfg: object = None
    """The :class:`simlab.config.SceneConfig`."""
    threads: int | None = None
    """drjit (and OpenCV and OIDN) threads it renders with in this run (None: the process's setting)."""
    pinned_threads: int | None = None
    """The drjit thread count its bytes depend on: ``threads`` when its spp is not a power of two, else None
    (every count gives the same bytes); recorded in dataset.json as ``drjit_threads``."""
    renderer: tuple = ()
    """``(("variant", ...), ("mitsuba", ...), ("drjit", ...))`` of the process that planned it: a worker
    renders with that variant and those versions, or refuses the job (empty: whatever the worker has)."""

    @property
    def view_type(self) -> str:
        return self.cfg.trajectory.kind

    @property
    def n_frames(self) -> int:
        return self.cfg.trajectory.n_frames


def plan_jobs(spec: DatasetSpec, root: Path) -> list[SequenceJob]:
    """Every sequence of ``spec`` at the seeds it asks for, in spec order (preset, seed, sweep values)."""
    jobs = []
    for k, preset in enumerate(spec.presets):
        for split, seeds in (("train", spec.train_seeds), ("test", spec.test_seeds)):
            for seed in seeds:
                for variant in spec.variants():
                    jobs.append(_job(spec, root, k, seed, seed, split, variant, ()))
    return jobs


def _job(spec, root, k, slot_seed, seed, split, variant, replaces) -> SequenceJob:
    name = sequence_name(spec.presets[k].name, seed, variant)
    return SequenceJob(name, str(Path(root).absolute() / name), k, spec.presets[k].name, slot_seed, seed, split,
                       tuple(variant), tuple(replaces), sequence_config(spec, k, seed, variant))


def replacement(spec: DatasetSpec, job: SequenceJob, root: Path) -> SequenceJob | None:
    """The job of the seed that replaces ``job``'s (``seed + W``), or None after :data:`MAX_REPLACEMENTS`;
    it renders like ``job`` (threads, renderer)."""
    if len(job.replaces) >= MAX_REPLACEMENTS:
        return None
    nxt = _job(spec, root, job.preset_index, job.slot_seed, job.seed + spec.seed_stride, job.split, job.variant,
               job.replaces + (job.seed,))
    return dataclasses.replace(nxt, threads=job.threads, pinned_threads=job.pinned_threads, renderer=job.renderer)


def _power_of_two(n: int) -> bool:
    return n >= 1 and n & (n - 1) == 0


def render_threads(spp: int, threads: int | None, mode_threads: int | None) -> tuple[int | None, int | None]:
    """``(threads, pinned_threads)`` of a sequence rendered at ``spp``: the drjit threads it renders with and
    the count its bytes depend on (see the module docstring, *Same bytes*). ``threads``: the user's setting
    (None: not set); ``mode_threads``: the mode's default (serial: the cores, pool: cores // workers, Ray: 1).
    A power of two renders with ``threads`` or the mode's count, pinned to none; any other spp with
    ``threads`` or 1, pinned to that."""
    if _power_of_two(spp):
        return (threads or mode_threads), None
    return (threads or 1), (threads or 1)


def with_run(job: SequenceJob, threads: int | None, mode_threads: int | None, renderer: tuple = ()) -> SequenceJob:
    """``job`` with the threads (:func:`render_threads`) and renderer it is rendered with."""
    run_threads, pinned = render_threads(job.cfg.render.spp, threads, mode_threads)
    return dataclasses.replace(job, threads=run_threads, pinned_threads=pinned, renderer=tuple(renderer))


def config_json(cfg) -> dict:
    """A config as meta.json records it."""
    from simlab.config import to_dict

    return json.loads(json.dumps(to_dict(cfg)))


def sequence_problems(path: Path, config: dict | None = None) -> list[str]:
    """Why the sequence folder ``path`` is not complete and verified (empty list: it is): its manifest is
    simlab render's, nothing else is in it, meta.json says complete (with ``config``, if given), and every
    file the manifest lists, every frame's included, has the size and SHA-256 recorded."""
    from simlab.c3vd import FRAME_FILES, frame_name
    from simlab.sequence import TOOL as RENDER_TOOL
    from simlab.sequence import with_legacy_sections

    path = Path(path)
    if not (path / MANIFEST).is_file():
        return ["not rendered" if not path.exists() else f"no {MANIFEST}"]
    with OwnedFolder(path, RENDER_TOOL) as folder:  # the lock: a render running there is refused (FolderError)
        if folder.manifest_tool != RENDER_TOOL:
            return [f"{MANIFEST} is {folder.manifest_tool}'s"]
        foreign = folder.foreign()
        if foreign:
            return [f"holds files simlab render did not write: {', '.join(foreign[:3])}"]
        if not folder.verified("meta.json"):
            return ["meta.json missing or changed"]
        try:
            meta = read_json(path / "meta.json")
        except (OSError, ValueError):
            return ["meta.json unreadable"]
        if not isinstance(meta, dict) or meta.get("complete") is not True:
            return ["incomplete (meta.json)"]
        if config is not None and with_legacy_sections(meta.get("config")) != config:
            return ["another config than the spec's"]
        n = meta.get("n_frames")
        problems = [f"{name} missing or changed" for name, e in sorted(folder.entries.items())
                    if "folder" not in e and not folder.verified(name)]
        if not is_int(n):
            return problems + ["meta.json: no n_frames"]
        problems += [f"{frame_name(i, k)} missing" for i in range(n) for k in FRAME_FILES if not folder.owns(frame_name(i, k))]
        return problems
