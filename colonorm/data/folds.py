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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colonorm.files import atomic_write_text

from colonorm.layout import FOLDS_FORMAT, DataError, parse_frame_name  # noqa: F401  (FOLDS_FORMAT re-exported)
from colonorm.layout.codecs import loads_json


class FoldRangeError(DataError, IndexError):
    """A fold number outside ``0..k-1``; the message names the folds file and the valid range.

    A :class:`DataError` (so the CLIs print it as one ``error:`` line and exit 2) and, for callers that
    index folds, an ``IndexError``.
    """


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
    source: str | None = field(default=None, compare=False, repr=False)
    """The file the folds were read from (named in errors); None for folds made in memory."""

    @property
    def k(self) -> int:
        return len(self.test)

    @property
    def never_tested(self) -> tuple[str, ...]:
        tested = {s for t in self.test for s in t}
        return tuple(s for s in self.sequences if s not in tested)

    def split(self, fold: int, which: str) -> tuple[str, ...]:
        """The ``'train'`` or ``'test'`` sequences of fold ``fold``.

        A fold outside ``0..k-1`` raises :class:`FoldRangeError` naming the folds file and the range.
        """
        where = self.source or "folds"
        if isinstance(fold, bool) or not isinstance(fold, (int, np.integer)):
            raise DataError(f"{where}: fold: expected an integer in 0..{self.k - 1}, got {fold!r}")
        if not 0 <= fold < self.k:
            held = f" (the file holds {self.k} fold{'s' if self.k != 1 else ''})" if self.source else ""
            raise FoldRangeError(f"{where}: fold: expected 0..{self.k - 1}, got {fold}{held}")
        if which not in ("train", "test"):
            raise DataError(f"which: expected 'train' or 'test', got {which!r}")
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
        """The folds of a :meth:`to_dict` dict; :class:`DataError` naming ``source`` and the field otherwise."""

        def names(value, where):
            if not isinstance(value, list) or not all(isinstance(s, str) for s in value):
                raise ValueError(f"{where}: expected a list of sequence names, got {_short(value)}")
            return tuple(value)

        def integer(value, where):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{where}: expected an integer, got {_short(value)}")
            return value

        try:
            if not isinstance(d, dict):
                raise ValueError(f"expected a JSON object, got {type(d).__name__}")
            if d.get("format") != FOLDS_FORMAT:
                raise ValueError(f"format: expected {FOLDS_FORMAT!r}, got {_short(d.get('format'))}")
            folds = d["folds"]
            if not isinstance(folds, list) or not folds or not all(isinstance(f, dict) for f in folds):
                raise ValueError(f"folds: expected a non-empty list of {{'train': [...], 'test': [...]}}, got {_short(folds)}")
            sequences = names(d["sequences"], "sequences")
            train = tuple(names(f["train"], f"folds[{i}].train") for i, f in enumerate(folds))
            test = tuple(names(f["test"], f"folds[{i}].test") for i, f in enumerate(folds))
            notes = d.get("notes", [])
            if not isinstance(notes, list) or not all(isinstance(n, str) for n in notes):
                raise ValueError(f"notes: expected a list of strings, got {_short(notes)}")
            return cls(integer(d["seed"], "seed"), integer(d["test_per_fold"], "test_per_fold"), sequences, train, test,
                       integer(d.get("k_requested", len(folds)), "k_requested"), tuple(notes),
                       integer(d.get("test_requested", d["test_per_fold"]), "test_requested"), source=source)
        except KeyError as e:
            raise DataError(f"{source}: not a colonorm folds file (no {e} entry)") from None
        except (TypeError, ValueError, AttributeError) as e:
            raise DataError(f"{source}: not a colonorm folds file ({e})") from None

    def summary(self) -> str:
        n = len(self.sequences)
        lines = [f"{n} sequences, seed {self.seed}: {self.k} fold{'s' if self.k != 1 else ''} of {self.test_per_fold} test / "
                 f"{n - self.test_per_fold} train sequences"]
        lines += [f"  fold {i}: test {', '.join(te)}" for i, te in enumerate(self.test)]
        lines += [f"  note: {note}" for note in self.notes]
        return "\n".join(lines)


def _short(value, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters (for one-line messages)."""
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 3] + "..."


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
        names = [parse_frame_name(p.name) for p in Path(path).iterdir()]
    except OSError:
        return False
    return any(n is not None and n[1:] == ("color", "png") for n in names)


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
    """Read a folds JSON written by :func:`write_folds`; :class:`DataError` naming the file otherwise.

    The folds remember the file (``source``), so an out-of-range fold names it too.
    """
    path = Path(path)
    try:
        d = loads_json(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise DataError(f"{path}: missing") from None
    except OSError as e:
        raise DataError(f"{path}: cannot read ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise DataError(f"{path.name}: not a folds file (not UTF-8 text: {e.reason} at byte {e.start})") from None
    except ValueError as e:
        raise DataError(f"{path.name}: not readable JSON ({e})") from None
    if not isinstance(d, dict):
        raise DataError(f"{path.name}: expected a JSON object, got {type(d).__name__}")
    return Folds.from_dict(d, path.name)
