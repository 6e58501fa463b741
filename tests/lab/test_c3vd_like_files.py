"""The c3vd_like preset writes what real C3VD holds, and colonorm reads its camera as simlab rendered it.

Oracles: simlab's camera (rays through every pixel centre) against colonorm's camera read from the
written meta.json, for both readings of the omni affine; simlab's Renderer ground truth at the written
pose, encoded here by exact ``floor(65535 x)``; the flat normal of each triangle of the written
``colon.ply``, looked up by face id, as C3VD's renderer computes it.
"""

from __future__ import annotations

import simlab  # noqa: F401  (before any drjit/mitsuba import: chooses libLLVM)

import json
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import tifffile
import trimesh

from simlab.camera_config import AFFINE_CONVENTIONS, CameraConfig, OmniConfig, make_camera
from simlab.config import apply_overrides, load_scene, override
from simlab.simulation import Simulation

from colonorm.layout.cameras import OmniCamera, c3vd_camera, camera_from_meta
from colonorm.data import open_sequence

ROOT = Path(__file__).resolve().parents[2]


def c3vd_like(convention: str):
    cfg = apply_overrides(load_scene(ROOT / "scenes" / "c3vd_like.toml"), frames=1, resolution=(135, 108), spp=1)
    return override(cfg, "camera", omni=OmniConfig(affine_convention=convention))


@pytest.mark.parametrize("convention", AFFINE_CONVENTIONS)
def test_simlab_and_colonorm_omni_cameras_agree_through_meta(convention):
    sim = make_camera(CameraConfig(model="omni", width=270, height=216, omni=OmniConfig(affine_convention=convention)))
    cam = camera_from_meta(json.loads(json.dumps(sim.to_meta())))
    assert isinstance(cam, OmniCamera) and cam.affine_convention == convention
    d_sim, in_sim = sim.pixel_rays()
    d, inside = cam.pixel_rays()
    assert np.max(np.abs(d - d_sim)) < 1e-12 and np.array_equal(inside, in_sim)
    pu, pv, ok = cam.project(d_sim)
    su, sv, sok = sim.project(d_sim)
    assert np.array_equal(ok, sok) and np.max(np.abs(pu - su)[ok]) < 1e-6 and np.max(np.abs(pv - sv)[ok]) < 1e-6


def test_old_simlab_meta_reads_as_the_python_loader():
    """Renders from before the choice existed used [[c, d], [e, 1]] and wrote no affine_convention."""
    sim = make_camera(CameraConfig(model="omni", width=270, height=216, omni=OmniConfig(affine_convention="c3vd-python-loader")))
    old = sim.to_meta()
    del old["affine_convention"]
    assert np.max(np.abs(camera_from_meta(old).pixel_rays()[0] - sim.pixel_rays()[0])) < 1e-12


@pytest.mark.parametrize("convention", AFFINE_CONVENTIONS)
def test_rendered_sequence_camera_matches_simlab(tiny_sequence, convention):
    cfg = c3vd_like(convention)
    out = tiny_sequence(cfg)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["intrinsics"]["affine_convention"] == convention
    seq = open_sequence(out)
    assert isinstance(seq.camera, OmniCamera) and seq.camera.affine_convention == convention
    d_sim, in_sim = make_camera(cfg.camera).pixel_rays()
    d, inside = seq.camera.pixel_rays()
    assert np.max(np.abs(d - d_sim)) < 1e-12 and np.array_equal(inside, in_sim)
    # through meta.json colonorm gets the very camera simlab rendered with: the C3VD calibration
    # rescaled to the frames, as colonorm assumes for a real C3VD folder of that size
    assert seq.camera == make_camera(cfg.camera) == c3vd_camera(135, 108, affine_convention=convention)


def test_c3vd_like_files_hold_truncated_face_normal_ground_truth(tiny_sequence):
    cfg = c3vd_like("c3vd-renderer")
    assert cfg.render.normals == "face" and cfg.render.quantize == "truncate"
    out = tiny_sequence(cfg)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["depth_encoding"].startswith("uint16 floor(") and "flat face normals" in meta["normal_encoding"]
    pose = open_sequence(out).world_T_cam[0]
    renderer = Simulation.from_config(cfg).renderer
    renderer.set_pose(pose)
    gt = renderer.ground_truth(extras=False)
    assert gt.valid.mean() > 0.5

    depth = tifffile.imread(out / "0000_depth.tiff")
    want = [min((65535 * Fraction(float(z)) / 100).__floor__(), 65535) for z in gt.depth_mm.ravel()]
    assert depth.ravel().tolist() == want

    raw = tifffile.imread(out / "0000_normals.tiff")
    # where a ray misses (or leaves the field of view), C3VD's renderer writes vec3(-1): 0 on every channel
    assert cfg.render.no_hit_normals == "c3vd" and (~gt.valid).sum() > 100
    assert np.all(raw[~gt.valid] == 0)
    assert not open_sequence(out).read_frame(0).normals_valid[~gt.valid].any()
    n = gt.normals_cam[gt.valid]
    want = np.array([(65535 * (Fraction(float(x)) + 1) / 2).__floor__() for x in n.ravel()]).reshape(n.shape)
    assert np.array_equal(raw[gt.valid], want)

    mesh = trimesh.load(out / "colon.ply", process=False)  # the surface in the pose world frame
    v, f = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    n_cam = fn[gt.face_id[gt.valid]] @ pose[:3, :3]
    dirs = make_camera(cfg.camera).pixel_rays()[0][gt.valid]
    n_cam = np.where((np.sum(n_cam * dirs, axis=-1) > 0)[:, None], -n_cam, n_cam)
    decoded = raw[gt.valid].astype(np.float64) * 2 / 65535 - 1
    err = np.linalg.norm(decoded - n_cam, axis=-1)
    assert err.max() < 2e-4  # float32 mesh + one step of the encoding (measured 5e-5)
