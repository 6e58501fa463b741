"""Mitsuba's light gradients (simlab.diffrender) against finite differences and against the torch
light-field model (colonorm.lightfield) fed with the rendered ground truth of the same frame.

Oracles: central finite differences of the Mitsuba render (same seed, so the same Monte Carlo
estimate); torch autograd of ``I0 rho / pi * A(mu) * max(0, N . F)`` on the exact depth and normals;
the closed-form identity d image / d log I0 = image; the ``path`` render of :meth:`Renderer.rgb`.
Direct light only (max_depth 2) on a Lambertian wall of constant albedo, so the torch model is the
whole image formation.
"""

import math

import numpy as np
import pytest
import simlab  # noqa: F401  (selects libLLVM before drjit is imported)
import torch
import trimesh

from colonorm.lightfield import lambertian_shading, light_field
from simlab.camera_config import CameraConfig, make_camera
from simlab.colon import ColonConfig, build_colon
from simlab.config import LightConfig, MaterialConfig, RenderConfig
from simlab.diffrender import DiffRenderer
from simlab.render import Renderer
from simlab.scene import Surface
from simlab.shapes import cylinder
from simlab.trajectory import TrajectoryConfig, make_trajectory

RHO = 0.5
DIFFUSE = MaterialConfig(model="diffuse", albedo=(RHO, RHO, RHO), vessel_density=0.0)
DIRECT = RenderConfig(spp=4, max_depth=2)
CAMERA = make_camera(CameraConfig(model="pinhole", width=80, height=64, fov_deg=100.0))
SPP = 8


def _tilted_pose():
    """Inside a 20 mm cylinder, 6 mm off its axis and tilted 20 degrees towards the wall."""
    pose = trimesh.transformations.rotation_matrix(math.radians(20.0), [0, 1, 0])
    pose[:3, 3] = [-6.0, 2.0, 0.0]
    return pose


@pytest.fixture(scope="module")
def cylinder_surface():
    return cylinder(20.0, z_min_mm=-40.0, z_max_mm=300.0, n_around=192, n_along=120)


@pytest.fixture(scope="module")
def colon_scene():
    colon = build_colon(ColonConfig(length_mm=90.0, n_sessile_polyps=1, n_pedunculated_polyps=0), seed=3)
    traj = make_trajectory(TrajectoryConfig(kind="barrel", n_frames=1, start_mm=20.0), colon, seed=3)
    return Surface.from_mesh(colon), traj.world_T_cam[0]


def torch_model(gt, camera, mu, intensity, profile, offset):
    """Image and per-pixel d/d mu, d/d I0 of the torch light-field model at the ground truth (float64)."""
    depth = torch.tensor(np.where(gt.valid, gt.depth_mm, 1.0), dtype=torch.float64)[None, None]
    normals = torch.tensor(gt.normals_cam, dtype=torch.float64).permute(2, 0, 1)[None]
    K = torch.tensor(camera.K, dtype=torch.float64)[None]

    def image(mu_t, i_t):
        Fdir, A = light_field(depth, K, mu_t, light_offset=offset, profile=profile)
        return lambertian_shading(normals, Fdir, A, albedo=RHO, intensity=i_t)[0, 0]

    mu_t = torch.tensor(float(mu), dtype=torch.float64, requires_grad=True)
    i_t = torch.tensor(float(intensity), dtype=torch.float64, requires_grad=True)
    img = image(mu_t, i_t)
    d_mu, d_i = torch.autograd.functional.jacobian(image, (mu_t, i_t))  # each (H, W)
    # reverse-mode autograd of the masked sum agrees with the per-pixel Jacobian
    mask = torch.tensor(gt.valid, dtype=torch.float64)
    g_mu, g_i = torch.autograd.grad((img * mask).sum(), (mu_t, i_t))
    assert torch.allclose(g_mu, (d_mu * mask).sum()) and torch.allclose(g_i, (d_i * mask).sum())
    return img.detach().numpy(), d_mu.numpy(), d_i.numpy()


def corr(a, b):
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


def compare(surface, pose, mu, profile, offset=(0.0, 0.0, 0.0), intensity=400.0):
    light = LightConfig(mu=mu, profile=profile, intensity=intensity, offset_mm=offset)
    r = Renderer(surface, CAMERA, DIFFUSE, light, DIRECT)
    r.set_pose(pose)
    gt = r.ground_truth(extras=False)
    g = DiffRenderer(r).render_with_gradients(mu, intensity, seed=1, spp=SPP)
    img_t, dmu_t, di_t = torch_model(gt, CAMERA, mu, intensity, profile, offset)
    # interior pixels: the torch model samples pixel centres, Mitsuba integrates the pixel footprint,
    # which differ where the pixel straddles a silhouette (fold or polyp edge)
    v = gt.valid.copy()
    v[1:-1, 1:-1] &= gt.valid[:-2, 1:-1] & gt.valid[2:, 1:-1] & gt.valid[1:-1, :-2] & gt.valid[1:-1, 2:]
    m_img, m_dmu, m_di = g.image.mean(-1)[v], g.d_mu.mean(-1)[v], g.d_log_intensity.mean(-1)[v] / intensity
    return {
        "image_rel": abs(m_img.mean() - img_t[v].mean()) / img_t[v].mean(),
        "mu_rel": abs(m_dmu.mean() - dmu_t[v].mean()) / abs(dmu_t[v].mean()),
        "mu_corr": corr(m_dmu, dmu_t[v]),
        "i_rel": abs(m_di.mean() - di_t[v].mean()) / abs(di_t[v].mean()),
        "i_corr": corr(m_di, di_t[v]),
    }


@pytest.mark.parametrize("profile, mu, offset", [
    ("cos", 1.0, (0.0, 0.0, 0.0)),
    ("cos", 2.0, (0.0, 0.0, 0.0)),
    ("cos", 4.0, (3.5, 0.0, 0.0)),
    ("exp", 2.8, (0.0, 0.0, 0.0)),
])
def test_mitsuba_gradients_match_torch_light_field_on_cylinder(cylinder_surface, profile, mu, offset):
    res = compare(cylinder_surface, _tilted_pose(), mu, profile, offset)
    assert res["image_rel"] < 0.02, res
    assert res["mu_rel"] < 0.05 and res["mu_corr"] > 0.95, res
    assert res["i_rel"] < 0.05 and res["i_corr"] > 0.95, res


def test_mitsuba_gradients_match_torch_light_field_on_colon(colon_scene):
    surface, pose = colon_scene
    res = compare(surface, pose, 2.0, "cos")
    assert res["image_rel"] < 0.03, res
    assert res["mu_rel"] < 0.05 and res["mu_corr"] > 0.95, res
    assert res["i_rel"] < 0.05 and res["i_corr"] > 0.95, res


def test_torch_comparison_can_fail(cylinder_surface):
    """The same comparison against the torch model at a different mu is clearly off (the check can tell)."""
    light = LightConfig(mu=2.0, intensity=400.0)
    r = Renderer(cylinder_surface, CAMERA, DIFFUSE, light, DIRECT)
    r.set_pose(_tilted_pose())
    gt = r.ground_truth(extras=False)
    g = DiffRenderer(r).render_with_gradients(2.0, 400.0, seed=1, spp=SPP)
    _, dmu_t, _ = torch_model(gt, CAMERA, 3.0, 400.0, "cos", (0.0, 0.0, 0.0))
    v = gt.valid
    assert abs(g.d_mu.mean(-1)[v].mean() - dmu_t[v].mean()) / abs(dmu_t[v].mean()) > 0.1


@pytest.mark.parametrize("profile, mu", [("cos", 2.0), ("exp", 2.8)])
def test_mitsuba_mu_gradient_matches_finite_differences(cylinder_surface, profile, mu):
    intensity, h = 400.0, 1e-2
    r = Renderer(cylinder_surface, CAMERA, DIFFUSE, LightConfig(mu=mu, profile=profile, intensity=intensity), DIRECT)
    r.set_pose(_tilted_pose())
    d = DiffRenderer(r)
    g = d.render_with_gradients(mu, intensity, seed=2, spp=SPP)
    fd = (d.render(mu + h, intensity, seed=2, spp=SPP) - d.render(mu - h, intensity, seed=2, spp=SPP)) / (2 * h)
    assert abs(g.d_mu.mean() - fd.mean()) / abs(fd.mean()) < 1e-3
    assert corr(g.d_mu, fd) > 0.999
    fd_i = (d.render(mu, intensity * math.exp(h), seed=2, spp=SPP) - d.render(mu, intensity * math.exp(-h), seed=2, spp=SPP)) / (2 * h)
    assert abs(g.d_log_intensity.mean() - fd_i.mean()) / fd_i.mean() < 1e-3
    # the image is linear in I0: d image / d log I0 is the image itself (another Monte Carlo
    # estimate of it: the derivative pass draws its own pixel jitter)
    assert abs(g.d_log_intensity.mean() / g.image.mean() - 1.0) < 1e-3
    assert corr(g.d_log_intensity, g.image) > 0.995


def test_loss_gradient_matches_finite_differences_and_forward_mode(cylinder_surface):
    r = Renderer(cylinder_surface, CAMERA, DIFFUSE, LightConfig(mu=2.0, intensity=400.0), DIRECT)
    r.set_pose(_tilted_pose())
    d = DiffRenderer(r)
    target = d.render(3.0, 500.0, seed=7, spp=SPP)
    w = np.ones(target.shape[:2])
    li, h = math.log(400.0), 1e-3
    lg = d.loss_gradients(2.0, li, target, w, seed=3, spp=SPP)
    fd_mu = (d.loss_gradients(2.0 + h, li, target, w, seed=3, spp=SPP).loss - d.loss_gradients(2.0 - h, li, target, w, seed=3, spp=SPP).loss) / (2 * h)
    fd_li = (d.loss_gradients(2.0, li + h, target, w, seed=3, spp=SPP).loss - d.loss_gradients(2.0, li - h, target, w, seed=3, spp=SPP).loss) / (2 * h)
    assert abs(lg.d_mu - fd_mu) < 2e-3 * abs(fd_mu)
    assert abs(lg.d_log_intensity - fd_li) < 2e-3 * abs(fd_li)
    g = d.render_with_gradients(2.0, 400.0, seed=3, spp=SPP)
    chain = 2 * np.sum((g.image - target) * g.d_mu) / np.sum(target**2)
    assert abs(lg.d_mu - chain) < 1e-3 * abs(chain)


def test_prb_image_matches_path_render_and_restore(cylinder_surface):
    light = LightConfig(mu=2.0, intensity=400.0)
    r = Renderer(cylinder_surface, CAMERA, DIFFUSE, light, DIRECT)
    r.set_pose(_tilted_pose())
    ref = r.rgb(seed=4, spp=SPP)
    d = DiffRenderer(r)
    img = d.render(2.0, 400.0, seed=4, spp=SPP)
    assert abs(img.mean() - ref.mean()) / ref.mean() < 2e-3
    brighter = d.render(2.0, 800.0, seed=4, spp=SPP)
    assert abs(brighter.mean() / img.mean() - 2.0) < 1e-4
    d.render(5.0, 100.0)  # change the scene's light, then put the config's light back
    d.restore()
    assert abs(r.rgb(seed=4, spp=SPP).mean() - ref.mean()) < 1e-6 * ref.mean() + 1e-9


def test_bad_light_values_are_named(cylinder_surface):
    r = Renderer(cylinder_surface, CAMERA, DIFFUSE, LightConfig(), DIRECT)
    d = DiffRenderer(r)
    with pytest.raises(ValueError, match=r"mu: expected a finite value >= 0, got -1.0"):
        d.render(-1.0, 400.0)
    with pytest.raises(ValueError, match=r"intensity: expected a finite value > 0, got 0.0"):
        d.render_with_gradients(1.0, 0.0)
    with pytest.raises(ValueError, match=r"target: expected a finite \(64, 80, 3\) image"):
        d.loss_gradients(1.0, 0.0, np.zeros((10, 10, 3)), np.ones((10, 10)))
