"""TensorBoard event files of a training run: ``tensorboard --logdir runs/`` shows it while it trains.

Each invocation of ``train-nd`` / ``train-nr`` writes one event file under ``OUT/tensorboard/<OUT's name>/``
(:func:`run_folder`: TensorBoard names the run after its output folder). Scalars: every loss term, the
learning rate, steps/s and the validation metrics (the number of validation images stays in ``log.jsonl``, it
is no curve). Images (:func:`prediction_images`, as Monodepth2 logs them): for a fixed validation tuple the
target, the ground-truth depth, the predicted depth at every scale (NR: every refinement step), the normals
and the relative depth error, each labelled and with its colour bar. The records are TensorBoard's own (the
``tensorboard`` package's record writer and protocol buffers, ``torch.utils.tensorboard``'s summaries); the
file is opened here rather than by ``SummaryWriter`` so that its name is known before it is written: the run
folder's manifest records it first (:meth:`colonorm.files.OwnedFolder.claim`), as for every other file of a
run. A resumed run marks its first step as a restart (TensorBoard's purge), so the steps redone after the
checkpoint replace those the interrupted invocation logged.
"""

from __future__ import annotations

import itertools
import os
import socket
import time

import numpy as np
import torch

SUBFOLDER = "tensorboard"
NOT_CURVES = ("n_images",)
"""Keys of the logged records that are counts, not curves: left out of the scalars."""
_COUNTER = itertools.count()


class EventLog:
    """An append-only TensorBoard event file inside an :class:`colonorm.files.OwnedFolder` (main process only)."""

    def __init__(self, folder, first_step: int = 1):
        """``first_step``: the first step this invocation logs (a resumed run's checkpoint step + 1)."""
        from tensorboard.compat.proto.event_pb2 import Event, SessionLog
        from tensorboard.summary.writer.record_writer import RecordWriter

        self._Event = Event
        while True:
            name = (f"{run_folder(folder.path)}/events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}."
                    f"{next(_COUNTER)}.colonorm")
            if not (folder.path / name).exists():
                break
        self.path = folder.claim(name)
        self._writer = RecordWriter(open(self.path, "xb"))
        self._write(Event(wall_time=time.time(), file_version="brain.Event:2"))
        # TensorBoard hides the events at or after a restart's step in earlier files; it ignores the first
        # restart of a run, so every file starts with one (a fresh run's at its first step)
        self._write(Event(wall_time=time.time(), step=max(int(first_step), 0),
                          session_log=SessionLog(status=SessionLog.START)))
        self.flush()

    def _write(self, event) -> None:
        self._writer.write(event.SerializeToString())

    def scalars(self, step: int, values: dict[str, float], prefix: str = "") -> None:
        """One scalar per finite value of ``values`` (nested dicts become ``a/b`` tags)."""
        from tensorboard.compat.proto.summary_pb2 import Summary

        flat = {}

        def walk(d, pre):
            for k, v in d.items():
                tag = f"{pre}/{k}" if pre else str(k)
                if k in NOT_CURVES:
                    continue
                if isinstance(v, dict):
                    walk(v, tag)
                elif isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v):
                    flat[tag] = float(v)

        walk(values, prefix)
        if flat:
            summary = Summary(value=[Summary.Value(tag=t, simple_value=v) for t, v in flat.items()])
            self._write(self._Event(wall_time=time.time(), step=int(step), summary=summary))

    def image(self, step: int, tag: str, picture: np.ndarray) -> None:
        """An ``(H, W, 3)`` uint8 picture."""
        from torch.utils.tensorboard.summary import image

        summary = image(tag, torch.from_numpy(np.ascontiguousarray(picture)), dataformats="HWC")
        self._write(self._Event(wall_time=time.time(), step=int(step), summary=summary))

    def images(self, step: int, pictures: dict[str, np.ndarray], prefix: str = "val") -> None:
        """Each ``(H, W, 3)`` uint8 picture of ``pictures`` as the image ``<prefix>/<key>``."""
        for key, picture in pictures.items():
            self.image(step, f"{prefix}/{key}", picture)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        if not self._writer.closed:
            self._writer.close()


def run_folder(out) -> str:
    """Where a run's event files go inside its folder ``out``: ``tensorboard/<out's name>``, so that
    TensorBoard names the run after its output folder (``tensorboard --logdir OUT/tensorboard``, or
    ``--logdir runs/`` over many runs)."""
    from pathlib import Path

    return f"{SUBFOLDER}/{Path(out).resolve().name or 'run'}"


def _tables() -> tuple[np.ndarray, np.ndarray]:
    import matplotlib

    from colonorm.layout import drawing as pic

    return pic.lut(matplotlib.colormaps[pic.DEPTH_CMAP]), pic.lut(matplotlib.colormaps[pic.ERROR_CMAP])


def _full_size(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    a = np.asarray(a, dtype=np.float32)
    return a if a.shape[:2] == tuple(shape) else cv2.resize(a, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)


def prediction_images(rgb: np.ndarray, depths: list[tuple[str, np.ndarray]], normals: np.ndarray | None = None,
                      gt_mm: np.ndarray | None = None, valid: np.ndarray | None = None,
                      max_rel_error: float | None = None, error_of: int = 0) -> dict[str, np.ndarray]:
    """TensorBoard images ``{tag: (H, W', 3) uint8}`` of one prediction, as Monodepth2 logs its own:

    * ``target``: the target image ``rgb`` ``(H, W, 3)`` in [0, 1];
    * ``depth_gt``: the ground truth ``gt_mm`` (when given), with its colour bar in mm;
    * ``depth_<name>`` for each ``(name, depth)`` of ``depths`` (e.g. every scale, every refinement step; a
      coarser one upsampled to H x W, nearest), median-scaled to the ground truth when there is one, with its
      colour bar: every depth image on the ground truth's scale (the first depth's without one);
    * ``normals``: ``(H, W, 3)`` camera-frame normals as ``(n + 1) / 2``, with the key in a corner;
    * ``error``: ``|s D - D_gt| / D_gt`` of ``depths[error_of]`` after median scaling, 0 to ``max_rel_error``
      (:data:`colonorm.layout.drawing.ERROR_MAX`), with its colour bar; black where the ground truth is invalid.

    Colours and labels: :mod:`colonorm.layout.drawing`."""
    from colonorm.layout import drawing as pic

    top_err = pic.ERROR_MAX if max_rel_error is None else max_rel_error
    depth_table, error_table = _tables()
    h, w = rgb.shape[:2]
    images = {"target": pic.label((np.clip(rgb, 0.0, 1.0) * 255).astype(np.uint8), "target")}
    ok = None
    if gt_mm is not None:
        ok = (gt_mm > 0) & np.isfinite(gt_mm) & (valid if valid is not None else True)
        ok = ok if ok.any() else None
    full = [(name, _full_size(d, (h, w))) for name, d in depths]
    scales = [float(np.median(gt_mm[ok]) / max(float(np.median(d[ok])), 1e-12)) if ok is not None else 1.0 for _, d in full]
    top = pic.depth_top(gt_mm, ok) if ok is not None else pic.depth_top(full[0][1])
    bar = pic.depth_bar(h, depth_table, top)
    if ok is not None:
        images["depth_gt"] = pic.row([pic.label(pic.coloured(pic.depth_unit(gt_mm, top), depth_table, ok), "gt depth"), bar], 0)
    for (name, d), s in zip(full, scales):
        text = f"{name}" + (" scaled" if ok is not None else "")
        images[f"depth_{name}"] = pic.row([pic.label(pic.coloured(pic.depth_unit(s * d, top), depth_table), text), bar], 0)
    if normals is not None:
        images["normals"] = pic.label(pic.key_corner(pic.normals_rgb(normals)), "normals")
    if ok is not None:
        d = full[error_of][1]
        err = np.where(ok, np.abs(scales[error_of] * d - gt_mm) / np.where(ok, gt_mm, 1.0), 0.0)
        tile = pic.coloured(err / top_err, error_table, ok)
        text = f"rel err {float(err[ok].mean()):.3f}"
        images["error"] = pic.row([pic.label(tile, text), pic.error_bar(h, error_table, top_err)], 0)
    return images
