"""An omnidirectional simlab sequence, read and undistorted by colonorm.data to a pinhole view, agrees
with a pinhole render of the same pose and scene: depth median relative error < 1 %, normals < 2
degrees, on the common field of view.

Two independent implementations meet here: simlab's camera models and ray casting produce both
renders; colonorm's own Scaramuzza model, decoders and remapping produce the undistorted view.
Ground truth only (no path tracing is compared).
"""

from __future__ import annotations

import simlab  # noqa: F401  (before any drjit/mitsuba import: chooses libLLVM)

from pathlib import Path

import numpy as np
import pytest

from simlab.config import apply_overrides, load_scene, override
from simlab.sequence import render_sequence
from simlab.simulation import Simulation

from colonorm.data import FrameTupleDataset, TupleConfig, View, ViewConfig, open_sequence

ROOT = Path(__file__).resolve().parents[2]
PIN_W, PIN_H, PIN_FOV = 128, 96, 90.0


def angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a.astype(np.float64), b.astype(np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


@pytest.fixture(scope="module")
def omni_and_pinhole(tmp_path_factory):
    cfg = apply_overrides(load_scene(ROOT / "scenes" / "c3vd_like.toml"), frames=3, resolution=(270, 216), spp=1)
    out = tmp_path_factory.mktemp("undistort") / "c3vd_like"
    render_sequence(cfg, out, progress=False)
    pin_cfg = override(cfg, "camera", model="pinhole", width=PIN_W, height=PIN_H, fov_deg=PIN_FOV)
    sim = Simulation.from_config(cfg, camera=pin_cfg.camera)  # the sequence's colon and path, seen by a pinhole camera
    return out, sim.trajectory, sim.renderer, sim.camera


@pytest.mark.parametrize("index", [0, 2])
def test_undistorted_omni_agrees_with_a_pinhole_render(omni_and_pinhole, index):
    out, traj, pinhole, pin_cam = omni_and_pinhole
    seq = open_sequence(out)
    assert seq.camera.model == "omni"
    view = View(seq.camera, ViewConfig(resolution=(PIN_W, PIN_H), fov_deg=PIN_FOV))
    assert np.allclose(view.camera.K, pin_cam.K)  # the same pinhole as simlab's for this field of view
    f = view.apply(seq.read_frame(index))
    pinhole.set_pose(seq.world_T_cam[index])
    gt = pinhole.ground_truth(extras=False)
    common = f.depth_valid & gt.valid & (gt.depth_mm < 100)
    assert common.mean() > 0.8
    rel = np.abs(f.depth_mm[common] - gt.depth_mm[common]) / gt.depth_mm[common]
    assert np.median(rel) < 0.01
    assert np.median(rel) < 1e-3 and np.percentile(rel, 90) < 5e-3  # what it achieves (quantised 16-bit depth)
    both = f.normals_valid & gt.valid
    ang = angles_deg(f.normals_cam[both], gt.normals_cam[both])
    assert np.median(ang) < 2.0
    assert np.median(ang) < 0.5
    # validity goes with the pixels: it differs only where the nearest omni pixel lies across a depth edge
    # (near fold / beyond 100 mm) from the pinhole pixel's centre ray
    differ = f.depth_valid & gt.valid & ~common
    assert differ.mean() < 0.002


def test_dataset_undistorts_the_same_way(omni_and_pinhole):
    out, traj, pinhole, pin_cam = omni_and_pinhole
    item = FrameTupleDataset(out, TupleConfig(view=ViewConfig(resolution=(PIN_W, PIN_H), fov_deg=PIN_FOV)))[0]
    assert np.allclose(item["K"].numpy(), pin_cam.K, atol=1e-4) and item["frame"] == 1
    pinhole.set_pose(traj.world_T_cam[1])
    gt = pinhole.ground_truth(extras=False)
    depth, valid = item["depth_mm"][0].numpy(), item["depth_valid"][0].numpy()
    common = valid & gt.valid & (gt.depth_mm < 100)
    rel = np.abs(depth[common] - gt.depth_mm[common]) / gt.depth_mm[common]
    assert common.mean() > 0.8 and np.median(rel) < 0.01
    assert item["fov_mask"].all()  # a 90-degree pinhole lies inside the omni image everywhere
