"""NR networks and recursion (colonorm.models.refine).

Oracles: hand-computed scale pyramids; the identity network (zero residual) with the analytic
integrator, which must return the flat init unchanged and an ND init up to discretisation; unit,
camera-facing outputs at every step; gradients reaching every parameter; L_dfn decreasing when only
the neural integrator trains; checked messages for bad input; the FastNFPS options: a detached path
carries exactly no gradient (None) where the attached one carries a non-zero one, separate first-step
networks share no parameter and a perturbation of one set changes only the steps that run it; one
refined normal turned into its ray's tangent plane, which the analytic integration turns into a spike
of 10^5 without the grazing guard and into a bounded step with it.
"""

import math
import re

import pytest
import torch

from colonorm.geometry import normals_from_depth, rays
from colonorm.losses import dfn_loss
from colonorm.config_io import REFINER_MODEL_LEGACY
from colonorm.config_io import refine_config_from_dict as config_from_dict
from colonorm.models.refine import (
    NeuralIntegrator,
    NormalDepthRefiner,
    NormalNet,
    RefineConfig,
    StepNets,
    masked_mean,
    refine,
    scale_sizes,
)

SMALL = dict(width=8, resblocks=1, integrator_width=4)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def camera(h, w, f=None, B=1):
    f = 0.6 * w if f is None else f
    return torch.tensor([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]]).repeat(B, 1, 1)


def sphere_depth(h, w, K, center=(3.0, -2.0, 60.0), radius=80.0):
    """z-depth of the inside of a big sphere seen from within (every ray hits): a smooth bowl."""
    c = torch.tensor(center).view(1, 3, 1, 1)
    r = rays(K, h, w)
    rn = r / r.norm(dim=1, keepdim=True)
    b = (rn * c).sum(1, keepdim=True)
    t = b + (b**2 - (c * c).sum(1, keepdim=True) + radius**2).sqrt()
    return (t * rn)[:, 2:3]


def identity_model(cfg):
    """A refiner whose normal net adds exactly zero to its input normal."""
    model = NormalDepthRefiner(cfg)
    with torch.no_grad():
        model.normal_net.tail.weight.zero_()
        model.normal_net.tail.bias.zero_()
    return model


def test_scale_sizes_hand_computed():
    assert scale_sizes(256, 320) == [(64, 80), (128, 160), (256, 320)]
    assert scale_sizes(1080, 1350) == [(68, 85), (135, 169), (270, 338), (540, 675), (1080, 1350)]
    assert scale_sizes(130, 150) == [(65, 75), (130, 150)]
    assert scale_sizes(80, 96) == [(80, 96)]
    assert scale_sizes(40, 48, coarsest=16) == [(20, 24), (40, 48)]


@pytest.mark.parametrize("iterations", [1, 4])
@pytest.mark.parametrize("size", [(40, 48), (65, 77), (128, 160)])
def test_nr_runs_at_several_resolutions(size, iterations):
    h, w = size
    torch.manual_seed(0)
    model = NormalDepthRefiner(RefineConfig(iterations=iterations, **SMALL))
    rgb, K = torch.rand(2, 3, h, w), camera(h, w, B=2)
    with torch.no_grad():
        out = model(rgb, K, depth=sphere_depth(h, w, K[:1]).repeat(2, 1, 1, 1))
    sizes = scale_sizes(h, w)
    assert len(out.depths) == len(sizes) * iterations
    assert out.scale == [k for k in range(len(sizes)) for _ in range(iterations)]
    assert out.iteration == list(range(iterations)) * len(sizes)
    for d, n, K_i, (hh, ww) in zip(out.depths, out.normals, out.K, [s for s in sizes for _ in range(iterations)]):
        assert d.shape == (2, 1, hh, ww) and n.shape == (2, 3, hh, ww)
        assert torch.isfinite(d).all() and (d > 0).all()
        assert torch.allclose(n.norm(dim=1), torch.ones(2, hh, ww), atol=1e-5)
        assert float((n * rays(K_i, hh, ww)).sum(1).max()) <= 1e-5  # facing the camera
    assert out.depth.shape == (2, 1, h, w) and out.normal.shape == (2, 3, h, w)


def test_identity_network_keeps_the_flat_init():
    cfg = RefineConfig(iterations=2, integrator="analytic", flat_depth=20.0, **SMALL)
    model = identity_model(cfg)
    h, w = 128, 144
    with torch.no_grad():
        out = model(torch.rand(1, 3, h, w), camera(h, w))
    for d, n in zip(out.depths, out.normals):
        assert torch.allclose(d, torch.full_like(d, 20.0), rtol=1e-4)
        assert torch.allclose(n, torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1).expand_as(n), atol=1e-5)


def test_identity_network_with_analytic_integrator_returns_the_nd_init():
    """Zero residual: each step integrates the normals of its own depth, so the ND init comes back
    (up to the discretisation of normals_from_depth), at the init's scale in mm."""
    h, w = 128, 160
    K = camera(h, w)
    depth = sphere_depth(h, w, K)
    model = identity_model(RefineConfig(iterations=1, integrator="analytic", **SMALL))
    with torch.no_grad():
        out = model(torch.rand(1, 3, h, w), K, depth=depth)
    rel = ((out.depth - depth).abs() / depth)
    assert float(rel.median()) < 0.01
    assert float(masked_mean(out.depth, torch.ones_like(depth))) == pytest.approx(float(depth.mean()), rel=1e-4)
    # a flat init would be far from it (the test can fail)
    assert float(((depth.mean() - depth).abs() / depth).median()) > 0.05


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    h, w = 64, 72
    model = NormalDepthRefiner(RefineConfig(iterations=2, coarsest=32, **SMALL))
    K = camera(h, w)
    out = model(torch.rand(1, 3, h, w), K, depth=sphere_depth(h, w, K))
    target = torch.nn.functional.normalize(torch.randn(1, 3, h, w), dim=1)
    loss = sum((n - torch.nn.functional.interpolate(target, size=n.shape[-2:])).abs().mean() for n in out.normals)
    loss = loss + sum(d.log().mean() for d in out.depths) + dfn_loss(out.depths, out.normals, out.K)
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name


def test_neural_integrator_learns_to_lower_l_dfn():
    """Phase-2 oracle: with the normals fixed, training only the integrator lowers L_dfn."""
    torch.manual_seed(0)
    h, w = 48, 56
    K = camera(h, w)
    truth = sphere_depth(h, w, K, center=(10.0, -6.0, 40.0), radius=55.0)
    normals = normals_from_depth(truth, K)
    integ = NeuralIntegrator(width=8)
    opt = torch.optim.Adam(integ.parameters(), lr=3e-3)
    flat = torch.ones(1, 1, h, w)
    mask = torch.ones(1, 1, h, w, dtype=torch.bool)

    def l_dfn():
        depths, d = [], flat
        for _ in range(3):
            d = integ(normals, d, K, mask)
            depths.append(d)
        return dfn_loss(depths, [normals] * 3, [K] * 3)

    with torch.no_grad():
        before = float(l_dfn())
    for _ in range(40):
        loss = l_dfn()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = float(l_dfn())
    assert after < 0.7 * before, (before, after)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(rgb=torch.rand(1, 4, 40, 48)), "rgb: expected 3 channels"),
        (dict(rgb=torch.rand(1, 3, 6, 48), K=camera(6, 48)), "at least 8x8 pixels"),
        (dict(rgb=torch.full((1, 3, 40, 48), float("nan"))), "rgb: expected finite values"),
        (dict(K=camera(100, 120)), "principal point"),
        (dict(K=camera(40, 48, B=2)), "K: expected shape (1, 3, 3)"),
        (dict(mask=torch.ones(1, 1, 40, 47)), "mask: expected shape (1, 1, 40, 48) like rgb"),
        (dict(mask=torch.zeros(1, 1, 40, 48)), "empty mask"),
        (dict(depth=torch.zeros(1, 1, 40, 48)), "depth: expected positive depth"),
        (dict(depth=torch.ones(1, 1, 20, 24)), "depth: expected the initial depth at the image's size"),
        (dict(normals=torch.ones(1, 3, 20, 24)), "normals: expected the initial normals at the image's size"),
        (dict(integrator="poisson"), "integrator: expected one of ('neural', 'analytic')"),
    ],
)
def test_bad_input_is_rejected_with_a_message(kwargs, message):
    model = NormalDepthRefiner(RefineConfig(**SMALL))
    args = dict(rgb=torch.rand(1, 3, 40, 48), K=camera(40, 48))
    args.update(kwargs)
    with pytest.raises(ValueError, match=re.escape(message)):
        model(**args)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(iterations=0), "iterations: expected an integer >= 1"),
        (dict(integrator="lsq"), "integrator: expected one of"),
        (dict(normal_input="gt"), "normal_input: expected one of"),
        (dict(mu=-1.0), "mu: expected a finite angular attenuation"),
        (dict(max_log_step=0.0), "max_log_step: expected a positive number"),
        (dict(light_offset=(1.0, 2.0)), "light_offset: expected (x, y, z)"),
        (dict(detach_between_scales=1), "detach_between_scales: expected true or false"),
        (dict(separate_first_scale="yes"), "separate_first_scale: expected true or false"),
    ],
)
def test_bad_config_is_rejected_with_a_message(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        RefineConfig(**kwargs)


def test_refine_checks_the_integrator_and_the_network_width():
    rgb, K = torch.rand(1, 3, 40, 48), camera(40, 48)
    with pytest.raises(ValueError, match="integrator: expected a NeuralIntegrator or 'analytic'"):
        refine(rgb, K, NormalNet(11, 8, 1), "neural", RefineConfig())
    with pytest.raises(ValueError, match=re.escape("x: expected 10 input channels")):
        refine(rgb, K, NormalNet(10, 8, 1), "analytic", RefineConfig())


def test_offset_light_field_seen_by_the_normal_net_is_the_one_in_mm():
    """With an offset light (mm), the F and A channels the normal net sees equal the light field of
    the initial depth in mm (F exactly; A up to the depth normalisation's scale squared)."""
    from colonorm.lightfield import light_field

    h, w = 64, 80
    K = camera(h, w)
    depth = sphere_depth(h, w, K)
    offset = (3.5, -1.0, 0.5)
    seen = []

    class Spy(torch.nn.Module):
        def forward(self, x, n_in, r):
            seen.append(x.detach().clone())
            return n_in

    cfg = RefineConfig(iterations=1, integrator="analytic", light_offset=offset, mu=2.0, **SMALL)
    with torch.no_grad():
        refine(torch.rand(1, 3, h, w), K, Spy(), "analytic", cfg, depth=depth)
    F_mm, A_mm = light_field(depth, K, 2.0, light_offset=offset)
    F_net, A_net = seen[0][:, 3:6], seen[0][:, 6:7]
    assert torch.allclose(F_net, F_mm, atol=1e-5)
    ratio = A_net / A_mm
    assert float(ratio.std() / ratio.mean()) < 1e-4  # one global factor
    # ignoring the offset's scale (mm given to unit-mean depth) would give another direction field
    F_wrong, _ = light_field(depth / depth.mean(), K, 2.0, light_offset=offset)
    assert (F_wrong - F_mm).abs().max() > 0.05


# ----------------------------------------------------------------------------------------------
# FastNFPS options: detach between scales, detached integration, separate first-step networks
# ----------------------------------------------------------------------------------------------


def _two_scale_run(cfg_kwargs, integrator="neural", seed=0):
    torch.manual_seed(seed)
    h, w = 48, 56  # coarsest 24: two scales
    model = NormalDepthRefiner(RefineConfig(iterations=1, coarsest=24, **SMALL, **cfg_kwargs))
    K = camera(h, w)
    out = model(torch.rand(1, 3, h, w), K, depth=sphere_depth(h, w, K), integrator=integrator)
    assert out.scale == [0, 1]
    return model, out


def _grads(loss, tensors):
    """d loss / d tensors, None where no path leads (also when nothing in ``loss`` needs a gradient)."""
    if not loss.requires_grad:
        return [None] * len(tensors)
    return torch.autograd.grad(loss, tensors, retain_graph=True, allow_unused=True)


@pytest.mark.parametrize("integrator", ["neural", "analytic"])
def test_detach_between_scales_stops_the_later_scale_loss_at_the_scale_boundary(integrator):
    """Oracle: d(loss of scale 1) / d(refined normals of scale 0) (which reach scale 1 through the
    integrated depth) is None (no path) with the detach and non-zero without; with separate first-step
    networks, scale 1's loss reaches their parameters only without the detach; the shared networks
    learn from scale 1's loss either way."""
    for detach in (False, True):
        model, out = _two_scale_run(dict(detach_between_scales=detach), integrator)
        loss = out.depths[1].log().mean() + out.normals[1].abs().mean()
        g = _grads(loss, [out.normals[0]])[0]
        assert (g is None) if detach else (g is not None and float(g.abs().sum()) > 0)
        head = _grads(loss, [model.normal_net.head.weight])[0]
        assert head is not None and float(head.abs().sum()) > 0
        model, out = _two_scale_run(dict(detach_between_scales=detach, separate_first_scale=True), integrator)
        loss = out.depths[1].log().mean() + out.normals[1].abs().mean()
        first = _grads(loss, list(model.normal_net.first.parameters()))
        if detach:
            assert all(gi is None for gi in first)
        else:
            assert all(gi is not None for gi in first) and sum(float(gi.abs().sum()) for gi in first) > 0


@pytest.mark.parametrize("integrator", ["neural", "analytic"])
def test_detach_integration_keeps_depth_losses_out_of_the_normals(integrator):
    """Oracle: d(depth of a step) / d(refined normals of that step) is None with the detach, non-zero without."""
    for detach in (False, True):
        _, out = _two_scale_run(dict(detach_integration=detach), integrator)
        g = _grads(out.depths[0].log().mean(), [out.normals[0]])[0]
        assert (g is None) if detach else (g is not None and float(g.abs().sum()) > 0)


def test_separate_first_scale_has_its_own_networks():
    """The first step runs the 'first' pair and every later one the 'later' pair: the two share no
    parameter, perturbing 'later' leaves step 0 bit-identical and changes step 1, perturbing 'first'
    changes step 0, and step 0's loss sends no gradient to 'later'."""
    model, out = _two_scale_run(dict(separate_first_scale=True))
    assert isinstance(model.normal_net, StepNets) and isinstance(model.integrator, StepNets)
    ptrs = lambda m: {p.data_ptr() for p in m.parameters()}  # noqa: E731
    for pair in (model.normal_net, model.integrator):
        assert ptrs(pair.first).isdisjoint(ptrs(pair.later))
    keys = set(model.state_dict())
    assert "normal_net.first.head.weight" in keys and "integrator.later.out.weight" in keys
    assert sum(p.numel() for p in model.parameters()) == 2 * sum(
        p.numel() for p in NormalDepthRefiner(RefineConfig(**SMALL)).parameters())
    assert all(p.grad is None for p in model.parameters())
    g = _grads(out.depths[0].log().mean() + out.normals[0].abs().mean(), list(model.parameters()))
    named = [n for n, _ in model.named_parameters()]
    assert all(gi is None for n, gi in zip(named, g) if ".later." in n)
    assert any(gi is not None and float(gi.abs().sum()) > 0 for n, gi in zip(named, g) if ".first." in n)

    def rerun(m):
        torch.manual_seed(0)
        h, w = 48, 56
        K = camera(h, w)
        with torch.no_grad():
            return m(torch.rand(1, 3, h, w), K, depth=sphere_depth(h, w, K))

    base = rerun(model)
    with torch.no_grad():
        model.normal_net.later.tail.bias.add_(0.3)
    moved = rerun(model)
    assert torch.equal(moved.depths[0], base.depths[0]) and torch.equal(moved.normals[0], base.normals[0])
    assert not torch.allclose(moved.normals[1], base.normals[1])
    with torch.no_grad():
        model.normal_net.first.tail.bias.add_(0.3)
    assert not torch.allclose(rerun(model).normals[0], base.normals[0])


def test_refine_refuses_networks_that_do_not_match_separate_first_scale():
    rgb, K = torch.rand(1, 3, 40, 48), camera(40, 48)
    one, pair = NormalNet(11, 8, 1), StepNets(NormalNet(11, 8, 1), NormalNet(11, 8, 1))
    with pytest.raises(ValueError, match="normal_net: cfg.separate_first_scale is True but got one network"):
        refine(rgb, K, one, "analytic", RefineConfig(separate_first_scale=True))
    with pytest.raises(ValueError, match="normal_net: cfg.separate_first_scale is False but got a StepNets pair"):
        refine(rgb, K, pair, "analytic", RefineConfig())
    with pytest.raises(ValueError, match="integrator: cfg.separate_first_scale is True but got one network"):
        refine(rgb, K, pair, NeuralIntegrator(4), RefineConfig(separate_first_scale=True))


def test_config_saved_before_the_fastnfps_fields_loads_as_it_behaved():
    """A model config dict from before these fields (JSON lists) becomes the config it ran with."""
    import dataclasses

    old = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(RefineConfig(light_offset=(1.0, 0.0, 0.5))).items()
           if k not in REFINER_MODEL_LEGACY}
    cfg = config_from_dict(old)
    assert cfg == RefineConfig(light_offset=(1.0, 0.0, 0.5), grazing_eps=1e-3)
    assert not (cfg.detach_between_scales or cfg.separate_first_scale or cfg.detach_integration)
    assert set(REFINER_MODEL_LEGACY) == {"detach_between_scales", "separate_first_scale", "detach_integration", "grazing_eps"}
    assert cfg.grazing_eps == 1e-3  # the analytic integrator's guard those models were trained with


class _PlaneNormals(torch.nn.Module):
    """A stand-in normal net: the normals of the current depth (exact for a plane), with one pixel's normal
    turned almost into the tangent plane of its ray (``n . r / |r| = -1e-4``) when ``grazing``."""

    def __init__(self, grazing: bool):
        super().__init__()
        self.grazing = grazing

    def forward(self, x, n_in, r):
        n = n_in.clone()
        if self.grazing:
            ray = r[0, :, 12, 16] / r[0, :, 12, 16].norm()
            t = torch.tensor([1.0, 0.0, 0.0]) - ray[0] * ray
            n[0, :, 12, 16] = t / t.norm() - 1e-4 * ray
        return n


def test_one_grazing_normal_spikes_the_analytic_integration_unless_guarded():
    """Oracle: a fronto-parallel plane and its own normals integrate to the same depth (jump 0, no spike);
    one grazing normal makes the plane-exact / midpoint edge target ~1 / (eps f) per pixel, so with the
    integrator's own guard (1e-3) that pixel's depth moves by > 10^4 (a spike) and the whole map is off
    (its median moved by the mean anchor); RefineConfig.grazing_eps (default) bounds the same step to under 1.5x."""
    H, W = 24, 32
    K = camera(H, W, f=20.0)
    rgb = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(0))
    depth = torch.full((1, 1, H, W), 40.0)
    for grazing, eps, lo, hi in ((False, 1e-3, 0.0, 1e-5), (True, 1e-3, math.log(1e4), math.inf),
                                 (True, RefineConfig().grazing_eps, 0.0, math.log(1.5))):
        out = refine(rgb, K, _PlaneNormals(grazing), "analytic", RefineConfig(coarsest=64, grazing_eps=eps), depth=depth)
        assert len(out.jumps) == 1 and out.jumps[0].shape == (1,)
        assert lo <= float(out.jumps[0]) <= hi, (grazing, eps, float(out.jumps[0]))
        assert out.spikes() == (1 if eps == 1e-3 and grazing else 0)
    with pytest.raises(ValueError, match="grazing_eps: expected a cosine in"):
        RefineConfig(grazing_eps=0.0)
