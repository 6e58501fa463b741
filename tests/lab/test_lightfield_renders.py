"""colonorm's light field, geometry and losses checked against simlab renders (the oracle).

Scenes are small procedural colons seen by a pinhole camera from a down-the-barrel trajectory:
* shading: a diffuse wall lit directly (max_depth 2, no interreflections), compared with
  ``I0 rho / pi * A * max(0, N . F)`` from the rendered ground-truth depth and normals;
* warping: an emissive wall (radiance independent of view and light, so two frames are exactly
  photo-consistent), warped with ground-truth depth and poses.
"""

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import dataclasses
import math

import numpy as np
import pytest
import scipy.ndimage as ndi
import torch

from colonorm import geometry as G
from colonorm import losses as L
from colonorm.lightfield import lambertian_shading, light_field
from simlab.camera_config import CameraConfig
from simlab.colon import ColonConfig
from simlab.config import LightConfig, MaterialConfig, RenderConfig, SceneConfig, load_preset
from simlab.render import Renderer
from simlab.scene import Surface
from simlab.simulation import Simulation
from simlab.trajectory import TrajectoryConfig

ALBEDO = (0.7, 0.4, 0.35)
INTENSITY = 1000.0


@pytest.fixture(scope="module")
def colon_scene():
    """One colon, path and camera; each test renders it with its own material and light."""
    sim = Simulation.from_config(SceneConfig(seed=3, colon=ColonConfig(length_mm=120.0, n_bends=1), camera=CameraConfig(width=96, height=80, fov_deg=90.0),
                                             trajectory=TrajectoryConfig(kind="barrel", n_frames=8, start_mm=20.0, speed_mm_per_frame=2.0)))
    return Surface.from_mesh(sim.colon), sim.trajectory, sim.camera


def to_torch(x, dtype=torch.float64):
    """(H, W) or (H, W, C) numpy -> (1, C, H, W)."""
    t = torch.as_tensor(np.asarray(x), dtype=dtype)
    return t[None, None] if t.ndim == 2 else t.permute(2, 0, 1)[None]


def usable(gt):
    """Pixels with a hit within the depth range that hide nothing (no fold edge behind them)."""
    return gt.valid & ~gt.occlusion & (gt.depth_mm < 100)


def shading_error(gt, img, K, mu, offset):
    depth = to_torch(np.where(gt.valid, gt.depth_mm, 1.0))
    Fdir, A = light_field(depth, K, mu, light_offset=offset)
    albedo = torch.tensor(ALBEDO, dtype=torch.float64).view(1, 3, 1, 1)
    pred = lambertian_shading(to_torch(gt.normals_cam), Fdir, A, albedo=albedo, intensity=INTENSITY)[0].permute(1, 2, 0).numpy()
    rel = np.abs(pred - img) / np.maximum(img, 1e-6)
    return float(np.median(rel[usable(gt)]))


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (3.5, 0.0, 0.0)], ids=["colocated", "offset"])
@pytest.mark.parametrize("mu", [0.0, 1.0, 2.0, 4.0])
def test_light_field_predicts_rendered_diffuse_shading(colon_scene, mu, offset):
    surface, traj, cam = colon_scene
    mat = MaterialConfig(model="diffuse", albedo=ALBEDO, vessel_density=0.0)
    r = Renderer(surface, cam, mat, LightConfig(mu=mu, intensity=INTENSITY, offset_mm=offset), RenderConfig(spp=16, max_depth=2))
    r.set_pose(traj.world_T_cam[2])
    gt = r.ground_truth()
    img = r.rgb(seed=0)
    assert usable(gt).sum() > 2000
    K = torch.tensor(cam.K, dtype=torch.float64)[None]
    right = shading_error(gt, img, K, mu, offset)
    assert right < 0.02
    # assuming the wrong attenuation (or forgetting the offset) makes the prediction worse, the more so the further off
    wrong = [shading_error(gt, img, K, mu + dm, offset) for dm in (0.5, 1.0, 2.0)]
    assert right < wrong[0] < wrong[1] < wrong[2]
    assert wrong[0] > 0.05
    if any(offset):
        assert shading_error(gt, img, K, mu, None) > 2 * right


def test_normals_from_rendered_depth_match_rendered_normals(colon_scene):
    surface, traj, cam = colon_scene
    r = Renderer(surface, cam, MaterialConfig(model="diffuse"), LightConfig(), RenderConfig(spp=1, max_depth=2))
    K = torch.tensor(cam.K, dtype=torch.float64)[None]
    for i in (1, 5):
        r.set_pose(traj.world_T_cam[i])
        gt = r.ground_truth()
        n = G.normals_from_depth(to_torch(np.where(gt.valid, gt.depth_mm, 1.0)), K)
        cos = (n * to_torch(gt.normals_cam)).sum(1)[0].clamp(-1, 1).numpy()
        angle = np.degrees(np.arccos(cos))
        # away from fold edges: no depth jump to the neighbours (relative depth step < 5 %), 2 pixels in
        gy, gx = np.gradient(gt.depth_mm)
        step = np.maximum(np.abs(gx), np.abs(gy)) / np.maximum(gt.depth_mm, 1e-3)
        smooth = ndi.binary_erosion(usable(gt) & (step < 0.05), iterations=2)
        assert smooth.sum() > 2000
        assert np.median(angle[smooth]) < 2.0
        # at fold edges the finite differences straddle two surfaces: there they disagree
        jumps = usable(gt) & (step >= 0.05)
        assert jumps.sum() > 20
        assert np.median(angle[jumps]) > 2.0


# ----------------------------------------------------------------------------------------------
# Two frames of an emissive colon, warped with ground truth
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def frame_pair(colon_scene):
    surface, traj, cam = colon_scene
    r = Renderer(surface, cam, MaterialConfig(model="emissive"), LightConfig(), RenderConfig(spp=16, max_depth=2))
    frames = []
    for i in (3, 4):
        r.set_pose(traj.world_T_cam[i])
        gt = r.ground_truth()
        frames.append(dict(rgb=to_torch(r.rgb(seed=i), torch.float32), depth=to_torch(np.where(gt.valid, gt.depth_mm, 1.0), torch.float32),
                           normals=to_torch(gt.normals_cam, torch.float32), mask=to_torch(usable(gt), torch.float32),
                           pose=torch.tensor(traj.world_T_cam[i], dtype=torch.float32)[None]))
    K = torch.tensor(cam.K, dtype=torch.float32)[None]
    return frames[0], frames[1], K


def rotation_y(angle):
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def pair_losses(tgt, src, K, depth_scale=1.0, shift_mm=0.0, normal_angle=0.0, tilt=0.0):
    """Masked means of the losses with (perturbed) ground truth: the target's depth scaled (and tilted:
    multiplied by ``1 + tilt * x/W``), the relative pose shifted sideways, the target's normals rotated."""
    W = tgt["depth"].shape[-1]
    ramp = 1.0 + tilt * torch.arange(W, dtype=torch.float32).view(1, 1, 1, W) / W
    depth = tgt["depth"] * depth_scale * ramp
    T = G.relative_pose(tgt["pose"], src["pose"]).clone()
    T[:, 0, 3] += shift_mm
    normals = torch.einsum("ij,bjhw->bihw", rotation_y(normal_angle), tgt["normals"])
    pix, computed = G.reproject(depth, K, T)
    warped, inside = G.sample(src["rgb"], pix)
    depth_at_p, _ = G.sample(src["depth"], pix, mode="nearest")
    normals_at_p, _ = G.sample(src["normals"], pix, mode="nearest")
    seen, _ = G.sample(src["mask"], pix, mode="nearest")
    m = tgt["mask"] * inside * seen
    mean = lambda x, w=m: float((x * w).sum() / w.sum())  # noqa: E731
    photo = L.photometric_error(warped, tgt["rgb"])
    return dict(photo_median=float(photo[m > 0].median()), photo=mean(photo),
                depth=mean(L.depth_consistency(depth_at_p, computed)),
                norm=mean(L.normal_consistency(normals_at_p, normals, T)),
                orth=mean(L.orthogonality(normals, depth, K), tgt["mask"]), coverage=float(m.mean()))


def test_ground_truth_warp_is_photo_consistent_and_losses_vanish(frame_pair):
    tgt, src, K = frame_pair
    gt = pair_losses(tgt, src, K)
    assert gt["coverage"] > 0.3
    assert gt["photo_median"] < 0.01  # rgb in [0, 1]; bilinear resampling and 16-spp pixel noise
    assert gt["depth"] < 0.005  # relative depth disagreement
    assert gt["norm"] < 0.05  # L1 over 3 components: ~1.5 degrees
    assert gt["orth"] < 0.03  # |cos| between the normal and the tangent chords: ~1.5 degrees
    # without warping (identity pose) the same pair is far from consistent: the check can fail
    ident = L.photometric_error(src["rgb"], tgt["rgb"])
    assert float(ident[tgt["mask"] > 0].median()) > 3 * gt["photo_median"]


@pytest.mark.parametrize("kind, values, grows", [
    ("depth_scale", (1.0, 1.05, 1.1, 1.2), ("photo", "depth", "norm")),
    ("shift_mm", (0.0, 0.2, 0.5, 1.0), ("photo", "depth", "norm")),
    ("normal_angle", (0.0, 0.02, 0.05, 0.1), ("norm", "orth")),
    ("tilt", (0.0, 0.1, 0.2, 0.4), ("photo", "depth", "orth")),
])
def test_each_loss_grows_monotonically_with_the_perturbation(frame_pair, kind, values, grows):
    tgt, src, K = frame_pair
    runs = [pair_losses(tgt, src, K, **{kind: v}) for v in values]
    for term in grows:
        seq = [r[term] for r in runs]
        assert all(a < b for a, b in zip(seq, seq[1:])), (kind, term, seq)
    if kind == "depth_scale":
        # L_orth uses unit chords: it does not see a global depth scale (by design, docs/METHOD.md section 1)
        assert runs[-1]["orth"] == pytest.approx(runs[0]["orth"], rel=1e-4)


def test_automask_hides_a_static_pair(frame_pair):
    """A pair taken at one pose (two renders, different noise) with a wrongly predicted motion:
    the un-warped source explains the target better, so auto-masking drops (almost) every pixel."""
    tgt, _, K = frame_pair
    src = dict(tgt)
    surface_noise = torch.Generator().manual_seed(0)
    src["rgb"] = (tgt["rgb"] + 0.002 * torch.randn(tgt["rgb"].shape, generator=surface_noise)).clamp(0, 1)
    T = torch.eye(4)[None].clone()
    T[:, 2, 3] = 1.5  # the network believes the scope moved 1.5 mm forward
    pix, _ = G.reproject(tgt["depth"], K, T)
    warped, _ = G.sample(src["rgb"], pix)
    _, automask = L.min_reprojection([L.photometric_error(warped, tgt["rgb"])], [L.photometric_error(src["rgb"], tgt["rgb"])])
    m = tgt["mask"] > 0
    assert automask[m].mean() < 0.05
    # on the moving pair the same mask keeps most pixels
    _, moving = frame_pair[0], frame_pair[1]
    T = G.relative_pose(tgt["pose"], moving["pose"])
    pix, _ = G.reproject(tgt["depth"], K, T)
    warped, _ = G.sample(moving["rgb"], pix)
    _, automask = L.min_reprojection([L.photometric_error(warped, tgt["rgb"])], [L.photometric_error(moving["rgb"], tgt["rgb"])])
    assert automask[m].mean() > 0.7


# ----------------------------------------------------------------------------------------------
# Specular highlights of rendered mucus
# ----------------------------------------------------------------------------------------------


def specular_detection(preset: str, frames=(5, 25, 45), size=(160, 128)):
    """(true positives, GT specular pixels, false positives, GT non-specular pixels) of
    :func:`colonorm.losses.specular_mask` on frames of a preset, against simlab's specular mask."""
    cfg = dataclasses.replace(load_preset(preset), render=RenderConfig(spp=16, max_depth=3))
    sim = Simulation.from_config(cfg, camera=CameraConfig(width=size[0], height=size[1], fov_deg=100.0))
    traj, r = sim.trajectory, sim.renderer
    tp = pos = fp = neg = 0
    for i in frames:
        r.set_pose(traj.world_T_cam[i])
        gt = r.ground_truth()
        img = np.clip(r.rgb(seed=i), 0.0, 1.0)
        truth = gt.specular > cfg.render.specular_threshold
        found = L.specular_mask(to_torch(img, torch.float32))[0, 0].numpy() > 0.5
        tp += int((found & truth).sum())
        pos += int(truth.sum())
        fp += int((found & ~truth & gt.valid).sum())
        neg += int((~truth & gt.valid).sum())
    return tp, pos, fp, neg


@pytest.mark.parametrize("preset", ["barrel", "enface"])
def test_specular_mask_catches_rendered_highlights(preset):
    tp, pos, fp, neg = specular_detection(preset)
    assert pos > 100
    recall, fpr = tp / pos, fp / neg
    print(f"{preset}: recall {recall:.3f}, false-positive rate {fpr:.4f}")
    assert recall >= 0.9
    assert fpr < 0.12
