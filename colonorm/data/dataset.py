"""A torch Dataset of frame tuples (a target and its sources at offsets -k and +k) for self-supervision.

Each item is a dict of tensors in the project's conventions (S = 2 sources, H x W the view's size):

| key | shape, dtype | content |
|---|---|---|
| ``rgb`` | (3, H, W) float32 | target colour in [0, 1] (linear, see Colour below; above 1 where a gain was divided out), not augmented (for the losses) |
| ``rgb_aug`` | (3, H, W) float32 | target colour after colour augmentation (for the networks) |
| ``src_rgb``, ``src_rgb_aug`` | (S, 3, H, W) float32 | the sources, same augmentation as the target |
| ``K`` | (3, 3) float32 | pinhole intrinsics in pixels of this resolution (a batch gives (B, 3, 3)) |
| ``fov_mask`` | (1, H, W) bool | pixels inside the camera's field of view |
| ``depth_mm``, ``depth_valid`` | (1, H, W) float32 / bool | target z-depth (0 where invalid or without ground truth) |
| ``normals_cam``, ``normals_valid`` | (3, H, W) float32 / (1, H, W) bool | target unit normals, camera frame |
| ``occlusion``, ``specular`` | (1, H, W) bool | target masks (all False where absent) |
| ``tissue`` | (1, H, W) bool | the first surface hit is tissue (all True without an object-id mask: no other shapes) |
| ``world_T_cam`` | (4, 4) float32 | target pose, camera to world, mm (identity without poses) |
| ``src_world_T_cam``, ``src_T_tgt`` | (S, 4, 4) float32 | source poses; target-to-source transforms |
| ``has_gt``, ``has_pose``, ``has_specular`` | () bool | what the ground-truth entries hold |
| ``view_type``, ``view_type_id`` | str / () int64 | 'barrel', 'enface', 'transition' or 'unknown'; its index in VIEW_TYPES |
| ``sequence``, ``frame``, ``src_frames`` | str / () int64 / (S,) int64 | where the tuple comes from |

Colour: each sequence's frames are linearised by its ``color_encoding`` (meta.json: the sRGB, gamma or
table curve simlab wrote) before anything sees them, so the light field compares radiance with radiance
(``linearize``); a sequence of unknown encoding (real C3VD, clinical video) is read by ``unknown_encoding``,
'linear' by default: the values as stored, as the paper reads C3VD. ``gain_normalize`` (off by default,
as in the paper) divides each frame by the exposure gain recorded with it (``sensor_frames.jsonl``).

Sources are ``k`` frames away on both sides: near-static neighbours carry no parallax and break
self-supervision, so ``k`` is configurable. Targets are the frames with both sources present.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from colonorm.data.c3vd import VIEW_TYPES, DataError, Sequence, open_sequence
from colonorm.data.regrid import View
from colonorm.layout.meta import linearize_color
from colonorm.layout.poses import relative_pose
from colonorm.configs import TupleConfig, UNKNOWN_ENCODINGS  # noqa: F401  (defined there, torch-free)


class ColourReading:
    """How the colour of one source's frames is read (see the module docstring): its curve (meta.json's
    ``color_encoding``, ``unknown`` for real C3VD and video) decoded when ``linearize``, ``unknown`` frames
    read by ``unknown_encoding``, and with ``gain_normalize`` each frame divided by its recorded gain."""

    def __init__(self, source, linearize: bool = True, unknown_encoding: str = "linear", gain_normalize: bool = False):
        self.response = getattr(source, "response", None) or {"curve": getattr(source, "color_encoding", "unknown")}
        self.linearize, self.unknown_encoding = linearize, unknown_encoding
        self.gains = source.frame_gains() if gain_normalize and hasattr(source, "frame_gains") else None
        curve = self.response["curve"] if self.response["curve"] != "unknown" else unknown_encoding
        self.identity = (not linearize or curve == "linear") and self.gains is None

    def apply(self, frame, index: int):
        """``frame`` (number ``index``) with its colour linearised (and divided by its gain); the same frame when
        nothing changes."""
        if self.identity:
            return frame
        rgb = frame.rgb
        if self.linearize:
            rgb = linearize_color(rgb, self.response, self.unknown_encoding)
        if self.gains is not None:
            rgb = (rgb / np.float32(self.gains[index])).astype(np.float32)
        return dataclasses.replace(frame, rgb=rgb)


def color_jitter(images: torch.Tensor, brightness: float, contrast: float, saturation: float, hue: float) -> torch.Tensor:
    """Monodepth2's colour augmentation with given factors, the same for all images ``(N, 3, H, W)`` in [0, 1].

    brightness: ``x * b``; contrast: blend with the image's mean grey by ``c``; saturation: blend with
    the pixel's grey by ``s``; hue: rotation by ``hue`` turns (HSV). Each step is clamped to [0, 1], as
    torchvision's ``ColorJitter`` (which Monodepth2 uses) does with these factors.
    """
    import kornia

    brightness, contrast, saturation, hue = (float(f) for f in (brightness, contrast, saturation, hue))
    x = (images * brightness).clamp(0, 1)
    grey = kornia.color.rgb_to_grayscale(x)
    x = ((x - grey.mean(dim=(-3, -2, -1), keepdim=True)) * contrast + grey.mean(dim=(-3, -2, -1), keepdim=True)).clamp(0, 1)
    grey = kornia.color.rgb_to_grayscale(x)
    x = (grey + saturation * (x - grey)).clamp(0, 1)  # as torchvision's adjust_saturation (not HSV scaling)
    if hue != 0:
        x = kornia.enhance.adjust_hue(x, hue * 2 * math.pi).clamp(0, 1)
    return x


def _as_sources(sources) -> list:
    if isinstance(sources, (str, Path)) or hasattr(sources, "read_frame"):
        sources = [sources]
    out = []
    for s in sources:
        out.append(open_sequence(s) if isinstance(s, (str, Path)) else s)
    return out


class FrameTupleDataset(Dataset):
    """Frame tuples from one or more sequences (paths, :class:`Sequence` or :class:`VideoSequence`).

    Each source needs ``name``, ``camera``, ``view_types``, ``world_T_cam`` (or None), ``__len__``
    and ``read_frame(index, gt)``. See the module docstring for the items.
    """

    def __init__(self, sources, cfg: TupleConfig = TupleConfig()):
        self.cfg = cfg
        self.sources = _as_sources(sources)
        if not self.sources:
            raise DataError("sources: expected at least one sequence, got none")
        self.views = [View(s.camera, cfg.view) for s in self.sources]
        self.colours = [ColourReading(s, cfg.linearize, cfg.unknown_encoding, cfg.gain_normalize) for s in self.sources]
        self.index = [(j, i) for j, s in enumerate(self.sources) for i in range(cfg.k, len(s) - cfg.k)]
        if not self.index:
            lens = ", ".join(f"{s.name}: {len(s)}" for s in self.sources)
            raise DataError(f"k={cfg.k}: no frame has sources at -{cfg.k} and +{cfg.k} (frames per sequence: {lens})")
        self.offsets = (-cfg.k, cfg.k)

    @classmethod
    def from_folds(cls, folds, fold: int, split: str, data_root: str | Path, cfg: TupleConfig = TupleConfig()) -> "FrameTupleDataset":
        """The ``'train'`` or ``'test'`` sequences of ``fold`` (a :class:`Folds` or the path of its JSON)."""
        from colonorm.data.folds import load_folds

        folds = load_folds(folds) if isinstance(folds, (str, Path)) else folds
        return cls([Path(data_root) / name for name in folds.split(fold, split)], cfg)

    @property
    def cameras(self):
        """The output pinhole camera of each sequence."""
        return [v.camera for v in self.views]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, item: int) -> dict:
        j, i = self.index[item]
        seq, view, cfg = self.sources[j], self.views[j], self.cfg
        colour = self.colours[j]
        tgt = view.apply(colour.apply(seq.read_frame(i, gt=cfg.ground_truth), i))
        srcs = [view.apply(colour.apply(seq.read_frame(i + o, gt=False), i + o)) for o in self.offsets]
        H, W = tgt.rgb.shape[:2]

        rgb = torch.from_numpy(np.stack([tgt.rgb] + [s.rgb for s in srcs])).permute(0, 3, 1, 2).contiguous()
        aug = rgb
        if cfg.augment and float(torch.rand(())) < cfg.jitter_prob:
            b, c, s, h = cfg.jitter
            r = torch.rand(4).tolist()
            aug = color_jitter(rgb, 1 + b * (2 * r[0] - 1), 1 + c * (2 * r[1] - 1), 1 + s * (2 * r[2] - 1), h * (2 * r[3] - 1))

        def mask(x):
            return torch.from_numpy(np.ascontiguousarray(x))[None] if x is not None else torch.zeros(1, H, W, dtype=torch.bool)

        has_gt = tgt.depth_mm is not None
        out = {
            "rgb": rgb[0], "rgb_aug": aug[0], "src_rgb": rgb[1:], "src_rgb_aug": aug[1:],
            "K": torch.from_numpy(view.camera.K.astype(np.float32)),
            "fov_mask": mask(tgt.fov_mask),
            "depth_mm": torch.from_numpy(tgt.depth_mm)[None] if has_gt else torch.zeros(1, H, W),
            "depth_valid": mask(tgt.depth_valid),
            "normals_cam": torch.from_numpy(tgt.normals_cam).permute(2, 0, 1).contiguous() if tgt.normals_cam is not None else torch.zeros(3, H, W),
            "normals_valid": mask(tgt.normals_valid),
            "occlusion": mask(tgt.occlusion),
            "specular": mask(tgt.specular),
            "tissue": mask(tgt.tissue) if tgt.tissue is not None else torch.ones(1, H, W, dtype=torch.bool),
            "has_gt": torch.tensor(has_gt),
            "has_specular": torch.tensor(tgt.specular is not None),
            "view_type": tgt.view_type if tgt.view_type in VIEW_TYPES else "unknown",
            "sequence": seq.name,
            "frame": torch.tensor(i, dtype=torch.int64),
            "src_frames": torch.tensor([i + o for o in self.offsets], dtype=torch.int64),
        }
        out["view_type_id"] = torch.tensor(VIEW_TYPES.index(out["view_type"]), dtype=torch.int64)
        poses = seq.world_T_cam
        if poses is not None and len(poses) == len(seq):
            T_t = poses[i]
            T_s = [poses[i + o] for o in self.offsets]
            out["world_T_cam"] = torch.from_numpy(T_t.astype(np.float32))
            out["src_world_T_cam"] = torch.from_numpy(np.stack(T_s).astype(np.float32))
            out["src_T_tgt"] = torch.from_numpy(np.stack([relative_pose(T_t, T) for T in T_s]).astype(np.float32))
            out["has_pose"] = torch.tensor(True)
        else:
            eye = torch.eye(4)
            out["world_T_cam"], out["src_world_T_cam"], out["src_T_tgt"] = eye, eye.repeat(2, 1, 1), eye.repeat(2, 1, 1)
            out["has_pose"] = torch.tensor(False)
        return out


__all__ = ["FrameTupleDataset", "Sequence", "TupleConfig", "color_jitter", "relative_pose"]
