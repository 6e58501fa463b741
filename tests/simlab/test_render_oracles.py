"""Renders checked against closed-form geometry and radiometry (plane, cylinder, sphere)."""


import numpy as np
import pytest
import trimesh

from simlab.camera_config import CameraConfig, make_camera
from simlab.config import LightConfig, MaterialConfig, RenderConfig
from simlab.render import Renderer
from simlab.scene import light_profile
from simlab.shapes import cylinder, plane, sphere

DIFFUSE = MaterialConfig(model="diffuse", albedo=(0.5, 0.5, 0.5), vessel_density=0.0)
DIRECT = RenderConfig(spp=4, max_depth=2)
PINHOLE = make_camera(CameraConfig(model="pinhole", width=96, height=80, fov_deg=100.0))
OMNI = make_camera(CameraConfig(model="omni", width=135, height=108))


def rotation(axis, angle):
    return trimesh.transformations.rotation_matrix(angle, axis)


@pytest.mark.parametrize("camera", [PINHOLE, OMNI], ids=["pinhole", "omni"])
def test_plane_depth_and_normals(camera):
    d = 37.5
    r = Renderer(plane(d), camera, DIFFUSE, LightConfig(), DIRECT)
    r.set_pose(np.eye(4))
    gt = r.ground_truth()
    dirs, inside = camera.pixel_rays()
    assert gt.valid.sum() == inside.sum() > 0.9 * inside.size * (0.97 if camera.model == "omni" else 1.0)
    z = gt.depth_mm[gt.valid]
    assert np.max(np.abs(z - d) / d) < 1e-3
    n = gt.normals_cam[gt.valid]
    assert np.allclose(n, [0.0, 0.0, -1.0], atol=1e-5)
    assert np.all(gt.face_id[gt.valid] >= 0) and np.all(gt.face_id[~gt.valid] == -1)
    assert not gt.occlusion.any()


def test_cylinder_depth_and_normals_on_axis():
    radius = 20.0
    r = Renderer(cylinder(radius, n_around=256), PINHOLE, DIFFUSE, LightConfig(), DIRECT)
    # camera at the origin on the axis, looking down +z, rolled by an arbitrary angle
    pose = rotation([0, 0, 1], 0.3)
    r.set_pose(pose)
    gt = r.ground_truth()
    dirs, _ = PINHOLE.pixel_rays()
    rxy = np.hypot(dirs[..., 0], dirs[..., 1])
    z_true = radius * dirs[..., 2] / np.maximum(rxy, 1e-12)
    hit = gt.valid & (z_true < 300)  # rays near the axis leave through the open end
    assert hit.mean() > 0.8
    rel = np.abs(gt.depth_mm[hit] - z_true[hit]) / z_true[hit]
    assert np.median(rel) < 1e-3 and rel.max() < 2e-3
    # analytic normal at the hit, in the camera frame: -(x, y, 0) / rxy of the ray
    n_true = -np.stack([dirs[..., 0], dirs[..., 1], np.zeros_like(rxy)], -1) / rxy[..., None]
    cosang = np.sum(gt.normals_cam[hit] * n_true[hit], axis=-1)
    ang = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    assert ang.max() < 1.0


@pytest.mark.parametrize("profile", ["cos", "exp"])
@pytest.mark.parametrize("mu", [0.0, 1.0, 2.0, 4.0])
def test_lambertian_plane_radiance_matches_spot_model(mu, profile):
    d, intensity, rho = 30.0, 400.0, 0.5
    light = LightConfig(mu=mu, profile=profile, intensity=intensity)
    r = Renderer(plane(d), PINHOLE, DIFFUSE, light, DIRECT)
    r.set_pose(np.eye(4))
    img = r.rgb(seed=1)
    dirs, _ = PINHOLE.pixel_rays()
    cos_t = dirs[..., 2]
    dist = d / cos_t
    # the profile written out (docs/METHOD.md section 2), not simlab's own light_profile
    prof = (lambda c, m: c**m) if profile == "cos" else (lambda c, m: np.exp(-m * (1.0 - c)))
    expected = intensity * rho / np.pi * prof(cos_t, mu) * cos_t / dist**2
    rel = np.abs(img[..., 1] - expected) / expected
    assert np.median(rel) < 0.01
    assert np.allclose(light_profile(cos_t, profile, mu), prof(cos_t, mu))
    # the other profile (or another mu) is clearly wrong: the test can tell the difference
    other = intensity * rho / np.pi * prof(cos_t, mu + 1.0) * cos_t / dist**2
    assert np.median(np.abs(img[..., 1] - other) / other) > 0.05


def test_offset_light_radiance():
    d, intensity, rho = 25.0, 300.0, 0.5
    offset = np.array([3.5, 0.0, 0.0])
    light = LightConfig(mu=2.0, profile="cos", intensity=intensity, offset_mm=tuple(offset))
    r = Renderer(plane(d), PINHOLE, DIFFUSE, light, DIRECT)
    r.set_pose(np.eye(4))
    img = r.rgb(seed=2)
    dirs, _ = PINHOLE.pixel_rays()
    X = dirs * (d / dirs[..., 2])[..., None]
    L = X - offset
    dist = np.linalg.norm(L, axis=-1)
    cos_t = L[..., 2] / dist  # angle from the light's axis (+z)
    cos_i = cos_t  # plane normal is -z; incidence cosine = n . (light - X) / dist
    expected = intensity * rho / np.pi * cos_t**2 * cos_i / dist**2
    assert np.median(np.abs(img[..., 0] - expected) / expected) < 0.01


def test_pose_convention_matches_trimesh_ray_casting():
    """Depth for an arbitrary pose equals trimesh's intersection of the same world rays."""
    surf = cylinder(18.0, z_min_mm=-100, z_max_mm=200, n_around=180, n_along=60)
    r = Renderer(surf, PINHOLE, DIFFUSE, LightConfig(), DIRECT)
    pose = rotation([1, 0.3, 0], 0.6) @ rotation([0, 0, 1], 1.1)
    pose[:3, 3] = [4.0, -3.0, 10.0]
    r.set_pose(pose)
    gt = r.ground_truth()
    mesh = trimesh.Trimesh(surf.vertices, surf.faces, process=False)
    dirs, _ = PINHOLE.pixel_rays()
    rng = np.random.default_rng(0)
    pix = rng.integers(0, [PINHOLE.height, PINHOLE.width], size=(200, 2))
    d_cam = dirs[pix[:, 0], pix[:, 1]]
    d_world = d_cam @ pose[:3, :3].T
    origins = np.repeat(pose[None, :3, 3], len(pix), axis=0)
    locs, idx_ray, idx_tri = mesh.ray.intersects_location(origins, d_world, multiple_hits=False)
    z_ref = np.zeros(len(pix))
    z_ref[idx_ray] = (locs - origins[idx_ray]) @ pose[:3, 2]
    z = gt.depth_mm[pix[:, 0], pix[:, 1]]
    both = (z_ref > 0) & (z > 0)
    assert both.sum() > 150
    assert np.allclose(z[both], z_ref[both], rtol=1e-4)
    faces = gt.face_id[pix[:, 0], pix[:, 1]]
    hit_face = np.full(len(pix), -1)
    hit_face[idx_ray] = idx_tri
    assert np.mean(faces[both] == hit_face[both]) > 0.97  # ties only on shared edges


@pytest.mark.parametrize("camera", [PINHOLE, OMNI], ids=["pinhole", "omni"])
def test_rgb_and_ground_truth_share_pixel_grid(camera):
    """A bright sphere on black: RGB coverage and ground-truth coverage have the same centroid."""
    surf = sphere([6.0, -4.0, 60.0], 15.0)
    r = Renderer(surf, camera, DIFFUSE, LightConfig(intensity=4000.0), RenderConfig(spp=16, max_depth=2))
    r.set_pose(np.eye(4))
    gt = r.ground_truth()
    img = r.rgb(seed=3)
    lit = img[..., 1] > 1e-6
    assert gt.valid.sum() > 100
    ys, xs = np.nonzero(gt.valid)
    yr, xr = np.nonzero(lit)
    assert abs(xs.mean() - xr.mean()) < 0.3 and abs(ys.mean() - yr.mean()) < 0.3
    assert np.mean(lit == gt.valid) > 0.97
    if camera.model == "omni":
        _, inside = camera.pixel_rays()
        assert not lit[~inside].any()


def test_specular_ground_truth_matches_ggx_peak():
    """Mucus highlight of a sphere seen head-on: at the mirror point the direct specular radiance is
    I / d^2 * D(0) F(0) / 4 with GGX D(0) = 1 / (pi alpha^2) and Schlick-free Fresnel F(0)."""
    cam = make_camera(CameraConfig(model="pinhole", width=97, height=81, fov_deg=100.0))  # a pixel on the axis
    alpha, ior, intensity = 0.1, 1.37, 400.0
    surf = sphere([0.0, 0.0, 40.0], 12.0, n_theta=256, n_phi=512)
    mat = MaterialConfig(model="mucus", albedo=(0.5, 0.3, 0.3), vessel_density=0.0, roughness=alpha, ior=ior)
    r = Renderer(surf, cam, mat, LightConfig(intensity=intensity), DIRECT)
    r.set_pose(np.eye(4))
    gt = r.ground_truth()
    spec = gt.specular
    peak = np.unravel_index(np.argmax(spec), spec.shape)
    assert peak == (40, 48)
    fresnel = ((ior - 1) / (ior + 1)) ** 2
    expected = intensity / 28.0**2 * fresnel / (4 * np.pi * alpha**2)
    assert spec[peak] == pytest.approx(expected, rel=0.02)
    # the specular radiance falls off with the angle between normal and view direction
    dirs, _ = cam.pixel_rays()
    cosv = -np.sum(gt.normals_cam * dirs, axis=-1)
    strong = spec > 0.5 * spec.max()
    assert cosv[strong].min() > cosv[gt.valid & ~strong].max() - 1e-3
    # a purely diffuse material has no specular ground truth
    r2 = Renderer(surf, cam, DIFFUSE, LightConfig(intensity=intensity), DIRECT)
    r2.set_pose(np.eye(4))
    assert r2.ground_truth().specular.max() == 0.0


def test_occlusion_marks_surfaces_that_hide_others():
    """A small sphere in front of a plane: its pixels occlude, the plane's do not."""
    near = sphere([0.0, 0.0, 30.0], 6.0)
    far = plane(60.0)
    v = np.concatenate([near.vertices, far.vertices])
    f = np.concatenate([near.faces, far.faces + len(near.vertices)])
    from simlab.scene import Surface

    r = Renderer(Surface(v, f), PINHOLE, DIFFUSE, LightConfig(), DIRECT)
    r.set_pose(np.eye(4))
    gt = r.ground_truth()
    on_sphere = gt.valid & (gt.face_id < len(near.faces))
    assert on_sphere.sum() > 50
    assert np.all(gt.occlusion[on_sphere])
    assert not gt.occlusion[gt.valid & ~on_sphere].any()


def test_emissive_wall_radiance_is_its_albedo_from_any_view():
    mat = MaterialConfig(model="emissive", albedo=(0.6, 0.3, 0.2), vessel_density=0.0)
    r = Renderer(cylinder(15.0), PINHOLE, mat, LightConfig(), RenderConfig(spp=2, max_depth=3))
    for k, pose in enumerate([np.eye(4), rotation([0, 1, 0], 0.7)]):
        r.set_pose(pose)
        gt = r.ground_truth()
        img = r.rgb(seed=k)
        inner = gt.valid & (gt.depth_mm < 150)  # away from the open far end, where pixels straddle it
        assert np.allclose(img[inner], [0.6, 0.3, 0.2], atol=2e-3)
        assert gt.specular.max() == 0
