"""TensorBoard event files of a training run: ``tensorboard --logdir runs/`` shows it while it trains.

Each invocation of ``train-nd`` / ``train-nr`` writes one event file under ``OUT/tensorboard/`` (scalars:
every loss term, the learning rate, steps/s and the validation metrics; images: a panel of target, depth,
normals and depth error for a fixed validation tuple). The records are TensorBoard's own (the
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
_COUNTER = itertools.count()


class EventLog:
    """An append-only TensorBoard event file inside an :class:`colonorm.files.OwnedFolder` (main process only)."""

    def __init__(self, folder, first_step: int = 1):
        """``first_step``: the first step this invocation logs (a resumed run's checkpoint step + 1)."""
        from tensorboard.compat.proto.event_pb2 import Event, SessionLog
        from tensorboard.summary.writer.record_writer import RecordWriter

        self._Event = Event
        while True:
            name = (f"{SUBFOLDER}/events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}."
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

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        if not self._writer.closed:
            self._writer.close()


def _colour(values: np.ndarray, vmin: float, vmax: float, cmap: str, valid: np.ndarray | None = None) -> np.ndarray:
    import matplotlib

    x = np.clip((values - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
    rgb = (matplotlib.colormaps[cmap](x)[..., :3] * 255).astype(np.uint8)
    if valid is not None:
        rgb[~valid] = 0
    return rgb


def depth_panel(rgb: np.ndarray, depth_mm: np.ndarray, normals: np.ndarray | None = None, gt_mm: np.ndarray | None = None,
                valid: np.ndarray | None = None, max_rel_error: float = 0.5) -> np.ndarray:
    """One picture of a prediction, tiles side by side: the target ``(H, W, 3)`` in [0, 1]; the depth ``(H, W)``
    (turbo, near = red, over its 2-98 % range); the normals ``(H, W, 3)`` as ``(n + 1) / 2`` (camera frame);
    and with ``gt_mm`` the relative error ``|s D - D_gt| / D_gt`` after median scaling (magma, 0 to
    ``max_rel_error``; black where the ground truth is invalid)."""
    tiles = [(np.clip(rgb, 0.0, 1.0) * 255).astype(np.uint8)]
    lo, hi = np.percentile(depth_mm, [2, 98])
    tiles.append(_colour(-depth_mm, -hi, -lo, "turbo"))
    if normals is not None:
        tiles.append((np.clip((normals + 1.0) / 2.0, 0.0, 1.0) * 255).astype(np.uint8))
    if gt_mm is not None:
        ok = (gt_mm > 0) & np.isfinite(gt_mm) & (valid if valid is not None else True)
        if ok.any():
            scale = np.median(gt_mm[ok]) / max(float(np.median(depth_mm[ok])), 1e-12)
            err = np.where(ok, np.abs(scale * depth_mm - gt_mm) / np.where(ok, gt_mm, 1.0), 0.0)
            tiles.append(_colour(err, 0.0, max_rel_error, "magma", ok))
    gap = np.full((tiles[0].shape[0], 2, 3), 255, np.uint8)
    out = [tiles[0]]
    for t in tiles[1:]:
        out += [gap, t]
    return np.concatenate(out, 1)
