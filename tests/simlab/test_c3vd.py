"""C3VD encodings: round trips within quantisation, and the column-major pose layout."""

import numpy as np
import pytest
import tifffile
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from simlab import c3vd


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (7, 5), elements=st.floats(0.01, 99.99)))
def test_depth_round_trip_within_quantisation(depth):
    raw = c3vd.encode_depth(depth)
    back, valid = c3vd.decode_depth(raw)
    assert raw.dtype == np.uint16
    # half a quantisation step, plus float32 rounding of the decoded value (< 1e-5 mm below 100 mm)
    assert np.all(np.abs(back - depth) <= 0.5 * 100.0 / 65535 + 1e-5)
    assert valid.all()


def test_depth_special_values():
    raw = c3vd.encode_depth(np.array([[0.0, 100.0, 250.0, 50.0]]))
    assert raw.tolist() == [[0, 65535, 65535, 32768]]
    _, valid = c3vd.decode_depth(raw)
    assert valid.tolist() == [[False, False, False, True]]


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (4, 6, 3), elements=st.floats(-1.0, 1.0)).filter(lambda v: np.all(np.linalg.norm(v, axis=-1) > 0.1)))
def test_normals_round_trip_within_quantisation(v):
    """Unit normals come back unit: the (one, shared) decoder renormalises and marks non-unit codes invalid."""
    n = v / np.linalg.norm(v, axis=-1, keepdims=True)
    back, valid = c3vd.decode_normals(c3vd.encode_normals(n))
    assert valid.all() and np.allclose(np.linalg.norm(back, axis=-1), 1.0, atol=1e-6)
    # each component is within half a step (1/65535) before renormalising; projecting that error onto the
    # tangent plane moves a component by at most (1 + sqrt(3)) / 2 of it
    assert np.all(np.abs(back - n) <= (1 + np.sqrt(3)) / 2 / 65535 + 1e-6)
    short, ok = c3vd.decode_normals(c3vd.encode_normals(0.5 * n))  # not unit (e.g. no hit): invalid, 0
    assert not ok.any() and not short.any()


def test_pose_text_is_column_major_with_translation_at_12_to_14():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    m = np.eye(4)
    m[:3, :3] = q
    m[:3, 3] = [11.5, -22.25, 33.125]
    text = c3vd.format_poses(np.stack([m, np.eye(4)]))
    first = [float(x) for x in text.splitlines()[0].split(",")]
    assert first[12:15] == [11.5, -22.25, 33.125] and first[15] == 1.0
    assert first[0:3] == pytest.approx(q[:, 0].tolist(), abs=1e-9)  # first column first
    assert np.allclose(c3vd.parse_poses(text), np.stack([m, np.eye(4)]), atol=1e-9)


def test_pose_text_with_wrong_count_names_the_line():
    with pytest.raises(ValueError, match=r"pose.txt: line 2 has 15 values, expected 16"):
        c3vd.parse_poses(",".join(["0"] * 16) + "\n" + ",".join(["0"] * 15) + "\n")


def test_encoders_reject_nan_and_bad_shapes():
    with pytest.raises(ValueError, match="depth_mm: expected finite values"):
        c3vd.encode_depth(np.array([[np.nan, 1.0]]))
    with pytest.raises(ValueError, match=r"depth_mm: expected shape \(H, W\)"):
        c3vd.encode_depth(np.ones((2, 2, 1)))
    with pytest.raises(ValueError, match=r"normals: expected shape \(H, W, 3\)"):
        c3vd.encode_normals(np.ones((2, 2)))


def test_write_frame_files_and_read_back(tmp_path):
    rng = np.random.default_rng(1)
    depth = rng.uniform(1, 90, (6, 8))
    n = rng.normal(size=(6, 8, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    rgb = rng.uniform(0, 1, (6, 8, 3))
    occl = rng.uniform(size=(6, 8)) > 0.5
    spec = rng.uniform(size=(6, 8)) > 0.8
    c3vd.write_frame(tmp_path, 3, rgb, depth, n, occl, spec)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(c3vd.frame_name(3, k) for k in c3vd.FRAME_FILES)
    assert tifffile.imread(tmp_path / "0003_depth.tiff").dtype == np.uint16
    assert tifffile.imread(tmp_path / "0003_normals.tiff").shape == (6, 8, 3)
    fr = c3vd.read_frame(tmp_path, 3)
    assert np.all(np.abs(fr["depth_mm"] - depth) < 1e-3)
    assert np.all(np.abs(fr["normals_cam"] - n) < 2e-5)
    assert np.all(np.abs(fr["rgb"].astype(float) / 255 - rgb) <= 0.5 / 255 + 1e-9)
    assert np.array_equal(fr["occlusion"], occl) and np.array_equal(fr["specular"], spec)
    assert c3vd.frame_complete(tmp_path, 3) and not c3vd.frame_complete(tmp_path, 4)
