"""A data root laid out as real C3VD is published, read by colonorm as it is: no conversion.

The fixture is written here byte by byte from C3VD's published description (its project page, and
its renderer's encodings), not with the project's writers: a sequence folder ``cecum_t1_a/`` with
``NNNN_color.png`` (8-bit RGB), ``NNNN_depth.tiff`` (uint16, ``floor(65535 z / 100)``, 0 = no hit),
``NNNN_normals.tiff`` (uint16 x3, ``floor(65535 (n + 1) / 2)``, ``vec3(-1)`` = 0 where no hit),
``NNNN_occlusion.png`` (0 / 255), ``NNNN_flow.tiff`` from frame 1 on (the first frame has none),
``pose.txt`` (16 comma-separated values a line, the camera-to-world matrix column-major),
``coverage_mesh.obj``; and, beside it, the calibration download unpacked:
``cfhq190l_omnidirectional_params/cfhq190l_omnidirectional_values.txt`` (11 numbers, centre 1-based).

Oracles: the published calibration values typed here; a plane at a known depth (depth decoded within
its quantisation step, the half-code reading unbiased); the plane's normal; the poses written; OCamCalib's
ray formula with and without a1.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from colonorm.layout.cameras import CameraError, c3vd_camera, parse_c3vd_calibration
from colonorm.cli import main
from colonorm.data import DataError, open_sequence
from colonorm.layout.codecs import decode_depth

W, H, N = 135, 108, 3
# C3VD's published values (cfhq190l_omnidirectional_values.txt): width height cx cy a0 a2 a3 a4 c d e,
# the centre in 1-based (MATLAB) pixels; C3VD's example loader uses cx - 1, cy - 1.
VALUES = ("1350 1080 679.544839263292 543.975887548343 769.243600037458 -0.000812770624150226 "
          "6.25674244578925e-07 -1.19662182144280e-09 0.999986882249990 0.00288273829525059 -0.00296316513429569")
PLANE_N = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])  # facing the camera


def plane_depth(rays: np.ndarray, offset_mm: float) -> np.ndarray:
    """z-depth of the plane ``n . p = -offset`` along unit rays ``(H, W, 3)``."""
    t = -offset_mm / (rays @ PLANE_N)
    return t * rays[..., 2]


def c3vd_root(tmp_path: Path, values: str = VALUES) -> Path:
    root = tmp_path / "c3vd"
    seq = root / "cecum_t1_a"
    seq.mkdir(parents=True)
    calib = root / "cfhq190l_omnidirectional_params"
    calib.mkdir()
    (calib / "cfhq190l_omnidirectional_values.txt").write_text(values + "\n")
    # OCamCalib rays through the 1350x1080 calibration, at the fixture's pixel centres (C3VD's loader's formula)
    v = [float(x) for x in VALUES.split()]
    s = W / 1350
    ix, iy = np.meshgrid(np.arange(W), np.arange(H))
    uv = np.stack([(ix + 0.5) / s - 0.5 - (v[2] - 1), (iy + 0.5) / s - 0.5 - (v[3] - 1)], -1)
    xy = uv @ np.linalg.inv(np.array([[v[8], v[10]], [v[9], 1.0]])).T  # the renderer's glm::mat2(c, d, e, 1)
    rho = np.linalg.norm(xy, axis=-1)
    rays = np.concatenate([xy, (v[4] + v[5] * rho**2 + v[6] * rho**3 + v[7] * rho**4)[..., None]], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    fov = rays[..., 2] > math.cos(math.radians(80.0))
    poses = []
    for i in range(N):
        z = plane_depth(rays, 30.0 + 5 * i)
        hit = fov & (z > 0)  # rays that meet the plane in front of the camera
        z = np.where(hit, z, 0.0)
        depth = np.floor(65535 * np.clip(z / 100, 0, 1)).astype(np.uint16)
        normals = np.where(hit[..., None], np.floor(65535 * (PLANE_N + 1) / 2), 0).astype(np.uint16)
        tifffile.imwrite(seq / f"{i:04d}_depth.tiff", depth)
        tifffile.imwrite(seq / f"{i:04d}_normals.tiff", normals, photometric="rgb")
        cv2.imwrite(str(seq / f"{i:04d}_occlusion.png"), np.where(ix > W - 10, 255, 0).astype(np.uint8))
        cv2.imwrite(str(seq / f"{i:04d}_color.png"), np.full((H, W, 3), 40 + 20 * i, np.uint8))
        if i > 0:
            tifffile.imwrite(seq / f"{i:04d}_flow.tiff", np.full((H, W, 3), 32767, np.uint16), photometric="rgb")
        T = np.eye(4)
        T[:3, 3] = [1.5 * i, -0.5, 2.0 * i]
        T[:3, :3] = cv2.Rodrigues(np.array([0.05 * i, 0.1, -0.02]))[0]
        poses.append(T)
    (seq / "pose.txt").write_text("".join(",".join(f"{x:.9f}" for x in T.flatten(order="F")) + "\n" for T in poses))
    (seq / "coverage_mesh.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 1 0\nf 1/1 2/1 3/1\n")
    return root


def test_inspect_reads_the_published_layout_as_is(tmp_path, capsys):
    root = c3vd_root(tmp_path)
    main(["inspect", str(root / "cecum_t1_a")])
    out = capsys.readouterr().out
    assert f"frames     {N} (0000-0002), {W}x{H}" in out and "problems   none" in out
    assert "cfhq190l_omnidirectional_values.txt" in out and "scaled from 1350x1080" in out


def test_the_values_file_is_the_built_in_calibration_at_full_precision(tmp_path):
    seq = open_sequence(c3vd_root(tmp_path) / "cecum_t1_a")
    assert "cfhq190l_omnidirectional_values.txt" in seq.camera_source
    v = [float(x) for x in VALUES.split()]
    native = parse_c3vd_calibration(VALUES)
    assert native == c3vd_camera()  # exact: every digit of the published values is built in
    assert (native.cx, native.cy) == (v[2] - 1, v[3] - 1) and native.poly == (v[4], 0.0, v[5], v[6], v[7])
    assert native.affine == (v[8], v[9], v[10])
    assert seq.camera == c3vd_camera(W, H)


def test_frames_decode_to_the_plane(tmp_path):
    seq = open_sequence(c3vd_root(tmp_path) / "cecum_t1_a")
    half_seq = open_sequence(seq.root, depth_reading="half-code")
    rays, inside = seq.camera.pixel_rays()
    step = 100 / 65535
    for i in range(N):
        f = seq.read_frame(i)
        z = plane_depth(rays, 30.0 + 5 * i)
        ok = f.depth_valid
        assert ok.sum() > 0.5 * ok.size and not ok[0, 0]  # the corners lie outside the field of view
        err = f.depth_mm[ok] - z[ok]
        assert err.min() > -step - 1e-4 and err.max() < 1e-4  # truncated: up to one step low
        assert -0.6 * step < err.mean() < -0.4 * step  # about half a code low on average, as stored
        raw = tifffile.imread(seq.path(i, "depth"))
        half = decode_depth(raw, reading="half-code")[0][ok] - z[ok]
        assert np.array_equal(half_seq.read_frame(i).depth_mm[ok] - z[ok], half)  # the reading, through the reader
        assert abs(half.mean()) < 0.1 * step and np.abs(half).max() < 0.5 * step + 1e-4
        hit = ok | (raw == 65535)  # a hit at or beyond 100 mm has a normal but no valid depth
        assert np.array_equal(f.normals_valid, hit) and np.abs(f.normals_cam[hit] - PLANE_N).max() < 3e-5
        assert np.all(f.normals_cam[~hit] == 0)  # C3VD's vec3(-1) (0 on every channel) reads as no normal
        T = np.eye(4)
        T[:3, 3] = [1.5 * i, -0.5, 2.0 * i]
        T[:3, :3] = cv2.Rodrigues(np.array([0.05 * i, 0.1, -0.02]))[0]
        assert np.abs(f.world_T_cam - T).max() < 1e-8


def test_a1_is_dropped_as_c3vd_s_renderer_does():
    w = VALUES.split()
    with_a1 = " ".join(w[:5] + ["0.05"] + w[5:])  # 12 numbers: the renderer's order, a1 after a0
    dropped = parse_c3vd_calibration(with_a1)
    kept = parse_c3vd_calibration(with_a1, a1="keep")
    assert dropped == parse_c3vd_calibration(VALUES) and kept.poly[1] == 0.05
    u, v = 1000.0, 300.0
    xy = np.linalg.solve(kept.affine_matrix, [u - kept.cx, v - kept.cy])
    rho = np.hypot(*xy)
    for cam, a1 in ((dropped, 0.0), (kept, 0.05)):
        z = cam.poly[0] + a1 * rho + sum(cam.poly[k] * rho**k for k in (2, 3, 4))
        ref = np.array([*xy, z]) / np.linalg.norm([*xy, z])
        assert np.allclose(np.array(cam.rays(u, v)).ravel(), ref, atol=1e-12)
    with pytest.raises(CameraError, match="a1: expected one of"):
        parse_c3vd_calibration(VALUES, a1="zero")


@pytest.mark.parametrize("text, message", [
    ("1350 1080 679.5", "expected 11 numbers (width height cx cy a0 a2 a3 a4 c d e) or 12 (with a1 after a0), got 3"),
    (VALUES.replace("769.243600037458", "x769"), "'x769' is not a number"),
    (VALUES.replace("769.243600037458", "-769"), "a0 > 0"),
])
def test_a_bad_values_file_is_one_problem_naming_it(tmp_path, capsys, text, message):
    root = c3vd_root(tmp_path, text)
    with pytest.raises(DataError, match="cfhq190l_omnidirectional_values.txt: .*" + message.replace("(", r"\(").replace(")", r"\)")):
        open_sequence(root / "cecum_t1_a")
    with pytest.raises(SystemExit) as e:
        main(["inspect", str(root / "cecum_t1_a")])
    assert e.value.code == 1 and message in capsys.readouterr().out


def test_the_five_digit_rounding_moved_rays_by_under_a_thousandth_of_a_degree():
    """What full precision changes: the constants as the project held them before, rounded to ~5 significant
    digits, against the published values (the numbers docs/METHOD.md section 6 states)."""
    full = c3vd_camera()
    rounded = type(full)(1350, 1080, 678.5448, 542.9759, (769.2436, 0.0, -8.1277e-4, 6.2567e-7, -1.1966e-9),
                         (0.99998688, 0.0028827, -0.0029632), full.max_half_angle)
    d1, inside = full.pixel_rays()
    d2, _ = rounded.pixel_rays()
    angle = np.degrees(2 * np.arcsin(np.linalg.norm(d1 - d2, axis=-1) / 2))
    assert 4.5e-4 < angle[inside].max() < 4.8e-4 and 6.5e-4 < angle.max() < 6.8e-4
    assert full != rounded


def test_half_code_reading_by_hand():
    raw = np.array([[0, 1, 2], [65534, 65535, 1000]], dtype=np.uint16)
    stored, valid = decode_depth(raw)
    half, valid_half = decode_depth(raw, reading="half-code")
    step = np.float32(100 / 65535)
    assert np.array_equal(valid, valid_half) and valid.tolist() == [[False, True, True], [True, False, True]]
    assert np.allclose(stored[valid], np.array([1, 2, 65534, 1000]) * step, rtol=1e-6)
    assert np.allclose(half[valid], (np.array([1, 2, 65534, 1000]) + 0.5) * step, rtol=1e-6)
    assert half[0, 0] == 0 and half[1, 1] == 0  # no hit and at-or-beyond stay 0 (invalid)
    with pytest.raises(ValueError, match="reading: expected one of"):
        decode_depth(raw, reading="round")
