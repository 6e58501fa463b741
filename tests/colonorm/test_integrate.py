"""Analytic depth-from-normal integration (colonorm.integrate) against closed-form surfaces.

Oracles: planes and spheres whose z-depth and normals are computed in closed form for the
project's pinhole camera (OpenCV frame, integer pixel centres); finite differences of the analytic
log depth; torch.autograd.gradcheck of the sparse solve; hand-computed scale conventions.
"""


import re

import pytest
import torch

from colonorm.geometry import rays
from colonorm.integrate import FactorCache, depth_log_gradients, edge_targets, integrate_normals, log_depth_gradients

H, W = 40, 48


def camera(f=30.0, h=H, w=W, cx=None, cy=None, dtype=torch.float64):
    cx = (w - 1) / 2 if cx is None else cx
    cy = (h - 1) / 2 if cy is None else cy
    return torch.tensor([[[f, 0.0, cx], [0.0, 0.8 * f, cy], [0.0, 0.0, 1.0]]], dtype=dtype)


def plane_scene(n, c, K, h=H, w=W):
    """The plane n . X = c (c < 0: in front, facing the camera): z-depth and normals."""
    n = torch.tensor(n, dtype=K.dtype)
    n = n / n.norm()
    r = rays(K, h, w)
    depth = c / (n.view(1, 3, 1, 1) * r).sum(1, keepdim=True)
    return depth, n.view(1, 3, 1, 1).expand(1, 3, h, w).clone()


def sphere_scene(center, radius, K, h=H, w=W):
    """Near intersection of every pixel's ray with a sphere: z-depth, outward normals, hit mask."""
    c = torch.tensor(center, dtype=K.dtype).view(1, 3, 1, 1)
    r = rays(K, h, w)
    rn = r / r.norm(dim=1, keepdim=True)
    b = (rn * c).sum(1, keepdim=True)
    disc = b**2 - (c * c).sum(1, keepdim=True) + radius**2
    t = b - disc.clamp(min=0).sqrt()
    X = t * rn
    return X[:, 2:3], (X - c) / radius, disc > 0


def cap(normals, hit, K, min_cos=0.3):
    """Hit pixels whose normal faces the ray by more than ``min_cos`` (away from the grazing silhouette)."""
    r = rays(K, normals.shape[-2], normals.shape[-1])
    return hit & (-(normals * r).sum(1, keepdim=True) / r.norm(dim=1, keepdim=True) > min_cos)


def median_rel(d, gt, m):
    alpha = gt[m].median() / d[m].median()
    return float(((alpha * d - gt).abs() / gt)[m].median())


def test_log_depth_gradients_match_finite_differences_of_a_sphere():
    K = camera(cx=20.0, cy=22.5)  # off-centre principal point: a / b enter the formula
    depth, normals, hit = sphere_scene([4.0, -3.0, 70.0], 50.0, K)
    u, v = log_depth_gradients(normals, K)
    gx, gy = depth_log_gradients(depth)
    inner = cap(normals, hit, K)
    inner[..., :2, :] = inner[..., -2:, :] = inner[..., :, :2] = inner[..., :, -2:] = False
    scale = u[inner].abs().max()
    assert scale > 1e-3  # the surface is tilted enough for the test to mean something
    assert (u - gx)[inner].abs().max() < 0.05 * scale and (v - gy)[inner].abs().max() < 0.05 * scale
    assert (u + gx)[inner].abs().max() > 0.5 * scale and (v + gy)[inner].abs().max() > 0.5 * scale  # a sign error would show
    # sign convention: depth grows to the right (+x) on a plane turned about the y axis
    d, n = plane_scene([0.3, 0.0, -1.0], -40.0, K)
    u, v = log_depth_gradients(n, K)
    assert d[0, 0, 20, 30] > d[0, 0, 20, 10] and (u > 0).all() and v.abs().max() < 1e-12


def test_depth_log_gradients_hand_computed():
    x = torch.arange(W, dtype=torch.float64).view(1, 1, 1, W).expand(1, 1, H, W)
    y = torch.arange(H, dtype=torch.float64).view(1, 1, H, 1).expand(1, 1, H, W)
    gx, gy = depth_log_gradients(torch.exp(0.05 * x - 0.02 * y))
    assert torch.allclose(gx, torch.full_like(gx, 0.05)) and torch.allclose(gy, torch.full_like(gy, -0.02))


@pytest.mark.parametrize("n", [(0.0, 0.0, -1.0), (0.5, -0.3, -0.8), (-0.6, 0.4, -0.7)])
def test_plane_is_integrated_exactly(n):
    K = camera()
    depth, normals = plane_scene(n, -30.0, K)
    mask = (depth > 0) & (depth < 300)
    assert mask.float().mean() > 0.6
    d = integrate_normals(normals, K, mask)
    assert median_rel(d, depth, mask) < 1e-5
    # plane-exact edge targets are the true log-depth steps
    gx, _ = edge_targets(normals, K)
    true = torch.log(depth[..., 1:]) - torch.log(depth[..., :-1])
    ok = mask[..., 1:] & mask[..., :-1]
    assert (gx - true)[ok].abs().max() < 1e-9


def test_sphere_cap_recovers_depth_up_to_scale():
    K = camera()
    depth, normals, hit = sphere_scene([5.0, -3.0, 60.0], 40.0, K)
    mask = cap(normals, hit, K)
    d = integrate_normals(normals, K, mask)
    assert median_rel(d, depth, mask) < 2e-3
    # scale convention: masked mean 1 without a reference, and positive everywhere
    assert float(d[mask].mean()) == pytest.approx(1.0, rel=1e-9) and (d > 0).all()
    # the reference's masked mean otherwise; pixels outside the mask take the reference
    ref = torch.full_like(depth, 50.0)
    d2 = integrate_normals(normals, K, mask, reference=ref)
    assert float(d2[mask].mean()) == pytest.approx(50.0, rel=1e-9)
    assert torch.equal(d2[~mask], ref[~mask])


def test_disconnected_regions_take_their_offsets_from_the_reference():
    K = camera()
    depth, normals, hit = sphere_scene([0.0, 0.0, 60.0], 45.0, K)
    mask = cap(normals, hit, K)
    mask[..., :, W // 2 - 1: W // 2 + 1] = False  # two regions, no edge between them
    d = integrate_normals(normals, K, mask, reference=depth)
    assert float(((d - depth).abs() / depth)[mask].max()) < 5e-3
    # without the reference, the regions are independent: each has geometric mean 1 before the global rescale
    d1 = integrate_normals(normals, K, mask)
    left, right = mask.clone(), mask.clone()
    left[..., W // 2:] = False
    right[..., : W // 2] = False
    gl, gr = torch.log(d1[left]).mean(), torch.log(d1[right]).mean()
    assert float((gl - gr).abs()) < 1e-6


def test_integration_is_differentiable():
    K = camera(f=6.0, h=7, w=8)
    _, normals, _ = sphere_scene([0.5, -0.3, 30.0], 25.0, K, h=7, w=8)
    normals = normals.clone().requires_grad_(True)
    mask = torch.ones(1, 1, 7, 8, dtype=torch.bool)
    mask[..., 0, 0] = False
    ref = torch.full((1, 1, 7, 8), 2.0, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda n, r: integrate_normals(n, K, mask, reference=r), (normals, ref), eps=1e-6, atol=1e-6)


def test_float32_gradients_are_not_swamped_by_the_offset_mode():
    """The prior's 1/lam amplification of each region's constant mode must cancel in the backward."""
    K32 = camera(dtype=torch.float32)
    _, normals, hit = sphere_scene([2.0, 1.0, 60.0], 45.0, camera())
    n32 = normals.float().requires_grad_(True)
    n64 = normals.clone().requires_grad_(True)
    w = torch.rand(1, 1, H, W, dtype=torch.float64)
    hit = cap(normals, hit, camera())
    (integrate_normals(n32, K32, hit) * w.float()).sum().backward()
    (integrate_normals(n64, camera(), hit) * w).sum().backward()
    assert torch.allclose(n32.grad.double(), n64.grad, atol=1e-4 * float(n64.grad.abs().max()))


def test_factor_cache_reuses_a_mask():
    K = camera()
    depth, normals, hit = sphere_scene([0.0, 0.0, 60.0], 45.0, K)
    hit = cap(normals, hit, K)
    cache = FactorCache(2)
    a = integrate_normals(normals, K, hit, cache=cache)
    b = integrate_normals(normals, K, hit, cache=cache)
    assert len(cache) == 1 and torch.equal(a, b)
    integrate_normals(normals, K, None, cache=cache)
    assert len(cache) == 2


def test_batches_are_independent():
    K = camera().repeat(2, 1, 1)
    d1, n1 = plane_scene((0.2, 0.1, -1.0), -30.0, K[:1])
    d2, n2, hit = sphere_scene([0.0, 0.0, 60.0], 45.0, K[:1])
    hit = cap(n2, hit, K[:1])
    normals = torch.cat([n1, n2])
    mask = torch.cat([torch.ones_like(hit), hit])
    d = integrate_normals(normals, K, mask)
    assert median_rel(d[:1], d1, mask[:1]) < 1e-5 and median_rel(d[1:], d2, mask[1:]) < 2e-3


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(normals=torch.zeros(1, 2, H, W)), "normals: expected 3 channels"),
        (dict(K=torch.eye(3)[None].repeat(2, 1, 1)), "K: expected shape (1, 3, 3)"),
        (dict(K=torch.tensor([[[30.0, 1.0, 23.5], [0.0, 30.0, 19.5], [0.0, 0.0, 1.0]]])), "without skew"),
        (dict(mask=torch.zeros(1, 1, H, W, dtype=torch.bool)), "empty mask"),
        (dict(mask=torch.ones(1, 1, H, W + 1)), "mask: expected shape (1, 1, 40, 48)"),
        (dict(mask=[[1]]), "mask: expected a torch.Tensor"),
        (dict(reference=torch.zeros(1, 1, H, W)), "reference: expected positive depth"),
        (dict(lam=0.0), "lam: expected a small positive prior weight"),
    ],
)
def test_bad_input_is_rejected_with_a_message(kwargs, message):
    args = dict(normals=torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1).expand(1, 3, H, W).clone(), K=camera(dtype=torch.float32))
    args.update(kwargs)
    with pytest.raises(ValueError, match=re.escape(message)):
        integrate_normals(**args)
