"""The camera models of the format layer (:mod:`colonorm.layout.cameras`) against hand-computed cases.

Oracles: the Scaramuzza formula written out for one pixel, in both readings of C3VD's affine;
project(rays(p)) == p; the rays of a resized omni camera are the original's at the scaled pixel
centres; a resized / cropped pinhole's K by hand; the messages of bad meta.json intrinsics.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from colonorm.layout.cameras import CameraError, OmniCamera, PinholeCamera, c3vd_camera, camera_from_meta
from colonorm.data import Regrid


def test_omni_ray_formula_by_hand():
    cam = OmniCamera(100, 80, 50.0, 40.0, (60.0, 0.0, -0.002), (1.0, 0.0, 0.0), math.radians(85))
    r = 20.0
    expected = np.array([r, 0.0, 60.0 - 0.002 * r * r])
    assert np.allclose(cam.rays(50.0 + r, 40.0), expected / np.linalg.norm(expected))
    assert np.allclose(cam.rays(50.0, 40.0), [0, 0, 1])
    # the affine matrix A maps (x', y') to (u - cx, v - cy): python loader A = [[c, d], [e, 1]],
    # C3VD's renderer (the default) A = [[c, e], [d, 1]]
    x, y = 8.0, -5.0
    rho = math.hypot(x, y)
    expected = np.array([x, y, 60.0 - 0.002 * rho**2])
    cam2 = OmniCamera(100, 80, 50.0, 40.0, (60.0, 0.0, -0.002), (1.1, 0.2, -0.1), math.radians(85), "c3vd-python-loader")
    u, v = 1.1 * x + 0.2 * y + 50.0, -0.1 * x + y + 40.0
    assert np.allclose(cam2.rays(u, v), expected / np.linalg.norm(expected))
    cam3 = OmniCamera(100, 80, 50.0, 40.0, (60.0, 0.0, -0.002), (1.1, 0.2, -0.1), math.radians(85))
    u, v = 1.1 * x - 0.1 * y + 50.0, 0.2 * x + y + 40.0
    assert np.allclose(cam3.rays(u, v), expected / np.linalg.norm(expected))


@pytest.mark.parametrize("cam", [c3vd_camera(), c3vd_camera(270, 216), c3vd_camera(300, 200)])
def test_omni_project_inverts_rays(cam):
    d, inside = cam.pixel_rays()
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(float)
    pu, pv, ok = cam.project(d * 7.0)  # any point on the ray
    assert np.array_equal(ok, inside)
    assert np.max(np.abs(pu[inside] - u[inside])) < 1e-6 and np.max(np.abs(pv[inside] - v[inside])) < 1e-6


@pytest.mark.parametrize("size", [(270, 216), (200, 100)])
def test_omni_resize_keeps_rays(size):
    cam = c3vd_camera()
    small = cam.resized(*size)
    sx, sy = size[0] / cam.width, size[1] / cam.height
    rng = np.random.default_rng(0)
    u, v = rng.uniform(300, 1000, 50), rng.uniform(200, 850, 50)
    assert np.allclose(small.rays(sx * (u + 0.5) - 0.5, sy * (v + 0.5) - 0.5), cam.rays(u, v), atol=1e-12)


def test_pinhole_resize_and_crop_by_hand():
    cam = PinholeCamera(160, 120, 100.0, 90.0, 79.5, 59.5)
    half = cam.resized(80, 60)
    assert np.allclose(half.K, [[50.0, 0, 39.5], [0, 45.0, 29.5], [0, 0, 1]])  # pixel centres at integers
    crop = cam.cropped(10, 20, 100, 80)
    assert np.allclose(crop.K, [[100.0, 0, 69.5], [0, 90.0, 39.5], [0, 0, 1]])
    # output pixel (0, 0) of the half-size image covers source pixels 0..1: it samples at 0.5
    rg = Regrid(cam, half)
    assert rg.map_x[0, 0] == pytest.approx(0.5) and rg.map_y[0, 0] == pytest.approx(0.5)


def test_camera_from_meta_errors_name_the_field():
    with pytest.raises(CameraError, match="unknown camera model 'fisheye'"):
        camera_from_meta({"model": "fisheye"})
    with pytest.raises(CameraError, match="intrinsics of a omni camera lack poly, affine"):
        camera_from_meta({"model": "omni", "width": 10, "height": 8, "center": [5, 4]})
    with pytest.raises(CameraError, match="fx, fy > 0"):
        camera_from_meta({"model": "pinhole", "width": 10, "height": 8, "K": [[-1, 0, 5], [0, 1, 4], [0, 0, 1]]})
    cam = c3vd_camera(135, 108)
    assert camera_from_meta(cam.to_meta()) == cam


def test_a_new_model_is_one_class_in_the_registry(monkeypatch):
    """Oracle: an equidistant fisheye (``r = f theta``) written as one class and one registry entry reads
    back from its meta.json entry, projects its own rays to their pixels, is described by the data report and
    re-gridded to the networks' pinhole view, with nothing else changed; the pinhole's rays through the
    view's pixels, projected by hand with ``r = f theta``."""
    from dataclasses import dataclass, field

    from colonorm.configs import ViewConfig
    from colonorm.data.regrid import View
    from colonorm.data.inspection import _camera_text
    from colonorm.layout import cameras as layout_cameras

    @dataclass(frozen=True)
    class EquidistantCamera(layout_cameras.Camera):
        width: int
        height: int
        f: float
        model: str = field(default="equidistant", init=False)
        META_KEYS = ("width", "height", "f")

        @classmethod
        def from_meta(cls, intr):
            return cls(int(intr["width"]), int(intr["height"]), float(intr["f"]))

        def to_meta(self):
            return {"model": self.model, "width": self.width, "height": self.height, "f": self.f}

        @staticmethod
        def meta_text(intr):
            return f"f {intr['f']:.1f}"

        @property
        def principal_point(self):
            return (self.width - 1) / 2, (self.height - 1) / 2

        def rays(self, u, v, xp=np):
            cx, cy = self.principal_point
            du, dv = (np.asarray(u, float) - cx) / self.f, (np.asarray(v, float) - cy) / self.f
            theta = np.hypot(du, dv)
            s = np.where(theta > 0, np.sin(theta) / np.where(theta > 0, theta, 1), 1.0)
            return du * s, dv * s, np.cos(theta)

        def in_fov(self, z):
            return z > 0

        def project(self, points_cam):
            p = np.asarray(points_cam, float)
            r = np.hypot(p[..., 0], p[..., 1])
            scale = self.f * np.arctan2(r, p[..., 2]) / np.where(r > 0, r, 1)
            cx, cy = self.principal_point
            return p[..., 0] * scale + cx, p[..., 1] * scale + cy, p[..., 2] > 0

        def network_view(self, width, height, fov_deg):
            return PinholeCamera.from_fov(width, height, fov_deg)

    monkeypatch.setitem(layout_cameras.CAMERA_CLASSES, "equidistant", EquidistantCamera)
    cam = EquidistantCamera(64, 48, 30.0)
    assert camera_from_meta(cam.to_meta()) == cam and _camera_text(cam.to_meta()) == "f 30.0"
    v, u = np.mgrid[0:48, 0:64].astype(float)
    pu, pv, ok = cam.project(np.stack(cam.rays(u, v), axis=-1))
    assert ok.all() and np.allclose(pu, u, atol=1e-9) and np.allclose(pv, v, atol=1e-9)
    view = View(cam, ViewConfig(resolution=(32, 24), fov_deg=90.0))
    assert view.camera == PinholeCamera.from_fov(32, 24, 90.0)
    d = view.camera.pixel_rays()[0]
    theta = np.arccos(d[..., 2])
    phi = np.arctan2(d[..., 1], d[..., 0])
    by_hand = 30.0 * theta * np.cos(phi) + 31.5, 30.0 * theta * np.sin(phi) + 23.5
    assert np.allclose(view.regrid.map_x, by_hand[0], atol=1e-4) and np.allclose(view.regrid.map_y, by_hand[1], atol=1e-4)
