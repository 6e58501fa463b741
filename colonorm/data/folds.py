"""Cross-validation folds over the sequences of a data root (the paper: 5 folds of 20 train / 3 test).

Rule (:func:`make_folds`): the sequence names are sorted, then shuffled by ``numpy``'s
``default_rng(seed).permutation``; fold ``i`` tests on the ``test`` sequences at positions
``[i * test, (i + 1) * test)`` and trains on all the others. Test sets are therefore disjoint
across folds; with ``n > k * test`` some sequences are never tested (the paper's 23 = 5 x 3 + 8).
When ``n < k * test`` the number of folds is **reduced** to ``n // test``; when not even one fold of
``test`` fits with a training sequence left (``n <= test``), each fold tests on **one** sequence
(``min(k, n)`` folds, leave-one-out). Every such change is said in ``notes`` (and printed by
``colonorm folds``). Only fewer than two sequences are an error.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colonorm.files import atomic_write_text

from colonorm.data.c3vd import DataError

FOLDS_FORMAT = "colonorm-folds"


@dataclass(frozen=True)
class Folds:
    """A k-fold split of named sequences."""

    seed: int
    """Seed of the shuffle."""
    test_per_fold: int
    """Test sequences per fold."""
    sequences: tuple[str, ...]
    """All sequences, sorted (names relative to the data root)."""
    train: tuple[tuple[str, ...], ...]
    """Per fold, the training sequences (sorted)."""
    test: tuple[tuple[str, ...], ...]
    """Per fold, the test sequences (sorted); disjoint across folds."""
    k_requested: int
    """The number of folds asked for (``k`` may be smaller, see ``notes``)."""
    notes: tuple[str, ...] = ()
    """What was done beyond the plain rule (fewer folds, sequences never tested)."""
    test_requested: int | None = None
    """The test sequences per fold asked for (``test_per_fold`` may be smaller, see ``notes``)."""

    @property
    def k(self) -> int:
        return len(self.test)

    @property
    def never_tested(self) -> tuple[str, ...]:
        tested = {s for t in self.test for s in t}
        return tuple(s for s in self.sequences if s not in tested)

    def split(self, fold: int, which: str) -> tuple[str, ...]:
        """The ``'train'`` or ``'test'`` sequences of fold ``fold``."""
        if not 0 <= fold < self.k:
            raise IndexError(f"fold: expected 0..{self.k - 1}, got {fold}")
        if which not in ("train", "test"):
            raise ValueError(f"which: expected 'train' or 'test', got {which!r}")
        return (self.train if which == "train" else self.test)[fold]

    def to_dict(self) -> dict:
        return {
            "format": FOLDS_FORMAT,
            "rule": "sorted names shuffled by numpy default_rng(seed).permutation; fold i tests on positions "
                    "[i*test, (i+1)*test) and trains on all other sequences",
            "seed": self.seed,
            "k": self.k,
            "k_requested": self.k_requested,
            "test_per_fold": self.test_per_fold,
            "test_requested": self.test_requested if self.test_requested is not None else self.test_per_fold,
            "sequences": list(self.sequences),
            "folds": [{"fold": i, "train": list(tr), "test": list(te)} for i, (tr, te) in enumerate(zip(self.train, self.test))],
            "never_tested": list(self.never_tested),
            "notes": list(self.notes),
        }

    @classmethod
    def from_dict(cls, d: dict, source: str = "folds") -> "Folds":
        try:
            if d.get("format") != FOLDS_FORMAT:
                raise ValueError(f"format: expected {FOLDS_FORMAT!r}, got {d.get('format')!r}")
            folds = d["folds"]
            return cls(int(d["seed"]), int(d["test_per_fold"]), tuple(d["sequences"]),
                       tuple(tuple(f["train"]) for f in folds), tuple(tuple(f["test"]) for f in folds),
                       int(d.get("k_requested", len(folds))), tuple(d.get("notes", ())),
                       int(d.get("test_requested", d["test_per_fold"])))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise DataError(f"{source}: not a colonorm folds file ({type(e).__name__}: {e})") from None

    def summary(self) -> str:
        n = len(self.sequences)
        lines = [f"{n} sequences, seed {self.seed}: {self.k} fold{'s' if self.k != 1 else ''} of {self.test_per_fold} test / "
                 f"{n - self.test_per_fold} train sequences"]
        lines += [f"  fold {i}: test {', '.join(te)}" for i, te in enumerate(self.test)]
        lines += [f"  note: {note}" for note in self.notes]
        return "\n".join(lines)


def make_folds(sequences, k: int = 5, test: int = 3, seed: int = 0) -> Folds:
    """Folds of ``test`` test sequences each, disjoint across folds, seeded; see the module docstring for the rule."""
    names = [str(s) for s in sequences]
    if len(set(names)) != len(names):
        dup = sorted({s for s in names if names.count(s) > 1})
        raise DataError(f"sequences: expected unique names, got duplicates {dup}")
    for name, v in (("k", k), ("test", test)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise DataError(f"{name}: expected an integer >= 1, got {v!r}")
    n = len(names)
    if n < 2:
        raise DataError(f"{n} sequence{'s' if n != 1 else ''}: cross-validation needs at least 2 "
                        "(one to test on, one to train on)")
    notes = []
    test_eff, k_eff = int(test), int(k)
    if n <= test:
        test_eff = 1
        k_eff = min(k, n)
        notes.append(f"asked for {test} test sequences per fold but there are only {n} sequences: "
                     f"made {k_eff} fold{'s' if k_eff > 1 else ''} of 1 test sequence each (disjoint test sets)")
    elif n < k * test:
        k_eff = n // test
        notes.append(f"asked for {k} folds of {test} test sequences but there are only {n} sequences: "
                     f"made {k_eff} fold{'s' if k_eff > 1 else ''} (disjoint test sets)")
    order = [str(s) for s in np.random.default_rng(seed).permutation(np.array(sorted(names), dtype=object))]
    tests = [tuple(sorted(order[i * test_eff:(i + 1) * test_eff])) for i in range(k_eff)]
    trains = [tuple(s for s in sorted(names) if s not in t) for t in tests]
    folds = Folds(int(seed), test_eff, tuple(sorted(names)), tuple(trains), tuple(tests), int(k), tuple(notes), int(test))
    left = folds.never_tested
    if left:
        notes.append(f"{len(left)} sequence{'s are' if len(left) > 1 else ' is'} never in a test set: {', '.join(left)}")
        folds = dataclasses.replace(folds, notes=tuple(notes))
    return folds


def is_sequence_folder(path: Path) -> bool:
    """A folder holding at least one ``NNNN_color.png``."""
    try:
        return any(p.name.endswith("_color.png") and p.name.split("_")[0].isdigit() for p in Path(path).iterdir())
    except OSError:
        return False


def find_sequences(root: str | Path) -> list[str]:
    """Sequence folders below ``root`` (any depth), as sorted POSIX paths relative to it."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: no such folder" if not root.exists() else f"{root}: not a folder")
    if is_sequence_folder(root):
        raise DataError(f"{root}: is itself a sequence folder (it holds NNNN_color.png frames); "
                        "expected a data root with one sub-folder per sequence")
    found, visited = [], set()
    for dirpath, dirnames, _ in os.walk(root, followlinks=True):  # data roots often link to the sequences
        real = os.path.realpath(dirpath)
        if real in visited:  # a link back up the tree
            dirnames.clear()
            continue
        visited.add(real)
        dirnames.sort()
        p = Path(dirpath)
        if p != root and is_sequence_folder(p):
            found.append(p.relative_to(root).as_posix())
            dirnames.clear()  # a sequence folder holds no sequences
    return sorted(found)


def write_folds(path: str | Path, folds: Folds, data_root: str | None = None) -> None:
    """The folds as JSON (atomic write); ``data_root`` is recorded for provenance."""
    from colonorm import __version__

    d = folds.to_dict()
    if data_root is not None:
        d["data_root"] = str(data_root)
    d["written_by"] = f"colonorm {__version__}"
    atomic_write_text(path, json.dumps(d, indent=2) + "\n")


def load_folds(path: str | Path) -> Folds:
    """Read a folds JSON written by :func:`write_folds`."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path}: missing") from None
    except (OSError, ValueError) as e:
        raise DataError(f"{path.name}: not readable JSON ({e})") from None
    if not isinstance(d, dict):
        raise DataError(f"{path.name}: expected a JSON object")
    return Folds.from_dict(d, path.name)
