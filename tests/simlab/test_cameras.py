"""Camera models: ray <-> pixel inverses, the C3VD omnidirectional calibration, config errors."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simlab.camera_config import CameraConfig, make_camera

OMNI_FULL = make_camera(CameraConfig(model="omni", width=1350, height=1080))


@settings(max_examples=200, deadline=None)
@given(st.floats(0, 1349), st.floats(0, 1079))
def test_omni_pixel_ray_pixel_round_trip(u, v):
    x, y, z = OMNI_FULL.rays(np.array(u), np.array(v))
    d = np.array([x, y, z])
    if not OMNI_FULL.valid(d[None])[0]:
        return
    pu, pv, ok = OMNI_FULL.project(d[None] * 17.0)
    assert ok[0]
    assert abs(pu[0] - u) < 1e-6 and abs(pv[0] - v) < 1e-6


@settings(max_examples=200, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(0.0, math.radians(79.0)))
def test_omni_ray_pixel_ray_round_trip(az, polar):
    d = np.array([math.sin(polar) * math.cos(az), math.sin(polar) * math.sin(az), math.cos(polar)])
    u, v, ok = OMNI_FULL.project(d[None])
    assert ok[0]
    x, y, z = OMNI_FULL.rays(u, v)
    assert np.allclose([x[0], y[0], z[0]], d, atol=1e-9)


def test_omni_matches_c3vd_calibration_formula():
    """Hand-computed ray of one pixel with the published C3VD coefficients; the default stretch matrix
    is C3VD's renderer's glm::mat2(c, d, e, 1), filled by columns: [[c, e], [d, 1]]."""
    u, v = 1000.0, 300.0
    # the published values to their last digit (C3VD's example loader; its values file states the centre 1-based)
    c, d, e = 0.999986882249990, 0.00288273829525059, -0.00296316513429569
    cx, cy = 678.544839263292, 542.975887548343
    xy = np.linalg.solve([[c, e], [d, 1.0]], [u - cx, v - cy])
    rho = np.hypot(*xy)
    zc = 769.243600037458 - 0.000812770624150226 * rho**2 + 6.25674244578925e-07 * rho**3 - 1.19662182144280e-09 * rho**4
    ref = np.array([xy[0], xy[1], zc]) / np.linalg.norm([xy[0], xy[1], zc])
    assert np.allclose(np.array(OMNI_FULL.rays(u, v)).ravel(), ref, atol=1e-12)
    # the centre of distortion looks straight ahead; rays right of it point to +x (OpenCV)
    x0, y0, z0 = OMNI_FULL.rays(cx, cy)
    assert abs(x0) < 1e-12 and abs(y0) < 1e-12 and z0 == pytest.approx(1.0)
    assert ref[0] > 0 and ref[1] < 0


def test_omni_rescaled_calibration_gives_the_same_rays():
    small = make_camera(CameraConfig(model="omni", width=270, height=216))
    s = 270 / 1350
    u, v = 800.0, 650.0
    big = np.array(OMNI_FULL.rays(u, v)).ravel()
    sm = np.array(small.rays(s * (u + 0.5) - 0.5, s * (v + 0.5) - 0.5)).ravel()
    assert np.allclose(big, sm, atol=1e-12)


def test_omni_field_of_view_masks_the_corners():
    d, valid = OMNI_FULL.pixel_rays()
    assert valid[540, 675] and not valid[0, 0] and not valid[-1, -1]
    half = np.degrees(np.arccos(d[..., 2]))
    assert half[valid].max() <= 80.0 + 1e-9
    assert half[540, 0] > 60  # a wide-angle scope: > 120 degrees across the width


def test_pinhole_project_inverts_rays():
    cam = make_camera(CameraConfig(model="pinhole", width=64, height=48, fov_deg=90.0))
    assert cam.fx == pytest.approx(32.0)
    d, valid = cam.pixel_rays()
    assert valid.all()
    u, v, ok = cam.project(d * 5.0)
    vv, uu = np.mgrid[0:48, 0:64]
    assert ok.all() and np.allclose(u, uu) and np.allclose(v, vv)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"fov_deg": 180.0}, r"fov_deg: expected 0 < fov_deg < 180"),
        ({"fov_deg": -5.0}, r"fov_deg: expected 0 < fov_deg < 180"),
        ({"model": "fisheye"}, r"model: expected one of \('pinhole', 'omni'\), got 'fisheye'"),
        ({"width": 0}, r"width: expected an integer >= 2, got 0"),
        ({"model": "omni", "width": 300, "height": 300}, r"width: the omni calibration is 1350x1080"),
        ({"fx": -1.0}, r"fx: expected a positive focal length"),
    ],
)
def test_camera_config_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CameraConfig(**kwargs)
