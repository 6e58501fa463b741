"""Analytic depth-from-normal integration and NR checked against simlab renders (the oracle).

Integrating the rendered ground-truth normals must give back the rendered z-depth up to one scale
factor: on a tilted plane, on a sphere cap and on a colon frame (away from occlusions). Any error in
the sign convention (OpenCV frame), in the pixel-centre convention or in the discretisation shows up
as a shape error far above the 1 % bound. NR overfitted to one rendered colon frame must beat the
depth it started from, read once at its last step, with no integration spike on the way.
"""

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import numpy as np
import pytest
import scipy.ndimage as ndi
import torch
import trimesh

from colonorm.geometry import normals_from_depth
from colonorm.integrate import integrate_normals
from colonorm.losses import gt_loss, median_scale
from colonorm.models.refine import NormalDepthRefiner, RefineConfig
from simlab.camera_config import CameraConfig, make_camera
from simlab.colon import ColonConfig, build_colon
from simlab.config import LightConfig, MaterialConfig, RenderConfig
from simlab.render import Renderer
from simlab.scene import Surface
from simlab.shapes import plane, sphere
from simlab.trajectory import TrajectoryConfig, make_trajectory

DIFFUSE = MaterialConfig(model="diffuse", albedo=(0.7, 0.4, 0.35), vessel_density=0.0)
DIRECT = RenderConfig(spp=8, max_depth=2)
CAM = make_camera(CameraConfig(width=96, height=80, fov_deg=90.0))
K = torch.tensor(CAM.K, dtype=torch.float64)[None]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def to_torch(x, dtype=torch.float64):
    t = torch.as_tensor(np.asarray(x), dtype=dtype)
    return t[None, None] if t.ndim == 2 else t.permute(2, 0, 1)[None]


def relative_error(depth, gt_depth, mask):
    """Per-pixel |alpha D - D_gt| / D_gt over the mask, alpha the median ratio."""
    d, g = depth[0, 0].numpy(), gt_depth
    alpha = np.median(g[mask]) / np.median(d[mask])
    return np.abs(alpha * d[mask] - g[mask]) / g[mask]


def integrate_gt(gt, mask):
    return integrate_normals(to_torch(gt.normals_cam), K, torch.from_numpy(mask)[None, None])


def render_gt(surface, pose=np.eye(4)):
    r = Renderer(surface, CAM, DIFFUSE, LightConfig(), DIRECT)
    r.set_pose(pose)
    return r, r.ground_truth()


def test_tilted_plane_depth_from_rendered_normals():
    # the plane z = 40 seen by a camera turned 35 deg about y and 20 deg about x: depth varies 2x over the image
    pose = trimesh.transformations.rotation_matrix(0.6, [0, 1, 0]) @ trimesh.transformations.rotation_matrix(0.35, [1, 0, 0])
    _, gt = render_gt(plane(40.0, half_size_mm=400.0), pose)
    mask = gt.valid & (gt.depth_mm < 200)
    assert mask.mean() > 0.9 and gt.depth_mm[mask].max() > 1.5 * gt.depth_mm[mask].min()
    rel = relative_error(integrate_gt(gt, mask), gt.depth_mm, mask)
    assert np.median(rel) < 0.01 and np.percentile(rel, 95) < 0.02
    # the oracle can tell: integrating with the y axis flipped (Mitsuba's frame) is far off
    flipped = gt.normals_cam * np.array([1.0, -1.0, 1.0])
    bad = integrate_normals(to_torch(flipped), K, torch.from_numpy(mask)[None, None])
    assert np.median(relative_error(bad, gt.depth_mm, mask)) > 0.05


def test_sphere_cap_depth_from_rendered_normals():
    _, gt = render_gt(sphere([6.0, -4.0, 60.0], 35.0, n_theta=256, n_phi=512))
    # the cap away from the silhouette (grazing normals), where the sphere faces the camera
    dirs, _ = CAM.pixel_rays()
    facing = -np.sum(gt.normals_cam * dirs, axis=-1)
    mask = gt.valid & (facing > 0.3)
    assert mask.sum() > 1500
    rel = relative_error(integrate_gt(gt, mask), gt.depth_mm, mask)
    assert np.median(rel) < 0.01
    # a flat depth would be clearly wrong here: the cap is curved enough for the test to mean something
    assert np.median(np.abs(np.median(gt.depth_mm[mask]) - gt.depth_mm[mask]) / gt.depth_mm[mask]) > 0.02


@pytest.fixture(scope="module")
def colon_frame():
    colon = build_colon(ColonConfig(length_mm=120.0, n_bends=1), seed=3)
    traj = make_trajectory(TrajectoryConfig(kind="barrel", n_frames=8, start_mm=20.0, speed_mm_per_frame=2.0), colon, seed=3)
    r = Renderer(Surface.from_mesh(colon), CAM, DIFFUSE, LightConfig(mu=2.0, intensity=1000.0), RenderConfig(spp=16, max_depth=2))
    r.set_pose(traj.world_T_cam[2])
    return r.ground_truth(), r.rgb(seed=0)


def test_colon_frame_depth_from_rendered_normals(colon_frame):
    gt, _ = colon_frame
    # away from occlusions: drop the occluding pixels and a one-pixel rim around them, keep near pixels
    near = gt.valid & (gt.depth_mm < 100)
    usable = near & ~ndi.binary_dilation(gt.occlusion | ~gt.valid, iterations=1)
    labels, n = ndi.label(usable)
    largest = labels == (np.argmax(np.bincount(labels.ravel())[1:]) + 1)
    assert largest.sum() > 2000
    rel = relative_error(integrate_gt(gt, largest), gt.depth_mm, largest)
    assert np.median(rel) < 0.01
    # with the ground truth as reference every connected region gets its own offset right too
    ref = torch.from_numpy(np.where(gt.valid, gt.depth_mm, 1.0)).double()[None, None]
    d = integrate_normals(to_torch(gt.normals_cam), K, torch.from_numpy(usable)[None, None], reference=ref)
    rel_all = np.abs(d[0, 0].numpy()[usable] - gt.depth_mm[usable]) / gt.depth_mm[usable]
    assert np.median(rel_all) < 0.01


def test_nr_overfits_a_rendered_colon_frame(colon_frame):
    """Phase-1-style overfitting of one frame (analytic integrator, L_gt): the refined depth beats the initial depth it refines."""
    gt, img = colon_frame
    torch.manual_seed(0)
    mask = gt.valid & ~gt.occlusion & (gt.depth_mm < 100)
    depth_gt = torch.from_numpy(np.where(gt.valid, gt.depth_mm, 0.0)).float()[None, None]
    normals_gt = to_torch(gt.normals_cam, torch.float32)
    rgb = to_torch(np.clip(img, 0, 1), torch.float32)
    Kf = K.float()
    m = torch.from_numpy(mask)[None, None]
    # initial depth: the ground truth heavily smoothed and rescaled (an "ND init" that misses the folds)
    filled = np.where(gt.valid, gt.depth_mm, np.median(gt.depth_mm[gt.valid]))
    init = torch.from_numpy(ndi.gaussian_filter(filled, 8.0)).float()[None, None] * 0.7
    model = NormalDepthRefiner(RefineConfig(iterations=1, coarsest=40, width=16, resblocks=1, integrator_width=8, integrator="analytic"))
    opt = torch.optim.Adam(model.parameters(), lr=3e-4)
    # depth in units of its median (as train_nr does), so the depth term does not swamp the normal term
    depth_rel = depth_gt / depth_gt[m].median()

    def depth_error(d):
        alpha = median_scale(d, depth_gt, m)
        return float(((alpha * d - depth_gt).abs() / depth_gt.clamp(min=1e-6))[m].mean())

    e0 = depth_error(init)
    # One reading, at the last step. With the analytic integrator's own grazing guard (grazing_eps 1e-3) this
    # run spiked at step 48 (one pixel's depth moved 16x, the error doubled for a few steps); RefineConfig's
    # grazing_eps keeps every step of it under the spike factor (benchmarks/nr_spikes.py).
    spikes = 0
    for _ in range(100):
        out = model(rgb, Kf, mask=m, depth=init)
        spikes += out.spikes()
        loss = gt_loss(out.normals, out.depths, normals_gt, depth_rel, m)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        out = model(rgb, Kf, mask=m, depth=init)
    e1 = depth_error(out.depth)
    assert spikes == 0
    assert e1 < 0.6 * e0, (e0, e1)
    # and the refined normals are closer to the truth than the initial depth's normals
    n0 = normals_from_depth(init, Kf)
    ang = lambda n: float((n * normals_gt).sum(1, keepdim=True)[m].clamp(-1, 1).acos().mean())  # noqa: E731
    assert ang(out.normal) < ang(n0)
