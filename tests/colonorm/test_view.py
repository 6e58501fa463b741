"""``colonorm view``: the frame-to-frame consistency its geometry reports, and the picture it writes.

Oracles:

* a plane at 40 mm seen by a pinhole whose camera moves sideways by exactly 3 pixel footprints a frame:
  consecutive frames' points coincide (consistency 0); read with a focal length 10 % too large, they lie
  0.3 of the (wrong) pixel spacing apart, a value computed by hand; the frustums are the corner rays;
* the real-C3VD-layout fixture of ``test_data_c3vd`` (omnidirectional calibration, no meta.json,
  column-major pose lines) with its depth replaced by a tube of radius 20 mm seen through C3VD's own ray
  formula (``test_omni_convention.glm_mat2``, the renderer's stretch matrix) and stored truncated as C3VD
  does: small as stored, more than 5x larger with the poses read row-major or inverted (measured 0.29
  mm against 8.7 and 12.1 mm); its fused mesh lies on the tube;
* the screenshot: a PNG of the size asked for, not blank; an existing file is kept without --overwrite.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from colonorm.cameras import C3VD_AFFINE, C3VD_CENTER, C3VD_POLY, C3VD_SIZE, PinholeCamera
from colonorm.cli import main
from colonorm.data import open_sequence, write_sequence
from colonorm.view import POSE_READINGS, build_view
from tests.colonorm.test_data_c3vd import H, W, fixture_poses, write_c3vd_fixture
from tests.colonorm.test_omni_convention import glm_mat2

# -- a pinhole plane, shifted by whole pixel footprints -------------------------------------------

PW, PH, F, PLANE_MM, SHIFT_PX = 64, 48, 50.0, 40.0, 3
Z_Q = float(np.float32(round(65535 * PLANE_MM / 100)) * np.float32(100.0 / 65535))  # the depth as decoded


@pytest.fixture(scope="module")
def plane(tmp_path_factory) -> Path:
    n = 4
    cam = PinholeCamera(PW, PH, F, F, (PW - 1) / 2, (PH - 1) / 2)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n) * SHIFT_PX * Z_Q / F  # mm: exactly SHIFT_PX pixel footprints on the plane
    return write_sequence(tmp_path_factory.mktemp("view") / "plane", np.full((n, PH, PW, 3), 0.5), T,
                          depth_mm=np.full((n, PH, PW), PLANE_MM), normals_cam=np.tile([0.0, 0.0, -1.0], (n, PH, PW, 1)),
                          camera=cam)


def test_plane_shifted_by_whole_pixels_is_consistent_to_zero(plane):
    geo = build_view(plane, every=1, frustum_mm=5.0, mesh="none")
    c = geo.consistency
    assert c.pairs == 3 and sorted(c.per_frame_mm) == [1, 2, 3]
    assert c.median_mm < 1e-4  # frame i's column u is frame i-1's column u + 3
    assert [len(p) for p in geo.clouds[0].points] == [PW * PH] * 4  # 3072 pixels < 4000: every pixel drawn
    # the frustums: camera centre, then the rays through the four corner pixels, 5 mm long
    cam = geo.clouds[0].camera
    corners = cam.rays(np.array([0, PW - 1, PW - 1, 0]), np.array([0, 0, PH - 1, PH - 1]))
    for k, T in enumerate(seq_poses(plane)):
        assert np.allclose(geo.frustums[k], np.concatenate([T[None, :3, 3], T[:3, 3] + 5.0 * corners]))


def seq_poses(root: Path) -> np.ndarray:
    return open_sequence(root).world_T_cam


def test_plane_with_a_wrong_focal_length_is_off_by_the_hand_computed_distance(plane):
    wrong = PinholeCamera(PW, PH, 1.1 * F, 1.1 * F, (PW - 1) / 2, (PH - 1) / 2)
    geo = build_view(open_sequence(plane, camera=wrong), every=1, mesh="none")
    # spacing s' = z / (1.1 f); the shift is 3 z / f = 3.3 s': the nearest point of frame i-1 is 0.3 s' away
    expected = 0.3 * Z_Q / (1.1 * F)
    assert abs(geo.consistency.median_mm - expected) < 1e-4, (geo.consistency.median_mm, expected)


def test_fewer_points_per_frame_take_a_regular_stride(plane):
    geo = build_view(plane, every=2, points_per_frame=800, mesh="none")
    assert geo.frames == [0, 2]
    assert [len(p) for p in geo.clouds[0].points] == [(PW // 2) * (PH // 2)] * 2  # stride ceil(sqrt(3072 / 800)) = 2
    assert geo.consistency.pairs == 1 and list(geo.consistency.per_frame_mm) == [2]  # frame 2 against frame 1
    assert geo.consistency.median_mm < 1e-4


# -- the real C3VD layout, with depth of a tube ----------------------------------------------------

AXIS_XY, RADIUS_MM = np.array([12.5, -4.0]), 20.0


def c3vd_rays(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """C3VD's ``pixel2Ray`` (renderer's stretch matrix) for every pixel of a ``width x height`` image of the
    1350 x 1080 calibration (pixel ``u`` of the small image is ``s (u + 0.5) - 0.5`` of the full one), and
    the 80-degree field of view."""
    s = C3VD_SIZE[0] / width
    v, u = np.mgrid[0:height, 0:width].astype(float)
    px = np.stack([s * (u + 0.5) - 0.5, s * (v + 0.5) - 0.5], -1) - np.asarray(C3VD_CENTER)
    uvpp = px @ np.linalg.inv(glm_mat2(C3VD_AFFINE[0], C3VD_AFFINE[1], C3VD_AFFINE[2], 1.0)).T
    rho = np.hypot(uvpp[..., 0], uvpp[..., 1])
    a0, _, a2, a3, a4 = C3VD_POLY
    ray = np.concatenate([uvpp, (a0 + a2 * rho**2 + a3 * rho**3 + a4 * rho**4)[..., None]], -1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    return ray, ray[..., 2] >= math.cos(math.radians(80.0))


def tube_z_depth(world_T_cam: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """z-depth (mm) where the rays leave the camera inside the tube ``|(x, y) - AXIS_XY| = RADIUS_MM`` (along world z)."""
    d = rays @ world_T_cam[:3, :3].T
    oc = world_T_cam[:2, 3] - AXIS_XY
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = 2 * (d[..., 0] * oc[0] + d[..., 1] * oc[1])
    c = oc @ oc - RADIUS_MM**2
    t = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
    return t * rays[..., 2]


def write_tube_fixture(root: Path) -> Path:
    """``write_c3vd_fixture`` with every depth frame replaced by the tube's, truncated to uint16 as C3VD stores it."""
    write_c3vd_fixture(root)
    rays, inside = c3vd_rays(W, H)
    for i, T in enumerate(fixture_poses()):
        z = tube_z_depth(T, rays)
        q = np.where(z >= 100, 65535, np.floor(65535 * z / 100))
        tifffile.imwrite(root / f"{i:04d}_depth.tiff", np.where(inside, q, 0).astype(np.uint16))
    return root


@pytest.fixture(scope="module")
def tube(tmp_path_factory) -> Path:
    return write_tube_fixture(tmp_path_factory.mktemp("view") / "trans_t1_a")


def test_c3vd_layout_is_consistent_and_wrong_pose_readings_are_not(tube):
    seq = open_sequence(tube)
    stored = seq.world_T_cam.copy()
    geo = build_view(seq, every=1, compare_poses=True)
    assert np.array_equal(seq.world_T_cam, stored)  # the other readings are copies
    assert geo.clouds[0].camera.model == "omni" and geo.pose_reading == "as-stored"
    good = geo.consistency.median_mm
    assert good < 0.5  # measured 0.29 mm: the points' own spacing at 135x108
    assert set(geo.readings) == set(POSE_READINGS) and geo.readings["as-stored"].median_mm == good
    for reading in ("row-major", "inverted"):
        assert geo.readings[reading].median_mm > 5 * good, (reading, geo.readings[reading].median_mm, good)  # measured 30x, 41x
    # the same number when the view itself is built from the row-major reading
    assert build_view(tube, every=1, pose_reading="row-major", mesh="none").consistency.median_mm == \
        pytest.approx(geo.readings["row-major"].median_mm)
    # no mesh in the folder: the shown frames are fused (undistorted to a pinhole), onto the tube
    assert geo.mesh_source.startswith("TSDF fusion of the 3 shown frames")
    r = np.hypot(*(np.asarray(geo.mesh.vertices)[:, :2] - AXIS_XY).T)
    assert np.median(np.abs(r - RADIUS_MM)) < 0.5  # voxels of 1 mm


def read_png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return img


def test_screenshot_is_written_at_the_size_asked_and_not_blank(tube, tmp_path, capsys):
    png = tmp_path / "view.png"
    main(["view", str(tube), "--every", "1", "--screenshot", str(png), "--size", "320", "200"])
    out = capsys.readouterr().out
    assert "frame-to-frame consistency, ground truth: median" in out and f"wrote {png}" in out
    img = read_png(png)
    assert img.shape == (200, 320, 3)
    background = np.all(img == img[0, -1], axis=-1)  # the top right corner is background
    assert 0.02 < 1 - background.mean() < 0.98  # something is drawn, and not everywhere
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50  # points in many frame colours, shading
    before = png.read_bytes()
    with pytest.raises(SystemExit) as e:
        main(["view", str(tube), "--screenshot", str(png)])
    assert e.value.code == 2 and "exists; pass --overwrite to replace it" in capsys.readouterr().err
    assert png.read_bytes() == before
    main(["view", str(tube), "--screenshot", str(png), "--size", "160", "120", "--overwrite", "--mesh", "none"])
    assert read_png(png).shape == (120, 160, 3)
    assert not list(tmp_path.glob(".*.tmp"))  # written atomically, no temporary left


def test_compare_poses_prints_every_reading(tube, tmp_path, capsys):
    main(["view", str(tube), "--screenshot", str(tmp_path / "v.png"), "--size", "64", "64", "--mesh", "none",
          "--compare-poses"])
    out = capsys.readouterr().out
    for reading in POSE_READINGS:
        assert f"  {reading}" in out


@pytest.mark.parametrize("args, message", [
    (["{seq}"], "no display to open a window on"),
    (["{seq}", "--screenshot", "{tmp}/v.jpg"], "screenshot: expected a .png file name"),
    (["{seq}", "--screenshot", "{tmp}/no/v.png"], "is not a folder"),
    (["{tmp}/nowhere", "--screenshot", "{tmp}/v.png"], "nowhere: no such folder"),
    (["{seq}", "--screenshot", "{tmp}/v.png", "--every", "0"], "every: expected an integer >= 1, got 0"),
    (["{seq}", "--screenshot", "{tmp}/v.png", "--mesh", "gt"], "no ground-truth mesh (colon.ply or coverage_mesh.obj)"),
    (["{seq}", "--screenshot", "{tmp}/v.png", "--prediction", "{tmp}"], "mismatched frame counts: 0 predicted depth frames"),
])
def test_bad_input_gets_one_line(tube, tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    with pytest.raises(SystemExit) as e:
        main(["view"] + [a.format(seq=tube, tmp=tmp_path) for a in args])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and err.startswith("colonorm: error: ") and "\n" not in err, err
    assert message in err
    assert not (tmp_path / "v.png").exists()
