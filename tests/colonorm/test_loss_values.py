"""The value of L_init on a fixed input, against independent implementations.

Monodepth2's objective is written here again from its published equations (Godard et al., ICCV 2019, and
its ``trainer.py`` / ``layers.py`` with default options, as restated in docs/METHOD.md section 1): average-pooled SSIM,
back-projection and ``grid_sample(padding_mode="border", align_corners=True)`` warps of every scale's
upsampled disparity, the per-pixel minimum over [identity errors - 1e-5, warped errors] averaged over all
pixels, and ``1e-3 / 2^s`` times the edge-aware smoothness of each scale's own mean-normalised disparity.
Nothing of :mod:`colonorm.losses` or :mod:`colonorm.geometry` is used by the oracle.

The NormDepth reading (Eq. 6 with the paper's mask) is combined here from the per-pixel terms, whose own
formulas are checked in ``test_losses.py``; what this checks is how they are combined: the mask, the mean,
the scales and the gradient-free parts.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from colonorm.losses import (
    MONODEPTH2,
    InitLossWeights,
    depth_consistency,
    init_loss,
    normal_consistency,
    orthogonality,
    specular_mask,
)

D64 = torch.float64
H, W = 16, 24
MIN_D, MAX_D = 1.0, 100.0


def axis_angle(rx, ry, rz, t):
    """A rigid transform from a small rotation (Rodrigues) and a translation, (1, 4, 4)."""
    r = torch.tensor([rx, ry, rz], dtype=D64)
    a = float(r.norm())
    k = r / a
    Kx = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=D64)
    R = torch.eye(3, dtype=D64) + math.sin(a) * Kx + (1 - math.cos(a)) * Kx @ Kx
    T = torch.eye(4, dtype=D64)
    T[:3, :3], T[:3, 3] = R, torch.tensor(t, dtype=D64)
    return T[None]


@pytest.fixture(scope="module")
def case():
    """Smooth random images, a source that equals the target in its left third (stationary pixels) and
    poses that push part of the target out of each source's view (the border handling matters)."""
    g = torch.Generator().manual_seed(7)

    def smooth_image():
        x = torch.rand(1, 3, H // 4, W // 4, generator=g, dtype=D64)
        return F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False) * 0.8 + 0.1 \
            + 0.05 * torch.rand(1, 3, H, W, generator=g, dtype=D64)

    target = smooth_image()
    src0, src1 = smooth_image(), smooth_image()
    src0[..., : W // 3] = target[..., : W // 3]
    K = torch.tensor([[[20.0, 0, W / 2 - 0.5], [0, 20.0, H / 2 - 0.5], [0, 0, 1]]], dtype=D64)
    poses = [axis_angle(0.02, -0.05, 0.01, [1.5, -0.5, 0.8]), axis_angle(-0.03, 0.04, 0.02, [-2.0, 0.7, -1.0])]
    sigmoids = [torch.rand(1, 1, H // 2**s, W // 2**s, generator=g, dtype=D64) * 0.3 + 0.05 for s in range(4)]
    return target, [src0, src1], poses, K, sigmoids


def depth_of(sigmoid):
    lo, hi = 1 / MAX_D, 1 / MIN_D
    return 1 / (lo + (hi - lo) * sigmoid)


# ---- Monodepth2, from its equations -------------------------------------------------------------


def md2_ssim_error(x, y):
    pool = torch.nn.AvgPool2d(3, 1)
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = pool(x), pool(y)
    sigma_x, sigma_y, sigma_xy = pool(x**2) - mu_x**2, pool(y**2) - mu_y**2, pool(x * y) - mu_x * mu_y
    n = (2 * mu_x * mu_y + 0.01**2) * (2 * sigma_xy + 0.03**2)
    d = (mu_x**2 + mu_y**2 + 0.01**2) * (sigma_x + sigma_y + 0.03**2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def md2_reprojection_loss(pred, target):
    return 0.85 * md2_ssim_error(pred, target).mean(1, True) + 0.15 * (target - pred).abs().mean(1, True)


def md2_warp(src, depth, K, T):
    ys, xs = torch.meshgrid(torch.arange(H, dtype=D64), torch.arange(W, dtype=D64), indexing="ij")
    pix = torch.stack([xs.flatten(), ys.flatten(), torch.ones(H * W, dtype=D64)])[None]
    cam = torch.cat([depth.view(1, 1, -1) * (torch.linalg.inv(K) @ pix), torch.ones(1, 1, H * W, dtype=D64)], 1)
    p = (K @ T[:, :3, :]) @ cam
    uv = p[:, :2] / (p[:, 2:3] + 1e-7)
    uv = uv.view(1, 2, H, W).permute(0, 2, 3, 1)
    uv = (uv / torch.tensor([W - 1, H - 1], dtype=D64) - 0.5) * 2
    return F.grid_sample(src, uv, padding_mode="border", align_corners=True)


def md2_smooth_loss(disp, img):
    gx = (disp[:, :, :, :-1] - disp[:, :, :, 1:]).abs()
    gy = (disp[:, :, :-1, :] - disp[:, :, 1:, :]).abs()
    ix = (img[:, :, :, :-1] - img[:, :, :, 1:]).abs().mean(1, True)
    iy = (img[:, :, :-1, :] - img[:, :, 1:, :]).abs().mean(1, True)
    return (gx * torch.exp(-ix)).mean() + (gy * torch.exp(-iy)).mean()


def monodepth2_loss(target, sources, poses, K, sigmoids):
    identity = torch.cat([md2_reprojection_loss(s, target) for s in sources], 1) - 1e-5
    total = 0.0
    for s, disp in enumerate(sigmoids):
        disp_full = F.interpolate(disp, size=(H, W), mode="bilinear", align_corners=False)
        depth = depth_of(disp_full)
        reproj = torch.cat([md2_reprojection_loss(md2_warp(src, depth, K, T), target) for src, T in zip(sources, poses)], 1)
        loss = torch.cat([identity, reproj], 1).min(1).values.mean()
        color_s = F.interpolate(target, size=disp.shape[-2:], mode="area")
        norm_disp = disp / (disp.mean((2, 3), True) + 1e-7)
        total = total + loss + 1e-3 * md2_smooth_loss(norm_disp, color_s) / 2**s
    return total / len(sigmoids)


def test_monodepth2_preset_is_monodepth2s_objective(case):
    target, sources, poses, K, sigmoids = case
    expected = monodepth2_loss(target, sources, poses, K, sigmoids)
    got = init_loss(target, sources, [depth_of(s) for s in sigmoids], poses, K, weights=MONODEPTH2,
                    depth_range_mm=(MIN_D, MAX_D))
    assert torch.allclose(got.total, expected, rtol=1e-9, atol=1e-12), (float(got.total), float(expected))
    # the case exercises what differs between readings: stationary pixels and projections out of view
    assert 0.05 < float(got.mask_fraction) < 0.95
    changed = {"invalid_projections": "mask", "photo_mean": "masked", "smoothness_scale": "full",
               "smoothness_of": "inverse_depth", "specular": True}
    for name, value in changed.items():
        other = init_loss(target, sources, [depth_of(s) for s in sigmoids], poses, K,
                          weights=InitLossWeights(**{**MONODEPTH2.__dict__, name: value}), depth_range_mm=(MIN_D, MAX_D))
        assert not torch.isclose(other.total, expected, rtol=1e-6), name


def test_monodepth2_preset_gradient_matches_the_independent_objective(case):
    target, sources, poses, K, sigmoids = case
    a = [s.clone().requires_grad_() for s in sigmoids]
    monodepth2_loss(target, sources, poses, K, a).backward()
    b = [s.clone().requires_grad_() for s in sigmoids]
    init_loss(target, sources, [depth_of(s) for s in b], poses, K, weights=MONODEPTH2, depth_range_mm=(MIN_D, MAX_D)).total.backward()
    for x, y in zip(a, b):  # Monodepth2 divides by z + 1e-7, colonorm by z: ~1e-6 of the largest gradient
        assert x.grad.abs().max() > 0
        assert torch.allclose(x.grad, y.grad, rtol=1e-5, atol=1e-5 * float(x.grad.abs().max()))


# ---- NormDepth's L_init, combined by hand from the per-pixel terms -------------------------------


def normdepth_loss(target, sources, poses, K, sigmoids, normals_t, depths_s, normals_s, w: InitLossWeights):
    """Eq. 6, the defaults' reading: M = valid projection of the winning source x auto-mask x (1 - specular);
    photometric minimum over the valid sources; every masked term averaged over all pixels (auto-masked
    pixels count with their identity error in L_photo, masked-out pixels with 0); L_orth over all pixels;
    L_sm as Monodepth2's."""
    ident = torch.cat([md2_reprojection_loss(s, target) for s in sources], 1).min(1, True).values
    not_spec = 1 - specular_mask(target)
    total = 0.0
    for s, disp in enumerate(sigmoids):
        depth = depth_of(F.interpolate(disp, size=(H, W), mode="bilinear", align_corners=False))
        errs, valid, nterm, dterm = [], [], [], []
        ys, xs = torch.meshgrid(torch.arange(H, dtype=D64), torch.arange(W, dtype=D64), indexing="ij")
        X = depth[0, 0] * (torch.linalg.inv(K[0]) @ torch.stack([xs, ys, torch.ones_like(xs)]).view(3, -1)).view(3, H, W)
        for src, T, d_s, n_s in zip(sources, poses, depths_s, normals_s):
            Xs = (T[0, :3, :3] @ X.view(3, -1) + T[0, :3, 3:]).view(3, H, W)
            uv = (K[0] @ Xs.view(3, -1)).view(3, H, W)
            u, v = uv[0] / uv[2], uv[1] / uv[2]
            grid = torch.stack([u / (W - 1) * 2 - 1, v / (H - 1) * 2 - 1], -1)[None]
            errs.append(md2_reprojection_loss(F.grid_sample(src, grid, padding_mode="border", align_corners=True), target))
            valid.append(((u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5) & (Xs[2] > 0)).to(D64)[None, None])
            n_at = F.grid_sample(n_s, grid, padding_mode="border", align_corners=True)
            nterm.append(normal_consistency(n_at / n_at.norm(dim=1, keepdim=True), normals_t, T))
            dterm.append(depth_consistency(F.grid_sample(d_s, grid, padding_mode="border", align_corners=True), Xs[2][None, None]))
        err, valid = torch.cat(errs, 1), torch.cat(valid, 1)
        photo, best = torch.where(valid > 0, err, torch.full_like(err, 1e9)).min(1, True)
        keep = valid.gather(1, best) * not_spec
        stationary = photo >= ident - w.automask_margin
        m = keep * (~stationary).to(D64)
        l_photo = (torch.where(stationary, ident - w.automask_margin, photo) * keep).mean()
        l_norm = (torch.cat(nterm, 1).gather(1, best) * m).mean()
        l_depth = (torch.cat(dterm, 1).gather(1, best) * m).mean()
        l_orth = orthogonality(normals_t, depth, K).mean()
        color_s = F.interpolate(target, size=disp.shape[-2:], mode="area")
        l_sm = md2_smooth_loss(disp / (disp.mean((2, 3), True) + 1e-7), color_s)
        total = total + l_photo + w.normal * l_norm + w.depth * l_depth + w.orthogonality * l_orth + w.smoothness / 2**s * l_sm
    return total / len(sigmoids)


def test_normdepth_init_loss_value(case):
    target, sources, poses, K, sigmoids = case
    g = torch.Generator().manual_seed(11)

    def normals():
        n = torch.randn(1, 3, H, W, generator=g, dtype=D64) * 0.3 + torch.tensor([0, 0, -1.0], dtype=D64).view(1, 3, 1, 1)
        return n / n.norm(dim=1, keepdim=True)

    n_t = normals()
    n_s = [normals(), normals()]
    d_s = [depth_of(F.interpolate(s, size=(H, W), mode="bilinear", align_corners=False)) * 1.1 for s in (sigmoids[0], sigmoids[1])]
    # a bright patch: the specular mask removes pixels from M
    target = target.clone()
    target[..., 4:7, 10:14] = 1.0
    w = InitLossWeights()
    assert w.photo_mean == "all" and w.invalid_projections == "mask" and w.smoothness_scale == "native" and w.specular
    expected = normdepth_loss(target, sources, poses, K, sigmoids, n_t, d_s, n_s, w)
    got = init_loss(target, sources, [depth_of(s) for s in sigmoids], poses, K, n_t, d_s, n_s, w, depth_range_mm=(MIN_D, MAX_D))
    assert float(specular_mask(target).mean()) > 0.02
    assert torch.allclose(got.total, expected, rtol=1e-9, atol=1e-12), (float(got.total), float(expected))
