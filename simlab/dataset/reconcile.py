"""What ROOT holds already: sequences the spec no longer names, or that another config or renderer
wrote; refused, or removed by their manifests (``prune``, ``overwrite``).
"""

from __future__ import annotations

from pathlib import Path

from colonorm.files import MANIFEST, FolderError, OwnedFolder
from colonorm.layout.codecs import read_json
from simlab.dataset.jobs import SequenceJob, config_json, replacement
from simlab.dataset.spec import MAX_REPLACEMENTS, DatasetError, DatasetSpec, _short, sequence_name


def _sequence_folders(folder: OwnedFolder) -> list[str]:
    """The sequence folders the root manifest lists that hold something simlab render wrote (its manifest)."""
    from simlab.sequence import TOOL as RENDER_TOOL

    return sorted(n for n, e in folder.entries.items()
                  if e.get("folder") == RENDER_TOOL and (folder.path / n / MANIFEST).is_file())


def _previous_sequences(folder: OwnedFolder) -> dict[str, dict]:
    """The sequence records of the dataset.json an earlier run wrote (empty: none, or changed since)."""
    if not folder.verified("dataset.json"):
        return {}
    try:
        doc = read_json(folder.path / "dataset.json")
        return {r["name"]: r for r in doc.get("sequences", []) if isinstance(r, dict) and "name" in r}
    except (OSError, ValueError, TypeError, AttributeError):
        return {}


def _first_difference(a, b, where: str = "") -> str:
    """The first dotted key where two config dicts differ, with both values."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            if a.get(k) != b.get(k):
                return _first_difference(a.get(k), b.get(k), f"{where}.{k}" if where else str(k))
    return f"{where or 'config'}: {_short(a, 30)} -> {_short(b, 30)}"


def _difference(job: SequenceJob, previous: dict | None) -> str | None:
    """Why the existing folder of ``job`` cannot be kept or resumed by this run (None: it can); a
    :class:`FolderError` when nothing may touch it (files simlab render did not write)."""
    from simlab.sequence import TOOL as RENDER_TOOL
    from simlab.sequence import with_legacy_sections

    path = Path(job.path)
    with OwnedFolder(path, RENDER_TOOL) as sub:  # the lock: a render running there is refused (FolderError)
        if sub.manifest_tool not in (None, RENDER_TOOL):
            raise FolderError(f"out: {path} was written by {sub.manifest_tool}, not {RENDER_TOOL}; move it out of the data set")
        sub.refuse_foreign("simlab renders, keeps or removes only a sequence folder holding nothing else: move them out")
        if not sub.entries:
            return None
        if not sub.verified("meta.json"):
            return "meta.json missing or changed since simlab wrote it"
        try:
            meta = read_json(path / "meta.json")
        except (OSError, ValueError):
            return "meta.json unreadable"
    if not isinstance(meta, dict):
        return "meta.json unreadable"
    want = config_json(job.cfg)
    saved = with_legacy_sections(meta.get("config"))
    if saved != want:
        return f"another config ({_first_difference(saved, want)})"
    have = meta.get("versions") if isinstance(meta.get("versions"), dict) else {}
    diff = [k for k, v in job.renderer if have.get(k) != v]
    if diff:
        return (f"rendered with {', '.join(f'{k} {have.get(k)}' for k in diff)}, this run renders with "
                f"{', '.join(f'{k} {dict(job.renderer)[k]}' for k in diff)}")
    if previous is not None and "drjit_threads" in previous and previous["drjit_threads"] != job.pinned_threads:
        n = previous["drjit_threads"]
        return (f"rendered with {n} drjit thread{'' if n == 1 else 's'} (spp {job.cfg.render.spp}: its bytes depend on "
                f"the count), this run uses {job.pinned_threads} (--threads {n} keeps it)")
    return None


def _removal_problem(folder: OwnedFolder, name: str) -> str | None:
    """Why the sequence folder ``name`` cannot be removed by its manifest (files simlab did not write, or changed)."""
    from simlab.sequence import TOOL as RENDER_TOOL

    path = folder.path / name
    with OwnedFolder(path, RENDER_TOOL) as sub:
        foreign = sub.foreign()
        if foreign:
            return f"{name}/ holds files simlab render did not write ({', '.join(foreign[:3])}); move them out first"
        changed = [n for n, e in sub.entries.items() if "folder" not in e and (path / n).exists() and not sub.verified(n)]
        if changed:
            return f"{name}/{sorted(changed)[0]} changed since simlab wrote it; move or delete it by hand first"
    sheet = f"contact_sheets/{name}.png"
    if (folder.path / sheet).exists() and not folder.verified(sheet):
        return f"{sheet} changed since simlab wrote it; move or delete it by hand first"
    return None


def _remove_sequence(folder: OwnedFolder, name: str) -> None:
    """Remove a sequence folder by its own manifest (:meth:`OwnedFolder.remove_owned`: only files simlab render
    wrote), then the folder itself once nothing but that manifest is left, and its contact sheet."""
    from simlab.sequence import TOOL as RENDER_TOOL

    path = folder.path / name
    with OwnedFolder(path, RENDER_TOOL) as sub:
        sub.remove_owned()
    if path.is_dir() and [p.name for p in path.iterdir()] in ([], [MANIFEST]):
        (path / MANIFEST).unlink(missing_ok=True)  # every file it listed is gone
        path.rmdir()
    sheet = f"contact_sheets/{name}.png"
    if folder.verified(sheet):
        (folder.path / sheet).unlink()  # the root manifest's record stays, for a file no longer there


def _remove_sequences(folder: OwnedFolder, names: list[str]) -> None:
    problems = [p for p in (_removal_problem(folder, n) for n in names) if p]
    if problems:
        raise FolderError(f"out: {folder.path}: {problems[0]}" + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else "")
                          + "; nothing was removed")
    for name in names:
        _remove_sequence(folder, name)


def _listing(names, n: int = 3) -> str:
    return ", ".join(names[:n]) + (f" and {len(names) - n} more" if len(names) > n else "")


def _reconcile(spec: DatasetSpec, folder: OwnedFolder, jobs: list[SequenceJob], prune: bool, overwrite: bool) -> None:
    """Before anything is written: refuse (one line) sequence folders the spec no longer names (unless
    ``prune``) and folders of its sequences that this run cannot keep or resume (unless ``overwrite``);
    with those options, remove them (only files simlab wrote)."""
    candidates: dict[str, tuple[SequenceJob, int]] = {}  # every name a slot can take: its seed + k W, k <= MAX_REPLACEMENTS
    for job in jobs:
        for k in range(MAX_REPLACEMENTS + 1):
            candidates.setdefault(sequence_name(job.preset, job.slot_seed + k * spec.seed_stride, job.variant), (job, k))
    present = _sequence_folders(folder)
    stale = [n for n in present if n not in candidates]
    previous = _previous_sequences(folder)
    changed = []
    for name in present:
        if name not in candidates:
            continue
        job, k = candidates[name]
        for _ in range(k):
            job = replacement(spec, job, folder.path)
        why = _difference(job, previous.get(name))
        if why:
            changed.append((name, why))
    problems = []
    if stale and not prune:
        problems.append(f"holds {len(stale)} sequence{'s' if len(stale) > 1 else ''} the spec does not name "
                        f"({_listing(stale)}); pass --prune to remove {'them' if len(stale) > 1 else 'it'} (only files "
                        "simlab wrote)")
    if changed and not overwrite:
        shown = "; ".join(f"{n}: {why}" for n, why in changed[:2]) + (f"; and {len(changed) - 2} more" if len(changed) > 2 else "")
        problems.append(f"holds {len(changed)} sequence{'s' if len(changed) > 1 else ''} this run would not keep or resume "
                        f"({shown}); pass --overwrite to render {'them' if len(changed) > 1 else 'it'} again (only files "
                        "simlab wrote are replaced)")
    if problems:
        raise DatasetError(f"out: {folder.path} " + ", and ".join(problems) + "; or choose another folder")
    _remove_sequences(folder, (stale if prune else []) + ([n for n, _ in changed] if overwrite else []))
