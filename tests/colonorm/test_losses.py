"""colonorm.losses: reference implementations, hand-computed cases, properties and gradchecks."""

import dataclasses
import numpy as np
import pytest
import torch

from colonorm.geometry import normals_from_depth, relative_pose
from colonorm.losses import (
    InitLossWeights,
    depth_consistency,
    dfn_loss,
    gt_loss,
    init_loss,
    min_reprojection,
    normal_consistency,
    orthogonality,
    photometric_error,
    smoothness,
    specular_mask,
)

D64 = torch.float64


@pytest.fixture(autouse=True)
def seeded():
    """Every test draws its random inputs from seed 0, whatever ran before it (and leaves the global RNG as found)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        yield


def K_of(B=1, H=12, W=16, f=12.0, dtype=D64):
    return torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=dtype).repeat(B, 1, 1)


def unit(x):
    return torch.nn.functional.normalize(x, dim=1)


def slow_ssim(x, y):
    """Reference SSIM map: 3x3 uniform window, C1 = 0.01^2, C2 = 0.03^2, reflection padding
    (scipy's 'mirror' = torch's 'reflect': the edge pixel is not repeated)."""
    from scipy.ndimage import correlate

    w = np.full((3, 3), 1.0 / 9.0)
    f = lambda z: correlate(z, w, mode="mirror")
    m1, m2 = f(x), f(y)
    s11, s22, s12 = f(x * x) - m1**2, f(y * y) - m2**2, f(x * y) - m1 * m2
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * m1 * m2 + c1) * (2 * s12 + c2)) / ((m1**2 + m2**2 + c1) * (s11 + s22 + c2))


def test_ssim_term_matches_a_slow_reference():
    a = torch.rand(1, 3, 20, 24, dtype=D64)
    b = (a + 0.1 * torch.randn_like(a)).clamp(0, 1)
    err = photometric_error(a, b, alpha=1.0)  # = (1 - SSIM) / 2 averaged over channels
    ref = np.mean([(1 - slow_ssim(a[0, c].numpy(), b[0, c].numpy())) / 2 for c in range(3)], axis=0)
    assert np.allclose(err[0, 0].numpy(), ref, atol=1e-8)


def test_ssim_matches_scikit_image_inside_the_border():
    from skimage.metrics import structural_similarity

    from colonorm.losses import ssim

    a = torch.rand(1, 3, 20, 24, dtype=D64)
    b = (a + 0.2 * torch.randn_like(a)).clamp(0, 1)
    ref = structural_similarity(a[0].permute(1, 2, 0).numpy(), b[0].permute(1, 2, 0).numpy(), win_size=3, data_range=1.0,
                                channel_axis=2, gaussian_weights=False, use_sample_covariance=False, full=True)[1]
    ours = ssim(a, b)[0].permute(1, 2, 0).numpy()
    assert np.abs(ours - ref)[1:-1, 1:-1].max() < 1e-10
    assert ours.min() < 0.5  # the noise is strong enough that the comparison means something


def test_photometric_error_zero_on_identical_and_l1_part():
    a = torch.rand(2, 3, 8, 9)
    assert photometric_error(a, a).abs().max() < 1e-5
    assert torch.allclose(photometric_error(a, a + 0.1, alpha=0.0), torch.full((2, 1, 8, 9), 0.1), atol=1e-6)


def test_automask_hides_a_static_pair_and_keeps_a_moving_one():
    err_static = torch.rand(1, 1, 5, 5)
    _, mask = min_reprojection([err_static], [err_static.clone()])
    assert mask.sum() == 0
    _, mask = min_reprojection([err_static * 0.5], [err_static + 0.1])
    assert mask.all()


def test_smoothness_zero_for_constant_and_grows_with_noise():
    img = torch.rand(1, 3, 10, 12)
    flat = torch.full((1, 1, 10, 12), 30.0)
    assert smoothness(flat, img) == 0
    small = smoothness(flat + 0.5 * torch.rand_like(flat), img)
    big = smoothness(flat + 5.0 * torch.rand_like(flat), img)
    assert 0 < small < big
    # scale-free: multiplying depth by a constant changes nothing (mean-normalised inverse depth)
    d = flat + 5.0 * torch.rand_like(flat)
    assert torch.allclose(smoothness(d, img), smoothness(3.0 * d, img), rtol=1e-5)


def test_normal_consistency_hand_case():
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    T = torch.eye(4, dtype=D64)[None]
    T[0, :3, :3] = axis_angle_to_rotation_matrix(torch.tensor([[0.0, 0.3, 0.0]], dtype=D64))
    n_t = unit(torch.randn(1, 3, 4, 5, dtype=D64))
    n_s = (T[0, :3, :3] @ n_t.reshape(3, -1)).reshape(1, 3, 4, 5)
    assert normal_consistency(n_s, n_t, T).abs().max() < 1e-12
    n_other = n_s.clone()
    n_other[:, 0] += 0.1
    assert torch.allclose(normal_consistency(n_other, n_t, T), torch.full((1, 1, 4, 5), 0.1, dtype=D64))


def test_orthogonality_zero_on_a_tilted_plane_and_sine_when_normals_tilt():
    K = K_of()
    from colonorm.geometry import rays

    r = rays(K, 12, 16)
    n_plane = unit(torch.tensor([0.3, -0.2, -1.0], dtype=D64).view(1, 3, 1, 1))
    depth = 40.0 / (r * (-n_plane)).sum(1, keepdim=True)  # plane n . X = -40
    assert orthogonality(n_plane.expand(1, 3, 12, 16), depth, K)[..., 1:-1, 1:-1].max() < 1e-10
    n_true = normals_from_depth(depth, K)
    assert torch.allclose(n_true[..., 1:-1, 1:-1], n_plane.expand(1, 3, 10, 14), atol=1e-10)
    # for a fronto-parallel plane, tilting the normal by t about x gives |sin t| on the vertical pair
    # component and 0 on the horizontal one: both diagonals see |sin t| / sqrt(2)
    flat = torch.full((1, 1, 12, 16), 30.0, dtype=D64)
    t = 0.2
    n_tilt = torch.tensor([0.0, np.sin(t), -np.cos(t)], dtype=D64).view(1, 3, 1, 1).expand(1, 3, 12, 16)
    o = orthogonality(n_tilt, flat, K)[..., 1:-1, 1:-1]
    assert torch.allclose(o, torch.full_like(o, np.sin(t) / np.sqrt(2)), atol=1e-10)


def test_depth_consistency_hand_case():
    a = torch.tensor([[[[10.0, 30.0]]]])
    b = torch.tensor([[[[10.0, 10.0]]]])
    assert depth_consistency(a, b).flatten().tolist() == pytest.approx([0.0, 0.5])


def test_specular_mask_finds_white_highlights_not_red_tissue():
    img = torch.zeros(1, 3, 20, 20)
    img[:, 0] = 0.7
    img[:, 1] = 0.3
    img[:, 2] = 0.25
    img[:, :, 5:8, 5:8] = 0.95  # white highlight, not saturated
    img[:, :, 12:14, 12:14] = 1.0  # saturated
    img[:, :, 2, 15:18] = torch.tensor([0.35, 0.06, 0.05]).view(1, 3, 1)  # a dark red vessel
    img[:, :, 16, 3] = torch.tensor([0.7 + 0.2, 0.3 + 0.2, 0.25 + 0.2]).view(1, 3)  # tissue + 0.2 white: faint highlight
    img[:, :, 17, 8] = torch.tensor([0.7 + 0.05, 0.3 + 0.05, 0.25 + 0.05]).view(1, 3)  # + 0.05 white: below min_specular
    m = specular_mask(img, dilate=0)
    assert m[0, 0, 5:8, 5:8].all() and m[0, 0, 12:14, 12:14].all() and m[0, 0, 16, 3] == 1
    assert m.sum() == 9 + 4 + 1
    assert specular_mask(img, dilate=1).sum() == 25 + 16 + 9
    # the tissue colour is estimated per image: a uniformly white image has no highlight except where saturated
    grey = torch.full((1, 3, 8, 8), 0.5)
    assert specular_mask(grey, dilate=0).sum() == 0


def test_gt_loss_zero_up_to_scale_and_grows_with_error():
    d = 20 + 10 * torch.rand(1, 1, 16, 16)
    n = unit(torch.randn(1, 3, 16, 16))
    assert gt_loss([n], [d * 0.37], n, d) < 1e-4  # median scaling removes the global scale
    half = [torch.nn.functional.interpolate(d, size=(8, 8), mode="nearest") * 2.0]
    assert gt_loss([torch.nn.functional.interpolate(n, size=(8, 8), mode="nearest")], half, n, d) < 1e-4
    noisy = [gt_loss([unit(n + s * torch.randn_like(n))], [d], n, d).item() for s in (0.05, 0.2, 0.8)]
    assert noisy[0] < noisy[1] < noisy[2]


def test_dfn_loss_zero_for_consistent_normals():
    K = K_of(dtype=torch.float32)
    d = 30 + 3 * torch.rand(1, 1, 12, 16)
    n = normals_from_depth(d, K)
    assert dfn_loss([d], [n], [K]) < 1e-6
    assert dfn_loss([d], [unit(n + 0.3)], [K]) > 0.1


def scene_pair(B=1, H=12, W=16):
    """A textured plane seen from two poses: target image and the source rendered by exact warping."""
    K = K_of(B, H, W)
    depth = torch.full((B, 1, H, W), 30.0, dtype=D64)
    world_T_tgt = torch.eye(4, dtype=D64).repeat(B, 1, 1)
    world_T_src = world_T_tgt.clone()
    world_T_src[:, 0, 3] = 0.4
    return K, depth, world_T_tgt, world_T_src


def test_gradcheck_losses():
    K = K_of()
    img_a = torch.rand(1, 3, 12, 16, dtype=D64, requires_grad=True)
    img_b = torch.rand(1, 3, 12, 16, dtype=D64)
    assert torch.autograd.gradcheck(lambda a: photometric_error(a, img_b), (img_a,))
    depth = (20 + 5 * torch.rand(1, 1, 12, 16, dtype=D64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda d: smoothness(d, img_b), (depth,))
    n = unit(torch.randn(1, 3, 12, 16, dtype=D64) + torch.tensor([0, 0, -2.0], dtype=D64).view(1, 3, 1, 1)).requires_grad_()
    T = torch.eye(4, dtype=D64)[None]
    # constants must not share storage with gradcheck's inputs, and must stay away from the kinks of
    # the L1 terms (|a - b| at a = b)
    n_other = unit(torch.randn(1, 3, 12, 16, dtype=D64) + torch.tensor([0, 0, -2.0], dtype=D64).view(1, 3, 1, 1))
    d_other = depth.detach().clone() * 1.3
    assert torch.autograd.gradcheck(lambda a: normal_consistency(a, n_other * 0.9, T), (n,))
    assert torch.autograd.gradcheck(lambda a, d: orthogonality(a, d, K), (n, depth))
    assert torch.autograd.gradcheck(lambda d: depth_consistency(d, d_other), (depth,))
    assert torch.autograd.gradcheck(lambda a, d: gt_loss([a], [d], n_other, d_other + 1, detach_scale=False), (n, depth))
    assert torch.autograd.gradcheck(lambda a, d: dfn_loss([d], [a], [K]), (n, depth))
    _, _, wt, ws = scene_pair()
    rel = relative_pose(wt, ws)
    # every gradient path open: the derivative of the loss as written
    w = InitLossWeights(automask=False, specular=False, orthogonality_to_depth=True, consistency_to_pose=True)
    src = torch.rand(1, 3, 12, 16, dtype=D64)
    assert torch.autograd.gradcheck(
        lambda d, a: init_loss(img_b, [src], [d], [rel], K, a, [d_other], [n_other], w).total, (depth, n))


@pytest.mark.parametrize("flag, zeroed, blocked", [("orthogonality_to_depth", ("orthogonality",), "depth"),
                                                   ("consistency_to_pose", ("normal", "depth"), "pose")])
def test_gradient_routing_flags(flag, zeroed, blocked):
    """Oracle: with a flag off, the blocked input's gradient equals the one of the loss without the
    routed terms (lambda = 0), and every other input's gradient equals the fully open loss's."""
    _, _, wt, ws = scene_pair()
    K = K_of()
    torch.manual_seed(3)
    tgt, src = torch.rand(1, 3, 12, 16, dtype=D64), torch.rand(1, 3, 12, 16, dtype=D64)
    n_t = unit(torch.randn(1, 3, 12, 16, dtype=D64) + torch.tensor([0, 0, -2.0], dtype=D64).view(1, 3, 1, 1))
    n_s = unit(torch.randn(1, 3, 12, 16, dtype=D64) + torch.tensor([0, 0, -2.0], dtype=D64).view(1, 3, 1, 1))
    d_t = 20 + 5 * torch.rand(1, 1, 12, 16, dtype=D64)
    d_s = 20 + 5 * torch.rand(1, 1, 12, 16, dtype=D64)
    rel = relative_pose(wt, ws)
    open_w = InitLossWeights(automask=False, specular=False, orthogonality_to_depth=True, consistency_to_pose=True)

    def grads(w):
        x = {"depth": d_t.clone().requires_grad_(), "normals": n_t.clone().requires_grad_(), "pose": rel.clone().requires_grad_()}
        init_loss(tgt, [src], [x["depth"]], [x["pose"]], K, x["normals"], [d_s], [n_s], w).total.backward()
        return {k: v.grad for k, v in x.items()}

    off = grads(dataclasses.replace(open_w, **{flag: False}))
    full = grads(open_w)
    without = grads(dataclasses.replace(open_w, **{z: 0.0 for z in zeroed}))
    assert torch.allclose(off[blocked], without[blocked], rtol=1e-10, atol=1e-14)
    assert off["pose"].abs().max() > 0 and off["depth"].abs().max() > 0  # L_photo still moves both
    assert not torch.allclose(off[blocked], full[blocked])
    for k in {"depth", "normals", "pose"} - {blocked}:
        assert torch.allclose(off[k], full[k], rtol=1e-10, atol=1e-14)


def test_init_loss_errors_name_the_argument():
    K = K_of(dtype=torch.float32)
    t = torch.rand(1, 3, 12, 16)
    d = torch.full((1, 1, 12, 16), 10.0)
    T = torch.eye(4)[None]
    with pytest.raises(ValueError, match=r"sources\[0\]: expected shape \(1, 3, 12, 16\) like the target"):
        init_loss(t, [torch.rand(1, 3, 6, 8)], [d], [T], K)
    with pytest.raises(ValueError, match=r"sources: expected one pose per source"):
        init_loss(t, [t], [d], [], K)
    with pytest.raises(ValueError, match=r"depths_tgt\[0\]: expected positive depth"):
        init_loss(t, [t], [d * 0], [T], K)
    with pytest.raises(ValueError, match=r"src_T_tgt\[0\]: expected shape \(1, 4, 4\)"):
        init_loss(t, [t], [d], [torch.eye(3)[None]], K)
    with pytest.raises(ValueError, match=r"target: expected 3 channels"):
        init_loss(t[:, :1], [t], [d], [T], K)
    with pytest.raises(ValueError, match=r"depths_tgt\[1\]: expected batch 1 at scale 1's own resolution 6x8, got shape \(1, 1, 12, 16\)"):
        init_loss(t, [t], [d, d], [T], K)
    with pytest.raises(ValueError, match=r"normals_tgt: expected 3 channels"):
        init_loss(t, [t], [d], [T], K, normals_tgt=d)
    with pytest.raises(ValueError, match=r"depths_src: expected one map per source \(1\), got 2"):
        init_loss(t, [t], [d], [T], K, depths_src=[d, d])


def test_every_lambda_has_its_term_and_every_weighted_term_its_lambda():
    """The table of L_init (losses.TERMS) and the TermWeight fields of InitLossWeights name the same terms,
    MONODEPTH2 has all of them off but smoothness, and the help lists each lambda once."""
    from colonorm.configs import MONODEPTH2, TERM_WEIGHTS
    from colonorm.losses import TERM_NAMES, TERMS

    assert {t.name for t in TERMS if t.weighted} == set(TERM_WEIGHTS)
    assert len(set(TERM_NAMES)) == len(TERM_NAMES) and TERM_NAMES[0] == "photo"
    assert {n: getattr(MONODEPTH2, n) for n in TERM_WEIGHTS} == {**dict.fromkeys(TERM_WEIGHTS, 0.0), "smoothness": 1e-3}
    with pytest.raises(ValueError, match="orthogonality: expected a finite weight"):
        InitLossWeights(orthogonality=-1.0)


def test_the_sources_maps_are_asked_for_only_by_terms_that_are_on():
    """Oracle: each term's inputs (L_norm: target and source normals; L_depth: source depth; L_orth: target normals)."""
    from colonorm.configs import MONODEPTH2
    from colonorm.losses import needed_inputs

    assert needed_inputs(InitLossWeights()) == {"normals_tgt", "normals_src", "depths_src"}
    assert needed_inputs(InitLossWeights(normal=0.0)) == {"normals_tgt", "depths_src"}
    assert needed_inputs(InitLossWeights(normal=0.0, orthogonality=0.0)) == {"depths_src"}
    assert needed_inputs(MONODEPTH2) == set()


def test_a_term_added_to_the_table_is_summed_and_reported(monkeypatch):
    """A row added to TERMS (an unweighted constant 0.25 at every scale) enters L_init, its parts and
    as_floats with no other change. Oracle: the total without it plus 0.25; the other parts unchanged."""
    from colonorm import losses as L

    t = torch.rand(1, 3, 16, 24)
    src = [torch.rand(1, 3, 16, 24)]
    depths = [10 + torch.rand(1, 1, 16 // 2**s, 24 // 2**s) for s in range(2)]
    T = torch.eye(4)[None].clone()
    T[:, 0, 3] = 0.3
    K = K_of(H=16, W=24, dtype=torch.float32)
    w = InitLossWeights()
    before = L.init_loss(t, src, depths, [T], K, weights=w)
    extra = L.InitTerm("constant", lambda s: s.target.new_tensor(0.25), weighted=False, always=True)
    monkeypatch.setattr(L, "TERMS", (*L.TERMS, extra))
    monkeypatch.setattr(L, "TERM_NAMES", (*L.TERM_NAMES, "constant"))
    after = L.init_loss(t, src, depths, [T], K, weights=w)
    assert float(after.constant) == 0.25 and list(after.as_floats())[-2:] == ["constant", "mask_fraction"]
    assert torch.allclose(after.total, before.total + 0.25, atol=1e-6, rtol=0)
    assert {k: v for k, v in after.as_floats().items() if k not in ("total", "constant")} == \
        {k: v for k, v in before.as_floats().items() if k != "total"}
