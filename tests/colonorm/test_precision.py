"""colonorm.precision and the CPU speed-ups of the losses: same values, float32 where it matters.

Oracles: torch's own F.normalize and avg_pool2d (the kernels replaced), finite differences, the
float32 run of the same network, and the dtype contract of colonorm.precision's docstring.
"""

import pytest
import torch
import torch.nn.functional as F

import colonorm.precision as precision_mod
from colonorm.geometry import check_tensor, unit
from colonorm.losses import InitLossWeights, ssim
from colonorm.models import ModelConfig, NormalDepthRefiner, NormDepth, RefineConfig
from colonorm.precision import FLOAT32, Precision, choose_precision
from colonorm.train import batch_loss


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_choice_follows_the_hardware_and_the_flags(monkeypatch):
    monkeypatch.setattr(precision_mod, "cpu_has_bf16", lambda: True)
    p = choose_precision("cpu")
    assert p.autocast and p.name == "bfloat16" and p.channels_last and "bfloat16 units" in p.reason
    assert choose_precision("cpu", amp_cpu=False).name == "float32"
    assert choose_precision("cpu", amp=False).name == "float32"
    monkeypatch.setattr(precision_mod, "cpu_has_bf16", lambda: False)
    p = choose_precision("cpu")
    assert p.name == "float32" and "without bfloat16 units" in p.reason
    assert p.to_dict()["networks"] == "float32"


def test_unit_is_f_normalize_with_its_gradient():
    g = torch.Generator().manual_seed(0)
    v = torch.randn(2, 3, 5, 7, generator=g, dtype=torch.float64)
    v[0, :, 0, 0] = 0.0  # the eps branch
    assert torch.allclose(unit(v), F.normalize(v, dim=1, eps=1e-12), atol=1e-15)
    w = torch.randn(2, 3, 4, 4, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: unit(x), (w,))


def test_ssim_box_filter_is_monodepth2s_average_pooling():
    g = torch.Generator().manual_seed(1)
    x, y = torch.rand(2, 3, 20, 24, generator=g, dtype=torch.float64), torch.rand(2, 3, 20, 24, generator=g, dtype=torch.float64)
    xp, yp = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mx, my = F.avg_pool2d(xp, 3, 1), F.avg_pool2d(yp, 3, 1)
    sx, sy, sxy = F.avg_pool2d(xp * xp, 3, 1) - mx**2, F.avg_pool2d(yp * yp, 3, 1) - my**2, F.avg_pool2d(xp * yp, 3, 1) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    ref = ((2 * mx * my + c1) * (2 * sxy + c2) / ((mx**2 + my**2 + c1) * (sx + sy + c2))).clamp(-1, 1)
    assert torch.allclose(ssim(x, y), ref, atol=1e-12)


def test_finite_check_by_one_reduction_still_names_bad_values():
    with pytest.raises(ValueError, match=r"d: expected finite values, got 1 NaN/inf"):
        check_tensor("d", torch.tensor([[[[1.0, float("nan")]]]]))
    with pytest.raises(ValueError, match=r"got 2 NaN/inf"):
        check_tensor("d", torch.tensor([[[[float("inf"), -float("inf")]]]]))
    check_tensor("d", torch.full((1, 1, 2, 2), 3e38))  # finite values whose sum overflows are fine


def test_networks_in_bfloat16_hand_float32_maps_to_the_losses():
    """The contract of colonorm.precision: depth, normals, poses and every loss term are float32 under
    bfloat16 autocast, normals are unit and facing the camera, and the depth stays close to float32's."""
    torch.manual_seed(0)
    model = NormDepth(ModelConfig()).eval()
    B, H, W = 2, 64, 96
    K = torch.tensor([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]]).expand(B, 3, 3).contiguous()
    x = torch.rand(B, 3, H, W, generator=torch.Generator().manual_seed(2))
    bf = Precision(True, True, "cpu", "test")
    with torch.no_grad():
        d32, n32 = model.predict_depth(x, K)
        bf.model(model)
        with bf.context():
            d16, n16 = model.predict_depth(bf.images(x), K)
    assert all(d.dtype == torch.float32 for d in d16) and n16[0].dtype == torch.float32
    assert torch.allclose(n16[0].norm(dim=1), torch.ones(B, H, W), atol=1e-5)
    assert (d16[0] - d32[0]).abs().div(d32[0]).median() < 0.01
    src = torch.rand(B, 2, 3, H, W, generator=torch.Generator().manual_seed(3))
    batch = {"rgb": x, "rgb_aug": x, "src_rgb": src, "src_rgb_aug": src, "K": K}
    model.train()
    terms, out = batch_loss(model, batch, InitLossWeights(), (-1, 1), bf)
    assert all(T.dtype == torch.float32 for T in out.src_T_tgt)
    assert all(v.dtype == torch.float32 for v in (terms.total, terms.photo, terms.normal, terms.depth, terms.orthogonality))
    terms.total.backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())


def test_refinement_in_bfloat16_keeps_geometry_float32():
    torch.manual_seed(0)
    nr = NormalDepthRefiner(RefineConfig(width=8, resblocks=1, integrator_width=4)).eval()
    B, H, W = 1, 32, 48
    K = torch.tensor([[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]]).expand(B, 3, 3).contiguous()
    x = torch.rand(B, 3, H, W, generator=torch.Generator().manual_seed(4))
    bf = Precision(True, True, "cpu", "test")
    with torch.no_grad():
        ref = nr(x, K, precision=FLOAT32)
        bf.model(nr)
        out = nr(x, K, precision=bf)
    assert out.depth.dtype == torch.float32 and out.normal.dtype == torch.float32
    assert torch.allclose(out.normal.norm(dim=1), torch.ones(B, H, W), atol=1e-5)
    assert (out.depth - ref.depth).abs().div(ref.depth).max() < 0.02


@pytest.mark.slow
def test_compiled_loss_has_the_eager_value_and_gradient():
    """TrainConfig.compile_loss: torch.compile(init_loss) gives L_init and its depth gradient as eager does,
    up to float rounding (slow: compiling takes tens of seconds)."""
    from colonorm.losses import init_loss

    g = torch.Generator().manual_seed(5)
    B, H, W = 2, 32, 48
    K = torch.tensor([[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]]).expand(B, 3, 3).contiguous()
    target, sources = torch.rand(B, 3, H, W, generator=g), [torch.rand(B, 3, H, W, generator=g) for _ in range(2)]
    T = torch.eye(4).repeat(B, 1, 1)
    T[:, 0, 3] = 0.5
    base = 20.0 + 10.0 * torch.rand(B, 1, H, W, generator=g)
    normals = unit(torch.randn(B, 3, H, W, generator=g) + torch.tensor([0, 0, -3.0]).view(1, 3, 1, 1))

    def run(fn):  # scale 1's depth at its own resolution, as NormDepth gives it
        d = [base.clone().requires_grad_(True), torch.nn.functional.avg_pool2d(base, 2).requires_grad_(True)]
        total = fn(target, sources, d, [T, T.clone()], K, normals, [base, base], [normals, normals], InitLossWeights()).total
        total.backward()
        return total.detach(), d[0].grad

    (a, ga), (b, gb) = run(init_loss), run(torch.compile(init_loss, dynamic=False))
    assert torch.allclose(a, b, rtol=1e-5) and torch.allclose(ga, gb, rtol=1e-4, atol=1e-9)
