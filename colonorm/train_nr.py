"""Supervised training of NR (the normal-depth refinement) in three phases (docs/METHOD.md section 2).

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
written into the model's config (``config.light_model`` of config.json; ``light_model`` of checkpoint.pt and model.pt) and
:func:`load_refiner` uses it; models saved before this record load with the light of their model
config (mu 2.0 unless it was set), the light they were trained with. An offset light with the flat
init needs ``model.flat_depth`` set to the scene's depth in mm (the offset is read against it).

Outputs in ``out``: ``config.json`` (:func:`colonorm.run.write_run_config`: the resolved config under ``config``), ``log.jsonl`` (one line per ``log_every``
steps), ``checkpoint.pt`` (atomic, every ``checkpoint_every`` steps and at each phase end, with the steps
done in each phase and the optimiser; resumed from when ``resume``, continuing the last phase that
made progress, so a finished run given more steps in its last phase trains on; earlier phases are not
extended), ``model.pt`` (final weights and config), ``loss_curves.png``
(every logged term against the step, and the validation metrics). The data order of each phase is a
seeded function of (seed, phase, epoch), and the RNG state is checkpointed, so a resumed run continues
bit-for-bit where it stopped. Validation (at every phase end, on ``val_data`` or the fold's test split
when it has ground truth): Abs Rel of the refined depth (median-scaled) and the mean normal angle.

Integration spikes: every log line's ``integration_spikes`` counts the refinement steps (per image, of the
training forwards, target and source) since the previous log line whose depth left its input depth by more
than :data:`colonorm.models.refine.SPIKE_FACTOR` at some pixel (:attr:`colonorm.models.refine.Refinement.jumps`);
TensorBoard plots it as ``phase<k>/integration_spikes``. A run's count is the sum of the field over its
``log.jsonl`` (a resume restarts the interval it was in). :attr:`colonorm.models.refine.RefineConfig.grazing_eps`
is the guard against them.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from colonorm.data.dataset import FrameTupleDataset
from colonorm.files import (
    Interruptible,
    Interrupted,
    OwnedFolder,
    ignore_interrupts,
)
from colonorm.events import EventLog
from colonorm.lightfield import LightModel, LightModelError, calibration_fields, common_light
from colonorm.losses import dfn_loss, gt_loss, median_scale, refined_normal_consistency
from colonorm.models.refine import NormalDepthRefiner, RefineConfig
from colonorm.precision import FLOAT32, Precision, choose_precision
from colonorm.run import (
    CHECKPOINT,
    ValidationScore,
    checkpoint_bytes,
    describe_validation,
    data_record,
    epoch_order,
    evaluating,
    load_run_checkpoint,
    open_run_folder,
    pick_device,
    plot_curves,
    read_log,
    resume_guard,
    resumed_seed_scheme,
    set_rng_state,
    to_device,
    validation_batches,
    write_run_config,
)
from colonorm.configs import DEPTH_UNITS, NRLossWeights, TrainNRConfig, config_to_dict  # noqa: F401  (defined there, torch-free)
from colonorm.layout.seeds import LEGACY_SEED_SCHEME, SEED_SCHEME, seed_int
from colonorm.config_io import TRAIN_NR_CONFIG_LEGACY, refine_config_from_dict, upgrade
from colonorm.models.io import LEGACY_LIGHT_SOURCE, load_refiner, load_refiner_file, recorded_light, refiner_bytes  # noqa: F401  (defined there)
from colonorm.commands import train_nr  # noqa: F401  (the command; its work is fit_nr)

PHASES = (1, 2, 3)
TOOL = "colonorm train-nr"
InitFn = Callable[[dict, bool], tuple]


# ----------------------------------------------------------------------------------------------
# The light
# ----------------------------------------------------------------------------------------------


def run_config(cfg: TrainNRConfig, light: LightModel) -> dict:
    """The resolved config that config.json, checkpoint.pt and model.pt record: every field of ``cfg``
    (JSON types) and the light the networks assumed (``light_model``, :meth:`LightModel.to_dict`)."""
    return {**config_to_dict(cfg), "light_model": light.to_dict()}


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


# ----------------------------------------------------------------------------------------------
# Initialisation
# ----------------------------------------------------------------------------------------------


def normdepth_init(checkpoint: Path, device: str = "cpu") -> InitFn:
    """"ND init": a ``colonorm train-nd`` checkpoint predicts the initial depth (and normals, when it
    has a normal decoder) of each frame at the tuple's own resolution (frozen, no gradients)."""
    from colonorm.models.io import load_checkpoint

    model, _, _ = load_checkpoint(checkpoint, device)
    model.eval()

    @torch.no_grad()
    def predict(batch: dict, source: bool):
        rgb = batch["src_rgb"][:, 0] if source else batch["rgb"]
        dev = next(model.parameters()).device
        depths, normals = model.predict_depth(rgb.to(dev), batch["K"].to(dev))
        return depths[0].cpu(), (normals[0].cpu() if normals else None)

    return predict


def _read_precomputed(path: Path, seq: str, fr: int) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Depth (1, H, W) and normals (3, H, W) or None of one precomputed ``.npz``; ValueError naming the file."""
    if not path.is_file():
        raise ValueError(f"init: {str(path)!r} is missing (precomputed depth for sequence {seq!r}, frame {fr})")
    try:
        with np.load(path) as z:
            depth = torch.from_numpy(np.asarray(z["depth_mm"], np.float32))[None]
            normals = torch.from_numpy(np.asarray(z["normals_cam"], np.float32)).permute(2, 0, 1) if "normals_cam" in z else None
    except (OSError, ValueError, KeyError, TypeError, RuntimeError, EOFError) as e:  # numpy raises many types on bad files
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise ValueError(f"init: {path}: not a precomputed depth .npz with a float 'depth_mm' array ({first[:160]})") from None
    if depth.ndim != 3 or (normals is not None and normals.shape[0] != 3):
        raise ValueError(f"init: {path}: expected depth_mm (H, W) and normals_cam (H, W, 3), got {tuple(depth.shape[1:])}"
                         f"{'' if normals is None else f' and {tuple(normals.shape)}'}")
    return depth, normals


def check_precomputed(spec: str, dataset) -> None:
    """Read every precomputed ``.npz`` the frames of ``dataset`` need (targets and sources), so a missing
    or unreadable one stops the run before its folder exists; a no-op for other inits or other datasets."""
    index, sources, offsets = (getattr(dataset, a, None) for a in ("index", "sources", "offsets"))
    if not spec.startswith("precomputed:") or index is None or sources is None or offsets is None:
        return
    root = Path(spec.split(":", 1)[1])
    needed = sorted({(sources[j].name, i + o) for j, i in index for o in (0, *offsets)})
    for seq, fr in needed:
        _read_precomputed(root / seq / f"{fr:04d}.npz", seq, fr)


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
                depth, normal = _read_precomputed(root / seq / f"{fr:04d}.npz", seq, fr)
                depths.append(depth)
                normals.append(normal)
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
    spikes = out.spikes()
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
            spikes += src.spikes()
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
    return {"total": total, **parts, "abs_rel": abs_rel, "normal_deg": angle, "integration_spikes": spikes}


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


def _dataset(cfg: TrainNRConfig) -> Dataset:
    if not cfg.data:
        raise ValueError("data: expected at least one sequence folder (or, with --folds, the data root), got none")
    if cfg.folds is not None:
        return FrameTupleDataset.from_folds(cfg.folds, cfg.fold, "train", _data_root(cfg), cfg.tuples)
    return FrameTupleDataset(list(cfg.data), cfg.tuples)


def _data_root(cfg: TrainNRConfig) -> Path:
    """The data root of a run with --folds (--data holds exactly it)."""
    if len(cfg.data) != 1:
        raise ValueError(f"data: with --folds, expected the one data root, got {len(cfg.data)} paths")
    return Path(cfg.data[0])


def _upgrade_run_config(saved: dict) -> dict:
    """A saved run config with the fields it predates filled in as that run behaved (:data:`TRAIN_NR_CONFIG_LEGACY`,
    the model's new fields, the light it assumed), for comparison with a resolved config."""
    out = upgrade(saved, TRAIN_NR_CONFIG_LEGACY)
    if "data_root" in out:  # runs from before --data named the data root of --folds, as train-nd's does
        root = out.pop("data_root")
        if root is not None and out.get("folds") is not None:
            out["data"] = [root]
    if isinstance(saved.get("model"), dict):
        try:
            model = refine_config_from_dict(saved["model"])
        except (TypeError, ValueError):
            return out
        out["model"] = config_to_dict(model)
        if "light_model" not in saved:
            out["light_model"] = LightModel.of(model, "assumed").to_dict()
    return out


# config fields a resumed run may change
_RESUMABLE_CHANGES = {"steps", "resume", "progress", "num_workers", "device", "log_every", "checkpoint_every", "val_data", "val_tuples", "out",
                      "tensorboard", "image_every"}


def _val_dataset(cfg: TrainNRConfig) -> Dataset | None:
    if cfg.val_data:
        return FrameTupleDataset(list(cfg.val_data), cfg.tuples)
    if cfg.folds is not None and cfg.data:
        ds = FrameTupleDataset.from_folds(cfg.folds, cfg.fold, "test", _data_root(cfg), cfg.tuples)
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

    score = ValidationScore()
    with evaluating(model):
        for items in validation_batches(dataset, max_tuples, batch_size):
            batch = to_device(default_collate(items), device)
            out = _refine_batch(model, batch, init_fn, integrator, device, precision)
            gt_mask = _bool(batch["depth_valid"]) & _bool(batch["normals_valid"])
            if "fov_mask" in batch:
                gt_mask = gt_mask & _bool(batch["fov_mask"])
            cos = (out.normal * batch["normals_cam"]).sum(1, keepdim=True).clamp(-1, 1)
            ang = torch.rad2deg(torch.acos(cos))
            for b in range(len(items)):
                if score.add_depth(out.depth[b, 0].cpu().numpy(), batch["depth_mm"][b, 0].cpu().numpy(), gt_mask[b, 0].cpu().numpy()):
                    score.add_angle(float(ang[b][gt_mask[b]].mean()))
    return score.summary()


@torch.no_grad()
def refinement_images(model: NormalDepthRefiner, item: dict, init_fn: InitFn, integrator: str, device,
                      precision: Precision = FLOAT32) -> dict[str, np.ndarray]:
    """:func:`colonorm.events.prediction_images` of the refinement of one dataset item: the depth after every
    refinement step (``depth_scale<s>_step<i>``, coarsest first), the refined normals and the final depth's error."""
    from torch.utils.data import default_collate

    from colonorm.events import prediction_images

    with evaluating(model):
        out = _refine_batch(model, to_device(default_collate([item]), device), init_fn, integrator, device, precision)
    has_gt = bool(item.get("has_gt", True))
    levels = [(f"scale{s}_step{i}", d[0, 0].float().cpu().numpy()) for s, i, d in zip(out.scale, out.iteration, out.depths)]
    return prediction_images(item["rgb"].permute(1, 2, 0).numpy(), levels, out.normal[0].permute(1, 2, 0).float().cpu().numpy(),
                             item["depth_mm"][0].numpy() if has_gt else None,
                             (item["depth_valid"][0].numpy() & item["normals_valid"][0].numpy()) if has_gt else None,
                             error_of=len(levels) - 1)


NR_LOSS_TERMS = ("total", "gt", "norm", "dfn")


def plot_nr_curves(records: list[dict], path: Path | None = None, folder: OwnedFolder | None = None) -> bytes:
    """:func:`colonorm.run.plot_curves` of a train-nr ``log.jsonl``: the NR losses (grey lines at the
    phase starts) and the training / validation Abs Rel against the global step."""
    train = [r for r in records if "total" in r]
    val = [(r["global_step"], r["val"]["abs_rel"]) for r in records if "val" in r and "abs_rel" in r["val"]]
    losses = {k: [(r["global_step"], r.get(k, 0.0)) for r in train] for k in NR_LOSS_TERMS}
    starts = tuple(r["global_step"] - r["step"] for prev, r in zip([None] + train[:-1], train)
                   if prev is None or prev["phase"] != r["phase"])
    return plot_curves(losses, val, "step (all phases)", "NR training losses (grey lines: phase starts)",
                       batch_abs_rel=[(r["global_step"], r["abs_rel"]) for r in train], marks=starts, path=path, folder=folder)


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
    if init_fn is None:
        init_fn = make_init(cfg.init)
        check_precomputed(cfg.init, dataset)
        if val_dataset is not None:
            check_precomputed(cfg.init, val_dataset)
    NormalDepthRefiner(cfg.model)  # the networks' own checks, before the run folder exists
    pick_device(cfg.device)
    out = Path(cfg.out)
    resolved = run_config(cfg, light)
    data = data_record(dataset, val_dataset, cfg.folds)
    with open_run_folder(out, TOOL, cfg.resume) as folder, Interruptible() as stop:
        return _fit_in(cfg, folder, stop, dataset, val_dataset, init_fn, resolved, data)


def _fit_in(cfg: TrainNRConfig, folder, stop, dataset, val_dataset, init_fn, resolved: dict, data: dict) -> dict:
    run = _NRRun(cfg, folder, dataset, val_dataset, init_fn, resolved, data)
    if run.finished():
        print(f"nr: nothing to do, {run.ckpt_path} has done {run.at.done} of {list(cfg.steps)} steps", file=sys.stderr)
        return run.summary()
    return run.train(stop)


@dataclass
class _Progress:
    """Where a train-nr run stands: the steps done in each phase, in all phases, the phase it is in and
    the optimiser state to continue that phase with."""

    done: list[int] = field(default_factory=lambda: [0, 0, 0])
    global_step: int = 0
    phase_idx: int = 0
    opt_state: dict | None = None
    seed_scheme: int | None = None
    """The seed scheme recorded in the checkpoint resumed (None: a fresh start)."""


_NR_CHECKPOINT_ENTRIES = ("model", "optimizer", "done", "global_step", "config")


def _resume_nr(cfg: TrainNRConfig, path: Path, model: NormalDepthRefiner, resolved: dict, data: dict, device) -> _Progress:
    """The progress of ``path`` with the model and the RNGs restored from it (a fresh start without
    ``resume`` or without a checkpoint)."""
    if not (cfg.resume and path.is_file()):
        return _Progress()
    ckpt = load_run_checkpoint(path, TOOL, _NR_CHECKPOINT_ENTRIES, device, unversioned=True)
    saved = _upgrade_run_config(ckpt["config"])
    if saved.get("model") != resolved["model"]:
        raise ValueError(f"resume: {path} holds a different model config; use another --out or the same settings")
    scheme = resumed_seed_scheme(saved)  # the run goes on with the seed scheme it began with
    resume_guard(ckpt, path, saved, {**resolved, "seed_scheme": scheme}, _RESUMABLE_CHANGES, data)
    model.load_state_dict(ckpt["model"])
    if "rng" in ckpt:
        set_rng_state(ckpt["rng"])
    done = list(ckpt["done"])
    # continue in the last phase that made progress (it may have been given more steps), then the later ones
    return _Progress(done, ckpt["global_step"], max([i for i in range(3) if done[i] > 0], default=0), ckpt["optimizer"], scheme)


def phase_order(n: int, seed: int, phase: int, epoch: int, seed_scheme: int = SEED_SCHEME):
    """The permutation of the ``n`` tuples in ``epoch`` of ``phase``: seeded by the ``nr.phase_order`` component at
    ``(phase, epoch)`` (:mod:`colonorm.layout.seeds`); seed scheme 1: train-nd's epoch order of ``seed * 7919 + phase``."""
    if seed_scheme == LEGACY_SEED_SCHEME:
        return epoch_order(n, seed * 7919 + phase, epoch, LEGACY_SEED_SCHEME)
    return torch.randperm(n, generator=torch.Generator().manual_seed(seed_int(seed, "nr.phase_order", phase, epoch, bits=64)))


class _NRRun:
    """One train-nr run in its locked folder: the model, where it stands (:class:`_Progress`) and what
    it writes (checkpoints, ``log.jsonl``, TensorBoard events and pictures, ``model.pt``)."""

    def __init__(self, cfg: TrainNRConfig, folder, dataset, val_dataset, init_fn: InitFn, resolved: dict, data: dict):
        self.cfg, self.folder, self.dataset, self.val_dataset, self.init_fn = cfg, folder, dataset, val_dataset, init_fn
        self.resolved, self.data = resolved, data
        torch.manual_seed(cfg.seed)
        self.device = pick_device(cfg.device)
        self.model = NormalDepthRefiner(cfg.model).to(self.device)
        self.precision = choose_precision(self.device, cfg.amp, cfg.amp_cpu, cfg.channels_last)
        self.precision.model(self.model)
        self.ckpt_path = folder.path / CHECKPOINT
        self.at = _resume_nr(cfg, self.ckpt_path, self.model, resolved, data, self.device)
        if self.at.seed_scheme is not None:  # a resumed run keeps its seed scheme (config.json records it)
            self.cfg = dataclasses.replace(cfg, seed_scheme=self.at.seed_scheme)
            self.resolved = {**resolved, "seed_scheme": self.at.seed_scheme}
        self.last: dict = {}
        self.spikes = 0
        """Integration spikes since the last log line (module docstring)."""
        self.last_val: dict = {}
        self.events: EventLog | None = None
        self.panel_item = None
        n = len(dataset)
        self.steps_per_epoch = n // cfg.batch_size if n >= cfg.batch_size else 1

    def finished(self) -> bool:
        return all(self.at.done[i] >= self.cfg.steps[i] for i in range(3)) and (self.folder.path / "model.pt").is_file()

    def summary(self) -> dict:
        out = self.folder.path
        return {"global_step": self.at.global_step, "last": self.last, "val": self.last_val, "out": str(out),
                "checkpoint": str(self.ckpt_path), "model": str(out / "model.pt")}

    def ending(self) -> str:
        """The last line train-nr prints (the numbers behind it are log.jsonl's records)."""
        return (f"wrote model.pt, {CHECKPOINT}, config.json, log.jsonl and loss_curves.png to {self.folder.path}/ "
                f"(step {self.at.global_step}/{sum(self.cfg.steps)}); {describe_validation(self.last_val)}")

    def train(self, stop: Interruptible) -> dict:
        """Every phase from where the run stands; then ``loss_curves.png`` and ``model.pt``."""
        from tqdm import tqdm

        cfg, at = self.cfg, self.at
        print(f"nr: networks in {self.precision.name}{', channels_last' if self.precision.channels_last else ''} "
              f"({self.precision.reason})", file=sys.stderr)
        print(f"nr: light {LightModel.from_dict(self.resolved['light_model'], 'light').describe()}", file=sys.stderr)
        write_run_config(self.folder, TOOL, self.resolved, world_size=1, device=str(self.device), train_tuples=len(self.dataset),
                         val_tuples=len(self.val_dataset) if self.val_dataset is not None else 0, data=self.data,
                         resumed_from_step=at.global_step, precision=self.precision.to_dict())
        bar = tqdm(total=sum(cfg.steps), initial=min(at.global_step, sum(cfg.steps)), disable=not cfg.progress, desc="nr",
                   dynamic_ncols=True)
        if at.global_step > 0:  # drop records written after the checkpoint (those steps are redone)
            kept = [r for r in read_log(self.folder.path / "log.jsonl") if r["global_step"] <= at.global_step]
            self.folder.write_text("log.jsonl", "".join(json.dumps(r) + "\n" for r in kept))
        t0 = time.perf_counter()
        try:
            self.events = EventLog(self.folder, first_step=at.global_step + 1) if cfg.tensorboard else None
            if self.events is not None and cfg.image_every:
                panel_set = self.val_dataset if self.val_dataset is not None else self.dataset
                with torch.random.fork_rng(devices=[]):  # an item's augmentation must not move the training RNG
                    self.panel_item = panel_set[len(panel_set) // 2]
            while at.phase_idx < 3:
                if at.done[at.phase_idx] < cfg.steps[at.phase_idx]:
                    self._phase(stop, bar, t0)
                at.phase_idx, at.opt_state = at.phase_idx + 1, None
        finally:
            bar.close()
            if self.events is not None:
                self.events.close()
        plot_nr_curves(read_log(self.folder.path / "log.jsonl"), folder=self.folder)
        set_phase(self.model, 3)
        self.folder.write_bytes("model.pt", refiner_bytes(self.model, self.resolved, self.data))
        print(self.ending())
        return self.summary()

    def _phase(self, stop: Interruptible, bar, t0: float) -> None:
        """The remaining steps of the phase the run is in, with logging, checkpoints, the phase-end
        validation and pictures. Ctrl-C checkpoints and raises :class:`Interrupted`."""
        cfg, at = self.cfg, self.at
        i = at.phase_idx
        phase, n_steps = PHASES[i], cfg.steps[i]
        optimizer = torch.optim.Adam(set_phase(self.model, phase), lr=cfg.lr)
        if at.opt_state is not None:
            optimizer.load_state_dict(at.opt_state)
            at.opt_state = None
        integrator = "analytic" if phase == 1 else "neural"
        while at.done[i] < n_steps:
            loader = DataLoader(self.dataset, batch_sampler=self._batches(phase, at.done[i], n_steps), num_workers=cfg.num_workers,
                                generator=torch.Generator().manual_seed(cfg.seed), worker_init_fn=ignore_interrupts)
            for batch in loader:
                self.model.train()
                self.last = train_step(self.model, optimizer, to_device(batch, self.device), phase, cfg.weights, self.init_fn,
                                       self.precision)
                self.spikes += self.last["integration_spikes"]
                at.done[i] += 1
                at.global_step += 1
                bar.update(1)
                bar.set_postfix(phase=phase, loss=f"{self.last['total']:.4f}", abs_rel=f"{self.last['abs_rel']:.3f}")
                step = at.done[i]
                if step % cfg.log_every == 0 or step == n_steps:
                    self._log({"phase": phase, "step": step, "global_step": at.global_step, "time_s": time.perf_counter() - t0,
                               **self.last, "integration_spikes": self.spikes})
                    self.spikes = 0
                interrupted = stop.requested
                if step == n_steps or at.global_step % cfg.checkpoint_every == 0 or interrupted:
                    self._save(optimizer)
                if step == n_steps and self.val_dataset is not None:
                    with torch.random.fork_rng(devices=[]):  # validation leaves the training RNG as it was
                        self.last_val = validate_nr(self.model, self.val_dataset, self.init_fn, integrator, cfg.val_tuples,
                                                    cfg.batch_size, self.device, self.precision)
                    self._log({"phase": phase, "step": step, "global_step": at.global_step, "val": self.last_val})
                if self.panel_item is not None and (at.global_step % cfg.image_every == 0 or step == n_steps):
                    with torch.random.fork_rng(devices=[]):
                        self.events.images(at.global_step, refinement_images(self.model, self.panel_item, self.init_fn,
                                                                             integrator, self.device, self.precision))
                if interrupted:  # after the phase-end validation, so a resume redoes nothing
                    raise Interrupted(f"{self.folder.path}: interrupted in phase {phase} at step {step} of {n_steps}; "
                                      f"{self.ckpt_path} holds it, a rerun with resume continues")

    def _batches(self, phase: int, step: int, n_steps: int) -> list[list[int]]:
        """Index batches of ``phase`` from its step ``step`` to the end of that step's epoch (or ``n_steps``)."""
        epoch, offset = divmod(step, self.steps_per_epoch)
        perm = phase_order(len(self.dataset), self.cfg.seed, phase, epoch, self.cfg.seed_scheme).tolist()
        b = self.cfg.batch_size
        return [perm[j * b:(j + 1) * b] for j in range(offset, self.steps_per_epoch)][:n_steps - step]

    def _save(self, optimizer) -> None:
        at = self.at
        self.folder.write_bytes(CHECKPOINT, checkpoint_bytes(
            model=self.model.state_dict(), optimizer=optimizer.state_dict() if optimizer is not None else None, done=list(at.done),
            phase_index=at.phase_idx, global_step=at.global_step, config=self.resolved, data=self.data))

    def _log(self, record: dict) -> None:
        self.folder.append_text("log.jsonl", json.dumps(record) + "\n")
        if self.events is not None:
            values = {k: v for k, v in record.items() if k not in ("phase", "step", "global_step", "time_s")}
            self.events.scalars(record["global_step"], {f"phase{record['phase']}": values})
            self.events.flush()


__all__ = ["LEGACY_LIGHT_SOURCE", "NRLossWeights", "TrainNRConfig", "fit_nr", "load_refiner", "make_init", "phase_losses",
           "plot_nr_curves", "recorded_light", "resolve_light", "set_phase", "train_nr", "train_step",
           "validate_nr"]
