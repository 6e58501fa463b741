"""The clinical-video reader (colonorm.data.video): border detection, crop, resize and intrinsics.

Oracle: a synthetic video with a known black border, content rectangle and overlay in the border.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from colonorm.data import DataError, FrameTupleDataset, TupleConfig, VideoConfig, ViewConfig, detect_border, read_video

VW, VH = 160, 120
CONTENT = (20, 10, 120, 100)  # x0, y0, w, h


def write_video(path: Path, n: int = 12) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (VW, VH))
    assert writer.isOpened()
    x0, y0, w, h = CONTENT
    v, u = np.mgrid[0:h, 0:w]
    for i in range(n):
        img = np.zeros((VH, VW, 3), np.uint8)
        content = np.stack([80 + (u + 3 * i) % 100, 90 + v, np.full_like(u, 120)], -1).astype(np.uint8)
        content[40:60, 50:70] = 4  # a dark lumen: enclosed, still content
        img[y0:y0 + h, x0:x0 + w] = content
        cv2.putText(img, "12", (145, 116), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (255, 255, 255), 1)  # overlay in the border
        writer.write(img)
    writer.release()
    return path


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    return write_video(tmp_path_factory.mktemp("video") / "clinic.avi")


def test_video_border_cropped_and_intrinsics_moved(video):
    cfg = VideoConfig(fx=100.0, fy=101.0, cx=80.0, cy=59.0, every=3)
    seq = read_video(video, cfg)
    x0, y0, w, h = seq.crop
    assert max(abs(a - b) for a, b in zip(seq.crop, CONTENT)) <= 1, seq.crop
    assert seq.source_frames == (0, 3, 6, 9) and len(seq) == 4
    assert np.allclose(seq.camera.K, [[100, 0, 80 - x0], [0, 101, 59 - y0], [0, 0, 1]])
    f = seq.read_frame(1)
    assert f.rgb.shape == (h, w, 3) and f.depth_mm is None and f.fov_mask.shape == (h, w)
    assert f.fov_mask[45:55, 55:65].all()  # the dark lumen is inside the content
    assert f.rgb[:, :, 2].min() < 0.05 and np.median(f.rgb[..., 2]) == pytest.approx(120 / 255, abs=0.03)


def test_video_resized_and_counted(video):
    cfg = VideoConfig(fx=100.0, fy=100.0, cx=80.0, cy=59.0, count=5, resolution=(60, 50))
    seq = read_video(video, cfg)
    assert seq.source_frames == (0, 3, 6, 8, 11)
    x0, y0, w, h = seq.crop
    sx, sy = 60 / w, 50 / h
    assert np.allclose(seq.camera.K, [[100 * sx, 0, sx * (80 - x0 + 0.5) - 0.5], [0, 100 * sy, sy * (59 - y0 + 0.5) - 0.5], [0, 0, 1]])
    item = FrameTupleDataset(seq, TupleConfig(view=ViewConfig(resolution=None)))[0]
    assert item["rgb"].shape == (3, 50, 60) and not bool(item["has_gt"]) and not bool(item["has_pose"])
    assert torch.allclose(item["K"], torch.from_numpy(seq.camera.K).float())
    assert torch.equal(item["src_T_tgt"], torch.eye(4).repeat(2, 1, 1))


def test_detect_border_keeps_the_largest_region_with_holes():
    img = np.zeros((50, 60), np.uint8)
    img[5:45, 10:50] = 200
    img[20:30, 25:35] = 0  # hole
    img[1:3, 55:58] = 255  # overlay
    box, mask = detect_border(img)
    assert box == (10, 5, 40, 40) and mask[25, 30] and not mask[2, 56] and mask.sum() == 1600
    with pytest.raises(DataError, match="all sampled frames are black"):
        detect_border(np.zeros((5, 5), np.uint8))


def test_video_errors(tmp_path, video):
    cfg = VideoConfig(fx=100.0, fy=100.0, cx=80.0, cy=59.0)
    with pytest.raises(DataError, match="nothing.avi: missing"):
        read_video(tmp_path / "nothing.avi", cfg)
    (tmp_path / "notes.avi").write_text("not a video")
    with pytest.raises(DataError, match="notes.avi: cannot open as a video"):
        read_video(tmp_path / "notes.avi", cfg)
    with pytest.raises(DataError, match=r"principal point \(300.0, 59.0\) lies outside the 160x120 video"):
        read_video(video, VideoConfig(fx=100.0, fy=100.0, cx=300.0, cy=59.0))
    with pytest.raises(ValueError, match="fx: expected a positive focal length"):
        VideoConfig(fx=-1.0, fy=1.0, cx=0.0, cy=0.0)
    assert math.isfinite(read_video(video, cfg).fps)
