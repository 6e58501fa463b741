"""Ground-truth-free frames from clinical video files (no depth, normals or poses).

:func:`read_video` samples frames (every N-th, or N spread evenly), finds the black border from the
per-pixel maximum of the grey level (luma) over the sampled frames (threshold, holes filled, largest bright region kept, so
text overlays in the border do not count), crops to its bounding box and optionally resizes. The
user gives the pinhole intrinsics at the video's own resolution; the crop moves the principal point
(``cx -> cx - x0``) and resizing scales them with the pixel-centre convention of
:mod:`colonorm.layout.cameras`. The result serves :class:`colonorm.data.FrameTupleDataset` like a sequence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from colonorm.layout.cameras import PinholeCamera
from colonorm.data.c3vd import DataError, Frame, open_sequence


VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".mpg", ".mpeg", ".wmv", ".m4v")


@dataclass(frozen=True)
class VideoConfig:
    """How a clinical video is sampled, cropped and scaled; intrinsics in pixels of the original video."""

    fx: float
    """Focal length along x in pixels of the original video."""
    fy: float
    """Focal length along y in pixels of the original video."""
    cx: float
    """Principal point x in pixels of the original video (pixel centres at integers)."""
    cy: float
    """Principal point y in pixels of the original video."""
    every: int = 1
    """Keep every N-th frame (ignored when count is given)."""
    count: int | None = None
    """Keep this many frames spread evenly over the video instead."""
    crop_border: bool = True
    """Detect the black border and crop it away."""
    border_threshold: int = 20
    """A pixel is content when its grey level (luma, 0-255) exceeds this in at least one sampled frame. Luma,
    not the brightest channel: lossy codecs bleed colour (chroma subsampling) into the black border."""
    resolution: tuple[int, int] | None = None
    """Output (width, height); None keeps the cropped size."""

    def __post_init__(self):
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive focal length in pixels, got {v!r}")
        for name in ("cx", "cy"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"{name}: expected a finite principal point in pixels, got {v!r}")
        if not (isinstance(self.every, int) and self.every >= 1):
            raise ValueError(f"every: expected an integer >= 1, got {self.every!r}")
        if self.count is not None and not (isinstance(self.count, int) and self.count >= 1):
            raise ValueError(f"count: expected an integer >= 1, got {self.count!r}")
        if not 0 <= self.border_threshold < 255:
            raise ValueError(f"border_threshold: expected 0..254, got {self.border_threshold}")
        if self.resolution is not None and (len(self.resolution) != 2 or min(self.resolution) < 2):
            raise ValueError(f"resolution: expected (width, height) >= 2, got {self.resolution}")


class VideoSequence:
    """Sampled, cropped frames of one video, held in memory as 8-bit RGB; no ground truth.

    Attributes: ``name``, ``camera`` (:class:`PinholeCamera` of the output frames), ``crop``
    ``(x0, y0, width, height)`` in the original video, ``source_frames`` (the video frame number of
    each kept frame), ``fps``, ``world_T_cam`` (None), ``view_types`` (all 'unknown').
    """

    def __init__(self, name, frames, camera, crop, fov_mask, source_frames, fps):
        self.name = name
        self.frames = frames
        self.camera = camera
        self.crop = crop
        self._fov = fov_mask
        self.source_frames = tuple(source_frames)
        self.fps = fps
        self.world_T_cam = None
        self.view_types = ("unknown",) * len(frames)
        self.color_encoding = "unknown"
        self.kinds = ("color",)

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return f"VideoSequence({self.name!r}, {len(self)} frames, {self.camera.width}x{self.camera.height})"

    def fov_mask(self) -> np.ndarray:
        """(H, W) bool: pixels inside the bright region found when the border was detected."""
        return self._fov

    def read_frame(self, index: int, gt: bool = False) -> Frame:
        """Frame ``index`` (colour and field-of-view mask only; ``gt`` is ignored: there is none)."""
        if not 0 <= index < len(self.frames):
            raise IndexError(f"{self.name}: frame {index} out of range (0..{len(self.frames) - 1})")
        return Frame(index=index, rgb=self.frames[index].astype(np.float32) / np.float32(255.0), fov_mask=self._fov)


def _open(path: Path) -> cv2.VideoCapture:
    if not path.is_file():
        raise DataError(f"{path}: missing")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise DataError(f"{path.name}: cannot open as a video (unsupported container or codec)")
    return cap


def _count_frames(path: Path) -> int:
    """Frames in the file, by grabbing them all (CAP_PROP_FRAME_COUNT is an estimate for many containers)."""
    cap = _open(path)
    try:
        n = 0
        while cap.grab():
            n += 1
        return n
    finally:
        cap.release()


def _frames(path: Path, keep):
    """Yield (number, BGR frame) for the frames where ``keep(number)``; decodes only those."""
    cap = _open(path)
    try:
        i = 0
        while cap.grab():
            if keep(i):
                ok, img = cap.retrieve()
                if not ok:
                    raise DataError(f"{path.name}: frame {i} could not be decoded")
                yield i, img
            i += 1
    finally:
        cap.release()


def detect_border(max_image: np.ndarray, threshold: int = 20) -> tuple[tuple[int, int, int, int], np.ndarray]:
    """Bounding box ``(x0, y0, w, h)`` and mask ``(H, W)`` of the content in a per-pixel max image ``(H, W)`` uint8.

    Content: brighter than ``threshold``, with enclosed dark holes filled (a dark lumen), keeping only
    the largest connected region (text overlays in the border are dropped).
    """
    fg = (max_image > threshold).astype(np.uint8)
    if not fg.any():
        raise DataError(f"all sampled frames are black (no pixel brighter than {threshold})")
    # fill holes: background components not touching the image border are content
    n_bg, lab_bg = cv2.connectedComponents(1 - fg, connectivity=4)
    edge = np.unique(np.concatenate([lab_bg[0], lab_bg[-1], lab_bg[:, 0], lab_bg[:, -1]]))
    outside = np.isin(lab_bg, edge[edge > 0]) & (fg == 0)
    filled = (~outside).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(filled, connectivity=8)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x0, y0, w, h = (int(stats[best, c]) for c in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
    return (x0, y0, w, h), lab == best


def read_video(path: str | Path, cfg: VideoConfig, progress: bool = False) -> VideoSequence:
    """Sample, crop and scale a clinical video (see the module docstring); frames are kept in memory."""
    from tqdm import tqdm

    path = Path(path)
    cap = _open(path)
    W, H = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    cap.release()
    if not (-0.5 <= cfg.cx <= W - 0.5 and -0.5 <= cfg.cy <= H - 0.5):
        raise DataError(f"{path.name}: principal point ({cfg.cx}, {cfg.cy}) lies outside the {W}x{H} video "
                        "(intrinsics are in pixels of the original video)")
    if cfg.count is not None:
        n = _count_frames(path)
        if n == 0:
            raise DataError(f"{path.name}: no frames")
        wanted = set(np.unique(np.round(np.linspace(0, n - 1, min(cfg.count, n))).astype(int)).tolist())
        keep = wanted.__contains__
    else:
        def keep(i):
            return i % cfg.every == 0

    crop, fov = (0, 0, W, H), np.ones((H, W), dtype=bool)
    if cfg.crop_border:
        running = None
        for _, img in _frames(path, keep):
            m = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            running = m if running is None else np.maximum(running, m)
        if running is None:
            raise DataError(f"{path.name}: no frames")
        crop, fov = detect_border(running, cfg.border_threshold)
    x0, y0, w, h = crop
    camera = PinholeCamera(W, H, float(cfg.fx), float(cfg.fy), float(cfg.cx), float(cfg.cy)).cropped(x0, y0, w, h)
    fov = fov[y0:y0 + h, x0:x0 + w]
    size = tuple(cfg.resolution) if cfg.resolution is not None else (w, h)
    if size != (w, h):
        camera = camera.resized(*size)
        fov = cv2.resize(fov.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST_EXACT) > 0
    frames, numbers = [], []
    for i, img in tqdm(_frames(path, keep), desc=f"video {path.name}", unit="frame", disable=not progress):
        rgb = cv2.cvtColor(img[y0:y0 + h, x0:x0 + w], cv2.COLOR_BGR2RGB)
        if size != (w, h):
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if size[0] < w else cv2.INTER_LINEAR)
        frames.append(np.ascontiguousarray(rgb))
        numbers.append(i)
    if not frames:
        raise DataError(f"{path.name}: no frames")
    return VideoSequence(path.stem, frames, camera, crop, fov, numbers, fps)


def open_frames(path: str | Path, intrinsics: tuple[float, float, float, float] | None = None, every: int = 1,
                count: int | None = None, resolution: tuple[int, int] | None = None):
    """A sequence folder (:func:`colonorm.data.open_sequence`) or a video file (:func:`read_video`, which
    needs ``intrinsics`` = (fx, fy, cx, cy) in pixels of the video; ``every`` and ``count`` sample it,
    ``resolution`` resizes the cropped frames)."""
    path = Path(path)
    if path.is_dir():
        return open_sequence(path)
    if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
        if intrinsics is None:
            raise ValueError(f"{path}: a video needs the intrinsics of its frames (fx, fy, cx, cy in pixels of the video): "
                             "pass --fx --fy --cx --cy to predict, --video-intrinsics FX FY CX CY to train-nd")
        fx, fy, cx, cy = intrinsics
        return read_video(path, VideoConfig(fx=fx, fy=fy, cx=cx, cy=cy, every=every, count=count, resolution=resolution))
    if not path.exists():
        raise DataError(f"{path}: missing (expected a sequence folder with NNNN_color.png frames or a video file)")
    raise DataError(f"{path}: expected a sequence folder or a video ({', '.join(VIDEO_SUFFIXES)}), got a {path.suffix or 'suffix-less'} file")
