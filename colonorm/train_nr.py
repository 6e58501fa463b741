"""Supervised training of NR (the normal-depth refinement) in three phases (METHOD.md section 2).

1. the normal net, with the analytic integrator (:func:`colonorm.integrate.integrate_normals`,
   differentiable, so L_gt on depth also reaches the normal net): ``L_gt + l1 L_norm``;
2. the normal net frozen, the neural integrator: ``L_dfn``;
3. both: ``L_gt + l1 L_norm + l2 L_dfn``.

``L_gt`` and ``L_dfn`` are :func:`colonorm.losses.gt_loss` and :func:`colonorm.losses.dfn_loss`,
summed over every refinement step (scales x iterations). **(choice)** With ``depth_unit='relative'``
the ground-truth depth is divided by its masked median per image before ``L_gt``, so the depth term
is in units of the scene depth and does not swamp the normal term (L_gt is median-scaled anyway; in
mm its gradient is ~30x the normal term's on a 25 mm colon frame); ``'mm'`` keeps the paper's units.

``L_norm`` (Eq. 2 on the refined normals) needs a second frame and its pose: the first source of
each tuple (offset -k) is refined as well (same init mode), and at every step the target pixels are
warped into it **with the ground-truth target depth** (training is supervised; the correspondences
are then exact) to compare ``N_s<p_s>`` with ``R_{t->s} N_t``. It is skipped (0) when ``l1 = 0`` or
when a tuple of the batch has no pose (``has_pose`` false), which also halves the cost of a step.

Initial depth (``init``): ``'flat'`` (the flat init); ``'precomputed:DIR'`` reads
``DIR/<sequence>/<frame:04d>.npz`` with ``depth_mm`` ``(H, W)`` and optionally ``normals_cam``
``(H, W, 3)`` at the network's view resolution (e.g. NormDepth's output written beforehand); or pass
``init_fn(batch, source: bool) -> (depth (B, 1, H, W) | None, normals (B, 3, H, W) | None)`` to
:func:`fit_nr`; ``'normdepth:CKPT'`` (the ND init) runs a ``colonorm train-nd`` checkpoint on each
frame (:func:`normdepth_init`).

The light (``light``): NR's light field needs the scope light's mu (and profile, offset).
``'assumed'`` takes ``model.mu``, ``model.profile`` and ``model.light_offset`` as given (default mu 2,
cos, co-located: simlab's default light, not a measurement); ``'sequence'`` reads every training
sequence's ``meta.json`` light and refuses sequences that disagree or record none (real C3VD); a path
reads ``simlab calibrate``'s ``calibration.json`` (its mu, and its profile when recorded; the offset,
which the file does not record, from ``model.light_offset``). A light value also set differently in
``model`` is refused. The resolved :class:`colonorm.lightfield.LightModel` (with its ``source``) is
written into the model's config (``light_model`` in config.json, checkpoint.pt, model.pt) and
:func:`load_refiner` uses it; models saved before this record load with the light of their model
config (mu 2.0 unless it was set), the light they were trained with. An offset light with the flat
init needs ``model.flat_depth`` set to the scene's depth in mm (the offset is read against it).

Outputs in ``out``: ``config.json`` (resolved config), ``log.jsonl`` (one line per ``log_every``
steps), ``checkpoint.pt`` (atomic, every ``checkpoint_every`` steps and at each phase end, with the steps
done in each phase and the optimiser; resumed from when ``resume``, continuing the last phase that
made progress, so a finished run given more steps in its last phase trains on; earlier phases are not
extended), ``model.pt`` (final weights and config), ``loss_curves.png``
(every logged term against the step, and the validation metrics). The data order of each phase is a
seeded function of (seed, phase, epoch), and the RNG state is checkpointed, so a resumed run continues
bit-for-bit where it stopped. Validation (at every phase end, on ``val_data`` or the fold's test split
when it has ground truth): Abs Rel of the refined depth (median-scaled) and the mean normal angle.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Callable

import numpy as np
import torch
import tyro
from torch.utils.data import DataLoader, Dataset

from colonorm.data.dataset import FrameTupleDataset, TupleConfig
from colonorm.files import (
    CheckpointError,
    Interruptible,
    Interrupted,
    atomic_write_bytes,
    git_revision,
    ignore_interrupts,
    load_torch_file,
    torch_bytes,
    versions,
)
from colonorm.events import EventLog
from colonorm.lightfield import LightModel, LightModelError, calibration_fields, common_light
from colonorm.losses import dfn_loss, gt_loss, median_scale, refined_normal_consistency
from colonorm.models.refine import NormalDepthRefiner, RefineConfig, config_from_dict
from colonorm.precision import FLOAT32, Precision, choose_precision
from colonorm.run import (
    Device,
    config_changes,
    data_changes,
    data_record,
    epoch_order,
    open_run_folder,
    pick_device,
    read_log,
    rng_state,
    set_rng_state,
    to_device,
)

PHASES = (1, 2, 3)
TOOL = "colonorm train-nr"
CHECKPOINT_VERSION = 1
DEPTH_UNITS = ("relative", "mm")
LEGACY_LIGHT_SOURCE = "assumed (saved before train-nr recorded its light: the model config's mu, 2.0 unless set)"
InitFn = Callable[[dict, bool], tuple]


@dataclass(frozen=True)
class NRLossWeights:
    """Weights of the refinement losses. The paper does not publish lambda_1 and lambda_2."""

    normal: float = 0.1
    """lambda_1: L_norm on the refined normals of the target and its first source (0 skips the source pass)."""
    dfn: float = 0.5
    """lambda_2: L_dfn in phase 3 (phase 2 trains on L_dfn alone)."""
    depth_unit: str = "relative"
    """Depth term of L_gt: 'relative' (ground truth over its masked median) or 'mm'."""

    def __post_init__(self):
        if self.depth_unit not in DEPTH_UNITS:
            raise ValueError(f"depth_unit: expected one of {DEPTH_UNITS}, got {self.depth_unit!r}")
        for name in ("normal", "dfn"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a weight >= 0, got {v}")


@dataclass(frozen=True)
class TrainNRConfig:
    """One NR training run (three phases)."""

    data: tuple[Path, ...] = ()
    """Sequence folders (C3VD layout) to train on; or use folds + data_root."""
    folds: Path | None = None
    """Folds JSON (colonorm folds); with data_root, trains on the 'train' split of fold."""
    fold: int = 0
    """Fold index (with folds)."""
    data_root: Path | None = None
    """Folder holding the sequences named in folds."""
    out: Path = Path("runs/nr")
    """Output folder: config.json, log.jsonl, checkpoint.pt, model.pt."""
    model: RefineConfig = field(default_factory=RefineConfig)
    """NR networks and recursion."""
    tuples: TupleConfig = field(default_factory=TupleConfig)
    """Frame tuples and the view the networks see (resolution, crop, undistortion)."""
    weights: NRLossWeights = field(default_factory=NRLossWeights)
    """Loss weights."""
    steps: tuple[int, int, int] = (2000, 1000, 1000)
    """Optimiser steps of phases 1, 2 and 3 (0 skips a phase)."""
    batch_size: int = 4
    """Tuples per step."""
    lr: float = 1e-4
    """Adam learning rate (a new optimiser per phase)."""
    init: str = "flat"
    """Initial depth: 'flat', 'precomputed:DIR' or 'normdepth:CKPT' (see the module docstring)."""
    light: str = "assumed"
    """The light NR assumes: 'assumed' (model.mu / profile / light_offset as given), 'sequence' (the training
    sequences' meta.json light) or the path of simlab calibrate's calibration.json."""
    seed: int = 0
    """Seed of the weights and the data order."""
    num_workers: int = 0
    """DataLoader workers."""
    device: Device = "auto"
    """Torch device of the networks (the analytic integrator always solves on the CPU)."""
    log_every: int = 10
    """Steps between log lines."""
    checkpoint_every: int = 200
    """Steps between checkpoints (and one at each phase end)."""
    resume: bool = False
    """Continue from OUT/checkpoint.pt (starts afresh when there is none); without it a folder holding a
    checkpoint is refused (as train-nd)."""
    val_data: tuple[Path, ...] = ()
    """Validation sequences with ground truth (default: the fold's test split with folds, else none)."""
    val_tuples: int = 32
    """At most this many validation targets (spread evenly)."""
    progress: bool = True
    """Show a tqdm progress bar."""
    tensorboard: bool = True
    """Write TensorBoard event files under OUT/tensorboard (every loss term, validation metrics, pictures)."""
    image_every: int = 250
    """Global steps between TensorBoard pictures (target, depth, normals, error) of a fixed tuple, and at each
    phase end; 0: none."""
    amp: bool = True
    """bfloat16 autocast of the normal net's and the neural integrator's convolutions where the device has
    bfloat16 units (light field, rays, losses and the analytic solve stay float32: colonorm.precision)."""
    amp_cpu: bool = True
    """Mixed precision on the CPU too (only where it has AVX-512 BF16 / AMX units)."""
    channels_last: bool = True
    """Networks and images in channels_last (NHWC) memory format."""

    def __post_init__(self):
        if len(self.steps) != 3 or any(int(s) != s or s < 0 for s in self.steps):
            raise ValueError(f"steps: expected three step counts >= 0 (phases 1, 2, 3), got {self.steps}")
        for name in ("batch_size", "log_every", "checkpoint_every", "val_tuples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr: expected a positive learning rate, got {self.lr}")
        if not (self.init == "flat" or self.init.startswith("precomputed:") or self.init.startswith("normdepth:")):
            raise ValueError(f"init: expected 'flat', 'precomputed:DIR' or 'normdepth:CKPT', got {self.init!r}")
        if not isinstance(self.light, str) or not self.light.strip():
            raise ValueError(f"light: expected 'assumed', 'sequence' or the path of a calibration.json, got {self.light!r}")
        if isinstance(self.image_every, bool) or not isinstance(self.image_every, int) or self.image_every < 0:
            raise ValueError(f"image_every: expected an integer >= 0, got {self.image_every!r}")


# ----------------------------------------------------------------------------------------------
# The light
# ----------------------------------------------------------------------------------------------


def run_config(cfg: TrainNRConfig, light: LightModel) -> dict:
    """The resolved config that config.json, checkpoint.pt and model.pt record: every field of ``cfg``
    (JSON types) and the light the networks assumed (``light_model``, :meth:`LightModel.to_dict`)."""
    return {**_jsonable(cfg), "light_model": light.to_dict()}


def resolve_light(spec: str, dataset, model: RefineConfig) -> LightModel:
    """The :class:`LightModel` of ``spec`` (see the module docstring) for training on ``dataset``
    (its ``sources`` are read with 'sequence') with the networks ``model``. Fields the light does not
    give (a calibration's offset) come from ``model``; a field ``model`` sets to a non-default value
    other than the light's is refused."""
    if spec == "assumed":
        return LightModel.of(model, "assumed")
    if spec == "sequence":
        sources = getattr(dataset, "sources", None)
        if sources is None:
            raise LightModelError(f"light: 'sequence' reads the training sequences' meta.json, but the training data "
                                  f"(a {type(dataset).__name__}) holds no sequences; pass --light CALIBRATION.json or --light assumed")
        light, given = common_light(sources), {"mu", "profile", "offset_mm"}
    else:
        light, given = calibration_fields(spec)
    default, now = RefineConfig(), LightModel.of(model)
    flags = {"mu": "--model.mu", "profile": "--model.profile", "offset_mm": "--model.light-offset"}
    for name in sorted(given):
        mine, theirs, dflt = getattr(now, name), getattr(light, name), getattr(LightModel.of(default), name)
        if mine != dflt and not LightModel(**{**now.to_dict(), name: theirs}).same_field(now):
            raise LightModelError(f"light: {light.source} gives {name} {theirs!r} but {flags[name]} sets {mine!r}; "
                                  f"drop {flags[name]} or pass --light assumed")
    return LightModel(mu=light.mu if "mu" in given else now.mu, profile=light.profile if "profile" in given else now.profile,
                      offset_mm=light.offset_mm if "offset_mm" in given else now.offset_mm, intensity=light.intensity,
                      source=light.source)


def recorded_light(config: dict, path) -> LightModel:
    """The light a saved NR model assumed: its ``light_model`` record, or for a model saved before
    the record, the light of its model config (the behaviour it had; source :data:`LEGACY_LIGHT_SOURCE`)."""
    if "light_model" in config:
        return LightModel.from_dict(config["light_model"], f"model: {path}: light_model")
    return LightModel.of(config_from_dict(config["model"]), LEGACY_LIGHT_SOURCE)


# ----------------------------------------------------------------------------------------------
# Initialisation
# ----------------------------------------------------------------------------------------------


def normdepth_init(checkpoint: Path, device: str = "cpu") -> InitFn:
    """"ND init": a ``colonorm train-nd`` checkpoint predicts the initial depth (and normals, when it
    has a normal decoder) of each frame at the tuple's own resolution (frozen, no gradients)."""
    from colonorm.train import load_checkpoint

    model, _, _ = load_checkpoint(checkpoint, device)
    model.eval()

    @torch.no_grad()
    def predict(batch: dict, source: bool):
        rgb = batch["src_rgb"][:, 0] if source else batch["rgb"]
        dev = next(model.parameters()).device
        depths, normals = model.predict_depth(rgb.to(dev), batch["K"].to(dev))
        return depths[0].cpu(), (normals[0].cpu() if normals else None)

    return predict


def make_init(spec: str) -> InitFn:
    """The init callable of a config's ``init`` string (see the module docstring)."""
    if spec == "flat":
        return lambda batch, source: (None, None)
    if spec.startswith("precomputed:"):
        root = Path(spec.split(":", 1)[1])
        if not root.is_dir():
            raise ValueError(f"init: precomputed folder {str(root)!r} does not exist")

        def load(batch: dict, source: bool):
            frames = batch["src_frames"][:, 0] if source else batch["frame"]
            depths, normals = [], []
            for seq, fr in zip(batch["sequence"], frames.tolist()):
                path = root / seq / f"{fr:04d}.npz"
                if not path.is_file():
                    raise ValueError(f"init: {str(path)!r} is missing (precomputed depth for sequence {seq!r}, frame {fr})")
                with np.load(path) as z:
                    depths.append(torch.from_numpy(np.asarray(z["depth_mm"], np.float32))[None])
                    normals.append(torch.from_numpy(np.asarray(z["normals_cam"], np.float32)).permute(2, 0, 1) if "normals_cam" in z else None)
            n = torch.stack(normals) if all(x is not None for x in normals) else None
            return torch.stack(depths), n

        return load
    if spec.startswith("normdepth:"):
        return normdepth_init(Path(spec.split(":", 1)[1]))
    raise ValueError(f"init: expected 'flat', 'precomputed:DIR' or 'normdepth:CKPT', got {spec!r}")


# ----------------------------------------------------------------------------------------------
# Losses of one step
# ----------------------------------------------------------------------------------------------


def _bool(x: torch.Tensor) -> torch.Tensor:
    return x if x.dtype == torch.bool else x > 0.5


def set_phase(model: NormalDepthRefiner, phase: int) -> list[torch.nn.Parameter]:
    """Freeze what ``phase`` does not train; returns the parameters it trains."""
    if phase not in PHASES:
        raise ValueError(f"phase: expected one of {PHASES}, got {phase!r}")
    model.normal_net.requires_grad_(phase in (1, 3))
    model.integrator.requires_grad_(phase in (2, 3))
    return [p for p in model.parameters() if p.requires_grad]


def phase_losses(model: NormalDepthRefiner, batch: dict, phase: int, weights: NRLossWeights, init_fn: InitFn,
                 precision: Precision = FLOAT32) -> dict:
    """The loss of ``phase`` on one batch (tensors already on the model's device) and its parts."""
    kind = "analytic" if phase == 1 else "neural"
    rgb, K = batch["rgb"], batch["K"]
    mask = _bool(batch["fov_mask"]) if "fov_mask" in batch else None
    gt_mask = _bool(batch["depth_valid"]) & _bool(batch["normals_valid"])
    if mask is not None:
        gt_mask = gt_mask & mask
        if not mask.flatten(1).any(1).all():
            mask = None
    depth0, normals0 = init_fn(batch, False)
    dev = rgb.device
    depth0 = depth0.to(dev) if depth0 is not None else None
    normals0 = normals0.to(dev) if normals0 is not None else None
    out = model(rgb, K, mask, depth0, normals0, integrator=kind, precision=precision)
    zero = rgb.new_zeros(())
    parts = {"gt": zero, "norm": zero, "dfn": zero}

    depth_gt = batch["depth_mm"]
    if phase in (1, 3):
        if weights.depth_unit == "relative":
            med = torch.stack([depth_gt[b][gt_mask[b]].median() if gt_mask[b].any() else depth_gt.new_ones(())
                               for b in range(depth_gt.shape[0])]).reshape(-1, 1, 1, 1)
            depth_ref = depth_gt / med.clamp(min=1e-6)
        else:
            depth_ref = depth_gt
        parts["gt"] = gt_loss(out.normals, out.depths, batch["normals_cam"], depth_ref, gt_mask)
        has_pose = bool(batch["has_pose"].all()) if "has_pose" in batch else False
        if weights.normal > 0 and has_pose:
            d_s, n_s = init_fn(batch, True)
            src = model(batch["src_rgb"][:, 0], K, mask, d_s.to(dev) if d_s is not None else None,
                        n_s.to(dev) if n_s is not None else None, integrator=kind, precision=precision)
            parts["norm"] = refined_normal_consistency(out.normals, src.normals, out.K, depth_gt, gt_mask, batch["src_T_tgt"][:, 0])
    if phase in (2, 3):
        fov = mask if mask is not None else None
        parts["dfn"] = dfn_loss(out.depths, out.normals, out.K, fov)
    if phase == 1:
        total = parts["gt"] + weights.normal * parts["norm"]
    elif phase == 2:
        total = parts["dfn"]
    else:
        total = parts["gt"] + weights.normal * parts["norm"] + weights.dfn * parts["dfn"]
    with torch.no_grad():
        m = gt_mask & (depth_gt > 0)
        if m.any():
            alpha = median_scale(out.depth, depth_gt, m)
            abs_rel = float(((alpha * out.depth - depth_gt).abs() / depth_gt.clamp(min=1e-6))[m].mean())
            cos = (out.normal * batch["normals_cam"]).sum(1, keepdim=True).clamp(-1, 1)
            angle = float(torch.rad2deg(torch.acos(cos))[gt_mask].mean())
        else:
            abs_rel = angle = float("nan")
    return {"total": total, **parts, "abs_rel": abs_rel, "normal_deg": angle}


def train_step(model: NormalDepthRefiner, optimizer: torch.optim.Optimizer, batch: dict, phase: int,
               weights: NRLossWeights, init_fn: InitFn, precision: Precision = FLOAT32) -> dict[str, float]:
    """One optimiser step of ``phase`` (call :func:`set_phase` first); returns the losses as floats."""
    res = phase_losses(model, batch, phase, weights, init_fn, precision)
    optimizer.zero_grad(set_to_none=True)
    res["total"].backward()
    optimizer.step()
    return {k: float(v.detach()) if isinstance(v, torch.Tensor) else v for k, v in res.items()}


# ----------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------


def _jsonable(x):
    if dataclasses.is_dataclass(x):
        return {f.name: _jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


def _dataset(cfg: TrainNRConfig) -> Dataset:
    if cfg.folds is not None:
        if cfg.data_root is None:
            raise ValueError("data_root: expected the folder of the sequences named in folds, got None")
        return FrameTupleDataset.from_folds(cfg.folds, cfg.fold, "train", cfg.data_root, cfg.tuples)
    if not cfg.data:
        raise ValueError("data: expected at least one sequence folder (or folds + data_root), got none")
    return FrameTupleDataset(list(cfg.data), cfg.tuples)


# config fields a resumed run may change
# fields added after the first checkpoints were written, with the behaviour those checkpoints had
_LEGACY = {"amp": False, "amp_cpu": False, "channels_last": False, "light": "assumed"}


def _upgrade_run_config(saved: dict) -> dict:
    """A saved run config with the fields it predates filled in as that run behaved (the model's new
    fields, the light it assumed), for comparison with a resolved config."""
    out = {**_LEGACY, **saved}
    if isinstance(saved.get("model"), dict):
        try:
            model = config_from_dict(saved["model"])
        except (TypeError, ValueError):
            return out
        out["model"] = _jsonable(model)
        if "light_model" not in saved:
            out["light_model"] = LightModel.of(model, "assumed").to_dict()
    return out

_RESUMABLE_CHANGES = {"steps", "resume", "progress", "num_workers", "device", "log_every", "checkpoint_every", "val_data", "val_tuples", "out",
                      "tensorboard", "image_every"}


def _val_dataset(cfg: TrainNRConfig) -> Dataset | None:
    if cfg.val_data:
        return FrameTupleDataset(list(cfg.val_data), cfg.tuples)
    if cfg.folds is not None and cfg.data_root is not None:
        ds = FrameTupleDataset.from_folds(cfg.folds, cfg.fold, "test", cfg.data_root, cfg.tuples)
        return ds if len(ds) else None
    return None


@torch.no_grad()
def _refine_batch(model: NormalDepthRefiner, batch: dict, init_fn: InitFn, integrator: str, device, precision: Precision):
    """The refinement of a collated batch from its init (the field-of-view mask where every image has one)."""
    mask = _bool(batch["fov_mask"]) if "fov_mask" in batch else None
    if mask is not None and not mask.flatten(1).any(1).all():
        mask = None
    d0, n0 = init_fn(batch, False)
    return model(batch["rgb"], batch["K"], mask, d0.to(device) if d0 is not None else None,
                 n0.to(device) if n0 is not None else None, integrator=integrator, precision=precision)


def validate_nr(model: NormalDepthRefiner, dataset: Dataset, init_fn: InitFn, integrator: str, max_tuples: int,
                batch_size: int = 4, device: str | torch.device = "cpu", precision: Precision = FLOAT32) -> dict:
    """Mean depth metrics (:func:`colonorm.metrics.depth_metrics`, median-scaled) of the refined depth and
    the mean angle (degrees) of the refined normals against the ground truth, over at most ``max_tuples`` targets."""
    from torch.utils.data import default_collate

    from colonorm.metrics import MetricError, depth_metrics

    was_training = model.training
    model.eval()
    n = len(dataset)
    idx = sorted({int(round(i)) for i in np.linspace(0, n - 1, min(n, max_tuples))})
    errs, angles = [], []
    try:
        for start in range(0, len(idx), batch_size):
            items = [dataset[i] for i in idx[start:start + batch_size]]
            items = [it for it in items if bool(it.get("has_gt", True))]
            if not items:
                continue
            batch = to_device(default_collate(items), device)
            out = _refine_batch(model, batch, init_fn, integrator, device, precision)
            gt_mask = _bool(batch["depth_valid"]) & _bool(batch["normals_valid"])
            if "fov_mask" in batch:
                gt_mask = gt_mask & _bool(batch["fov_mask"])
            cos = (out.normal * batch["normals_cam"]).sum(1, keepdim=True).clamp(-1, 1)
            ang = torch.rad2deg(torch.acos(cos))
            for b in range(len(items)):
                try:
                    errs.append(depth_metrics(out.depth[b, 0].cpu().numpy(), batch["depth_mm"][b, 0].cpu().numpy(),
                                              mask=gt_mask[b, 0].cpu().numpy()).to_dict())
                except MetricError:  # a target without usable ground truth
                    continue
                angles.append(float(ang[b][gt_mask[b]].mean()))
    finally:
        model.train(was_training)
    if not errs:
        return {"n_images": 0}
    keys = ("abs_rel", "sq_rel", "rmse_mm", "log_rmse", "delta1")
    return {"n_images": len(errs), **{k: float(np.mean([e[k] for e in errs])) for k in keys}, "normal_deg": float(np.mean(angles))}


@torch.no_grad()
def refinement_panel(model: NormalDepthRefiner, item: dict, init_fn: InitFn, integrator: str, device, precision: Precision = FLOAT32):
    """:func:`colonorm.events.depth_panel` of the refined depth and normals of one dataset item."""
    from torch.utils.data import default_collate

    from colonorm.events import depth_panel

    was_training = model.training
    model.eval()
    try:
        out = _refine_batch(model, to_device(default_collate([item]), device), init_fn, integrator, device, precision)
    finally:
        model.train(was_training)
    has_gt = bool(item.get("has_gt", True))
    return depth_panel(item["rgb"].permute(1, 2, 0).numpy(), out.depth[0, 0].float().cpu().numpy(),
                       out.normal[0].permute(1, 2, 0).float().cpu().numpy(), item["depth_mm"][0].numpy() if has_gt else None,
                       (item["depth_valid"][0].numpy() & item["normals_valid"][0].numpy()) if has_gt else None)


def plot_nr_curves(records: list[dict], path: Path | None = None) -> bytes:
    """PNG of the logged NR losses (per phase) and the training / validation Abs Rel against the global step
    (written to ``path`` when given; returned as bytes)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [r for r in records if "total" in r]
    val = [r for r in records if "val" in r and "abs_rel" in r["val"]]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for k in ("total", "gt", "norm", "dfn"):
        pts = [(r["global_step"], r[k]) for r in train if r.get(k, 0.0) > 0]
        if pts:
            axes[0].plot(*zip(*pts), ".-", ms=3, label=k)
    for prev, r in zip([None] + train[:-1], train):
        if prev is None or prev["phase"] != r["phase"]:
            axes[0].axvline(r["global_step"] - r["step"], color="0.8", lw=0.8)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step (all phases)")
    axes[0].set_title("NR training losses (grey lines: phase starts)")
    axes[0].legend(fontsize=8)
    axes[1].plot([r["global_step"] for r in train], [r["abs_rel"] for r in train], ".", ms=3, label="train Abs Rel (batch)")
    if val:
        axes[1].plot([r["global_step"] for r in val], [r["val"]["abs_rel"] for r in val], "o-", label="validation Abs Rel")
    axes[1].set_xlabel("step (all phases)")
    axes[1].set_title("refined depth, median-scaled")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    if path is not None:
        atomic_write_bytes(path, buf.getvalue())
    return buf.getvalue()


def fit_nr(cfg: TrainNRConfig, dataset: Dataset | None = None, init_fn: InitFn | None = None,
           val_dataset: Dataset | None = None) -> dict:
    """Train NR as ``cfg`` says; ``dataset`` (items as :class:`FrameTupleDataset`'s) and ``init_fn``
    override ``cfg.data`` and ``cfg.init`` (``val_dataset`` the validation set). Returns a summary (steps
    done, last losses, the last validation, paths).

    The run folder is locked while training and holds only files train-nr wrote (its manifest); an
    existing checkpoint is continued only with ``resume`` and only on the same data (sequence names,
    frame counts, folds file hash). Ctrl-C checkpoints at the next step and raises :class:`Interrupted`."""

    dataset = dataset if dataset is not None else _dataset(cfg)
    val_dataset = val_dataset if val_dataset is not None else _val_dataset(cfg)
    if len(dataset) == 0:
        raise ValueError("dataset: expected at least one frame tuple, got none")
    light = resolve_light(cfg.light, dataset, cfg.model)
    if not light.same_field(LightModel.of(cfg.model)):
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, mu=light.mu, profile=light.profile,
                                                                 light_offset=light.light_offset))
    if not light.co_located and init_fn is None and cfg.init == "flat" and cfg.model.flat_depth == RefineConfig().flat_depth:
        raise LightModelError(f"light: {light.describe()} is offset from the camera centre, and the flat init's scene is "
                              f"flat_depth = {cfg.model.flat_depth:g} mm deep, against which the offset would be read; set "
                              "--model.flat-depth to the scene's typical depth in mm (or start from an ND init)")
    init_fn = init_fn if init_fn is not None else make_init(cfg.init)
    out = Path(cfg.out)
    resolved = run_config(cfg, light)
    data = data_record(dataset, val_dataset, cfg.folds)
    with open_run_folder(out, TOOL, cfg.resume) as folder, Interruptible() as stop:
        return _fit_in(cfg, folder, stop, dataset, val_dataset, init_fn, resolved, data)


def _fit_in(cfg: TrainNRConfig, folder, stop, dataset, val_dataset, init_fn, resolved: dict, data: dict) -> dict:
    from tqdm import tqdm


    out = folder.path

    torch.manual_seed(cfg.seed)
    device = pick_device(cfg.device)
    model = NormalDepthRefiner(cfg.model).to(device)
    precision = choose_precision(device, cfg.amp, cfg.amp_cpu, cfg.channels_last)
    precision.model(model)
    ckpt_path = out / "checkpoint.pt"
    done, global_step, opt_state, phase_idx = [0, 0, 0], 0, None, 0
    last_val: dict = {}
    if cfg.resume and ckpt_path.is_file():
        ckpt = load_torch_file(ckpt_path, "checkpoint", map_location=device)
        if not isinstance(ckpt, dict) or any(k not in ckpt for k in ("model", "optimizer", "done", "global_step", "config")):
            raise CheckpointError(f"checkpoint: {ckpt_path} is not a colonorm train-nr checkpoint")
        saved = _upgrade_run_config(ckpt["config"])
        if saved.get("model") != resolved["model"]:
            raise ValueError(f"resume: {ckpt_path} holds a different model config; use another out or resume=False")
        details = config_changes(saved, resolved, _RESUMABLE_CHANGES)
        if details:
            raise ValueError(f"resume: {ckpt_path} was trained with another config ({details}); use another out or resume=False")
        if "data" in ckpt:
            changed = data_changes(ckpt["data"], data)
            if changed:
                raise ValueError(f"resume: {ckpt_path} was trained on other data ({changed}); resume with the same data or "
                                 "choose another out")
        else:
            print(f"resume: {ckpt_path} predates data records: cannot check that the data are the same", file=sys.stderr)
        model.load_state_dict(ckpt["model"])
        done, global_step, opt_state = list(ckpt["done"]), ckpt["global_step"], ckpt["optimizer"]
        if "rng" in ckpt:
            set_rng_state(ckpt["rng"])
        # continue in the last phase that made progress (it may have been given more steps), then the later ones
        phase_idx = max([i for i in range(3) if done[i] > 0], default=0)

    if all(done[i] >= cfg.steps[i] for i in range(3)) and (out / "model.pt").is_file():
        print(f"nr: nothing to do, {ckpt_path} has done {done} of {list(cfg.steps)} steps", file=sys.stderr)
        return {"global_step": global_step, "last": {}, "val": {}, "out": str(out), "checkpoint": str(ckpt_path),
                "model": str(out / "model.pt")}
    print(f"nr: networks in {precision.name}{', channels_last' if precision.channels_last else ''} ({precision.reason})",
          file=sys.stderr)
    print(f"nr: light {LightModel.from_dict(resolved['light_model'], 'light').describe()}", file=sys.stderr)
    folder.write_text("config.json", json.dumps({**resolved, "data": data, "resumed_from_step": global_step,
                                                 "precision": precision.to_dict(),
                                                 "provenance": {"versions": versions(), "git_revision": git_revision()}}, indent=2))

    def save(optimizer) -> None:
        folder.write_bytes("checkpoint.pt", torch_bytes({
            "version": CHECKPOINT_VERSION, "model": model.state_dict(),
            "optimizer": optimizer.state_dict() if optimizer is not None else None, "done": list(done), "phase_index": phase_idx,
            "global_step": global_step, "rng": rng_state(), "config": resolved, "data": data}))

    n = len(dataset)
    drop_last = n >= cfg.batch_size
    steps_per_epoch = n // cfg.batch_size if drop_last else 1

    def batches_from(phase: int, step: int, n_steps: int) -> list[list[int]]:
        """Index batches of ``phase`` from its step ``step`` to the end of that step's epoch (or ``n_steps``)."""
        epoch, offset = divmod(step, steps_per_epoch)
        perm = epoch_order(n, cfg.seed * 7919 + phase, epoch).tolist()
        out_ = [perm[j * cfg.batch_size:(j + 1) * cfg.batch_size] for j in range(offset, steps_per_epoch)]
        return out_[:n_steps - step]

    bar = tqdm(total=sum(cfg.steps), initial=min(global_step, sum(cfg.steps)), disable=not cfg.progress, desc="nr", dynamic_ncols=True)
    last: dict = {}
    log_path = out / "log.jsonl"
    if global_step > 0:  # drop records written after the checkpoint (those steps are redone)
        kept = [r for r in read_log(log_path) if r["global_step"] <= global_step]
        folder.write_text("log.jsonl", "".join(json.dumps(r) + "\n" for r in kept))

    events = None
    panel_item = None

    def log_write(record: dict) -> None:
        folder.append_text("log.jsonl", json.dumps(record) + "\n")
        if events is not None:
            values = {k: v for k, v in record.items() if k not in ("phase", "step", "global_step", "time_s")}
            events.scalars(record["global_step"], {f"phase{record['phase']}": values})
            events.flush()

    def picture(phase: int) -> None:
        events.image(global_step, "prediction (target | depth | normals | error)",
                     refinement_panel(model, panel_item, init_fn, "analytic" if phase == 1 else "neural", device, precision))

    t0 = time.perf_counter()
    try:
        events = EventLog(folder, first_step=global_step + 1) if cfg.tensorboard else None
        if events is not None and cfg.image_every:
            panel_set = val_dataset if val_dataset is not None else dataset
            with torch.random.fork_rng(devices=[]):  # an item's augmentation must not move the training RNG
                panel_item = panel_set[len(panel_set) // 2]
        while phase_idx < 3:
            phase, n_steps = PHASES[phase_idx], cfg.steps[phase_idx]
            if done[phase_idx] >= n_steps:
                phase_idx, opt_state = phase_idx + 1, None
                continue
            params = set_phase(model, phase)
            optimizer = torch.optim.Adam(params, lr=cfg.lr)
            if opt_state is not None:
                optimizer.load_state_dict(opt_state)
                opt_state = None
            while done[phase_idx] < n_steps:
                loader = DataLoader(dataset, batch_sampler=batches_from(phase, done[phase_idx], n_steps), num_workers=cfg.num_workers,
                                    generator=torch.Generator().manual_seed(cfg.seed),
                                    worker_init_fn=ignore_interrupts)
                for batch in loader:
                    model.train()
                    last = train_step(model, optimizer, to_device(batch, device), phase, cfg.weights, init_fn, precision)
                    done[phase_idx] += 1
                    global_step += 1
                    bar.update(1)
                    bar.set_postfix(phase=phase, loss=f"{last['total']:.4f}", abs_rel=f"{last['abs_rel']:.3f}")
                    step = done[phase_idx]
                    if step % cfg.log_every == 0 or step == n_steps:
                        log_write({"phase": phase, "step": step, "global_step": global_step, "time_s": time.perf_counter() - t0,
                                   **last})
                    interrupted = stop.requested
                    if step == n_steps or global_step % cfg.checkpoint_every == 0 or interrupted:
                        save(optimizer)
                    if step == n_steps and val_dataset is not None:
                        with torch.random.fork_rng(devices=[]):  # validation leaves the training RNG as it was
                            last_val = validate_nr(model, val_dataset, init_fn, "analytic" if phase == 1 else "neural",
                                                   cfg.val_tuples, cfg.batch_size, device, precision)
                        log_write({"phase": phase, "step": step, "global_step": global_step, "val": last_val})
                    if panel_item is not None and (global_step % cfg.image_every == 0 or step == n_steps):
                        with torch.random.fork_rng(devices=[]):
                            picture(phase)
                    if interrupted:  # after the phase-end validation, so a resume redoes nothing
                        raise Interrupted(f"{out}: interrupted in phase {phase} at step {step} of {n_steps}; {ckpt_path} holds "
                                          "it, a rerun with resume continues")
            phase_idx += 1
    finally:
        bar.close()
        if events is not None:
            events.close()
    folder.write_bytes("loss_curves.png", plot_nr_curves(read_log(log_path)))
    set_phase(model, 3)
    folder.write_bytes("model.pt", torch_bytes({"version": CHECKPOINT_VERSION, "model": model.state_dict(), "config": resolved,
                                                "data": data}))
    return {"global_step": global_step, "last": last, "val": last_val, "out": str(out), "checkpoint": str(ckpt_path), "model": str(out / "model.pt")}


def train_nr(cfg: Annotated[TrainNRConfig, tyro.conf.arg(name="")]) -> None:
    """Train NR (normal-depth refinement) in three phases on sequences with ground truth, and write
    config.json, log.jsonl, checkpoint.pt and model.pt into the output folder.

    --light picks the light NR assumes: 'assumed' (--model.mu, default 2), 'sequence' (the training
    sequences' meta.json) or a calibration.json of simlab calibrate; the model records it."""
    summary = fit_nr(cfg)
    print(json.dumps(summary, indent=2))


def load_refiner_file(path: str | Path, device: str = "cpu") -> dict:
    """The dict saved in ``model.pt`` (or ``checkpoint.pt``) by :func:`fit_nr`, loaded with
    ``weights_only=True``; :class:`CheckpointError` naming the file when it is not one."""
    ckpt = load_torch_file(path, "model", map_location=device)
    if not isinstance(ckpt, dict) or "model" not in ckpt or not isinstance(ckpt.get("config"), dict) or "model" not in ckpt["config"]:
        raise CheckpointError(f"model: {path} is not a colonorm train-nr model (expected model.pt of colonorm train-nr)")
    return ckpt


def load_refiner(path: str | Path, device: str = "cpu") -> NormalDepthRefiner:
    """The :class:`NormalDepthRefiner` saved in ``model.pt`` (or ``checkpoint.pt``) by :func:`fit_nr`,
    with ``light`` the light it recorded (:func:`recorded_light`); config fields added since it was
    saved take the values it was trained with (:data:`colonorm.models.refine.LEGACY_FIELDS`)."""
    ckpt = load_refiner_file(path, device)
    try:
        mcfg = config_from_dict(ckpt["config"]["model"])
        model = NormalDepthRefiner(mcfg, light=recorded_light(ckpt["config"], path)).to(device)
        model.load_state_dict(ckpt["model"])
    except (TypeError, ValueError, KeyError, RuntimeError, AttributeError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise CheckpointError(f"model: {path} does not hold a usable train-nr model ({first[:160]})") from None
    return model


__all__ = ["LEGACY_LIGHT_SOURCE", "NRLossWeights", "TrainNRConfig", "fit_nr", "load_refiner", "make_init", "phase_losses",
           "plot_nr_curves", "recorded_light", "resolve_light", "set_phase", "train_nr", "train_step",
           "validate_nr"]
