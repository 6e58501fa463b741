"""The two readings of C3VD's omni affine (c, d, e) in colonorm's camera, against C3VD's own formulas.

Oracles: the ray of C3VD's ground-truth renderer written out here from its source (DurrLab/C3VD
``render/Intrinsics.h`` builds ``glm::mat2(c, d, e, 1)``, and GLM fills the columns first;
``render/Render.cu`` ``pixel2Ray`` casts ``normalize(inverse(stretchMat) * (px - center), z(rho))``
with ``px`` = (column, row)); the ray of C3VD's ``python/exampleDataLoader.py`` (``[[c, d], [e, 1]]``);
project(rays(p)) == p; resizing keeps every ray; meta.json round trips, old ones read as written.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from colonorm.layout.cameras import (
    AFFINE_CONVENTIONS, C3VD_AFFINE, C3VD_CENTER, C3VD_POLY, CameraError, OmniCamera, affine_matrix, c3vd_camera,
    camera_from_meta,
)
from colonorm.data import open_sequence, write_sequence

RENDERER, LOADER = "c3vd-renderer", "c3vd-python-loader"


def glm_mat2(x0, y0, x1, y1) -> np.ndarray:
    """GLM's ``mat2(x0, y0, x1, y1)``: column 0 is (x0, y0), column 1 is (x1, y1)."""
    m = np.empty((2, 2))
    m[:, 0] = x0, y0
    m[:, 1] = x1, y1
    return m


def c3vd_ray(px, stretch: np.ndarray) -> np.ndarray:
    """C3VD's ``pixel2Ray`` for a pixel ``px = (column, row)`` with the published calibration."""
    a0, _, a2, a3, a4 = C3VD_POLY
    uvpp = np.linalg.inv(stretch) @ (np.asarray(px, dtype=float) - np.asarray(C3VD_CENTER))
    rho = math.hypot(*uvpp)
    ray = np.array([uvpp[0], uvpp[1], a0 + a2 * rho**2 + a3 * rho**3 + a4 * rho**4])
    return ray / np.linalg.norm(ray)


PIXELS = [(0.0, 540.0), (1349.0, 540.0), (675.0, 0.0), (675.0, 1079.0), (200.0, 150.0), (1100.0, 900.0), (1000.0, 300.0)]


@pytest.mark.parametrize("px", PIXELS)
def test_renderer_convention_is_glms_column_major_matrix(px):
    c, d, e = C3VD_AFFINE
    cam = c3vd_camera()
    assert cam.affine_convention == RENDERER  # the default: what real C3VD ground truth follows
    assert np.allclose(cam.rays(*px), c3vd_ray(px, glm_mat2(c, d, e, 1.0)), atol=1e-12)
    loader = c3vd_camera(affine_convention=LOADER)
    assert np.allclose(loader.rays(*px), c3vd_ray(px, np.array([[c, d], [e, 1.0]])), atol=1e-12)


def test_the_two_readings_differ_by_a_third_of_a_degree():
    a, b = c3vd_camera(), c3vd_camera(affine_convention=LOADER)
    assert np.allclose(a.affine_matrix, [[C3VD_AFFINE[0], C3VD_AFFINE[2]], [C3VD_AFFINE[1], 1.0]])
    assert np.allclose(b.affine_matrix, [[C3VD_AFFINE[0], C3VD_AFFINE[1]], [C3VD_AFFINE[2], 1.0]])
    da, inside = a.pixel_rays()
    db, _ = b.pixel_rays()
    ang = np.degrees(np.arccos(np.clip(np.sum(da * db, axis=-1), -1.0, 1.0)))
    assert 0.32 < ang[inside].max() < 0.34  # measured 0.330 inside the 80-degree field, 0.335 over the image
    assert ang[540, 675] < 0.01  # they agree at the distortion centre
    u, v, ok = b.project(da)  # where the loader's reading puts the renderer's rays
    rows, cols = np.mgrid[0:a.height, 0:a.width]
    shift = np.hypot(u - cols, v - rows)[inside & ok]
    assert 4.0 < shift.max() < 5.0  # measured 4.54 px


@pytest.mark.parametrize("convention", AFFINE_CONVENTIONS)
@pytest.mark.parametrize("size", [(1350, 1080), (270, 216), (300, 200)])
def test_project_inverts_rays_for_both_readings(convention, size):
    cam = c3vd_camera(*size, affine_convention=convention)
    v, u = np.mgrid[0:cam.height:7, 0:cam.width:7].astype(float)
    d = np.stack(cam.rays(u, v), axis=-1)  # rays are (x, y, z) components, for every array module
    inside = cam.valid(d)
    pu, pv, ok = cam.project(d * 11.0)
    assert np.array_equal(ok, inside) and inside.mean() > 0.5
    assert np.max(np.abs(pu[inside] - u[inside])) < 1e-6 and np.max(np.abs(pv[inside] - v[inside])) < 1e-6


@pytest.mark.parametrize("convention", AFFINE_CONVENTIONS)
@pytest.mark.parametrize("size", [(270, 216), (200, 100), (675, 1080)])
def test_resize_and_crop_keep_the_rays_of_either_reading(convention, size):
    """Also when not isotropic: the resized camera's (c, d, e) stay in the same reading."""
    cam = OmniCamera(1350, 1080, 678.5, 543.0, C3VD_POLY, (1.02, 0.03, -0.05), math.radians(80), convention)
    small = cam.resized(*size)
    assert small.affine_convention == convention
    sx, sy = size[0] / cam.width, size[1] / cam.height
    rng = np.random.default_rng(1)
    u, v = rng.uniform(200, 1100, 60), rng.uniform(150, 900, 60)
    assert np.allclose(small.rays(sx * (u + 0.5) - 0.5, sy * (v + 0.5) - 0.5), cam.rays(u, v), atol=1e-12)
    crop = cam.cropped(100, 50, 800, 700)
    assert crop.affine_convention == convention and np.allclose(crop.rays(u - 100, v - 50), cam.rays(u, v), atol=1e-12)


def test_affine_matrix_by_hand_and_bad_names():
    assert np.array_equal(affine_matrix((2.0, 3.0, 5.0), RENDERER), [[2.0, 5.0], [3.0, 1.0]])
    assert np.array_equal(affine_matrix((2.0, 3.0, 5.0), LOADER), [[2.0, 3.0], [5.0, 1.0]])
    with pytest.raises(CameraError, match="affine_convention: expected one of .*got 'glm'"):
        affine_matrix((1.0, 0.0, 0.0), "glm")
    with pytest.raises(CameraError, match="affine_convention: expected one of"):
        OmniCamera(10, 8, 5.0, 4.0, (6.0, 0.0), (1.0, 0.0, 0.0), 1.0, "rows")


@pytest.mark.parametrize("convention", AFFINE_CONVENTIONS)
def test_meta_round_trip_keeps_the_reading(convention):
    cam = c3vd_camera(135, 108, affine_convention=convention)
    meta = cam.to_meta()
    assert meta["affine_convention"] == convention
    assert camera_from_meta(meta) == cam


def test_meta_without_the_field_reads_as_the_python_loader():
    """simlab wrote meta.json without ``affine_convention`` when it rendered with [[c, d], [e, 1]]."""
    old = c3vd_camera(135, 108, affine_convention=LOADER).to_meta()
    del old["affine_convention"]
    cam = camera_from_meta(old)
    assert cam.affine_convention == LOADER and cam == c3vd_camera(135, 108, affine_convention=LOADER)
    with pytest.raises(CameraError, match="meta.json: affine_convention: expected one of .*got 'columns'"):
        camera_from_meta({**old, "affine_convention": "columns"})


def test_real_c3vd_folder_gets_the_renderer_reading(tmp_path):
    """A folder without meta.json (real C3VD) gets the calibration in the renderer's reading."""
    n, H, W = 1, 108, 135
    write_sequence(tmp_path / "seq", np.zeros((n, H, W, 3)), np.eye(4)[None], depth_mm=np.full((n, H, W), 30.0),
                   normals_cam=np.broadcast_to([0.0, 0.0, -1.0], (n, H, W, 3)))
    seq = open_sequence(tmp_path / "seq")
    assert isinstance(seq.camera, OmniCamera) and seq.camera == c3vd_camera(W, H)
    assert seq.camera.affine_convention == RENDERER and "renderer" in seq.camera_source
