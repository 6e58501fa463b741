"""A simlab sequence read back by colonorm.data equals the ground truth simlab rendered (within quantisation).

The oracle is simlab's Renderer at the written poses (exact float ground truth) and simlab's own
trajectory and camera; colonorm reads the files with its own decoders and camera models.
"""

from __future__ import annotations

import simlab  # noqa: F401  (before any drjit/mitsuba import: chooses libLLVM)

from pathlib import Path

import numpy as np
import pytest
import torch

from simlab.camera_config import make_camera
from simlab.config import apply_overrides, load_scene
from simlab.sequence import render_sequence
from simlab.simulation import Simulation

from colonorm.layout.cameras import OmniCamera, PinholeCamera
from colonorm.data import FrameTupleDataset, TupleConfig, ViewConfig, inspect_sequence, open_sequence

ROOT = Path(__file__).resolve().parents[2]
Q_DEPTH = 100.0 / 65535


def small(preset: str, frames: int, resolution):
    return apply_overrides(load_scene(ROOT / "scenes" / preset), frames=frames, resolution=resolution, spp=2)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    cfg = small("enface.toml", 4, (64, 48))
    out = tmp_path_factory.mktemp("lab") / "enface"
    render_sequence(cfg, out, progress=False)
    sim = Simulation.from_config(cfg)
    return cfg, out, sim.trajectory, sim.renderer


def test_sequence_reads_back_to_its_ground_truth(rendered):
    cfg, out, traj, renderer = rendered
    seq = open_sequence(out)
    assert len(seq) == 4 and seq.size == (64, 48) and seq.camera_source == "meta.json"
    assert isinstance(seq.camera, PinholeCamera) and np.allclose(seq.camera.K, make_camera(cfg.camera).K)
    assert np.allclose(seq.world_T_cam, traj.world_T_cam, atol=1e-6)
    assert seq.view_types == tuple(traj.view_type) and seq.color_encoding == cfg.render.color_encoding
    assert seq.has_specular and seq.light["mu"] == cfg.light.mu
    for i in range(4):
        renderer.set_pose(traj.world_T_cam[i])
        gt = renderer.ground_truth()
        f = seq.read_frame(i)
        inrange = gt.valid & (gt.depth_mm < 100)
        assert inrange.mean() > 0.5
        assert np.array_equal(f.depth_valid, inrange)
        # half a step of the encoding, plus float32 rounding of the decoded value
        assert np.max(np.abs(f.depth_mm[inrange] - gt.depth_mm[inrange])) <= 0.5 * Q_DEPTH + 1e-5
        assert np.array_equal(f.normals_valid, gt.valid)
        a, b = f.normals_cam[gt.valid].astype(np.float64), gt.normals_cam[gt.valid].astype(np.float64)
        angle = np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))
        assert np.max(angle) < 4 / 65535  # quantisation: each component within half a step of 2/65535
        assert np.array_equal(f.occlusion, gt.occlusion)
        assert np.array_equal(f.specular, gt.specular > cfg.render.specular_threshold)
        assert f.view_type == traj.view_type[i]


def test_simlab_and_colonorm_decode_the_same_frames(rendered):
    """simlab's check reader and colonorm's Sequence read every file of the sequence to the same arrays."""
    from simlab import c3vd

    _, out, _, _ = rendered
    seq = open_sequence(out)
    for i in range(len(seq)):
        a, b = c3vd.read_frame(out, i), seq.read_frame(i)
        assert np.array_equal(a["rgb"], np.round(b.rgb * 255).astype(np.uint8))
        for key in ("depth_mm", "depth_valid", "normals_cam", "normals_valid", "occlusion", "specular"):
            assert np.array_equal(a[key], getattr(b, key)), key
        assert not a["depth_mm"][~a["depth_valid"]].any() and not a["normals_cam"][~a["normals_valid"]].any()


def test_dataset_item_at_native_resolution_is_the_ground_truth(rendered):
    cfg, out, traj, renderer = rendered
    ds = FrameTupleDataset(out, TupleConfig(view=ViewConfig(resolution=None)))
    item = ds[0]
    renderer.set_pose(traj.world_T_cam[1])
    gt = renderer.ground_truth()
    inrange = gt.valid & (gt.depth_mm < 100)
    assert torch.equal(item["depth_valid"][0], torch.from_numpy(inrange))
    assert np.max(np.abs(item["depth_mm"][0].numpy()[inrange] - gt.depth_mm[inrange])) <= 0.5 * Q_DEPTH + 1e-5
    assert np.allclose(item["K"].numpy(), make_camera(cfg.camera).K)
    rel = np.linalg.inv(traj.world_T_cam[2]) @ traj.world_T_cam[1]
    assert np.allclose(item["src_T_tgt"][1].numpy(), rel, atol=1e-4)


def test_omni_sequence_camera_matches_simlab(tiny_sequence):
    # 1 spp: nothing checked here depends on the samples (cameras, masks and ground truth are cast by
    # ray, the colour outside the field of view is 0 at any spp), and test_c3vd_like_files.py reads this render too
    cfg = apply_overrides(load_scene(ROOT / "scenes" / "c3vd_like.toml"), frames=1, resolution=(135, 108), spp=1)
    out = tiny_sequence(cfg)
    seq = open_sequence(out)
    sim = make_camera(cfg.camera)
    assert isinstance(seq.camera, OmniCamera)
    d_sim, in_sim = sim.pixel_rays()
    d, inside = seq.camera.pixel_rays()
    assert np.max(np.abs(d - d_sim)) < 1e-12 and np.array_equal(inside, in_sim)
    f = seq.read_frame(0)
    assert np.array_equal(f.fov_mask, in_sim) and not f.depth_valid[~in_sim].any()
    far_out = d_sim[..., 2] < np.cos(np.radians(82))  # pixels wholly outside (samples are jittered within a pixel)
    assert far_out.sum() > 50 and np.all(f.rgb[far_out] == 0)  # the black corners
    rep = inspect_sequence(out)
    assert rep.ok and rep.camera_model == "omni" and rep.normals_facing_fraction > 0.99
