"""Checking a data set (:func:`verify_dataset`)."""

from __future__ import annotations

from pathlib import Path

from colonorm.files import OwnedFolder
from colonorm.layout.codecs import read_json
from simlab.dataset.jobs import sequence_problems
from simlab.dataset.reconcile import _sequence_folders
from simlab.dataset.records import folds_dict
from simlab.dataset.spec import TOOL


def verify_dataset(root: str | Path) -> list[str]:
    """Problems of a data set written by :func:`build_dataset` (empty list: none): dataset.json,
    folds.json and the contact sheets match the root manifest, dataset.json says complete, every
    sequence verifies (:func:`sequence_problems`), no sequence folder is left that dataset.json does not
    list, and train and test seeds are disjoint per view type."""
    root = Path(root)
    problems = []
    with OwnedFolder(root, TOOL) as folder:
        if folder.manifest_tool != TOOL:
            return [f"{root}: not a simlab dataset folder"]
        problems += [f"{name}: not written by {TOOL}" for name in folder.foreign()]
        listed = set()
        for name in ("dataset.json", "folds.json"):
            if not folder.verified(name):
                problems.append(f"{name} missing or changed")
        if problems:
            return problems
        doc = read_json(root / "dataset.json")
        folds = read_json(root / "folds.json")
        if not doc.get("complete"):
            problems.append("dataset.json: not complete")
        for r in doc["sequences"]:
            listed.add(r["name"])
            problems += [f"{r['name']}: {p}" for p in sequence_problems(root / r["name"])]
            if not folder.verified(f"contact_sheets/{r['name']}.png"):
                problems.append(f"contact_sheets/{r['name']}.png missing or changed")
        problems += [f"{name}: a sequence folder dataset.json does not list (rerun with --prune)"
                     for name in _sequence_folders(folder) if name not in listed]
        seeds = {}
        for r in doc["sequences"]:
            seeds.setdefault((r["view_type"], r["split"]), set()).add(r["seed"])
        for view in {v for v, _ in seeds}:
            both = seeds.get((view, "train"), set()) & seeds.get((view, "test"), set())
            if both:
                problems.append(f"{view}: seeds {sorted(both)} in both train and test")
        fold = folds["folds"][0]
        want = folds_dict([r["name"] for r in doc["sequences"] if r["split"] == "train"],
                          [r["name"] for r in doc["sequences"] if r["split"] == "test"])["folds"][0]
        if fold != want:
            problems.append("folds.json does not match dataset.json's splits")
    return problems
