"""NormDepth networks: shapes, the depth mapping, unit camera-facing normals, poses, torchvision weights, input errors."""

import math

import pytest
import torch

from colonorm.geometry import invert_rigid, rays, resize_intrinsics
from colonorm.models import (
    ModelConfig,
    NormDepth,
    ResNet18Encoder,
    load_torchvision_weights,
    pose_from_params,
    sigmoid_to_depth,
)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def intrinsics(B, H, W, f=None):
    f = f or 0.6 * W
    return torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]]).repeat(B, 1, 1)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return NormDepth(ModelConfig(min_depth_mm=2.0, max_depth_mm=80.0, normal_scales=4)).eval()


@pytest.mark.parametrize("H,W", [(64, 64), (64, 96), (128, 96)])
def test_forward_shapes_and_ranges(model, H, W):
    B = 2
    g = torch.Generator().manual_seed(H * W)
    target, sources = torch.rand(B, 3, H, W, generator=g), torch.rand(B, 2, 3, H, W, generator=g)
    with torch.no_grad():
        out = model(target, intrinsics(B, H, W), sources, (-1, 1), source_geometry=True)
    assert len(out.depth_mm) == 4 and len(out.normals_cam) == 4
    for s in range(4):
        assert out.depth_mm[s].shape == (B, 1, H >> s, W >> s)
        assert out.normals_cam[s].shape == (B, 3, H >> s, W >> s)
        assert out.depth_mm[s].min() >= 2.0 - 1e-4 and out.depth_mm[s].max() <= 80.0 + 1e-3
    assert [T.shape for T in out.src_T_tgt] == [(B, 4, 4)] * 2
    assert out.axisangle.shape == out.translation_mm.shape == (B, 2, 3)
    assert [d.shape for d in out.source_depth_mm] == [(B, 1, H, W)] * 2
    assert [n.shape for n in out.source_normals_cam] == [(B, 3, H, W)] * 2
    for T in out.src_T_tgt:  # rigid
        R = T[:, :3, :3]
        assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(B, 3, 3), atol=1e-5)
        assert torch.equal(T[:, 3], torch.tensor([0.0, 0, 0, 1]).expand(B, 4))


def test_default_normals_at_full_resolution_only():
    with torch.no_grad():
        depth, normals = NormDepth().eval().predict_depth(torch.rand(1, 3, 64, 64), intrinsics(1, 64, 64))
    assert len(depth) == 4 and len(normals) == 1 and normals[0].shape == (1, 3, 64, 64)


def test_shared_normal_head_is_one_convolution_on_the_depth_trunk():
    """normal_head='shared': unit normals facing the camera from a 3x3 convolution on the depth decoder's
    full-resolution features (16 -> 3 channels), no second decoder; the depth is the decoder model's."""
    torch.manual_seed(0)
    full = NormDepth(ModelConfig())
    torch.manual_seed(0)
    shared = NormDepth(ModelConfig(normal_head="shared"))
    assert shared.normal_decoder is None and shared.has_normals and full.has_normals
    extra = sum(p.numel() for k, p in shared.state_dict().items() if k.startswith("normal_head"))
    assert extra == 16 * 3 * 9 + 3
    shared.encoder.load_state_dict(full.encoder.state_dict())
    shared.depth_decoder.load_state_dict(full.depth_decoder.state_dict())
    K = intrinsics(1, 64, 96)
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        (d_f, _), (d_s, n_s) = full.eval().predict_depth(x, K), shared.eval().predict_depth(x, K)
    assert torch.equal(d_f[0], d_s[0]) and n_s[0].shape == (1, 3, 64, 96)
    assert torch.allclose(n_s[0].norm(dim=1), torch.ones(1, 64, 96), atol=1e-5)
    rays = torch.linalg.inv(K[0]) @ torch.stack([torch.arange(96.0).repeat(64), torch.arange(64.0).repeat_interleave(96), torch.ones(64 * 96)])
    assert ((n_s[0].reshape(3, -1) * rays).sum(0) <= 1e-5).all()
    with pytest.raises(ValueError, match="normal_head: expected 'decoder' or 'shared'"):
        ModelConfig(normal_head="tiny")
    with pytest.raises(ValueError, match="shared normal head predicts scale 0 only"):
        ModelConfig(normal_head="shared", normal_scales=2)


def test_monodepth2_has_no_normal_decoder():
    m = NormDepth(ModelConfig(normals=False))
    assert m.normal_decoder is None and not any(k.startswith("normal_decoder") for k in m.state_dict())
    with torch.no_grad():
        depth, normals = m.eval().predict_depth(torch.rand(1, 3, 64, 96), intrinsics(1, 64, 96))
    assert normals is None and depth[0].shape == (1, 1, 64, 96)


def test_source_geometry_matches_separate_passes(model):
    """Depth of the sources from the joint (target + sources) pass equals their own pass (eval-mode BN)."""
    B, H, W = 1, 64, 96
    target, sources = torch.rand(B, 3, H, W), torch.rand(B, 2, 3, H, W)
    K = intrinsics(B, H, W)
    with torch.no_grad():
        out = model(target, K, sources, (-1, 1), source_geometry=True)
        d1, n1 = model.predict_depth(sources[:, 1], K)
        T0 = model.predict_pose(target, sources[:, 0], -1)
        T1 = model.predict_pose(target, sources[:, 1], +1)
    assert torch.allclose(out.source_depth_mm[1], d1[0], rtol=1e-4, atol=1e-4)
    assert torch.allclose(out.source_normals_cam[1], n1[0], atol=1e-4)
    assert torch.allclose(out.src_T_tgt[0], T0, atol=1e-5) and torch.allclose(out.src_T_tgt[1], T1, atol=1e-5)


def test_predicted_normals_are_unit_and_face_the_camera(model):
    B, H, W = 2, 64, 96
    K = intrinsics(B, H, W, f=30.0)  # wide view: rays far off the axis
    with torch.no_grad():
        _, normals = model.predict_depth(torch.rand(B, 3, H, W), K)
    for s, n in enumerate(normals):
        K_s = resize_intrinsics(K, 2.0**-s, 2.0**-s)
        r = rays(K_s, n.shape[-2], n.shape[-1])
        assert torch.allclose(n.norm(dim=1), torch.ones(()), atol=1e-5)
        assert (n * r).sum(1).max() <= 1e-6


def test_sigmoid_to_depth_endpoints():
    s = torch.tensor([0.0, 1.0, 0.5])
    d = sigmoid_to_depth(s, 1.0, 100.0)
    assert torch.allclose(d, torch.tensor([100.0, 1.0, 1.0 / (0.01 + 0.99 * 0.5)]))


def test_pose_from_params_hand_case_and_inverse():
    aa = torch.tensor([[0.0, 0.0, math.pi / 2]])
    t = torch.tensor([[1.0, 2.0, 3.0]])
    T = pose_from_params(aa, t)
    expected = torch.tensor([[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]])
    assert torch.allclose(T[0], expected, atol=1e-6)
    assert torch.allclose(invert_rigid(T) @ T, torch.eye(4)[None], atol=1e-6)


def test_pose_of_earlier_source_is_inverse_of_pair(model):
    a, b = torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        b_T_a = pose_from_params(*model.pair_pose(a, b))
        assert torch.allclose(model.predict_pose(b, a, -1), invert_rigid(b_T_a), atol=1e-6)  # target b, source a before it
        assert torch.allclose(model.predict_pose(a, b, +2), b_T_a, atol=1e-6)


# -- torchvision weights ----------------------------------------------------------------------


def torchvision_resnet18_shapes():
    """Key names and shapes of torchvision's resnet18().state_dict(), written out from its architecture."""
    shapes = {"conv1.weight": (64, 3, 7, 7)}

    def bn(prefix, c):
        shapes.update({f"{prefix}.weight": (c,), f"{prefix}.bias": (c,), f"{prefix}.running_mean": (c,),
                       f"{prefix}.running_var": (c,), f"{prefix}.num_batches_tracked": ()})

    bn("bn1", 64)
    cin = 64
    for layer, cout in zip(range(1, 5), (64, 128, 256, 512)):
        for block in range(2):
            p = f"layer{layer}.{block}"
            c_in = cin if block == 0 else cout
            shapes[f"{p}.conv1.weight"] = (cout, c_in, 3, 3)
            bn(f"{p}.bn1", cout)
            shapes[f"{p}.conv2.weight"] = (cout, cout, 3, 3)
            bn(f"{p}.bn2", cout)
            if block == 0 and layer > 1:
                shapes[f"{p}.downsample.0.weight"] = (cout, cin, 1, 1)
                bn(f"{p}.downsample.1", cout)
        cin = cout
    shapes["fc.weight"], shapes["fc.bias"] = (1000, 512), (1000,)
    return shapes


def fake_checkpoint(tmp_path, seed=0):
    g = torch.Generator().manual_seed(seed)
    state = {k: (torch.randint(0, 100, s, generator=g) if k.endswith("num_batches_tracked") else torch.randn(s, generator=g))
             for k, s in torchvision_resnet18_shapes().items()}
    path = tmp_path / "resnet18-f37072fd.pth"
    torch.save(state, path)
    return path, state


def test_loads_torchvision_state_dict(tmp_path):
    shapes = torchvision_resnet18_shapes()
    assert len(shapes) == 122  # torchvision resnet18 has 122 state-dict entries
    path, state = fake_checkpoint(tmp_path)
    enc = ResNet18Encoder(1)
    ignored = load_torchvision_weights(enc, path)
    assert "fc.weight" in ignored and "fc.bias" in ignored
    own = enc.state_dict()
    for k, v in state.items():
        if k.startswith("fc.") or k.endswith("num_batches_tracked"):
            continue
        assert torch.equal(own[k], v), k
    assert set(own) - set(shapes) == set()  # no key of ours that torchvision lacks


def test_pose_encoder_repeats_conv1_over_two_frames(tmp_path):
    path, state = fake_checkpoint(tmp_path, seed=1)
    enc = ResNet18Encoder(2)
    load_torchvision_weights(enc, path)
    w = enc.conv1.weight
    assert w.shape == (64, 6, 7, 7)
    assert torch.equal(w[:, :3], state["conv1.weight"] / 2) and torch.equal(w[:, 3:], state["conv1.weight"] / 2)
    assert torch.equal(enc.layer4[1].bn2.running_var, state["layer4.1.bn2.running_var"])


def test_loaded_weights_through_training_option(tmp_path):
    """A "module."-prefixed dict under 'state_dict' loads too (DataParallel checkpoints)."""
    _, state = fake_checkpoint(tmp_path, seed=2)
    path = tmp_path / "wrapped.pth"
    torch.save({"state_dict": {"module." + k: v for k, v in state.items()}}, path)
    enc = ResNet18Encoder(1)
    load_torchvision_weights(enc, path)
    assert torch.equal(enc.layer2[0].downsample[0].weight, state["layer2.0.downsample.0.weight"])


def test_weight_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_torchvision_weights(ResNet18Encoder(1), tmp_path / "nope.pth")
    _, state = fake_checkpoint(tmp_path)
    del state["layer3.1.conv2.weight"]
    state["head.weight"] = torch.zeros(3)
    torch.save(state, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match=r"missing 1 keys \(layer3\.1\.conv2\.weight\), unexpected 1 \(head\.weight\)"):
        load_torchvision_weights(ResNet18Encoder(1), tmp_path / "bad.pth")
    _, state = fake_checkpoint(tmp_path)
    state["layer1.0.conv1.weight"] = torch.zeros(64, 64, 1, 1)
    torch.save(state, tmp_path / "shape.pth")
    with pytest.raises(ValueError, match=r"layer1\.0\.conv1\.weight: expected \(64, 64, 3, 3\), got \(64, 64, 1, 1\)"):
        load_torchvision_weights(ResNet18Encoder(1), tmp_path / "shape.pth")


# -- input errors -----------------------------------------------------------------------------


def test_input_errors(model):
    K = intrinsics(1, 64, 64)
    with pytest.raises(ValueError, match=r"images: expected 3 channels, got shape \(1, 4, 64, 64\)"):
        model.predict_depth(torch.rand(1, 4, 64, 64), K)
    with pytest.raises(ValueError, match=r"expected height and width divisible by 32, got 64x80"):
        model.predict_depth(torch.rand(1, 3, 64, 80), intrinsics(1, 64, 80))
    with pytest.raises(ValueError, match=r"expected height and width >= 64 .*, got 32x64"):
        model.predict_depth(torch.rand(1, 3, 32, 64), intrinsics(1, 32, 64))
    with pytest.raises(ValueError, match=r"images: expected 6 channels"):
        model.pose_encoder(torch.rand(1, 3, 64, 64))
    with pytest.raises(ValueError, match="finite"):
        model.predict_depth(torch.full((1, 3, 64, 64), float("nan")), K)
    with pytest.raises(ValueError, match=r"sources: expected shape \(1, S, 3, 64, 64\), got \(1, 3, 64, 64\)"):
        model(torch.rand(1, 3, 64, 64), K, torch.rand(1, 3, 64, 64))
    with pytest.raises(ValueError, match="source_offsets: expected 2 non-zero frame offsets"):
        model(torch.rand(1, 3, 64, 64), K, torch.rand(1, 2, 3, 64, 64), (0, 1))
    with pytest.raises(ValueError, match=r"K: expected shape \(1, 3, 3\)"):
        model.predict_depth(torch.rand(1, 3, 64, 64), intrinsics(2, 64, 64))
    with pytest.raises(ValueError, match="offset: expected a non-zero"):
        model.predict_pose(torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32), 0)
    with pytest.raises(ValueError, match="min_depth_mm, max_depth_mm"):
        ModelConfig(min_depth_mm=5.0, max_depth_mm=1.0)


def test_bfloat16_autocast_keeps_geometry_in_float32(model):
    """Mixed precision (as train_nd on CUDA; bfloat16 autocast works on CPU too): the networks run in
    bfloat16, but rays and rigid transforms stay float32, so normals still face the camera and poses are rigid."""
    B, H, W = 1, 64, 96
    K = intrinsics(B, H, W, f=30.0)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(torch.rand(B, 3, H, W), K, torch.rand(B, 2, 3, H, W), (-1, 1))
    n = out.normals_cam[0]
    assert n.dtype == torch.float32 and out.depth_mm[0].dtype == torch.float32
    assert torch.allclose(n.norm(dim=1), torch.ones(()), atol=1e-5)
    assert (n * rays(K, H, W)).sum(1).max() <= 1e-6
    for T in out.src_T_tgt:
        assert T.dtype == torch.float32
        assert torch.allclose(T[:, :3, :3] @ T[:, :3, :3].transpose(1, 2), torch.eye(3)[None], atol=1e-6)
