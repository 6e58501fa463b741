"""Depth, normals and camera trajectory of a sequence or a video from a trained NormDepth / Monodepth2 checkpoint.

Writes, in the C3VD encodings (:mod:`colonorm.data.c3vd`), at the network's resolution:
``NNNN_depth.tiff`` (uint16, ``65535 z / 100 mm``), ``NNNN_normals.tiff`` (uint16 x3, camera frame,
facing the camera; a Monodepth2 checkpoint has no normal decoder, its normals are then those of the
predicted depth), ``pose.txt`` (``world_T_cam`` column-major, the first camera is the world frame,
later ones chain the predicted relative poses of consecutive frames), ``strip.png`` (colour, depth,
normals of a few frames) and ``predict.json`` (intrinsics of the output, checkpoint, frame list).
Depth is in mm up to the scale ambiguity of self-supervision. Every file is written atomically.

Safety: the output folder is locked while predict writes it, and every file is first recorded in its
``manifest.jsonl`` (:class:`colonorm.files.OwnedFolder`). An output folder that is the input, or that
holds any file predict did not write (a sequence's ground truth, a user's pose.txt), is refused before
anything is written; one that holds an earlier prediction needs ``--overwrite``, which removes only
what predict wrote there.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import cv2
import numpy as np
import torch
import tyro

from colonorm.data.video import open_frames
from colonorm.geometry import normals_from_depth
from colonorm.files import FolderError, OwnedFolder
from colonorm.layout import tiff_bytes
from colonorm.precision import choose_precision
from colonorm.run import Device, pick_device
from colonorm.models.io import load_checkpoint
from colonorm.commands import predict, predict_nr  # noqa: F401  (the commands; predict's work is run_predict)

if TYPE_CHECKING:  # pragma: no cover
    from colonorm.data.regrid import ViewConfig
    from colonorm.models import NormDepth, NormalDepthRefiner, RefineConfig
    from colonorm.precision import Precision

TOOL = "colonorm predict"

@dataclass
class PredictResult:
    """What :func:`predict` wrote."""

    out: Path
    frames: int
    width: int
    height: int
    K: list
    """Intrinsics of the written images (pixels)."""
    world_T_cam: np.ndarray
    """``(N, 4, 4)`` chained poses (mm)."""


def picture_strip(rgb: list[np.ndarray], depth_mm: list[np.ndarray], normals: list[np.ndarray]) -> np.ndarray:
    """uint8 RGB picture drawn as every picture of the lab is (:mod:`colonorm.layout.drawing`): one column per frame,
    rows colour, predicted depth (near = bright, over the frames' shared scale, its colour bar in mm on the right)
    and normals (with the key of their colours in the last frame's corner), each row labelled."""
    import matplotlib

    from colonorm.layout import drawing

    table = drawing.lut(matplotlib.colormaps[drawing.DEPTH_CMAP])
    top = drawing.depth_top(np.concatenate([np.ravel(d) for d in depth_mm]))
    colour = [np.round(255 * np.clip(np.asarray(c, dtype=np.float64), 0, 1)).astype(np.uint8) for c in rgb]
    depth = [drawing.coloured(drawing.depth_unit(d, top), table, valid=np.isfinite(d) & (d > 0)) for d in depth_mm]
    normal = [drawing.normals_rgb(n) for n in normals]
    normal[-1] = drawing.key_corner(normal[-1])
    rows = [drawing.row([drawing.label(colour[0], "colour"), *colour[1:]]),
            drawing.row([drawing.label(depth[0], "predicted depth"), *depth[1:]]),
            drawing.row([drawing.label(normal[0], "normals"), *normal[1:]])]
    h = rows[0].shape[0]
    bar = drawing.depth_bar(h, table, top)
    pad = np.zeros_like(bar)
    return np.concatenate([np.concatenate([r, b], 1) for r, b in zip(rows, (pad, bar, pad))], 0)


def open_output(out: Path, inputs: Path, overwrite: bool) -> OwnedFolder:
    """The locked output folder of a prediction, checked and (with ``overwrite``) cleared of an earlier
    prediction; :class:`colonorm.files.FolderError` when it is the input or holds files predict did not write."""
    out, inputs = Path(out), Path(inputs)
    if inputs.exists():
        o, i = out.resolve(), inputs.resolve()
        if o == i:
            raise FolderError(f"out: {out} is the input folder; predict never writes into its input (choose another --out)")
        if o.is_relative_to(i) or i.is_relative_to(o):
            raise FolderError(f"out: {out} {'is inside' if o.is_relative_to(i) else 'holds'} the input {inputs}; predict "
                              "writes only outside its input (choose another --out)")
    folder = OwnedFolder(out, TOOL).open()
    try:
        folder.refuse_foreign("predict writes only into an empty folder or one holding its own earlier prediction")
        if folder.manifest_tool not in (None, TOOL):
            raise FolderError(f"out: {out} was written by {folder.manifest_tool}, not {TOOL}; choose another folder")
        if folder.entries:
            if not overwrite:
                raise FolderError(f"out: {out} holds an earlier prediction; pass --overwrite to replace it (only files predict "
                                  "wrote are removed)")
            folder.remove_owned()
    except BaseException:
        folder.close()
        raise
    return folder


@torch.no_grad()
def run_predict(checkpoint: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="CHECKPOINT")],
                inputs: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SEQUENCE_OR_VIDEO")], out: Path, fx: float | None = None,
                fy: float | None = None, cx: float | None = None, cy: float | None = None, every: int = 1, count: int | None = None,
                batch_size: int = 8, device: Device = "auto", strip_frames: int = 6, overwrite: bool = False, amp: bool = True) -> PredictResult:
    """:func:`colonorm.commands.predict` (its arguments and help are there)."""
    from colonorm.data.regrid import View, ViewConfig

    dev = pick_device(device)
    model, cfg, step = load_checkpoint(checkpoint, dev)
    precision = choose_precision(dev, amp, amp, cfg.channels_last)
    precision.model(model)
    seq = open_frames(inputs, (fx, fy, cx, cy) if None not in (fx, fy, cx, cy) else None, every, count)
    view = View(seq.camera, ViewConfig(resolution=(cfg.width, cfg.height)))
    K1 = torch.from_numpy(view.camera.K.astype(np.float32))[None].to(dev)
    out = Path(out)
    n = len(seq)
    if n < 1:
        raise ValueError(f"{inputs}: no frames")
    with open_output(out, inputs, overwrite) as folder:
        return _predict_into(folder, model, cfg, step, seq, view, K1, dev, checkpoint, inputs, batch_size, strip_frames, precision)


def _predict_into(folder: OwnedFolder, model, cfg, step: int, seq, view, K1, dev, checkpoint, inputs, batch_size, strip_frames,
                  precision):
    from colonorm.layout import encode_depth, encode_normals, format_poses, frame_name

    out, n = folder.path, len(seq)

    from colonorm.data.dataset import ColourReading

    colour = ColourReading(seq, cfg.linearize, cfg.unknown_encoding, cfg.gain_normalize)  # as the network was trained

    def frame(i):
        return torch.from_numpy(np.ascontiguousarray(view.apply(colour.apply(seq.read_frame(i, gt=False), i)).rgb)).permute(2, 0, 1)

    shown = set(np.linspace(0, n - 1, min(n, strip_frames)).round().astype(int).tolist())
    pics = {"rgb": [], "depth": [], "normals": []}
    world_T_cam = [np.eye(4)]
    prev = None
    for start in range(0, n, batch_size):
        idx = list(range(start, min(n, start + batch_size)))
        imgs = torch.stack([frame(i) for i in idx]).to(dev)
        K = K1.repeat(len(idx), 1, 1)
        with precision.context():
            depth, normals = model.predict_depth(precision.images(imgs), K)
        d0 = depth[0]
        n0 = normals[0] if normals is not None else normals_from_depth(d0, K)
        # poses of consecutive pairs (i-1, i): src_T_tgt with the earlier frame as source = prev_T_cur
        seq_imgs = torch.cat([prev[None], imgs]) if prev is not None else imgs
        if len(seq_imgs) > 1:
            with precision.context():
                prev_T_cur = model.predict_pose(precision.images(seq_imgs[1:]), precision.images(seq_imgs[:-1]), -1)
            prev_T_cur = prev_T_cur.double().cpu().numpy()
            for T in prev_T_cur:
                world_T_cam.append(world_T_cam[-1] @ T)
        prev = imgs[-1]
        for j, i in enumerate(idx):
            d = d0[j, 0].float().cpu().numpy()
            nn_ = n0[j].permute(1, 2, 0).float().cpu().numpy()
            folder.write_many({frame_name(i, "depth"): tiff_bytes(encode_depth(d)),
                               frame_name(i, "normals"): tiff_bytes(encode_normals(nn_))})
            if i in shown:
                pics["rgb"].append(imgs[j].permute(1, 2, 0).cpu().numpy())
                pics["depth"].append(d)
                pics["normals"].append(nn_)
    poses = np.stack(world_T_cam)
    folder.write_text("pose.txt", format_poses(poses))
    strip = picture_strip(pics["rgb"], pics["depth"], pics["normals"])
    ok, png = cv2.imencode(".png", cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
    folder.write_bytes("strip.png", png.tobytes())
    K_list = view.camera.K.tolist()
    info = {"checkpoint": str(checkpoint), "checkpoint_step": step, "preset": cfg.preset, "inputs": str(inputs), "frames": n,
            "intrinsics": view.camera.to_meta(),  # meta.json's intrinsics entry (colonorm.layout)
            "normals": "predicted" if model.has_normals else "from predicted depth",
            "precision": precision.to_dict(),
            "units": "mm; OpenCV camera frame; z-depth; pose.txt world_T_cam column-major, world = first camera"}
    folder.write_text("predict.json", json.dumps(info, indent=2) + "\n")
    return PredictResult(out=out, frames=n, width=cfg.width, height=cfg.height, K=K_list, world_T_cam=poses)


@dataclass
class NRPredictor:
    """A train-nr model loaded once, ready to predict sequences (:func:`load_nr_predictor`)."""

    model: Path
    iterations: int
    refiner: NormalDepthRefiner
    cfg: RefineConfig
    """The refiner's config with ``iterations``."""
    init: str
    """'flat' or 'normdepth:CKPT', as the model was trained."""
    nd: NormDepth | None
    view_cfg: ViewConfig
    precision: Precision
    device: torch.device = torch.device("cpu")
    colour: dict = field(default_factory=lambda: {"linearize": False, "unknown_encoding": "linear", "gain_normalize": False})
    """How the training read colour (:class:`colonorm.data.dataset.ColourReading`); runs saved before it: as stored."""

    @torch.no_grad()
    def predict(self, sequence: Path, out: Path, overwrite: bool = False) -> Path:
        """Write float32 ``NNNN_depth.tiff`` (mm, in the NR training's view) and ``predict.json`` of every
        frame of ``sequence`` into ``out``; returns ``out``."""
        from colonorm.data import open_sequence
        from colonorm.data.regrid import View
        from colonorm.layout import frame_name
        from colonorm.models.refine import refine

        from colonorm.data.dataset import ColourReading

        seq = open_sequence(sequence)
        colour = ColourReading(seq, **self.colour)
        view = View(seq.camera, self.view_cfg)
        dev = self.device
        K = torch.from_numpy(view.camera.K.astype(np.float32))[None].to(dev)
        precision, refiner = self.precision, self.refiner
        with open_output(Path(out), Path(sequence), overwrite) as folder:
            for i in range(len(seq)):
                f = view.apply(colour.apply(seq.read_frame(i, gt=False), i))
                rgb = torch.from_numpy(np.ascontiguousarray(f.rgb)).permute(2, 0, 1)[None].to(dev)
                mask = torch.from_numpy(np.ascontiguousarray(f.fov_mask))[None, None].to(dev) if f.fov_mask is not None else None
                d0 = n0 = None
                if self.nd is not None:
                    with precision.context():
                        d, n = self.nd.predict_depth(precision.images(rgb), K)
                    d0, n0 = d[0], (n[0] if n else None)
                depth = refine(rgb, K, refiner.normal_net, refiner.integrator, self.cfg, mask=mask, depth=d0, normals=n0,
                               precision=precision).depth
                folder.write_bytes(frame_name(i, "depth"), tiff_bytes(depth[0, 0].float().cpu().numpy().astype(np.float32)))
            info = {"model": str(self.model), "iterations": self.iterations, "init": self.init, "light": refiner.light.to_dict(),
                    "precision": precision.to_dict(), "intrinsics": view.camera.to_meta(), "frames": len(seq),
                    "units": "mm; OpenCV camera frame; z-depth in the intrinsics' view"}
            folder.write_text("predict.json", json.dumps(info, indent=2) + "\n")
            return folder.path


def load_nr_predictor(model: Path, iterations: int = 1, amp: bool = True, device: Device = "cpu") -> NRPredictor:
    """Load a train-nr model (and the NormDepth checkpoint it was initialised from, ``--init normdepth:CKPT``;
    or a flat init) to refine with ``iterations`` x NR in its training's view. A missing ND checkpoint is a
    ``FileNotFoundError``, an init that cannot be reproduced a ``ValueError``."""
    import dataclasses

    from colonorm.data.regrid import ViewConfig
    from colonorm.models.io import load_refiner, load_refiner_file

    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations: expected an integer >= 1, got {iterations!r}")
    dev = pick_device(device)
    run = load_refiner_file(model)["config"]
    init = str(run.get("init", "flat"))
    nd = None
    precision = choose_precision(dev, amp, amp, True)
    if init.startswith("normdepth:"):
        nd_path = Path(init.split(":", 1)[1])
        if not nd_path.is_file():
            raise FileNotFoundError(f"{model}: its ND init checkpoint {nd_path} does not exist")
        nd = load_checkpoint(nd_path, dev)[0]
        precision.model(nd)
    elif init != "flat":
        raise ValueError(f"{model}: init {init!r} cannot be reproduced here (expected 'flat' or 'normdepth:CKPT')")
    refiner = load_refiner(model, dev).eval()
    precision.model(refiner)
    v = dict(run["tuples"]["view"])
    view_cfg = ViewConfig(resolution=tuple(v["resolution"]) if v.get("resolution") else None, fov_deg=v["fov_deg"],
                          crop=tuple(v["crop"]) if v.get("crop") else None, depth_mode=v["depth_mode"])
    t = run["tuples"]
    colour = {"linearize": bool(t.get("linearize", False)), "unknown_encoding": t.get("unknown_encoding", "linear"),
              "gain_normalize": bool(t.get("gain_normalize", False))}
    return NRPredictor(Path(model), iterations, refiner, dataclasses.replace(refiner.cfg, iterations=iterations), init, nd,
                       view_cfg, precision, dev, colour)


