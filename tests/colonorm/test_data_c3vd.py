"""colonorm.data reads the C3VD layout: decoders (property tests), a fixture in the real C3VD naming and
encoding (no meta.json, omnidirectional calibration, column-major pose lines), and bad data: every
error names the file and the problem, and ``inspect_sequence`` lists every problem, not the first.

The fixture is written here with cv2/tifffile and the encoding formulas spelt out (not with colonorm's
or simlab's encoders), so the reader is checked against an independent writer.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from colonorm.layout.cameras import C3VD_CENTER, C3VD_POLY, OmniCamera, c3vd_camera
from colonorm.data import (
    DataError,
    decode_color,
    decode_depth,
    decode_mask,
    decode_normals,
    encode_depth,
    encode_normals,
    format_poses,
    inspect_sequence,
    open_sequence,
    parse_poses,
    read_pose_lines,
)

W, H, N = 135, 108, 3  # C3VD's 1350 x 1080 scaled by 0.1
PLANE_MM = 40.0
Q_DEPTH = 100.0 / 65535  # one step of the depth encoding, mm


# -- an independent writer of the real C3VD layout ----------------------------------------------------


def look_at_rotation(forward, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """World_R_cam whose third column (the optical axis, +z) is ``forward``; +y (down) roughly against ``up``."""
    z = np.asarray(forward, float) / np.linalg.norm(forward)
    x = np.cross(-np.asarray(up, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


CENTRES = np.array([[10.0, -5.0, 100.0], [12.5, -4.0, 103.0], [15.0, -2.5, 106.5]])
AXES = np.array([[0.0, 0.0, 1.0], [0.2, 0.1, 1.0], [-0.3, 0.25, 0.9]])


def fixture_poses() -> np.ndarray:
    T = np.tile(np.eye(4), (N, 1, 1))
    for i in range(N):
        T[i, :3, :3] = look_at_rotation(AXES[i])
        T[i, :3, 3] = CENTRES[i]
    return T


def c3vd_pose_line(T: np.ndarray) -> str:
    """A line as in the public pose.txt files: the 4x4 matrix column by column, comma-separated."""
    return ",".join(f"{v:.6f}" for v in T.T.reshape(-1))


def write_png(path: Path, img: np.ndarray) -> None:
    assert cv2.imwrite(str(path), img if img.ndim == 2 else img[..., ::-1])


def write_c3vd_fixture(root: Path) -> Path:
    """A 3-frame sequence in real C3VD naming and encoding: a fronto-parallel plane at 40 mm seen by the
    C3VD omnidirectional camera (corners outside its 80-degree field: depth 0), one patch at >= 100 mm
    (65535), normals (0, 0, -1), a small occlusion block; no meta.json, no specular masks."""
    root.mkdir(parents=True)
    cam = c3vd_camera(W, H)
    d, inside = cam.pixel_rays()
    for i in range(N):
        v, u = np.mgrid[0:H, 0:W]
        rgb = np.stack([(u * 255 // (W - 1)), (v * 255 // (H - 1)), np.full_like(u, 40 * i)], axis=-1).astype(np.uint8)
        rgb[~inside] = 0
        write_png(root / f"{i:04d}_color.png", rgb)
        depth = np.where(inside, round(65535 * PLANE_MM / 100), 0).astype(np.uint16)
        depth[50:54, 60:64] = 65535  # at or beyond 100 mm
        tifffile.imwrite(root / f"{i:04d}_depth.tiff", depth)
        n = np.zeros((H, W, 3))
        n[..., 2] = -1.0
        n[~inside] = 0.0  # no surface: stored as the zero vector
        tifffile.imwrite(root / f"{i:04d}_normals.tiff", np.round(65535 * (n + 1) / 2).astype(np.uint16), photometric="rgb")
        occ = np.zeros((H, W), np.uint8)
        occ[10:20, 30:45] = 255
        write_png(root / f"{i:04d}_occlusion.png", occ)
    (root / "pose.txt").write_text("".join(c3vd_pose_line(T) + "\n" for T in fixture_poses()))
    return root


@pytest.fixture(scope="module")
def c3vd_seq(tmp_path_factory) -> Path:
    return write_c3vd_fixture(tmp_path_factory.mktemp("c3vd") / "trans_t1_a")


@pytest.fixture
def bad(c3vd_seq, tmp_path) -> Path:
    """A fresh copy of the good fixture, to break."""
    return Path(shutil.copytree(c3vd_seq, tmp_path / "seq"))


# -- decoders: properties -------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (5, 7), elements=st.floats(0.001, 99.99)))
def test_depth_encoding_round_trip_within_half_a_step(z):
    raw = encode_depth(z)
    assert raw.dtype == np.uint16
    depth, valid = decode_depth(raw)
    assert depth.dtype == np.float32
    inner = (raw > 0) & (raw < 65535)
    assert np.array_equal(valid, inner)
    assert np.all(np.abs(depth[inner] - z[inner]) <= 0.5 * Q_DEPTH + 1e-5 * z[inner])


@settings(max_examples=60, deadline=None)
@given(arrays(np.uint16, (4, 6), elements=st.integers(0, 65535)))
def test_depth_decoder_marks_0_and_65535_invalid_and_inverts_the_encoder(raw):
    depth, valid = decode_depth(raw)
    assert np.array_equal(valid, (raw != 0) & (raw != 65535))
    assert np.all(depth[~valid] == 0)
    assert np.array_equal(encode_depth(depth)[valid], raw[valid])  # decoding loses nothing


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (6, 3), elements=st.floats(-1, 1)).filter(lambda v: np.all(np.linalg.norm(v, axis=1) > 0.1)))
def test_normal_encoding_round_trip(v):
    n = (v / np.linalg.norm(v, axis=1, keepdims=True)).reshape(2, 3, 3)
    dec, valid = decode_normals(encode_normals(n))
    assert valid.all()
    assert np.allclose(np.linalg.norm(dec, axis=-1), 1.0, atol=1e-6)
    # each component moves by at most half a step (1/65535) before renormalising
    assert np.max(np.abs(dec - n)) <= 2.5 / 65535


@settings(max_examples=40, deadline=None)
@given(arrays(np.uint16, (3, 4, 3), elements=st.integers(0, 65535)))
def test_normal_decoder_valid_iff_near_unit(raw):
    dec, valid = decode_normals(raw)
    m = raw.astype(np.float64) * 2 / 65535 - 1
    norm = np.linalg.norm(m, axis=-1)
    assert np.array_equal(valid, np.abs(norm - 1) < 0.05)
    assert np.allclose(np.linalg.norm(dec[valid], axis=-1), 1.0, atol=1e-5)
    assert np.all(dec[~valid] == 0)


def test_zero_normal_is_invalid():
    raw = np.round(65535 * (np.zeros((2, 2, 3)) + 1) / 2).astype(np.uint16)
    assert not decode_normals(raw)[1].any()


def test_colour_and_mask_decoders():
    raw = np.array([[[0, 128, 255]]], np.uint8)
    assert np.allclose(decode_color(raw), [[[0.0, 128 / 255, 1.0]]])
    assert np.array_equal(decode_mask(np.array([[0, 1, 255]], np.uint8)), [[False, True, True]])
    with pytest.raises(DataError, match=r"x\.png: expected an 8-bit \(uint8\) RGB .* got 16-bit uint16"):
        decode_color(raw.astype(np.uint16), "x.png")
    with pytest.raises(DataError, match=r"d\.tiff: expected a 16-bit \(uint16\) single-channel .* got 8-bit uint8"):
        decode_depth(np.zeros((2, 2), np.uint8), "d.tiff")


def random_rigid(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T = np.eye(4)
    T[:3, :3] = q * np.sign(np.linalg.det(q))
    T[:3, 3] = rng.normal(scale=100, size=3)
    return T


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 5))
def test_pose_lines_round_trip(seed, n):
    rng = np.random.default_rng(seed)
    T = np.stack([random_rigid(rng) for _ in range(n)])
    text = format_poses(T)
    assert np.allclose(parse_poses(text), T, atol=1e-7)
    first = [float(v) for v in text.splitlines()[0].split(",")]
    assert np.allclose(first[12:15], T[0, :3, 3], atol=1e-6) and first[15] == 1.0  # translation at 12-14


def test_pose_line_as_in_the_public_files():
    # a camera at (1, 2, 3) mm turned 90 degrees about z: x_cam -> +y_world, y_cam -> -x_world
    (T,) = parse_poses("0,1,0,0,-1,0,0,0,0,0,1,0,1,2,3,1\n")
    assert np.allclose(T[:3, 3], [1, 2, 3])
    assert np.allclose(T[:3, 0], [0, 1, 0]) and np.allclose(T[:3, 1], [-1, 0, 0]) and np.allclose(T[:3, 2], [0, 0, 1])


def test_pose_problems_are_all_listed_with_line_numbers():
    good = "0,1,0,0,-1,0,0,0,0,0,1,0,1,2,3,1"
    row_major = "0,-1,0,1,1,0,0,2,0,0,1,3,0,0,0,1"
    text = "\n".join([good, "1,2,3", row_major, good.replace("-1", "x"), "2,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1"]) + "\n"
    poses, problems = read_pose_lines(text)
    assert poses[0] is not None and all(p is None for p in poses[1:])
    assert "pose.txt: line 2 has 3 values, expected 16" in problems
    assert any("line 3: bottom row" in p and "column-major" in p for p in problems)
    assert any("line 4: 'x' is not a number" in p for p in problems)
    assert any("line 5: the rotation is not orthonormal" in p for p in problems)
    with pytest.raises(DataError, match="line 2 has 3 values"):
        parse_poses(text)


# -- the real C3VD layout ---------------------------------------------------------------------------------


def test_c3vd_fixture_loads_with_the_calibration_and_poses(c3vd_seq):
    seq = open_sequence(c3vd_seq)
    assert len(seq) == N and seq.size == (W, H) and seq.name == "trans_t1_a"
    assert isinstance(seq.camera, OmniCamera) and "C3VD calibration" in seq.camera_source
    # the calibration scaled by 0.1 with the pixel-centre convention
    assert seq.camera.cx == pytest.approx(0.1 * (C3VD_CENTER[0] + 0.5) - 0.5)
    assert seq.camera.poly[0] == pytest.approx(0.1 * C3VD_POLY[0])
    assert seq.view_types == ("unknown",) * N and seq.color_encoding == "unknown" and not seq.has_specular
    # camera centres and orientations as constructed
    assert np.allclose(seq.world_T_cam[:, :3, 3], CENTRES, atol=1e-6)
    axes = AXES / np.linalg.norm(AXES, axis=1, keepdims=True)
    assert np.allclose(seq.world_T_cam[:, :3, 2], axes, atol=1e-5)
    for T in seq.world_T_cam:
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-5) and np.allclose(T[3], [0, 0, 0, 1])
        assert T[:3, 0] @ [0, -1, 0] == pytest.approx(0, abs=1e-6)  # x_cam stays horizontal (look-at)


def test_c3vd_fixture_frame_decodes(c3vd_seq):
    seq = open_sequence(c3vd_seq)
    f = seq.read_frame(1)
    inside = c3vd_camera(W, H).pixel_rays()[1]
    assert np.array_equal(f.fov_mask, inside) and not inside[0, 0] and inside[H // 2, W // 2]
    far = np.zeros((H, W), bool)
    far[50:54, 60:64] = True
    assert np.array_equal(f.depth_valid, inside & ~far)
    assert np.all(np.abs(f.depth_mm[f.depth_valid] - PLANE_MM) <= 0.5 * Q_DEPTH)
    assert np.all(f.depth_mm[~f.depth_valid] == 0)
    assert np.array_equal(f.normals_valid, inside)
    assert np.allclose(f.normals_cam[inside], [0, 0, -1], atol=1e-4)
    assert f.occlusion.sum() == 150 and f.occlusion[15, 40] and f.specular is None
    assert f.rgb.dtype == np.float32 and f.rgb[H // 2, W - 10, 0] > 0.9 and f.rgb[H // 2, W // 2, 2] == pytest.approx(40 / 255)
    assert np.allclose(f.world_T_cam[:3, 3], CENTRES[1], atol=1e-6)
    g = seq.read_frame(2, gt=False)
    assert g.depth_mm is None and not g.has_gt


def test_inspect_summarises_a_good_sequence(c3vd_seq):
    rep = inspect_sequence(c3vd_seq)
    assert rep.ok, rep.problems
    assert (rep.n_frames, rep.width, rep.height, rep.camera_model) == (N, W, H, "omni")
    assert rep.depth_min_mm == pytest.approx(PLANE_MM, abs=Q_DEPTH) and rep.depth_max_mm == pytest.approx(PLANE_MM, abs=Q_DEPTH)
    assert rep.normals_facing_fraction == 1.0  # (0, 0, -1) faces every ray of a forward camera
    assert rep.view_types == {"unknown": N} and rep.kinds == ["color", "depth", "normals", "occlusion"]
    steps = np.linalg.norm(np.diff(CENTRES, axis=0), axis=1)
    assert rep.path_length_mm == pytest.approx(steps.sum(), rel=1e-6)
    text = rep.format()
    for piece in ("frames     3 (0000-0002), 135x108", "camera     omni (C3VD calibration", "depth      40.00-40.00 mm",
                  "views      unknown 3", "problems   none"):
        assert piece in text


def test_lzw_tiff_as_other_tools_write_it_still_reads(bad):
    raw = tifffile.imread(bad / "0000_depth.tiff")
    ok, buf = cv2.imencode(".tiff", raw)  # OpenCV writes LZW, which tifffile cannot decode without imagecodecs
    (bad / "0000_depth.tiff").write_bytes(buf.tobytes())
    assert tifffile.TiffFile(bad / "0000_depth.tiff").pages[0].compression == 5
    f = open_sequence(bad).read_frame(0)
    assert np.all(np.abs(f.depth_mm[f.depth_valid] - PLANE_MM) <= 0.5 * Q_DEPTH)


# -- bad data: each error names the file and the problem ------------------------------------------------


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def test_missing_file(bad):
    (bad / "0001_depth.tiff").unlink()
    with pytest.raises(DataError, match=r"0001_depth\.tiff: missing"):
        open_sequence(bad)


def test_missing_frame_in_the_middle(bad):
    for p in bad.glob("0001_*"):
        p.unlink()
    with pytest.raises(DataError) as e:
        open_sequence(bad)
    for kind in ("color.png", "depth.tiff", "normals.tiff", "occlusion.png"):
        assert f"0001_{kind}: missing" in str(e.value)
    assert "colonorm inspect" in str(e.value)


def test_truncated_png(bad):
    truncate(bad / "0002_color.png")
    seq = open_sequence(bad)  # structure is fine; the file fails when decoded
    with pytest.raises(DataError, match=r"^seq/0002_color\.png: not a readable PNG \(truncated or corrupt"):
        seq.read_frame(2)


def test_truncated_first_png_is_found_when_opening(bad):
    truncate(bad / "0000_color.png", 0.002)
    with pytest.raises(DataError, match=r"0000_color\.png: not a PNG file"):
        open_sequence(bad)


def test_truncated_tiff(bad):
    truncate(bad / "0001_normals.tiff", 0.6)
    with pytest.raises(DataError, match=r"0001_normals\.tiff: not a readable TIFF \(truncated or corrupt"):
        open_sequence(bad).read_frame(1)


def test_depth_with_the_wrong_bit_depth(bad):
    tifffile.imwrite(bad / "0001_depth.tiff", np.full((H, W), 100, np.uint8))
    with pytest.raises(DataError, match=r"0001_depth\.tiff: expected a 16-bit \(uint16\) .* got 8-bit uint8 \(108, 135\)"):
        open_sequence(bad).read_frame(1)


def test_colour_with_the_wrong_bit_depth(bad):
    cv2.imwrite(str(bad / "0000_color.png"), np.zeros((H, W, 3), np.uint16))
    with pytest.raises(DataError, match=r"0000_color\.png: expected an 8-bit RGB PNG, got bit depth 16"):
        open_sequence(bad)


def test_frame_of_the_wrong_size(bad):
    tifffile.imwrite(bad / "0002_depth.tiff", np.ones((H // 2, W // 2), np.uint16))
    with pytest.raises(DataError, match=r"0002_depth\.tiff: 67x54 pixels, expected 135x108"):
        open_sequence(bad).read_frame(2)


@pytest.mark.parametrize("keep", [2, 4])
def test_pose_file_with_the_wrong_count(bad, keep):
    lines = (bad / "pose.txt").read_text().splitlines()
    lines = lines[:keep] if keep < N else lines + lines[:1]
    (bad / "pose.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=rf"pose\.txt: {keep} poses, expected 3 \(one line per frame, the frames are numbered 0000-0002\)"):
        open_sequence(bad)


def test_missing_pose_file(bad):
    (bad / "pose.txt").unlink()
    with pytest.raises(DataError, match=r"pose\.txt: missing"):
        open_sequence(bad)


def test_unknown_camera_model(bad):
    (bad / "meta.json").write_text(json.dumps({"intrinsics": {"model": "fisheye", "width": W, "height": H}}))
    with pytest.raises(DataError, match=r"meta\.json: unknown camera model 'fisheye' \(expected 'pinhole' or 'omni'\)"):
        open_sequence(bad)


def test_meta_intrinsics_for_another_size(bad):
    K = [[50.0, 0, 60.0], [0, 50.0, 40.0], [0, 0, 1]]
    (bad / "meta.json").write_text(json.dumps({"intrinsics": {"model": "pinhole", "width": 120, "height": 80, "K": K}}))
    with pytest.raises(DataError, match=r"intrinsics are for 120x80 images, the frames are 135x108"):
        open_sequence(bad)


def test_not_a_folder(tmp_path):
    with pytest.raises(DataError, match="no such folder"):
        open_sequence(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"no NNNN_color\.png frames found \(empty folder\)"):
        open_sequence(tmp_path / "empty")


def test_inspect_lists_every_problem(bad):
    (bad / "0001_depth.tiff").unlink()                                   # missing file
    truncate(bad / "0002_color.png")                                     # truncated PNG
    truncate(bad / "0000_normals.tiff", 0.6)                             # truncated TIFF
    tifffile.imwrite(bad / "0002_depth.tiff", np.ones((H, W), np.uint8))  # wrong bit depth
    cv2.imwrite(str(bad / "0001_occlusion.png"), np.zeros((H, W), np.uint16))  # 16-bit mask
    lines = (bad / "pose.txt").read_text().splitlines()
    (bad / "pose.txt").write_text("\n".join(lines[:2]) + "\n")           # a pose short
    (bad / "meta.json").write_text(json.dumps({"intrinsics": {"model": "kannala-brandt", "width": W, "height": H}}))
    rep = inspect_sequence(bad)
    assert not rep.ok
    expected = [
        "0001_depth.tiff: missing",
        "0002_color.png: not a readable PNG",
        "0000_normals.tiff: not a readable TIFF",
        "0002_depth.tiff: expected a 16-bit",
        "0001_occlusion.png: expected an 8-bit",
        "pose.txt: 2 poses, expected 3",
        "meta.json: unknown camera model 'kannala-brandt'",
    ]
    for piece in expected:
        assert sum(piece in p for p in rep.problems) == 1, (piece, rep.problems)
    assert len(rep.problems) == len(expected), rep.problems
    assert f"problems   {len(expected)}:" in rep.format()


# -- the object-id mask of scenes with several shapes ------------------------------------------------------


def write_objects(folder: Path) -> np.ndarray:
    """An object-id mask per frame (0 none, 1 colon, 2 fluid, 3 bubbles in vertical bands), written with cv2."""
    ids = np.repeat(np.arange(W, dtype=np.uint8)[None, :] * 4 // W, H, axis=0)
    for i in range(N):
        cv2.imwrite(str(folder / f"{i:04d}_objects.png"), ids)
    return ids


def test_an_object_mask_gives_each_frame_its_ids_and_tissue(bad):
    from colonorm.data.regrid import undistort

    ids = write_objects(bad)
    seq = open_sequence(bad)
    assert seq.has_objects and seq.tissue_ids == (1,)  # without meta.json: the colon's id alone is tissue
    f = seq.read_frame(1)
    assert np.array_equal(f.objects, ids) and np.array_equal(f.tissue, ids == 1)
    assert seq.read_frame(1, gt=False).tissue is None
    g, _ = undistort(f, seq.camera, resolution=(64, 48))  # nearest: ids stay ids, tissue stays their mask
    assert set(np.unique(g.objects)) <= {0, 1, 2, 3} and np.array_equal(g.tissue, g.objects == 1)
    assert g.tissue.any() and not g.objects[~g.fov_mask].any()
    assert inspect_sequence(bad).ok and "objects" in inspect_sequence(bad).kinds


def test_an_object_mask_is_all_frames_or_none(bad):
    write_objects(bad)
    (bad / "0002_objects.png").unlink()
    with pytest.raises(DataError, match=r"0002_objects\.png: missing"):
        open_sequence(bad)


def test_meta_names_the_tissue_ids_and_a_bad_table_is_one_line():
    from colonorm.layout import meta_tissue_ids

    assert meta_tissue_ids(None) == (1,) and meta_tissue_ids({}) == (1,)
    table = {"1": {"name": "colon", "tissue": True}, "2": {"name": "fluid", "tissue": False}, "7": {"name": "x", "tissue": True}}
    assert meta_tissue_ids({"objects": table}) == (1, 7)
    for bad_table in ({"0": {"tissue": True}}, {"1": {"name": "colon"}}, ["colon"], {"one": {"tissue": True}}):
        with pytest.raises(DataError, match=r"^meta\.json: objects: expected \{id \(1-255\)") as e:
            meta_tissue_ids({"objects": bad_table})
        assert "\n" not in str(e.value)
