"""FrameTupleDataset items.

Oracles: a textured plane seen by a moving pinhole camera, rendered here in closed form, so that
(i) depth backprojected with the item's (resized) K lands on the plane, (ii) a source frame warped into
the target with depth, K and ``src_T_tgt`` reproduces the target's colour; hand-computed colour
jitter.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from colonorm.layout.cameras import PinholeCamera
from colonorm.data import (
    VIEW_TYPES,
    DataError,
    FrameTupleDataset,
    TupleConfig,
    ViewConfig,
    color_jitter,
    relative_pose,
    write_sequence,
)

PLANE_Z = 60.0
KEYS = {"rgb", "rgb_aug", "src_rgb", "src_rgb_aug", "K", "fov_mask", "depth_mm", "depth_valid", "normals_cam",
        "normals_valid", "occlusion", "specular", "tissue", "world_T_cam", "src_world_T_cam", "src_T_tgt", "has_gt", "has_pose",
        "has_specular", "view_type", "view_type_id", "sequence", "frame", "src_frames"}


def rot(axis, angle) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * angle)[0]


def texture(X: np.ndarray) -> np.ndarray:
    """Colour of the plane at world points ``(..., 3)``: smooth, so bilinear sampling is accurate."""
    x, y = X[..., 0], X[..., 1]
    return np.stack([0.5 + 0.35 * np.sin(x / 6.0), 0.5 + 0.35 * np.cos(y / 5.0), 0.4 + 0.3 * np.sin((x + y) / 9.0)], -1)


def plane_poses(n: int) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = rot([0.3, 1.0, 0.2], 0.04 * i) @ rot([1.0, 0, 0], -0.03 * i)
        T[i, :3, 3] = [2.0 * i, 0.7 * i, 0.5 * i]
    return T


def render_plane(cam: PinholeCamera, world_T_cam: np.ndarray):
    d = cam.pixel_rays()[0]
    R, c = world_T_cam[:3, :3], world_T_cam[:3, 3]
    dw = d @ R.T
    t = (PLANE_Z - c[2]) / dw[..., 2]
    X = c + t[..., None] * dw
    normal_cam = np.broadcast_to(R.T @ [0.0, 0.0, -1.0], d.shape)
    return texture(X), t * d[..., 2], normal_cam


def write_plane_sequence(root: Path, n: int = 6, size=(96, 72), view_types=None) -> Path:
    cam = PinholeCamera(size[0], size[1], 70.0, 70.0, (size[0] - 1) / 2, (size[1] - 1) / 2)
    poses = plane_poses(n)
    rgb, depth, normals = zip(*(render_plane(cam, T) for T in poses))
    occ = np.zeros((n, size[1], size[0]), bool)
    occ[:, :5, :7] = True
    view_types = view_types or ["barrel", "barrel", "transition", "enface", "enface", "enface"][:n]
    return write_sequence(root, np.stack(rgb), poses, np.stack(depth), np.stack(normals), occ, specular=occ[:, ::-1],
                          camera=cam, view_types=view_types)


@pytest.fixture(scope="module")
def plane_seq(tmp_path_factory) -> Path:
    return write_plane_sequence(tmp_path_factory.mktemp("plane") / "plane")


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(float)
    p = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    return p * depth[..., None]


def to_world(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    return X @ T[:3, :3].T + T[:3, 3]


# -- items ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("resolution", [None, (64, 48), (80, 40)])
def test_item_keys_shapes_and_K_consistent_with_resizing(plane_seq, resolution):
    ds = FrameTupleDataset(plane_seq, TupleConfig(k=1, view=ViewConfig(resolution=resolution)))
    assert len(ds) == 4
    item = ds[1]
    assert set(item) == KEYS
    W, H = resolution or (96, 72)
    shapes = {"rgb": (3, H, W), "rgb_aug": (3, H, W), "src_rgb": (2, 3, H, W), "src_rgb_aug": (2, 3, H, W), "K": (3, 3),
              "fov_mask": (1, H, W), "depth_mm": (1, H, W), "depth_valid": (1, H, W), "normals_cam": (3, H, W),
              "normals_valid": (1, H, W), "occlusion": (1, H, W), "specular": (1, H, W), "world_T_cam": (4, 4),
              "src_world_T_cam": (2, 4, 4), "src_T_tgt": (2, 4, 4), "frame": (), "src_frames": (2,)}
    for k, shape in shapes.items():
        assert tuple(item[k].shape) == shape, k
    for k in ("fov_mask", "depth_valid", "normals_valid", "occlusion", "specular"):
        assert item[k].dtype == torch.bool, k
    assert item["rgb"].dtype == torch.float32 and item["K"].dtype == torch.float32
    assert bool(item["has_gt"]) and bool(item["has_pose"]) and bool(item["has_specular"])
    assert item["frame"] == 2 and item["src_frames"].tolist() == [1, 3] and item["sequence"] == "plane"
    assert item["view_type"] == "transition" and VIEW_TYPES[int(item["view_type_id"])] == "transition"
    # depth backprojected with the item's K lands on the plane (to the depth encoding's quantisation)
    K, T = item["K"].double().numpy(), item["world_T_cam"].double().numpy()
    X = to_world(T, backproject(item["depth_mm"][0].double().numpy(), K))
    valid = item["depth_valid"][0].numpy()
    assert valid.all() and np.max(np.abs(X[..., 2] - PLANE_Z)) < 0.01
    # ... at the places the native camera saw: the plane's texture there is the item's colour
    assert np.median(np.abs(texture(X) - item["rgb"].permute(1, 2, 0).numpy())) < 3e-3
    # normals are the plane's, in the camera frame
    n = item["normals_cam"].permute(1, 2, 0).numpy()
    assert np.allclose(n, T[:3, :3].T @ [0, 0, -1], atol=1e-4)


def test_source_warped_with_depth_K_and_pose_matches_the_target(plane_seq):
    ds = FrameTupleDataset(plane_seq, TupleConfig(k=2, view=ViewConfig(resolution=(64, 48))))
    assert len(ds) == 2
    item = ds[0]
    assert item["src_frames"].tolist() == [0, 4]
    K = item["K"].double().numpy()
    X = backproject(item["depth_mm"][0].double().numpy(), K)
    for s in range(2):
        T = item["src_T_tgt"][s].double().numpy()
        expected = relative_pose(item["world_T_cam"].double().numpy(), item["src_world_T_cam"][s].double().numpy())
        assert np.allclose(T, expected, atol=1e-4)
        Xs = X @ T[:3, :3].T + T[:3, 3]
        p = Xs @ K.T
        mx, my = (p[..., 0] / p[..., 2]).astype(np.float32), (p[..., 1] / p[..., 2]).astype(np.float32)
        src = np.ascontiguousarray(item["src_rgb"][s].permute(1, 2, 0).numpy())
        warped = cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
        seen = np.all(warped >= 0, axis=-1) & (mx > 1) & (mx < 62) & (my > 1) & (my < 46)
        assert seen.mean() > 0.5
        err = np.abs(warped[seen] - item["rgb"].permute(1, 2, 0).numpy()[seen])
        assert np.median(err) < 5e-3, np.median(err)


def test_k_controls_the_offsets_and_the_length(plane_seq):
    assert len(FrameTupleDataset(plane_seq, TupleConfig(k=1))) == 4
    assert FrameTupleDataset(plane_seq, TupleConfig(k=2))[1]["src_frames"].tolist() == [1, 5]
    with pytest.raises(DataError, match=r"k=3: no frame has sources at -3 and \+3 \(frames per sequence: plane: 6\)"):
        FrameTupleDataset(plane_seq, TupleConfig(k=3))
    with pytest.raises(ValueError, match="k: expected an integer >= 1, got 0"):
        TupleConfig(k=0)


def test_without_ground_truth(plane_seq):
    item = FrameTupleDataset(plane_seq, TupleConfig(ground_truth=False))[0]
    assert set(item) == KEYS and not bool(item["has_gt"]) and bool(item["has_pose"])
    assert not item["depth_valid"].any() and torch.all(item["depth_mm"] == 0)


def test_batches_from_two_workers(plane_seq, tmp_path):
    other = write_plane_sequence(tmp_path / "other", n=4, view_types=["enface"] * 4)
    ds = FrameTupleDataset([plane_seq, other], TupleConfig(view=ViewConfig(resolution=(48, 32))))
    assert len(ds) == 4 + 2
    loader = DataLoader(ds, batch_size=3, num_workers=2, shuffle=False)
    batches = list(loader)
    assert [b["K"].shape for b in batches] == [(3, 3, 3), (3, 3, 3)]
    assert batches[0]["rgb"].shape == (3, 3, 32, 48) and batches[0]["src_rgb"].shape == (3, 2, 3, 32, 48)
    assert batches[1]["sequence"] == ["plane", "other", "other"] and batches[1]["view_type"] == ["enface"] * 3
    assert torch.equal(batches[0]["rgb"], torch.stack([ds[i]["rgb"] for i in range(3)]))


# -- colour augmentation ----------------------------------------------------------------------------


def test_color_jitter_by_hand():
    x = torch.tensor([0.1, 0.4, 0.8]).view(1, 3, 1, 1).repeat(2, 1, 2, 2)
    assert torch.allclose(color_jitter(x, 1, 1, 1, 0), x, atol=1e-6)
    assert torch.allclose(color_jitter(x, 1.5, 1, 1, 0), (x * 1.5).clamp(0, 1), atol=1e-6)
    grey = 0.299 * 0.1 + 0.587 * 0.4 + 0.114 * 0.8
    assert torch.allclose(color_jitter(x, 1, 1, 0, 0), torch.full_like(x, grey), atol=1e-5)  # saturation 0: grey
    assert torch.allclose(color_jitter(x, 1, 0, 1, 0), torch.full_like(x, grey), atol=1e-5)  # contrast 0: mean grey
    h = color_jitter(x, 1, 1, 1, 1 / 3)  # a third of a turn: R -> G -> B (up to the HSV round trip)
    assert torch.allclose(h[:, [1, 2, 0]], x, atol=2e-3)


def test_augmentation_changes_only_rgb_aug_with_one_factor_per_tuple(plane_seq):
    plain = FrameTupleDataset(plane_seq, TupleConfig())[2]
    torch.manual_seed(0)
    ds = FrameTupleDataset(plane_seq, TupleConfig(augment=True, jitter=(0.5, 0.0, 0.0, 0.0), jitter_prob=1.0))
    item = ds[2]
    assert torch.equal(item["rgb"], plain["rgb"]) and torch.equal(item["src_rgb"], plain["src_rgb"])
    both = torch.cat([item["rgb"][None], item["src_rgb"]])
    both_aug = torch.cat([item["rgb_aug"][None], item["src_rgb_aug"]])
    ok = (both > 0.05) & (both_aug < 0.99)
    ratio = both_aug[ok] / both[ok]
    assert abs(float(ratio.mean()) - 1) > 1e-3  # it did change the brightness
    assert float(ratio.max() - ratio.min()) < 1e-4  # by one factor for target and sources alike
