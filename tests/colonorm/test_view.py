"""``colonorm view``: the frame-to-frame consistency its geometry reports, and the picture it writes.

Oracles:

* a tilted world plane seen by a pinhole camera that turns (3-6 degrees a frame about every axis) and moves
  by fractions of pixels, its depth computed per pixel by intersecting each ray with the plane: every
  back-projected point lies on the plane (to the encoding's 1.5 um) with the poses as stored, and tens of
  mm off it read row-major or inverted; consecutive frames agree to a fraction of the pixel spacing as
  stored (measured 0.35 mm, 0.43 of the spacing at the median depth) and more than 5x worse read wrongly
  (measured 2.8 and 4.8 mm); the frustums are the hand-computed corner rays placed by the generating poses;
* the same plane with frames of few valid pixels: the stride counts the valid pixels only (a frame with a
  quarter of its pixels valid keeps all 768 of them where 800 are asked), a frame keeps at least
  ``min_points`` points (130 at stride 5, counted by hand), a pair with a frame of fewer is skipped and
  counted; a uint16 prediction's 65535 (saturated) and 0 pixels are left out like the ground truth's, so
  every predicted point lies on the plane;
* a plane at 40 mm seen by a pinhole whose camera moves sideways by exactly 3 pixel footprints a frame:
  consecutive frames' points coincide (consistency 0); read with a focal length 10 % too large, they lie
  0.3 of the (wrong) pixel spacing apart, a value computed by hand;
* the real-C3VD-layout fixture of ``test_data_c3vd`` (omnidirectional calibration, no meta.json,
  column-major pose lines) with its depth replaced by a tube of radius 20 mm seen through C3VD's own ray
  formula (``test_omni_convention.glm_mat2``, the renderer's stretch matrix) and stored truncated as C3VD
  does: small as stored, more than 5x larger with the poses read row-major or inverted (measured 0.29
  mm against 8.7 and 12.1 mm); its fused mesh lies on the tube;
* the screenshot: a PNG of the size asked for, not blank; an existing file is kept without --overwrite,
  also one that appears while the picture is rendered (with and without hard links); no screenshot goes
  into a folder (or below one) holding a manifest.jsonl; the EGL window variable is set only while VTK
  renders.
"""

from __future__ import annotations

import errno
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from colonorm.layout.cameras import C3VD_AFFINE, C3VD_CENTER, C3VD_POLY, C3VD_SIZE, PinholeCamera
from colonorm.cli import main
from colonorm.data import open_sequence, write_sequence
from colonorm.view import EGL_WINDOW, POSE_READINGS, _egl_window, build_view, read_prediction_depth
from scipy.spatial.transform import Rotation
from tests.colonorm.test_data_c3vd import H, W, fixture_poses, write_c3vd_fixture
from tests.colonorm.test_omni_convention import glm_mat2

# -- a tilted world plane, seen by a camera that turns and moves ------------------------------------

TW, TH, TF = 64, 48, 50.0
TCAM = PinholeCamera(TW, TH, TF, TF, (TW - 1) / 2, (TH - 1) / 2)
PLANE_N = np.array([0.25, -0.2, 1.0]) / np.linalg.norm([0.25, -0.2, 1.0])
PLANE_D = 42.0  # world points X on the plane: PLANE_N . X = PLANE_D (mm)


def tilted_poses(n: int = 4) -> np.ndarray:
    """``world_T_cam``: frame k turned (-3k, 4k, 6k) degrees about x, y, z and moved by (3.7, -2.1, 1.4) k mm."""
    T = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        T[k, :3, :3] = Rotation.from_euler("xyz", [-3.0 * k, 4.0 * k, 6.0 * k], degrees=True).as_matrix()
        T[k, :3, 3] = np.array([3.7, -2.1, 1.4]) * k
    return T


def hand_rays(u, v) -> np.ndarray:
    """Rays ``K^-1 (u, v, 1)`` of TCAM (z = 1), written out here rather than taken from colonorm.layout.cameras."""
    u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
    return np.stack([(u - (TW - 1) / 2) / TF, (v - (TH - 1) / 2) / TF, np.ones_like(u)], -1)


def plane_z_depth(world_T_cam: np.ndarray) -> np.ndarray:
    """z-depth (mm) of every pixel: the ray ``c + s R r`` (r with z = 1, so s is the z-depth) meets the plane."""
    v, u = np.mgrid[0:TH, 0:TW]
    R, c = world_T_cam[:3, :3], world_T_cam[:3, 3]
    return (PLANE_D - PLANE_N @ c) / (hand_rays(u, v) @ (R.T @ PLANE_N))


def write_tilted(root: Path, masks=None) -> Path:
    """The tilted plane's sequence; ``masks`` (one ``(H, W)`` bool per frame) keep only those pixels' depth."""
    T = tilted_poses()
    z = np.stack([plane_z_depth(t) for t in T])
    if masks is not None:
        z = np.where(np.asarray(masks), z, 0.0)
    normals = np.stack([np.broadcast_to(-(t[:3, :3].T @ PLANE_N), (TH, TW, 3)) for t in T])  # facing the camera
    write_sequence(root, np.full((len(T), TH, TW, 3), 0.5), T, depth_mm=z, normals_cam=normals, camera=TCAM)
    # pose.txt holds world_T_cam column-major (translation in elements 12-14), read here without colonorm.data
    stored = np.loadtxt(root / "pose.txt", delimiter=",")
    assert np.allclose(stored, np.stack([t.flatten(order="F") for t in T]))
    return root


@pytest.fixture(scope="module")
def tilted(tmp_path_factory) -> Path:
    return write_tilted(tmp_path_factory.mktemp("view") / "tilted")


def off_plane_mm(points: np.ndarray) -> np.ndarray:
    return np.abs(points @ PLANE_N - PLANE_D)


def test_tilted_plane_lies_on_itself_only_with_the_stored_pose_reading(tilted):
    z = np.stack([plane_z_depth(t) for t in tilted_poses()])
    assert 30 < z.min() and z.max() < 60  # every pixel sees the plane, well inside the 100 mm range
    geo = build_view(tilted, every=1, mesh="none", compare_poses=True)
    assert [len(p) for p in geo.clouds[0].points] == [TW * TH] * 4
    for p in geo.clouds[0].points:  # the world plane, independently of the viewer's own poses
        assert off_plane_mm(p).max() < 0.01  # depth quantised to 100 / 65535 mm
    good = geo.consistency
    assert good.pairs == 3 and good.skipped == 0
    spacing = float(np.median(z)) / TF  # one pixel at the median depth
    assert good.median_mm < 0.6 * spacing  # measured 0.35 mm = 0.43 of it: the frames are offset by fractions of pixels
    assert good.median_mm > 0.1 * spacing  # not whole pixels: this is no degenerate case
    for reading in ("row-major", "inverted"):
        bad = build_view(tilted, every=1, mesh="none", pose_reading=reading)
        assert max(off_plane_mm(p).max() for p in bad.clouds[0].points) > 10  # measured 24 and 32 mm
        assert geo.readings[reading].median_mm > 5 * good.median_mm, (reading, geo.readings[reading].median_mm)  # 8x, 13x
        assert bad.consistency.median_mm == pytest.approx(geo.readings[reading].median_mm)


def test_frustums_are_the_corner_rays_placed_by_the_generating_poses(tilted):
    geo = build_view(tilted, every=2, frustum_mm=5.0, mesh="none")
    assert geo.frames == [0, 2]
    r = hand_rays([0, TW - 1, TW - 1, 0], [0, 0, TH - 1, TH - 1])
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    for frustum, T in zip(geo.frustums, tilted_poses()[geo.frames]):
        expected = np.concatenate([T[None, :3, 3], T[:3, 3] + 5.0 * r @ T[:3, :3].T])
        assert np.allclose(frustum, expected, atol=1e-9)
    # a frustum edge, carried on to the plane, ends at the corner pixel's back-projected point
    T, corner = tilted_poses()[2], geo.frustums[1][1]
    c = T[:3, 3]
    hit = c + (corner - c) * (PLANE_D - PLANE_N @ c) / (PLANE_N @ (corner - c))
    assert np.linalg.norm(geo.clouds[0].points[1][0] - hit) < 0.01  # point 0 is pixel (0, 0)


# -- sparse frames, saturated predictions --------------------------------------------------------

def sparse_masks() -> np.ndarray:
    """Frame 0 and 3 whole; frame 1 its left quarter (16 x 48 = 768 pixels); frame 2 a 5 x 5 patch (25 pixels)."""
    m = np.ones((4, TH, TW), dtype=bool)
    m[1, :, TW // 4:] = False
    m[2] = False
    m[2, 20:25, 30:35] = True
    return m


@pytest.fixture(scope="module")
def sparse(tmp_path_factory) -> Path:
    return write_tilted(tmp_path_factory.mktemp("view") / "sparse", sparse_masks())


def test_the_stride_counts_valid_pixels_and_sparse_pairs_are_skipped(sparse):
    geo = build_view(sparse, every=1, points_per_frame=800, mesh="none")
    # frame 0: 3072 valid, stride ceil(sqrt(3072 / 800)) = 2 -> 32 x 24; frame 1: 768 valid, stride 1 (not 2 of all 3072 pixels)
    assert [len(p) for p in geo.clouds[0].points] == [768, 768, 25, 768]
    c = geo.consistency
    assert c.pairs == 1 and list(c.per_frame_mm) == [1] and c.skipped == 2  # 2 -> 1 and 3 -> 2 have frame 2's 25 points
    assert c.points == 768 and c.min_points == 100
    assert "2 pairs skipped (a frame with fewer than 100 points)" in c.line()
    assert "2 pairs skipped" in geo.summary()
    every = build_view(sparse, every=1, points_per_frame=800, mesh="none", min_points=20).consistency
    assert every.pairs == 3 and every.skipped == 0 and every.per_frame_mm[1] == c.per_frame_mm[1]
    none = build_view(sparse, every=1, mesh="none", min_points=1000).consistency
    assert none.pairs == 0 and none.skipped == 3 and math.isnan(none.median_mm)
    assert none.line() == "no pair of consecutive frames with depth; 3 pairs skipped (a frame with fewer than 1000 points)"


def test_a_frame_keeps_at_least_min_points(sparse):
    # 50 points asked of frame 0's 3072: stride 8 gives 8 x 6 = 48 < 100; 7: 10 x 7 = 70; 6: 11 x 8 = 88; 5: 13 x 10 = 130
    geo = build_view(sparse, every=3, points_per_frame=50, mesh="none")
    assert len(geo.clouds[0].points[0]) == 130
    assert len(build_view(sparse, every=3, points_per_frame=50, mesh="none", min_points=40).clouds[0].points[0]) == 48


@pytest.mark.parametrize("value", [0, 2.5])
def test_min_points_is_validated(tilted, value):
    with pytest.raises(ValueError, match=f"min_points: expected an integer >= 1, got {value}"):
        build_view(tilted, min_points=value)


def test_saturated_and_empty_prediction_pixels_are_left_out(tilted, tmp_path):
    seq = open_sequence(tilted)
    pred = tmp_path / "pred"
    pred.mkdir()
    for i in range(len(seq)):
        raw = tifffile.imread(tilted / f"{i:04d}_depth.tiff").copy()  # the ground truth itself, uint16
        raw[:6, :6] = 65535  # "at or beyond 100 mm": no value
        raw[-6:, -6:] = 0
        tifffile.imwrite(pred / f"{i:04d}_depth.tiff", raw)
    depth, valid = read_prediction_depth(pred / "0000_depth.tiff")
    assert valid.sum() == TW * TH - 72 and not valid[:6, :6].any() and not valid[-6:, -6:].any()
    assert depth[0, 0] == pytest.approx(100.0)  # decoded as colonorm evaluate decodes it; only left out of the view
    geo = build_view(tilted, every=1, prediction=pred, mesh="none")
    cloud = geo.clouds[1]
    assert [len(p) for p in cloud.points] == [TW * TH - 72] * 4
    for p in cloud.points:  # scale 1 (the ground truth's own values): every point on the plane
        assert off_plane_mm(p).max() < 0.01
    # a float prediction: its pixels are valid where > 0
    tifffile.imwrite(tmp_path / "0000_depth.tiff", np.where(np.arange(TW) < 10, 0.0, 2.0).astype(np.float32)[None].repeat(TH, 0))
    assert read_prediction_depth(tmp_path / "0000_depth.tiff")[1].sum() == (TW - 10) * TH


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
    geo = build_view(plane, every=1, mesh="none")
    c = geo.consistency
    assert c.pairs == 3 and sorted(c.per_frame_mm) == [1, 2, 3]
    assert c.median_mm < 1e-4  # frame i's column u is frame i-1's column u + 3
    assert [len(p) for p in geo.clouds[0].points] == [PW * PH] * 4  # 3072 pixels < 4000: every pixel drawn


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


def test_screenshot_is_written_at_the_size_asked_and_not_blank(tube, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(EGL_WINDOW[0], raising=False)
    png = tmp_path / "view.png"
    main(["view", str(tube), "--every", "1", "--screenshot", str(png), "--size", "320", "200"])
    assert EGL_WINDOW[0] not in os.environ  # set for the render only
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


@pytest.mark.parametrize("links", [True, False])
def test_a_file_that_appears_during_the_render_is_kept(tube, tmp_path, capsys, monkeypatch, links):
    import colonorm.view as view_module

    png = tmp_path / "v.png"
    render = view_module._render

    def render_then_someone_writes(*args, **kwargs):
        out = render(*args, **kwargs)
        png.write_bytes(b"theirs")
        return out

    monkeypatch.setattr(view_module, "_render", render_then_someone_writes)
    if not links:  # a file system without hard links: the name is claimed with O_EXCL instead
        def no_link(*_):
            raise OSError(errno.EPERM, "Operation not permitted")
        monkeypatch.setattr(os, "link", no_link)
    with pytest.raises(SystemExit) as e:
        main(["view", str(tube), "--screenshot", str(png), "--size", "64", "64", "--mesh", "none"])
    assert e.value.code == 2 and f"{png}: exists; pass --overwrite to replace it" in capsys.readouterr().err
    assert png.read_bytes() == b"theirs" and not list(tmp_path.glob(".*.tmp"))
    # one that appears after the last check, while the picture is flushed: the exclusive creation keeps it
    check, late = view_module._check_screenshot, tmp_path / "late.png"

    def check_then_someone_writes(path, overwrite):
        check(path, overwrite)
        path.write_bytes(b"theirs")

    monkeypatch.setattr(view_module, "_check_screenshot", check_then_someone_writes)
    with pytest.raises(view_module.ViewError, match="late.png: exists; pass --overwrite to replace it"):
        view_module._write_png(late, b"ours", overwrite=False)
    assert late.read_bytes() == b"theirs" and not list(tmp_path.glob(".*.tmp"))
    view_module._write_png(late, b"ours", overwrite=True)  # asked to replace: replaced
    assert late.read_bytes() == b"ours"
    late.unlink()
    monkeypatch.setattr(view_module, "_check_screenshot", check)
    # nothing in the way: written (through the link, or the claimed name)
    monkeypatch.setattr(view_module, "_render", render)
    fresh = tmp_path / "fresh.png"
    main(["view", str(tube), "--screenshot", str(fresh), "--size", "64", "48", "--mesh", "none"])
    assert read_png(fresh).shape == (48, 64, 3) and sorted(p.name for p in tmp_path.iterdir()) == ["fresh.png", "v.png"]


def test_the_egl_variable_is_scoped(monkeypatch):
    key, value = EGL_WINDOW
    monkeypatch.delenv(key, raising=False)
    with pytest.raises(RuntimeError):
        with _egl_window(True):
            assert os.environ[key] == value
            raise RuntimeError("a failed render")
    assert key not in os.environ
    with _egl_window(False):
        assert key not in os.environ
    monkeypatch.setenv(key, "vtkOSOpenGLRenderWindow")  # the user's own choice is kept, and left in place
    with _egl_window(True):
        assert os.environ[key] == "vtkOSOpenGLRenderWindow"
    assert os.environ[key] == "vtkOSOpenGLRenderWindow"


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
    (["{seq}", "--screenshot", "{tmp}/v.png", "--min-points", "0"], "min_points: expected an integer >= 1, got 0"),
    (["{seq}", "--screenshot", "{tmp}/owned/v.png"], "screenshot: {tmp}/owned holds a manifest.jsonl"),
    (["{seq}", "--screenshot", "{tmp}/owned/sub/v.png"], "screenshot: {tmp}/owned holds a manifest.jsonl"),
])
def test_bad_input_gets_one_line(tube, tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    (tmp_path / "owned" / "sub").mkdir(parents=True)
    (tmp_path / "owned" / "manifest.jsonl").write_text("")  # a folder simlab or colonorm writes
    with pytest.raises(SystemExit) as e:
        main(["view"] + [a.format(seq=tube, tmp=tmp_path) for a in args])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and err.startswith("colonorm: error: ") and "\n" not in err, err
    assert message.format(tmp=tmp_path) in err
    assert not (tmp_path / "v.png").exists()
    assert sorted(p.name for p in (tmp_path / "owned").rglob("*")) == ["manifest.jsonl", "sub"]


@pytest.mark.parametrize("broken, message", [
    ("wrong size", "0001_depth.tiff: 12x10 pixels, expected"),
    ("all-NaN float", "0001_depth.tiff: expected a 16-bit (uint16) single-channel (H, W) depth image, got 32-bit float32"),
])
def test_a_broken_depth_frame_is_refused_as_inspect_reports_it(tmp_path, capsys, broken, message):
    """Reproduction: a depth frame between the shown ones (--every 10 shows frame 0 only) was never read and the
    view was drawn with exit 0. Oracle: inspect's own report of the same frame."""
    import shutil

    import tifffile

    from colonorm.data.inspection import inspect_sequence

    seq = write_tilted(tmp_path / "tilted")
    f = seq / "0001_depth.tiff"
    if broken == "wrong size":
        tifffile.imwrite(f, np.full((10, 12), 1000, np.uint16))
    else:
        tifffile.imwrite(f, np.full((TH, TW), np.nan, np.float32))
    expected = [p for p in inspect_sequence(seq).problems if p.startswith("0001_depth.tiff")]
    assert len(expected) == 1 and message in expected[0]
    with pytest.raises(SystemExit) as e:
        main(["view", str(seq), "--screenshot", str(tmp_path / "v.png")])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and err == f"colonorm: error: tilted/{expected[0]}"
    assert not (tmp_path / "v.png").exists()
    shutil.rmtree(seq)


def test_the_scale_bar_is_a_round_length_along_the_longest_axis_below_the_points():
    """Oracle: hand-made point sets. A 100 x 30 mm grid in the xy plane gets 20 mm along x (40 % is 40: the largest
    of 1, 2, 5 x 10^k below it is 20), outside the grid's y range (below it on screen); 130 mm along y gets 50 mm."""
    from colonorm.view import scale_bar

    x, y = np.meshgrid(np.linspace(0, 100, 21), np.linspace(0, 30, 7))
    grid = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    a, b = scale_bar(grid)
    d = b - a
    assert np.isclose(np.linalg.norm(d), 20) and np.allclose(np.abs(d), [20, 0, 0], atol=1e-9)
    assert (a[1] < 0 or a[1] > 30) and np.isclose(a[2], 0, atol=1e-9) and np.isclose(a[1], b[1])
    a, b = scale_bar(np.array([[0.0, 0, 0], [0, 130, 0], [0, 65, 1]]))
    assert np.isclose(np.linalg.norm(b - a), 50) and np.isclose(abs((b - a)[1]), 50)
    assert scale_bar(np.zeros((1, 3))) is None and scale_bar(np.zeros((4, 3))) is None
    # seen from +z with y up, the screen's right is +x (the view direction -z cross up +y): the bar runs from the
    # grid's left edge (x = 0) to the right, 5 % of the width below it; seen from -z, right is -x and it starts at x = 100
    a, b = scale_bar(grid, view=((50, 15, 200), (50, 15, 0), (0, 1, 0)))
    assert np.allclose(a, [0, -5, 0]) and np.allclose(b, [20, -5, 0])
    a, b = scale_bar(grid, view=((50, 15, -200), (50, 15, 0), (0, 1, 0)))
    assert np.allclose(a, [100, -5, 0]) and np.allclose(b, [80, -5, 0])
