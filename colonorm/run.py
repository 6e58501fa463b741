"""The run layer: what every training run of colonorm (train-nd, train-nr) shares, and predict's device.

* the device (:data:`Device`, :func:`pick_device`);
* the run folder (:func:`open_run_folder`: locked, owned, resumed or refused), its ``log.jsonl``
  (:func:`read_log`) and the resume guards (:func:`data_record`, :func:`data_changes`, :func:`config_changes`);
* what a run writes: ``config.json`` (:func:`write_run_config`: the resolved config with its data record and
  provenance, the same schema for every tool), versioned checkpoints (:func:`checkpoint_bytes`,
  :func:`load_run_checkpoint`, :func:`resume_guard`) and ``loss_curves.png`` (:func:`plot_curves`);
* reproducibility: the epoch order (:func:`epoch_order`), per-item augmentation seeds (:class:`SeededItems`)
  and the RNG state a checkpoint holds (:func:`rng_state`, :func:`set_rng_state`);
* validation: the targets scored (:func:`validation_batches`), the mean metrics (:class:`ValidationScore`)
  and the model's eval mode while scoring (:func:`evaluating`);
* :func:`to_device` of a collated batch.
"""

from __future__ import annotations

import contextlib
import io
import json
import random
import sys
from pathlib import Path
from typing import Iterator, get_args

import numpy as np
import torch
from torch.utils.data import Dataset

from colonorm.layout.codecs import parse_json
from colonorm.layout.seeds import LEGACY_SEED_SCHEME, SEED_SCHEME, scheme_of, seed_int
from colonorm.files import CheckpointError, FolderError, OwnedFolder, file_sha256, git_revision, load_torch_file, torch_bytes, versions
from colonorm.configs import Device  # noqa: F401  (defined there, torch-free)
from colonorm.models.io import CHECKPOINT, CHECKPOINT_VERSION  # noqa: F401  (defined there)

UNITS = "mm, radians; OpenCV camera frame; z-depth"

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


def item_seed(seed: int, epoch: int, index: int, seed_scheme: int = SEED_SCHEME) -> int:
    """Seed of one tuple's augmentation in one epoch: the ``train.sample_draw`` component at ``(epoch, index)``
    (:mod:`colonorm.layout.seeds`); seed scheme 1: ``SeedSequence([seed, epoch, index])``."""
    if seed_scheme == LEGACY_SEED_SCHEME:
        return int(np.random.SeedSequence([seed, epoch, index]).generate_state(1)[0])
    return seed_int(seed, "train.sample_draw", epoch, index)


def epoch_order(n: int, seed: int, epoch: int, seed_scheme: int = SEED_SCHEME) -> torch.Tensor:
    """The permutation of the ``n`` tuples in ``epoch``: torch's ``randperm`` seeded by the ``train.epoch_order``
    component at ``epoch``; seed scheme 1: by ``seed * 1_000_003 + epoch``."""
    if seed_scheme == LEGACY_SEED_SCHEME:
        return torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch))
    return torch.randperm(n, generator=torch.Generator().manual_seed(seed_int(seed, "train.epoch_order", epoch, bits=64)))


def resumed_seed_scheme(saved_config: dict) -> int:
    """The seed scheme a resumed run goes on with: the one its checkpoint's config recorded (scheme 1 for a
    run from before the field), whatever the scheme of a new run is now, so a run continues as it began."""
    return scheme_of(saved_config)


class SeededItems(Dataset):
    """A dataset whose items draw their random augmentation from a seed of ``(seed, epoch, index)``
    (:func:`item_seed`; the caller's RNG is left untouched), so augmentation does not depend on workers or resumption."""

    def __init__(self, dataset: Dataset, seed: int, epoch: int, seed_scheme: int = SEED_SCHEME):
        self.dataset, self.seed, self.epoch, self.seed_scheme = dataset, seed, epoch, seed_scheme

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, i):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(item_seed(self.seed, self.epoch, int(i), self.seed_scheme))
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
    return [parse_json(line, f"{path}: line {k + 1}") for k, line in enumerate(path.read_text().splitlines()) if line.strip()]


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
    checkpointed, or that was killed while writing its first checkpoint (its temporary is the proof),
    is cleared of them (with ``resume`` too: there is nothing to continue). A folder holding any file
    ``tool`` did not write is refused."""
    folder = OwnedFolder(out, tool, keep_temporaries=True).open()  # the proof of a killed first checkpoint stays until used
    try:
        folder.refuse_foreign("training writes only into an empty folder or its own run folder")
        if folder.manifest_tool not in (None, tool):
            raise FolderError(f"out: {out} was written by {folder.manifest_tool}, not {tool}; choose another --out")
        if (out / CHECKPOINT).exists() and not resume:
            raise FolderError(f"out: {out / CHECKPOINT} exists; pass --resume to continue that run or choose another --out")
        if (out / CHECKPOINT).exists():  # a resume rewrites config.json: one the user edited is theirs
            folder.protect(["config.json"], "move it away first: --resume writes it anew")
        if not (out / CHECKPOINT).exists() and folder.entries:
            killed = CHECKPOINT in folder.interrupted_writes and "model.pt" not in folder.entries
            if killed:  # the first checkpoint was being written when the run was killed: nothing to continue
                print(f"{tool}: {out}: the earlier run was stopped while writing its first {CHECKPOINT}; starting again",
                      file=sys.stderr)
            elif any(n in folder.entries for n in (CHECKPOINT, "model.pt")):
                raise FolderError(f"out: {out} holds a run's outputs whose {CHECKPOINT} is gone; it is not cleared "
                                  "automatically: choose another --out (or delete the folder)")
            # the outputs of a run that stopped before its first checkpoint; a log or event file that run appended to
            # has no recorded hash when it was killed before closing the folder: it is that run's output all the same
            folder.remove_owned(unsealed=True)
        folder.remove_temporaries()
    except BaseException:
        folder.close()
        raise
    return folder


# ----------------------------------------------------------------------------------------------
# What a run writes: config.json, checkpoints, curves
# ----------------------------------------------------------------------------------------------


def write_run_config(folder: OwnedFolder, tool: str, config: dict, **record) -> None:
    """``config.json`` of a run: ``{"tool", "config", **record, "units", "provenance"}``, where ``config``
    is the resolved config, ``record`` what the tool adds (data record, device, world size, tuples,
    precision, the step it resumed from) and ``provenance`` the versions and git revision."""
    info = {"tool": tool, "config": config, **record, "units": UNITS,
            "provenance": {"versions": versions(), "git_revision": git_revision()}}
    folder.write_text("config.json", json.dumps(info, indent=2) + "\n")


def checkpoint_bytes(**entries) -> bytes:
    """The bytes of a checkpoint (or model file): ``entries`` plus what every one holds, the format
    version :data:`CHECKPOINT_VERSION`, the RNG state (:func:`rng_state`) and the torch thread count."""
    return torch_bytes({"version": CHECKPOINT_VERSION, "rng": rng_state(), "threads": torch.get_num_threads(), **entries})


def load_run_checkpoint(path: Path, tool: str, need: tuple[str, ...], map_location, unversioned: bool = False) -> dict:
    """A checkpoint of ``tool`` as a dict (weights only), holding the entries ``need``; a missing entry
    or another format version is a :class:`CheckpointError` naming the file. ``unversioned`` accepts
    a file written before checkpoints carried a version, as version 1."""
    ck = load_torch_file(path, "checkpoint", map_location=map_location)
    if not isinstance(ck, dict) or any(k not in ck for k in need):
        raise CheckpointError(f"checkpoint: {path} is not a {tool} checkpoint (expected the entries {', '.join(need)})")
    version = ck.get("version", 1 if unversioned else None)
    if version != CHECKPOINT_VERSION:
        raise CheckpointError(f"checkpoint: {path} has checkpoint version {version}, expected {CHECKPOINT_VERSION}")
    return ck


def resume_guard(ck: dict, path: Path, saved_config: dict, config: dict, allowed, data: dict, main: bool = True) -> None:
    """Refuse (``ValueError``) to continue checkpoint ``ck`` of ``path`` with another ``config`` (fields
    outside ``allowed``) or on other ``data`` (:func:`data_record`); warn (on stderr, in the ``main``
    process) where the check or a bit-for-bit continuation is not possible."""
    details = config_changes(saved_config, config, allowed)
    if details:
        raise ValueError(f"resume: the checkpoint was trained with another config ({details}); use another --out or the same "
                         f"settings (checkpoint: {path})")
    if "data" in ck:
        saved = parse_json(ck["data"], f"{path}: data") if isinstance(ck["data"], str) else ck["data"]
        changed = data_changes(saved, data)
        if changed:
            raise ValueError(f"resume: {path} was trained on other data ({changed}); resume with the same data or choose another --out")
    elif main:
        print(f"resume: {path} predates data records: cannot check that the data are the same", file=sys.stderr)
    if main and ck.get("threads") not in (None, torch.get_num_threads()):
        print(f"resume: the checkpoint was written with {ck['threads']} torch threads, this process has "
              f"{torch.get_num_threads()}: the continuation is not bit-for-bit", file=sys.stderr)


def plot_curves(losses: dict[str, list[tuple[int, float]]], val: list[tuple[int, float]], xlabel: str, loss_title: str,
                batch_abs_rel: list[tuple[int, float]] = (), marks: tuple[int, ...] = (), path: Path | None = None,
                folder: OwnedFolder | None = None) -> bytes:
    """PNG of a run's curves: each loss term's ``(step, value)`` points above 0 (log scale) with vertical
    lines at ``marks``, and the Abs Rel of the training batches and of ``val`` (median-scaled). Written to
    ``folder`` as ``loss_curves.png`` (or to ``path``) when given; returned as bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(15, 4))
    for k, pts in losses.items():
        pts = [(x, y) for x, y in pts if y > 0]
        if pts:
            axes[0].plot(*zip(*pts), ".-", ms=3, label=k)
    for x in marks:
        axes[0].axvline(x, color="0.8", lw=0.8)
    axes[0].set_yscale("log")
    axes[0].set_xlabel(xlabel)
    axes[0].set_title(loss_title)
    axes[0].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)  # beside the curves
    if batch_abs_rel:
        axes[1].plot(*zip(*batch_abs_rel), ".", ms=3, label="train Abs Rel (batch)")
    if val:
        axes[1].plot(*zip(*val), "o-", label="validation Abs Rel")
    if batch_abs_rel or val:
        axes[1].set_xlabel(xlabel)
        axes[1].set_title("depth, median-scaled")
        axes[1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)  # beside the points
    else:
        axes[1].set_axis_off()
        axes[1].text(0.5, 0.5, "no validation data with ground truth", ha="center", va="center")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    if folder is not None:
        folder.write_bytes("loss_curves.png", buf.getvalue())
    elif path is not None:
        from colonorm.files import atomic_write_bytes

        atomic_write_bytes(path, buf.getvalue())
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------


VAL_METRICS = ("abs_rel", "sq_rel", "rmse_mm", "log_rmse", "delta1")


@contextlib.contextmanager
def evaluating(model: torch.nn.Module) -> Iterator[None]:
    """The model in eval mode inside the block, back in the mode it had afterwards."""
    was_training = model.training
    model.eval()
    try:
        yield
    finally:
        model.train(was_training)


def validation_batches(dataset, max_tuples: int, batch_size: int) -> Iterator[list[dict]]:
    """Lists of at most ``batch_size`` items with ground truth, from at most ``max_tuples`` targets
    spread evenly over ``dataset`` (the same targets at every validation)."""
    n = len(dataset)
    idx = sorted({int(round(i)) for i in np.linspace(0, n - 1, min(n, max_tuples))})
    for start in range(0, len(idx), batch_size):
        items = [dataset[i] for i in idx[start:start + batch_size]]
        items = [it for it in items if bool(it.get("has_gt", True))]
        if items:
            yield items


def describe_validation(val: dict | None) -> str:
    """One phrase of a validation summary (:meth:`ValidationScore.summary`) for a command's last line:
    ``"last validation (12 images): abs_rel 0.123, sq_rel ..."``; "no validation" without one."""
    if not val or not val.get("n_images"):
        return "no validation"
    shown = [f"{k} {val[k]:.4g}" for k in (*VAL_METRICS, "normal_deg") if k in val]
    return f"last validation ({val['n_images']} images): " + ", ".join(shown)


class ValidationScore:
    """The mean :data:`VAL_METRICS` (:func:`colonorm.metrics.depth_metrics`: per-image median scaling) of
    the depth images added, and the mean normal angle (degrees) of the normal images added."""

    def __init__(self):
        self.errs: list[dict] = []
        self.angles: list[float] = []

    def add_depth(self, pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> bool:
        """Score one (H, W) depth image in mm; False (and nothing added) without usable ground truth."""
        from colonorm.metrics import MetricError, depth_metrics

        try:
            self.errs.append(depth_metrics(pred, gt, mask=mask).to_dict())
        except MetricError:
            return False
        return True

    def add_angle(self, degrees: float) -> None:
        self.angles.append(float(degrees))

    def summary(self) -> dict:
        """``{"n_images", *VAL_METRICS, "normal_deg"}`` (``{"n_images": 0}`` when nothing was scored;
        no ``normal_deg`` without normals)."""
        if not self.errs:
            return {"n_images": 0}
        out = {"n_images": len(self.errs), **{k: float(np.mean([e[k] for e in self.errs])) for k in VAL_METRICS}}
        if self.angles:
            out["normal_deg"] = float(np.mean(self.angles))
        return out
