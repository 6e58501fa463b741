"""Self-supervised training of NormDepth (Eq. 6), its "- L_norm" ablation and the Monodepth2 baseline.

    python -m colonorm.train --data SEQ_DIR [SEQ_DIR ...] --out runs/nd [--preset normdepth] [--resume]
    torchrun --nproc_per_node 2 -m colonorm.train --data ... --out ...      # DistributedDataParallel

Presets (:data:`PRESET_DEFAULTS`): ``normdepth`` (the full L_init), ``normdepth-no-lnorm`` (lambda_1 = 0),
``monodepth2`` (Monodepth2's objective exactly, no normal decoder). A preset gives the defaults of the
networks and the loss (:func:`preset_config`, ``--preset``); explicit flags win over them, and
``config.json`` records the values the run used.

Outputs in ``--out``: ``config.json`` (:func:`colonorm.run.write_run_config`: the resolved config, world size,
device, data record, precision, provenance), ``checkpoint.pt`` (model, optimizer, scheduler, RNG states, step; written atomically
every ``checkpoint_every`` steps and at the end), ``log.jsonl`` (one record per ``log_every`` steps,
and the validation records), ``loss_curves.png``.

Determinism: the data order of every epoch is a permutation seeded by ``(seed, epoch)``, split
over the processes; each tuple's colour augmentation is seeded by ``(seed, epoch, index)``. A run
resumed from its checkpoint therefore continues bit-for-bit (on CPU) where the uninterrupted run
would have been (given the same hardware, torch version and thread count: float reductions depend
on them). Units and frames: see :mod:`colonorm.geometry` (mm, OpenCV camera, z-depth).
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Callable

import numpy as np
import torch
import torch.distributed as dist
import tyro
from torch.utils.data import DataLoader

from colonorm.files import (
    CheckpointError,
    Interrupted,
    Interruptible,
    OwnedFolder,
    ignore_interrupts,
    one_line_errors,
)
from colonorm.events import EventLog
from colonorm.layout.codecs import parse_json
from colonorm.losses import TERM_NAMES, TERMS, InitLossWeights, init_loss, needed_inputs
from colonorm.models import NormDepth, load_torchvision_weights
from colonorm.precision import FLOAT32, Precision, choose_precision
from colonorm.run import (
    CHECKPOINT,
    SeededItems,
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
from colonorm.configs import PRESET_DEFAULTS, PRESETS, TrainConfig, config_to_dict, preset_config  # noqa: F401  (defined there, torch-free)
from colonorm.config_io import (  # noqa: F401  (defined there, torch-free)
    CLI_DESCRIPTION, TRAIN_ND_CONFIG_LEGACY, config_from_cli, config_from_dict, upgrade_config_dict,
)
from colonorm.models.io import load_checkpoint  # noqa: F401  (defined there)
from colonorm.commands import train_nd  # noqa: F401  (the command; its work is run_train_nd)

TOOL = "colonorm train-nd"
# fields that may differ between a run and its resumption
_RESUMABLE_CHANGES = ("steps", "resume", "progress", "num_workers", "log_every", "checkpoint_every", "val_every", "device",
                      "val_data", "val_tuples", "stop_after", "threads", "tensorboard", "image_every")


# ----------------------------------------------------------------------------------------------
# Small helpers
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------


def build_datasets(cfg: TrainConfig):
    """(training tuples, validation tuples or None) as :class:`FrameTupleDataset`."""
    from colonorm.data.dataset import FrameTupleDataset, TupleConfig
    from colonorm.data.regrid import ViewConfig

    if not cfg.data:
        raise ValueError("data: expected at least one sequence folder (or, with --folds, the data root), got none")
    view = ViewConfig(resolution=(cfg.width, cfg.height))
    colour = {"linearize": cfg.linearize, "unknown_encoding": cfg.unknown_encoding, "gain_normalize": cfg.gain_normalize}
    train_t = TupleConfig(k=cfg.k, view=view, ground_truth=False, augment=cfg.augment, **colour)
    val_t = TupleConfig(k=cfg.k, view=view, ground_truth=True, augment=False, **colour)
    if cfg.folds is not None:
        if len(cfg.data) != 1:
            raise ValueError(f"data: with --folds, expected the one data root, got {len(cfg.data)} paths")
        train = FrameTupleDataset.from_folds(cfg.folds, cfg.fold, "train", cfg.data[0], train_t)
        val = FrameTupleDataset.from_folds(cfg.folds, cfg.fold, "test", cfg.data[0], val_t) if not cfg.val_data else None
    else:
        from colonorm.data.video import VIDEO_SUFFIXES, open_frames

        # videos are held in memory: read them at the networks' size
        sources = [open_frames(p, cfg.video_intrinsics, cfg.video_every, resolution=(cfg.width, cfg.height))
                   if Path(p).suffix.lower() in VIDEO_SUFFIXES else p for p in cfg.data]
        train, val = FrameTupleDataset(sources, train_t), None
    if cfg.val_data:
        val = FrameTupleDataset(list(cfg.val_data), val_t)
    return train, val


# ----------------------------------------------------------------------------------------------
# Loss of one batch
# ----------------------------------------------------------------------------------------------


def batch_loss(model, batch: dict, weights: InitLossWeights, offsets: tuple[int, ...], precision: Precision | bool = False,
               loss_fn=init_loss):
    """L_init of a collated :class:`FrameTupleDataset` batch: (terms, network output).

    The networks see the augmented colours (in ``precision``: a :class:`colonorm.precision.Precision`,
    or True for bfloat16 autocast on the batch's device); the losses the original ones, in float32,
    with every scale's depth at its own resolution (init_loss upsamples it for the warps).
    """
    normals = getattr(model, "module", model).has_normals
    needs = needed_inputs(weights)  # the source maps only the terms that are on read
    need_src = "depths_src" in needs or (normals and "normals_src" in needs)
    K = batch["K"]
    if isinstance(precision, bool):
        precision = Precision(precision, False, K.device.type, "bfloat16 autocast" if precision else "float32")
    with precision.context():
        out = model(precision.images(batch["rgb_aug"]), K, batch["src_rgb_aug"], offsets, source_geometry=need_src)
    target, src = batch["rgb"], batch["src_rgb"]
    m = getattr(model, "module", model).cfg
    terms = loss_fn(target, [src[:, i] for i in range(src.shape[1])], list(out.depth_mm), out.src_T_tgt, K,
                      normals_tgt=out.normals_cam[0] if out.normals_cam is not None else None,
                      depths_src=out.source_depth_mm if "depths_src" in needs else None,
                      normals_src=out.source_normals_cam if "normals_src" in needs else None, weights=weights,
                      depth_range_mm=(m.min_depth_mm, m.max_depth_mm))
    return terms, out


@torch.no_grad()
def validate(model: NormDepth, dataset, device: torch.device, max_tuples: int, batch_size: int = 4,
             precision: Precision = FLOAT32) -> dict:
    """Depth metrics of the scale-0 depth against the ground truth (:func:`colonorm.metrics.depth_metrics`:
    per-image median scaling, valid = ground truth in (0, 100) mm), the mean over at most ``max_tuples`` targets;
    with predicted normals also ``normal_deg``, the mean angle (degrees) to the ground-truth normals."""
    score = ValidationScore()
    with evaluating(model):
        for items in validation_batches(dataset, max_tuples, batch_size):
            rgb = torch.stack([it["rgb"] for it in items]).to(device)
            K = torch.stack([it["K"] for it in items]).to(device)
            with precision.context():
                depth, normals = model.predict_depth(precision.images(rgb), K)
            if normals is not None:
                n_gt = torch.stack([it["normals_cam"] for it in items]).to(device)
                n_ok = torch.stack([it["normals_valid"] for it in items]).to(device)[:, 0]
                cos = (normals[0].float() * n_gt).sum(1).clamp(-1.0, 1.0)
                for c, m in zip(cos, n_ok):
                    if m.any():
                        score.add_angle(float(torch.rad2deg(torch.acos(c[m])).mean()))
            gt = torch.stack([it["depth_mm"] for it in items]).to(device)
            valid = torch.stack([it["depth_valid"] for it in items]).to(device)
            for p, g, v in zip(depth[0].float().cpu().numpy(), gt.cpu().numpy(), valid.cpu().numpy()):
                score.add_depth(p[0], g[0], v[0])
    return score.summary()


@torch.no_grad()
def prediction_images(model: NormDepth, item: dict, device: torch.device, precision: Precision = FLOAT32) -> dict[str, np.ndarray]:
    """:func:`colonorm.events.prediction_images` of the model's prediction for one dataset item: the depth
    at every scale (``depth_scale<s>``), the scale-0 normals, and with ground truth the error at scale 0."""
    from colonorm.events import prediction_images as images

    with evaluating(model):
        rgb = item["rgb"][None].to(device)
        with precision.context():
            depth, normals = model.predict_depth(precision.images(rgb), item["K"][None].to(device))
    has_gt = bool(item.get("has_gt", False))
    return images(item["rgb"].permute(1, 2, 0).numpy(), [(f"scale{s}", d[0, 0].float().cpu().numpy()) for s, d in enumerate(depth)],
                  normals[0][0].permute(1, 2, 0).float().cpu().numpy() if normals is not None else None,
                  item["depth_mm"][0].numpy() if has_gt else None, item["depth_valid"][0].numpy() if has_gt else None)


# ----------------------------------------------------------------------------------------------
# Logs and pictures
# ----------------------------------------------------------------------------------------------


LOSS_TERMS = ("total", *TERM_NAMES)


def plot_loss_curves(records: list[dict], path: Path | None = None, folder: OwnedFolder | None = None) -> bytes:
    """:func:`colonorm.run.plot_curves` of a train-nd ``log.jsonl``: every loss term and the validation
    Abs Rel against the step."""
    train = [r for r in records if "loss" in r]
    val = [(r["step"], r["val"]["abs_rel"]) for r in records if "val" in r and "abs_rel" in r["val"]]
    losses = {k: [(r["step"], r["loss"].get(k, 0.0)) for r in train] for k in LOSS_TERMS}
    return plot_curves(losses, val, "step", "training loss terms (unweighted, mean over scales)", path=path, folder=folder)


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    """What a call of :func:`train_nd` did."""

    out: Path
    step: int
    """Steps done in total (including resumed ones)."""
    resumed_from: int
    """Step of the checkpoint this call started from (0 for a fresh run)."""
    losses: list[float] = field(default_factory=list)
    """L_init of every step of this call (this process's batch)."""
    val: dict | None = None
    """The last validation metrics (None without validation data)."""
    seconds: float = 0.0


class _Dist:
    """This process's place in a ``torchrun`` job (or a single process)."""

    def __init__(self, device_pref: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.device = pick_device(device_pref, self.local_rank)
        self.owned = False
        if self.world > 1 and not dist.is_initialized():
            backend = "nccl" if self.device.type == "cuda" else "gloo"
            if self.device.type == "cuda":
                torch.cuda.set_device(self.device)
            dist.init_process_group(backend)
            self.owned = True
        self.main = self.rank == 0

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        if self.world == 1:
            return values
        keys = sorted(values)
        t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return {k: float(v) / self.world for k, v in zip(keys, t.tolist())}

    def barrier(self):
        if self.world > 1:
            dist.barrier()

    def close(self):
        if self.owned:
            dist.destroy_process_group()


def run_train_nd(cfg: Annotated[TrainConfig, tyro.conf.arg(name="")]) -> TrainResult:
    """:func:`colonorm.commands.train_nd` (its arguments and help are there)."""
    t_start = time.perf_counter()
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    ctx = _Dist(cfg.device)
    try:
        return _train(cfg, ctx, t_start)
    finally:
        ctx.close()


_CHECKPOINT_ENTRIES = ("version", "step", "model", "optimizer", "scheduler", "rng", "config")


def load_train_checkpoint(path: Path, device) -> dict:
    """A train-nd ``checkpoint.pt`` as a dict (weights only; :class:`CheckpointError` naming the file)."""
    return load_run_checkpoint(path, TOOL, _CHECKPOINT_ENTRIES, device)


def _train(cfg: TrainConfig, ctx: _Dist, t_start: float) -> TrainResult:
    out = Path(cfg.out)
    train_set, val_set = build_datasets(cfg)
    folder, refusal = None, None
    if ctx.main:
        try:
            folder = open_run_folder(out, TOOL, cfg.resume)
        except ValueError as e:
            refusal = e
    if ctx.world > 1:  # every process stops when the main one cannot use the folder
        flag = torch.tensor([1.0 if refusal is not None else 0.0], device=ctx.device)
        dist.broadcast(flag, 0)
        if flag.item() > 0 and refusal is None:
            raise ValueError(f"out: process 0 refused {out} (its message says why)")
    if refusal is not None:
        raise refusal
    try:
        with Interruptible() as stop:
            return _train_in(cfg, ctx, t_start, train_set, val_set, folder, stop)
    finally:
        if folder is not None:
            folder.close()


@dataclass
class _Optimisation:
    """What one train-nd process optimises: the model (``net`` is its DistributedDataParallel wrapper in
    a multi-process job, :func:`_wrap`), Adam, the step schedule, the precision and the loss function."""

    model: NormDepth
    net: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LRScheduler
    precision: Precision
    loss_fn: Callable


def _optimisation(cfg: TrainConfig, ctx: _Dist) -> _Optimisation:
    """A fresh model (from ``cfg.seed``, with ``--encoder-weights`` loaded), its optimiser and schedule."""
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    random.seed(cfg.seed)
    model = NormDepth(cfg.model)
    if cfg.encoder_weights is not None:
        load_torchvision_weights(model.encoder, cfg.encoder_weights)
        load_torchvision_weights(model.pose_encoder, cfg.encoder_weights)
    model.to(ctx.device)
    precision = choose_precision(ctx.device, cfg.amp, cfg.amp_cpu, cfg.channels_last)
    precision.model(model)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, [max(1, int(cfg.lr_decay_at * cfg.steps))], gamma=cfg.lr_gamma)
    return _Optimisation(model, model, opt, sched, precision, init_loss)


def _wrap(cfg: TrainConfig, ctx: _Dist, run: _Optimisation) -> None:
    """The model of a multi-process job in DistributedDataParallel (after a resume loaded its state, which
    DDP then broadcasts from process 0), and L_init compiled with ``--compile-loss``."""
    if ctx.world > 1:
        unused = cfg.model.normals and cfg.model.normal_scales > 1  # coarse normal heads get no gradient from L_init
        run.net = torch.nn.parallel.DistributedDataParallel(
            run.model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None, find_unused_parameters=unused)
    if cfg.compile_loss:
        run.loss_fn = torch.compile(init_loss, dynamic=False)


def _resume(cfg: TrainConfig, ctx: _Dist, run: _Optimisation, data: dict) -> tuple[int, TrainConfig]:
    """The step of ``OUT/checkpoint.pt`` with the model, optimiser, schedule and RNGs restored from it
    (0 without ``--resume`` or without a checkpoint), and ``cfg`` with the seed scheme the run began with."""
    path = Path(cfg.out) / CHECKPOINT
    if not (cfg.resume and path.exists()):
        return 0, cfg
    ck = load_train_checkpoint(path, ctx.device)
    saved = upgrade_config_dict(parse_json(ck["config"], f"{path}: config"))
    cfg = dataclasses.replace(cfg, seed_scheme=resumed_seed_scheme(saved))
    resume_guard(ck, path, saved, config_to_dict(cfg), _RESUMABLE_CHANGES, data, ctx.main)
    run.model.load_state_dict(ck["model"])
    run.opt.load_state_dict(ck["optimizer"])
    run.sched.load_state_dict(ck["scheduler"])
    set_rng_state(ck["rng"])
    return int(ck["step"]), cfg


def _epoch_batches(cfg: TrainConfig, ctx: _Dist, n: int, step: int, end: int, steps_per_epoch: int) -> tuple[int, list[list[int]]]:
    """(epoch, this process's index batches) from ``step`` to the end of its epoch (or ``end``): the
    epoch's permutation of the ``n`` tuples, cut into global batches split over the processes."""
    epoch, offset = divmod(step, steps_per_epoch)
    perm = epoch_order(n, cfg.seed, epoch, cfg.seed_scheme)
    global_batch = cfg.batch_size * ctx.world
    batches = []
    for j in range(offset, steps_per_epoch):
        g = perm[j * global_batch:(j + 1) * global_batch]
        batches.append(g[ctx.rank * cfg.batch_size:(ctx.rank + 1) * cfg.batch_size].tolist())
    return epoch, batches[:end - step]


def _train_in(cfg: TrainConfig, ctx: _Dist, t_start: float, train_set, val_set, folder: OwnedFolder | None,
              stop: Interruptible) -> TrainResult:
    out = Path(cfg.out)
    ctx.barrier()
    steps_per_epoch = len(train_set) // (cfg.batch_size * ctx.world)
    if steps_per_epoch < 1:
        raise ValueError(f"batch_size: {len(train_set)} training tuples cannot fill one batch of {cfg.batch_size} x {ctx.world} "
                         "process(es); lower --batch-size or add data")
    run = _optimisation(cfg, ctx)
    data = data_record(train_set, val_set, cfg.folds)
    start, cfg = _resume(cfg, ctx, run, data)
    end = cfg.steps if cfg.stop_after is None else min(cfg.steps, start + cfg.stop_after)
    result = TrainResult(out=out, step=start, resumed_from=start)
    if start >= end:  # nothing to do: the run is as its checkpoint left it
        if ctx.main:
            print(f"{cfg.preset}: nothing to do, {out / CHECKPOINT} is at step {start} of {cfg.steps}", file=sys.stderr)
        result.seconds = time.perf_counter() - t_start
        return result
    if ctx.main:
        if start > 0:  # drop log records written after the checkpoint (the steps are redone)
            kept = [r for r in read_log(out / "log.jsonl") if r["step"] <= start]
            folder.write_text("log.jsonl", "".join(json.dumps(r) + "\n" for r in kept))
        write_run_config(folder, TOOL, config_to_dict(cfg), world_size=ctx.world, device=str(ctx.device),
                         train_tuples=len(train_set), val_tuples=len(val_set) if val_set else 0, data=data,
                         resumed_from_step=start, precision=run.precision.to_dict())
    _wrap(cfg, ctx, run)
    if ctx.main:
        print(f"{cfg.preset}: networks in {run.precision.name}{', channels_last' if run.precision.channels_last else ''} "
              f"({run.precision.reason})", file=sys.stderr)
    events = EventLog(folder, first_step=start + 1) if (ctx.main and cfg.tensorboard) else None
    try:
        result.step = _steps(cfg, ctx, run, train_set, val_set, folder, stop, events, data, start, end, steps_per_epoch, result)
    finally:
        if events is not None:
            events.close()
    result.seconds = time.perf_counter() - t_start
    if ctx.main:
        print(f"wrote {CHECKPOINT}, config.json, log.jsonl and loss_curves.png to {out}/ (step {result.step}/{cfg.steps}); "
              f"{describe_validation(result.val)}")
    return result


def _steps(cfg: TrainConfig, ctx: _Dist, run: _Optimisation, train_set, val_set, folder: OwnedFolder | None,
           stop: Interruptible, events: EventLog | None, data: dict, start: int, end: int, steps_per_epoch: int,
           result: TrainResult) -> int:
    """The optimisation from step ``start`` to ``end``, with its logging, validation, pictures and
    checkpoints; the last step done (``end``). Ctrl-C checkpoints and raises :class:`Interrupted`."""
    from tqdm import tqdm

    offsets = tuple(train_set.offsets)
    log_path, ckpt_path = Path(cfg.out) / "log.jsonl", Path(cfg.out) / CHECKPOINT

    def save(step_done: int):
        if ctx.main:
            folder.write_bytes(CHECKPOINT, checkpoint_bytes(
                step=step_done, model=run.model.state_dict(), optimizer=run.opt.state_dict(), scheduler=run.sched.state_dict(),
                config=json.dumps(config_to_dict(cfg)), data=json.dumps(data), world_size=ctx.world))
            plot_loss_curves(read_log(log_path), folder=folder)
        ctx.barrier()

    def log(record: dict):
        if ctx.main:
            folder.append_text("log.jsonl", json.dumps(record) + "\n")
        if events is not None:
            events.scalars(record["step"], {k: v for k, v in record.items() if k in ("loss", "val", "lr", "steps_per_s")})
            events.flush()

    panel_item = None
    if events is not None and cfg.image_every:
        panel_set = val_set if val_set is not None else train_set
        with torch.random.fork_rng(devices=[]):  # an item's augmentation must not move the training RNG
            panel_item = panel_set[len(panel_set) // 2]
    run.model.train()
    bar = tqdm(total=cfg.steps, initial=start, disable=not (ctx.main and cfg.progress), dynamic_ncols=True, desc=cfg.preset)
    step, t_log, n_log = start, time.perf_counter(), 0
    sums: dict[str, float] = {}
    while step < end:
        epoch, batches = _epoch_batches(cfg, ctx, len(train_set), step, end, steps_per_epoch)
        loader = DataLoader(SeededItems(train_set, cfg.seed, epoch, cfg.seed_scheme), batch_sampler=batches, num_workers=cfg.num_workers,
                            pin_memory=ctx.device.type == "cuda", generator=torch.Generator().manual_seed(cfg.seed),
                            persistent_workers=False, worker_init_fn=ignore_interrupts)
        for batch in loader:
            vals = _train_step(run, to_device(batch, ctx.device), cfg.weights, offsets, step)
            step += 1
            result.losses.append(vals["total"])
            for k, v in vals.items():
                sums[k] = sums.get(k, 0.0) + v
            n_log += 1
            bar.update(1)
            if step % cfg.log_every == 0 or step == end:
                now = time.perf_counter()
                rate = n_log / max(now - t_log, 1e-9)
                mean = ctx.mean({k: v / n_log for k, v in sums.items()})
                log({"step": step, "epoch": epoch, "lr": run.sched.get_last_lr()[0], "steps_per_s": rate,
                     "precision": run.precision.name, "loss": mean})
                bar.set_postfix({**_progress(mean), "steps/s": f"{rate:.2f}"})
                sums, n_log, t_log = {}, 0, now
            if val_set is not None and ctx.main and ((cfg.val_every and step % cfg.val_every == 0) or step == cfg.steps):
                result.val = validate(run.model, val_set, ctx.device, cfg.val_tuples, precision=run.precision)
                log({"step": step, "val": result.val})
            if panel_item is not None and (step % cfg.image_every == 0 or step == end):
                events.images(step, prediction_images(run.model, panel_item, ctx.device, run.precision))
            interrupted = _stop_requested(stop, ctx)
            if step % cfg.checkpoint_every == 0 or step == end or interrupted:
                save(step)
            if interrupted:
                bar.close()
                raise Interrupted(f"{cfg.out}: interrupted at step {step} of {cfg.steps}; {ckpt_path} holds it, --resume continues")
    bar.close()
    return step


def _progress(mean: dict[str, float]) -> dict[str, str]:
    """The loss on the progress bar: L_init and every term of :data:`colonorm.losses.TERMS` that has a label."""
    return {"L": f"{mean['total']:.4f}", **{t.progress: f"{mean[t.name]:.{t.digits}f}" for t in TERMS if t.progress}}


def _train_step(run: _Optimisation, batch: dict, weights: InitLossWeights, offsets: tuple[int, ...], step: int) -> dict[str, float]:
    """One optimiser step on ``batch``; the loss terms as floats. A non-finite L_init is a ``FloatingPointError``."""
    terms, _ = batch_loss(run.net, batch, weights, offsets, run.precision, run.loss_fn)
    if not torch.isfinite(terms.total):
        raise FloatingPointError(f"step {step}: L_init is {float(terms.total)} ({terms.as_floats()})")
    run.opt.zero_grad(set_to_none=True)
    terms.total.backward()
    run.opt.step()
    run.sched.step()
    return terms.as_floats()


def _stop_requested(stop: Interruptible, ctx: "_Dist") -> bool:
    """Whether any process of the job was interrupted (all of them stop at the same step)."""
    if ctx.world == 1:
        return stop.requested
    flag = torch.tensor([1.0 if stop.requested else 0.0], device=ctx.device)
    dist.all_reduce(flag)
    return bool(flag.item() > 0)


def main(argv: list[str] | None = None) -> None:
    """``python -m colonorm.train`` (also under ``torchrun``)."""
    with one_line_errors("colonorm.train"):
        train_nd(config_from_cli(argv, "colonorm.train"))


if __name__ == "__main__":
    main()
