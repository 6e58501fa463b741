"""Re-gridding (undistortion, resizing, cropping) against hand-computed cases (the camera models: test_cameras.py).

Oracles: a tilted plane whose z-depth through any ray is known in closed form; colour and masks
defined as functions of the ray direction (so the expected undistorted image is that function of
the pinhole's rays).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from colonorm.layout.cameras import PinholeCamera, c3vd_camera
from colonorm.data import DataError, Frame, View, ViewConfig, undistort

PLANE_POINT = np.array([0.0, 0.0, 40.0])
PLANE_NORMAL = np.array([0.35, -0.25, -1.0]) / np.linalg.norm([0.35, -0.25, -1.0])  # faces a forward camera


def plane_depth(rays: np.ndarray) -> np.ndarray:
    """z-depth of the tilted plane along unit rays ``(..., 3)``."""
    t = (PLANE_NORMAL @ PLANE_POINT) / (rays @ PLANE_NORMAL)
    return t * rays[..., 2]


def colour_of(rays: np.ndarray) -> np.ndarray:
    """A smooth colour as a function of the ray direction."""
    x, y = rays[..., 0] / rays[..., 2], rays[..., 1] / rays[..., 2]
    return np.stack([0.5 + 0.4 * np.sin(1.5 * x), 0.5 + 0.4 * np.cos(1.2 * y), 0.5 + 0.2 * x * y], axis=-1).astype(np.float32)


def plane_frame(cam) -> Frame:
    d, inside = cam.pixel_rays()
    z = np.where(inside, plane_depth(d), 0.0)
    valid = inside & (z > 0) & (z < 100)
    n = np.where(valid[..., None], PLANE_NORMAL, 0.0)
    rgb = np.where(inside[..., None], colour_of(d), 0.0).astype(np.float32)
    return Frame(0, rgb, inside, np.where(valid, z, 0).astype(np.float32), valid, n.astype(np.float32), valid,
                 occlusion=inside & (d[..., 0] > 0.1), specular=np.zeros_like(inside))


# -- undistortion ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def omni_plane():
    cam = c3vd_camera(270, 216)
    return cam, plane_frame(cam)


def test_undistorted_plane_depth_is_exact_in_tangent_mode(omni_plane):
    cam, frame = omni_plane
    out, pin = undistort(frame, cam, fov_deg=90.0, resolution=(96, 72))
    assert np.allclose(pin.K[0, 0], 48.0 / math.tan(math.radians(45)))
    expected = plane_depth(pin.pixel_rays()[0])
    m = out.depth_valid
    assert m.mean() > 0.95
    rel = np.abs(out.depth_mm[m] - expected[m]) / expected[m]
    assert rel.max() < 2e-5
    near, _ = undistort(frame, cam, fov_deg=90.0, resolution=(96, 72), depth_mode="nearest")
    rel_near = np.abs(near.depth_mm[m] - expected[m]) / expected[m]
    assert np.median(rel_near) > 20 * rel.max()  # the neighbour's own z is off by its ray's offset
    assert np.allclose(out.normals_cam[out.normals_valid], PLANE_NORMAL, atol=1e-5)


@pytest.mark.parametrize("resolution, prefilter", [((96, 72), True), ((400, 300), False)])
def test_undistorted_colour_is_the_scene_seen_through_the_pinhole(omni_plane, resolution, prefilter):
    cam, frame = omni_plane
    view = View(cam, ViewConfig(resolution=resolution, fov_deg=90.0))
    assert (view.regrid.prefilter is not None) == prefilter
    out = view.apply(frame)
    expected = colour_of(view.camera.pixel_rays()[0])
    inner = out.fov_mask.copy()
    inner[[0, -1], :] = inner[:, [0, -1]] = False
    err = np.abs(out.rgb[inner] - expected[inner])
    assert np.median(err) < 2e-3 and err.max() < 0.03


def test_undistorted_masks_are_nearest(omni_plane):
    cam, frame = omni_plane
    out, pin = undistort(frame, cam, fov_deg=90.0, resolution=(96, 72))
    d = pin.pixel_rays()[0]
    expected = d[..., 0] > 0.1
    wrong = out.occlusion != expected
    assert out.occlusion.dtype == bool and wrong.mean() < 0.03
    assert np.all(np.abs(d[wrong][:, 0] - 0.1) < 2.0 / cam.poly[0])  # only within a source pixel of the edge


def test_pinhole_beyond_the_omni_image_is_masked():
    cam = c3vd_camera(270, 216)
    frame = plane_frame(cam)
    out, pin = undistort(frame, cam, fov_deg=150.0, resolution=(96, 72))
    # along the centre row the omni image ends at its left and right pixel edges
    left, right = cam.rays(-0.5, cam.cy), cam.rays(cam.width - 0.5, cam.cy)
    lim_left, lim_right = math.atan2(-left[0], left[2]), math.atan2(right[0], right[2])
    assert 1.0 < lim_left < 1.2 and 1.0 < lim_right < 1.2  # about 63 degrees: C3VD's image is narrower than its 80-degree circle
    d = pin.pixel_rays()[0][36]
    ang = np.arctan2(d[:, 0], d[:, 2])
    outside = (ang < -lim_left - 0.02) | (ang > lim_right + 0.02)
    inside = (ang > -lim_left + 0.02) & (ang < lim_right - 0.02)
    assert outside.sum() > 10 and inside.sum() > 40
    assert not out.fov_mask[36][outside].any() and not out.depth_valid[36][outside].any() and np.all(out.rgb[36][outside] == 0)
    near = inside & (plane_depth(d) > 0) & (plane_depth(d) < 99)  # the tilted plane passes 100 mm on one side
    assert out.fov_mask[36][inside].all() and out.depth_valid[36][near].all() and near.sum() > 30
    with pytest.raises(DataError, match=r"fov_deg: only \d+ % of the 96x72 pinhole view .* choose a smaller fov_deg"):
        View(cam, ViewConfig(resolution=(96, 72), fov_deg=170.0))


# -- resizing and cropping pinhole frames ----------------------------------------------------------


def test_resized_pinhole_depth_is_the_plane_through_the_new_rays():
    cam = PinholeCamera(160, 120, 90.0, 90.0, 79.5, 59.5)
    frame = plane_frame(cam)
    view = View(cam, ViewConfig(resolution=(64, 40)))  # anisotropic on purpose
    assert np.allclose(view.camera.K, [[36.0, 0, 31.5], [0, 30.0, 19.5], [0, 0, 1]])
    out = view.apply(frame)
    expected = plane_depth(view.camera.pixel_rays()[0])
    assert out.depth_valid.all()
    assert np.max(np.abs(out.depth_mm - expected) / expected) < 2e-5
    assert np.median(np.abs(out.rgb - colour_of(view.camera.pixel_rays()[0]))) < 2e-3


def test_crop_then_resize():
    cam = PinholeCamera(160, 120, 90.0, 90.0, 79.5, 59.5)
    frame = plane_frame(cam)
    only_crop = View(cam, ViewConfig(resolution=None, crop=(20, 10, 100, 80)))
    assert only_crop.regrid is None and np.allclose(only_crop.camera.K, [[90, 0, 59.5], [0, 90, 49.5], [0, 0, 1]])
    out = only_crop.apply(frame)
    assert np.array_equal(out.depth_mm, frame.depth_mm[10:90, 20:120]) and out.rgb.shape == (80, 100, 3)
    both = View(cam, ViewConfig(resolution=(50, 40), crop=(20, 10, 100, 80)))
    assert np.allclose(both.camera.K, [[45, 0, 29.5], [0, 45, 24.5], [0, 0, 1]])
    out = both.apply(frame)
    expected = plane_depth(both.camera.pixel_rays()[0])
    assert np.max(np.abs(out.depth_mm - expected) / expected) < 2e-5
    with pytest.raises(DataError, match=r"crop: \(100, 10, 100, 80\) does not fit in the 160x120 image"):
        View(cam, ViewConfig(crop=(100, 10, 100, 80)))


@pytest.mark.parametrize("kwargs, message", [
    ({"resolution": (1, 40)}, "resolution: expected (width, height) integers >= 2"),
    ({"fov_deg": 180.0}, "fov_deg: expected 0 < fov_deg < 180"),
    ({"depth_mode": "linear"}, "depth_mode: expected one of ('tangent', 'nearest'), got 'linear'"),
    ({"crop": (0, 0, 1, 5)}, "crop: expected (x0, y0, width, height)"),
])
def test_view_config_validation(kwargs, message):
    with pytest.raises(ValueError) as e:
        ViewConfig(**kwargs)
    assert message in str(e.value)
