"""The run layer: what every training run of colonorm (train-nd, train-nr) shares, and predict's device.

* the device (:data:`Device`, :func:`pick_device`);
* the run folder (:func:`open_run_folder`: locked, owned, resumed or refused), its ``log.jsonl``
  (:func:`read_log`) and the resume guards (:func:`data_record`, :func:`data_changes`, :func:`config_changes`);
* reproducibility: the epoch order (:func:`epoch_order`), per-item augmentation seeds (:class:`SeededItems`)
  and the RNG state a checkpoint holds (:func:`rng_state`, :func:`set_rng_state`);
* :func:`to_device` of a collated batch.
"""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Literal, get_args

import numpy as np
import torch
from torch.utils.data import Dataset

from colonorm.files import FolderError, OwnedFolder, file_sha256

CHECKPOINT = "checkpoint.pt"

Device = Literal["auto", "cpu", "cuda"]
"""Where a run computes: 'auto' (CUDA when torch sees a device, else the CPU), 'cpu' or 'cuda'."""
DEVICES: tuple[str, ...] = get_args(Device)


def pick_device(pref: str, local_rank: int = 0) -> torch.device:
    """The torch device of :data:`Device` ``pref``: 'auto' and 'cuda' take this process's local rank's
    GPU; 'cuda' without one, or any other name, is a ``ValueError``."""
    if pref not in DEVICES:
        raise ValueError(f"device: expected one of {DEVICES}, got {pref!r}")
    if pref == "cuda" and not torch.cuda.is_available():
        raise ValueError("device: 'cuda' asked for, but torch sees no CUDA device")
    if pref in ("auto", "cuda") and torch.cuda.is_available():
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device("cpu")


def item_seed(seed: int, epoch: int, index: int) -> int:
    """Seed of one tuple's augmentation in one epoch."""
    return int(np.random.SeedSequence([seed, epoch, index]).generate_state(1)[0])


def epoch_order(n: int, seed: int, epoch: int) -> torch.Tensor:
    """The permutation of the ``n`` tuples in ``epoch``."""
    return torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch))


class SeededItems(Dataset):
    """A dataset whose items draw their random augmentation from a seed of ``(seed, epoch, index)``
    (the caller's RNG is left untouched), so augmentation does not depend on workers or resumption."""

    def __init__(self, dataset: Dataset, seed: int, epoch: int):
        self.dataset, self.seed, self.epoch = dataset, seed, epoch

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, i):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(item_seed(self.seed, self.epoch, int(i)))
            return self.dataset[int(i)]


def rng_state() -> dict:
    np_state = np.random.get_state()
    out = {"torch": torch.get_rng_state(), "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                                                     "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
           "python": random.getstate()}
    if torch.cuda.is_available():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def set_rng_state(state: dict) -> None:
    """Restore :func:`rng_state` (its tensors may have been loaded onto another device)."""
    torch.set_rng_state(state["torch"].cpu())
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].cpu().numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([c.cpu() for c in state["cuda"]])


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def read_log(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def data_record(train_set, val_set, folds: Path | None) -> dict:
    """What a run trains and validates on: each sequence's name and frame count, and the SHA-256 of
    the folds file (a resume whose record differs is refused: it would train on other data)."""

    def names(ds):
        if ds is None:
            return []
        if not hasattr(ds, "sources"):  # a dataset given in code: described by its type and length only
            return [[f"<{type(ds).__name__}>", len(ds)]]
        return [[s.name, len(s)] for s in ds.sources]

    return {"train": names(train_set), "val": names(val_set),
            "folds_sha256": file_sha256(Path(folds)) if folds is not None else None}


def data_changes(saved: dict, now: dict) -> str:
    """How two :func:`data_record` s differ, as a short phrase (empty when equal)."""
    out = []
    for split in ("train", "val"):
        a = {tuple(x) for x in saved.get(split, [])}
        b = {tuple(x) for x in now.get(split, [])}
        if a != b:
            gone = sorted(n for n, _ in a - b)
            new = sorted(n for n, _ in b - a)
            out.append(f"{split} sequences: {len(a)} -> {len(b)}" + (f", no longer {', '.join(gone[:3])}" if gone else "")
                       + (f", now also {', '.join(new[:3])}" if new else ""))
    if saved.get("folds_sha256") != now.get("folds_sha256"):
        out.append("the folds file's content changed")
    return "; ".join(out)


def config_changes(saved: dict, now: dict, allowed) -> str:
    """The fields (at most 4) of ``now`` outside ``allowed`` that differ from ``saved``, as
    ``'k: old -> new; ...'``; empty when a resume may go on."""
    diff = [k for k in now if k not in allowed and saved.get(k) != now[k]]
    return "; ".join(f"{k}: {saved.get(k)!r} -> {now[k]!r}" for k in diff[:4])


def open_run_folder(out: Path, tool: str, resume: bool) -> OwnedFolder:
    """The locked run folder of a training: empty, or written by ``tool`` before. Without ``resume``,
    a folder holding a checkpoint is refused; one holding only the outputs of a run that never
    checkpointed is cleared of them. A folder holding any file ``tool`` did not write is refused."""
    folder = OwnedFolder(out, tool).open()
    try:
        folder.refuse_foreign("training writes only into an empty folder or its own run folder")
        if folder.manifest_tool not in (None, tool):
            raise FolderError(f"out: {out} was written by {folder.manifest_tool}, not {tool}; choose another --out")
        if (out / CHECKPOINT).exists() and not resume:
            raise FolderError(f"out: {out / CHECKPOINT} exists; pass --resume to continue that run or choose another --out")
        if not (out / CHECKPOINT).exists() and folder.entries:
            if any(n in folder.entries for n in (CHECKPOINT, "model.pt")):
                raise FolderError(f"out: {out} holds a run's outputs whose {CHECKPOINT} is gone; it is not cleared "
                                  "automatically: choose another --out (or delete the folder)")
            folder.remove_owned()  # the outputs of a run that stopped before its first checkpoint
    except BaseException:
        folder.close()
        raise
    return folder
