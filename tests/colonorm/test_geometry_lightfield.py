"""colonorm.geometry and colonorm.lightfield on hand-computed cases, properties and gradchecks."""

import math

import pytest
import torch

from colonorm.geometry import (
    backproject,
    face_camera,
    normals_from_depth,
    project,
    rays,
    relative_pose,
    reproject,
    resize_intrinsics,
    sample,
)
from colonorm.lightfield import angular_profile, lambertian_shading, light_field

torch.manual_seed(0)


def K_of(B=1, f=20.0, H=24, W=32, dtype=torch.float32):
    return torch.tensor([[f, 0, (W - 1) / 2], [0, f * 1.1, (H - 1) / 2], [0, 0, 1]], dtype=dtype).repeat(B, 1, 1)


def random_pose(B=1, dtype=torch.float64, scale=0.2):
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    T = torch.eye(4, dtype=dtype).repeat(B, 1, 1)
    T[:, :3, :3] = axis_angle_to_rotation_matrix(scale * torch.randn(B, 3, dtype=dtype))
    T[:, :3, 3] = 2.0 * torch.randn(B, 3, dtype=dtype)
    return T


def test_backproject_then_project_is_identity():
    K = K_of(2)
    depth = 10 + 20 * torch.rand(2, 1, 24, 32)
    pix, z = project(backproject(depth, K), K)
    v, u = torch.meshgrid(torch.arange(24.0), torch.arange(32.0), indexing="ij")
    assert torch.allclose(pix[..., 0], u.expand(2, -1, -1), atol=1e-3)
    assert torch.allclose(pix[..., 1], v.expand(2, -1, -1), atol=1e-3)
    assert torch.allclose(z, depth)


def test_reproject_plane_with_known_translation():
    """A fronto-parallel plane at 40 mm, source camera moved 5 mm forward: computed depth is 35 mm,
    and pixels move away from the principal point by 40/35."""
    K = K_of(1, dtype=torch.float64)
    depth = torch.full((1, 1, 24, 32), 40.0, dtype=torch.float64)
    world_T_tgt = torch.eye(4, dtype=torch.float64)[None]
    world_T_src = world_T_tgt.clone()
    world_T_src[0, 2, 3] = 5.0
    pix, d = reproject(depth, K, relative_pose(world_T_tgt, world_T_src))
    assert torch.allclose(d, torch.full_like(d, 35.0))
    cx, cy = K[0, 0, 2], K[0, 1, 2]
    assert torch.allclose(pix[0, 3, 7, 0], cx + (7 - cx) * 40 / 35)
    assert torch.allclose(pix[0, 3, 7, 1], cy + (3 - cy) * 40 / 35)


def test_relative_pose_inverts_rigid_transforms():
    a, b = random_pose(3), random_pose(3)
    rel = relative_pose(a, b)
    assert torch.allclose(b @ rel, a, atol=1e-10)
    assert torch.allclose(relative_pose(a, a), torch.eye(4, dtype=torch.float64).expand(3, 4, 4), atol=1e-12)


def test_sample_at_integer_pixels_returns_the_image():
    img = torch.rand(1, 3, 5, 6)
    v, u = torch.meshgrid(torch.arange(5.0), torch.arange(6.0), indexing="ij")
    out, inside = sample(img, torch.stack([u, v], -1)[None])
    assert torch.allclose(out, img, atol=1e-6) and inside.all()
    out, inside = sample(img, torch.tensor([[[[5.5, 0.0]]]]))
    assert inside.item() == 0


def test_normals_of_a_sphere_from_depth():
    """Depth of a sphere of radius 20 centred at 60 mm on the axis: normals point from the centre."""
    K = K_of(1, f=60.0, H=48, W=64, dtype=torch.float64)
    from colonorm.geometry import rays

    r = rays(K, 48, 64)
    d = r / r.norm(dim=1, keepdim=True)
    c = torch.tensor([0.0, 0.0, 60.0], dtype=torch.float64).view(1, 3, 1, 1)
    b = (d * c).sum(1, keepdim=True)
    disc = b**2 - ((c * c).sum(1, keepdim=True) - 20.0**2)
    hit = disc > 0
    t = b - torch.sqrt(disc.clamp(min=0))
    z = (t * d[:, 2:3]).where(hit, torch.full_like(t, 100.0))
    n = normals_from_depth(z, K)
    X = backproject(z, K)
    n_true = (X - c) / 20.0
    inner = hit.clone()
    inner[..., 1:-1, 1:-1] &= hit[..., :-2, 1:-1] & hit[..., 2:, 1:-1] & hit[..., 1:-1, :-2] & hit[..., 1:-1, 2:]
    inner[..., [0, -1], :] = False
    inner[..., :, [0, -1]] = False
    facing = (-(n_true * d).sum(1, keepdim=True)) > 0.3  # central differences degrade at the grazing limb
    ang = torch.rad2deg(torch.acos((n * n_true).sum(1, keepdim=True).clamp(-1, 1)))[inner & facing]
    assert ang.numel() > 200 and ang.median() < 0.5 and ang.max() < 3.0
    assert ((n * X).sum(1) < 0).all()  # facing the camera everywhere


def test_resize_intrinsics_maps_pixel_centres():
    K = K_of(1, dtype=torch.float64)
    K2 = resize_intrinsics(K, 0.5, 0.5)
    # the 3-D point seen at pixel centre (u, v) is seen at 0.5 (u + 0.5) - 0.5 after halving
    X = torch.tensor([[3.0], [-2.0], [25.0]], dtype=torch.float64)
    p1 = (K[0] @ X).squeeze()
    p2 = (K2[0] @ X).squeeze()
    u1, u2 = p1[:2] / p1[2], p2[:2] / p2[2]
    assert torch.allclose(u2, 0.5 * (u1 + 0.5) - 0.5)


def test_light_field_on_the_axis_and_off_it():
    K = K_of(1, dtype=torch.float64)
    depth = torch.full((1, 1, 24, 32), 20.0, dtype=torch.float64)
    Fd, A = light_field(depth, K, mu=3.0)
    X = backproject(depth, K)
    dist = X.norm(dim=1, keepdim=True)
    assert torch.allclose(Fd, -X / dist)
    cos = X[:, 2:3] / dist
    assert torch.allclose(A, cos**3 / dist**2)
    # offset light: F points at the offset, theta measured from the light's own axis
    Fo, Ao = light_field(depth, K, mu=1.0, light_offset=(3.0, 0.0, 0.0))
    L = torch.tensor([3.0, 0, 0], dtype=torch.float64).view(1, 3, 1, 1) - X
    assert torch.allclose(Fo, L / L.norm(dim=1, keepdim=True))
    assert torch.allclose(Ao, (-L[:, 2:3] / L.norm(dim=1, keepdim=True)) / (L * L).sum(1, keepdim=True))
    _, Ae = light_field(depth, K, mu=2.0, profile="exp")
    assert torch.allclose(Ae, torch.exp(-2.0 * (1 - cos)) / dist**2)


def test_angular_profile_mu_zero_is_isotropic_and_behind_is_dark():
    c = torch.tensor([1.0, 0.5, 0.0, -0.5])
    assert angular_profile(c, 0.0).tolist() == [1.0, 1.0, 0.0, 0.0]
    assert angular_profile(c, 2.0).tolist() == [1.0, 0.25, 0.0, 0.0]


def test_lambertian_shading_formula():
    n = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1)
    Fd = torch.tensor([0.0, 0.6, -0.8]).view(1, 3, 1, 1)
    A = torch.full((1, 1, 1, 1), 0.01)
    out = lambertian_shading(n, Fd, A, albedo=torch.tensor([0.5, 0.25, 0.1]).view(1, 3, 1, 1), intensity=100.0)
    assert torch.allclose(out.flatten(), 100 * torch.tensor([0.5, 0.25, 0.1]) / math.pi * 0.01 * 0.8)


def test_gradcheck_light_field_and_shading():
    K = K_of(1, f=5.0, H=4, W=5, dtype=torch.float64)
    depth = (10 + 5 * torch.rand(1, 1, 4, 5, dtype=torch.float64)).requires_grad_()
    mu = torch.tensor(1.7, dtype=torch.float64, requires_grad=True)
    n = torch.nn.functional.normalize(torch.randn(1, 3, 4, 5, dtype=torch.float64) + torch.tensor([0, 0, -3.0], dtype=torch.float64).view(1, 3, 1, 1), dim=1).requires_grad_()
    for profile in ("cos", "exp"):
        assert torch.autograd.gradcheck(lambda d, m: light_field(d, K, m, (1.0, 0.5, 0.0), profile), (depth, mu))
    assert torch.autograd.gradcheck(lambda d, nn_: lambertian_shading(nn_, *light_field(d, K, 2.0)), (depth, n))
    assert torch.autograd.gradcheck(lambda d: normals_from_depth(d, K), (depth,))
    T = random_pose(1)
    assert torch.autograd.gradcheck(lambda d: reproject(d, K, T), (depth,))


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: light_field(torch.ones(1, 2, 4, 4), K_of(1, H=4, W=4), 1.0), r"depth: expected 1 channels"),
        (lambda: light_field(-torch.ones(1, 1, 4, 4), K_of(1, H=4, W=4), 1.0), r"depth: expected positive depth"),
        (lambda: light_field(torch.full((1, 1, 4, 4), float("nan")), K_of(1, H=4, W=4), 1.0), r"depth: expected finite values"),
        (lambda: light_field(torch.ones(1, 1, 4, 4), K_of(1, H=4, W=4), -1.0), r"mu: expected a finite angular attenuation >= 0"),
        (lambda: light_field(torch.ones(1, 1, 4, 4), K_of(1, H=240, W=320), 1.0), r"K: principal point .* lies outside the 4x4 image"),
        (lambda: light_field(torch.ones(2, 1, 4, 4), K_of(1, H=4, W=4), 1.0), r"K: expected shape \(2, 3, 3\)"),
        (lambda: light_field(torch.ones(1, 4, 4), K_of(1, H=4, W=4), 1.0), r"depth: expected shape \(B, C, H, W\)"),
        (lambda: light_field(torch.ones(1, 1, 4, 4), K_of(1, H=4, W=4), 1.0, profile="linear"), r"profile: expected one of"),
    ],
)
def test_bad_input_names_the_argument(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_face_camera_hand_cases():
    K = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])  # one pixel on the optical axis: ray (0, 0, 1)
    away = torch.tensor([0.6, 0.0, 0.8]).reshape(1, 3, 1, 1)
    toward = torch.tensor([0.6, 0.0, -0.8]).reshape(1, 3, 1, 1)
    assert torch.allclose(face_camera(away, rays(K, 1, 1)), toward)  # reflected about the image plane
    assert torch.equal(face_camera(toward, rays(K, 1, 1)), toward)  # facing: unchanged


def test_face_camera_reflects_only_back_facing_normals():
    r = torch.tensor([0.2, -0.1, 1.0]).view(1, 3, 1, 1)
    good = torch.nn.functional.normalize(torch.tensor([0.3, 0.2, -1.0]).view(1, 3, 1, 1), dim=1)
    assert torch.equal(face_camera(good, r), good)
    bad = -good
    out = face_camera(bad, r)
    assert float((out * r).sum()) <= 1e-6 and float(out.norm()) == pytest.approx(1.0, abs=1e-6)
    # the tangential part is kept (a reflection, not a flip)
    rn = r / r.norm()
    tang = lambda n: n - (n * rn).sum(1, keepdim=True) * rn  # noqa: E731
    assert torch.allclose(tang(out), tang(bad), atol=1e-6)
