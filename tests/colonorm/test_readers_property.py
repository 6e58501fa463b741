"""Every colonorm reader either reads or raises the project's error naming the file (data safety).

Property (the oracle): fed random bytes, a valid file truncated anywhere, or a valid file with bytes
flipped, each reader (``read_color``, ``read_depth``, ``read_normals``, ``read_mask``, ``read_png``,
``read_tiff``, ``parse_poses``, ``open_sequence`` + ``read_frame`` for pose.txt / meta.json, and
``load_folds``) returns a value of its documented type and shape, or raises :class:`DataError`
(a ValueError, which the CLI prints as one ``colonorm: error:`` line) whose one-line message names the
file. Any other exception (IndexError, OverflowError, UnicodeDecodeError, ...) fails the test.

The valid files come from the project's own writers (``write_sequence``, ``write_folds``) and from
OpenCV / tifffile for the encodings other tools write (LZW TIFF, 16-bit PNG).
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.strategies import Seeds, mutations

from colonorm.layout.cameras import PinholeCamera
from colonorm.data.c3vd import (
    DataError,
    Frame,
    Sequence,
    encode_depth,
    encode_normals,
    open_sequence,
    parse_poses,
    read_color,
    read_depth,
    read_mask,
    read_normals,
    read_png,
    read_tiff,
    write_sequence,
)
from colonorm.data.folds import Folds, load_folds, make_folds, write_folds

W, H, N = 12, 9, 2
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _poses() -> np.ndarray:
    p = np.tile(np.eye(4), (N, 1, 1))
    c, s = math.cos(0.3), math.sin(0.3)
    p[1, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    p[:, :3, 3] = [[1.0, 2.0, 3.0], [1.5, 2.0, 4.0]]
    return p


def _frames(rng):
    depth = rng.uniform(5.0, 80.0, (N, H, W))
    depth[:, 0, 0] = 0.0  # no hit
    n = rng.normal(size=(N, H, W, 3))
    n[..., 2] = -np.abs(n[..., 2]) - 0.5  # facing the camera
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return rng.uniform(0, 1, (N, H, W, 3)), depth, n, rng.uniform(size=(N, H, W)) > 0.7, rng.uniform(size=(N, H, W)) > 0.9


@pytest.fixture(scope="module")
def valid(tmp_path_factory):
    """A simlab-style sequence written by colonorm's own writer, and the bytes of each of its files."""
    root = tmp_path_factory.mktemp("valid") / "seq"
    rgb, depth, normals, occ, spec = _frames(np.random.default_rng(0))
    write_sequence(root, rgb, _poses(), depth, normals, occ, spec, camera=PinholeCamera.from_fov(W, H, 90.0),
                   view_types=["barrel", "enface"])
    files = Seeds({p.name: p.read_bytes() for p in root.iterdir()})
    # encodings other tools write: LZW TIFF (tifffile needs imagecodecs for it; the reader falls back to
    # OpenCV), a 16-bit greyscale PNG, an RGBA PNG
    ok, lzw = cv2.imencode(".tiff", encode_depth(depth[0]))
    assert ok
    files["lzw_depth.tiff"] = lzw.tobytes()
    ok, lzw3 = cv2.imencode(".tiff", cv2.cvtColor(encode_normals(normals[0]), cv2.COLOR_RGB2BGR))
    assert ok
    files["lzw_normals.tiff"] = lzw3.tobytes()
    ok, png16 = cv2.imencode(".png", encode_depth(depth[0]))
    assert ok
    files["png16.png"] = png16.tobytes()
    ok, rgba = cv2.imencode(".png", np.dstack([np.round(255 * rgb[0]).astype(np.uint8), np.full((H, W), 255, np.uint8)]))
    assert ok
    files["rgba_color.png"] = rgba.tobytes()
    f = make_folds([f"s{i}" for i in range(7)], k=2, test=2, seed=1)
    write_folds(root.parent / "folds.json", f, data_root="/data")
    files["folds.json"] = (root.parent / "folds.json").read_bytes()
    return root, files


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """One folder the examples write into (hypothesis reuses fixtures, so each example overwrites it)."""
    return tmp_path_factory.mktemp("work")


def assert_named_error(err: BaseException, name: str) -> None:
    """The project's error (a ValueError, printed as one CLI line) whose message names the file."""
    assert isinstance(err, DataError), f"{type(err).__name__} escaped: {err}"
    msg = str(err)
    assert name in msg, f"the message does not name {name}: {msg}"
    assert "\n" not in msg, f"not one line: {msg!r}"


def check_reader(read, path: Path, check_value) -> None:
    try:
        value = read(path)
    except Exception as e:  # noqa: BLE001 -- the property: only a DataError naming the file
        assert_named_error(e, path.name)
        return
    check_value(value)


def is_image(x):
    assert isinstance(x, np.ndarray) and x.ndim in (2, 3) and x.size > 0


def is_color(x):
    assert x.dtype == np.float32 and x.ndim == 3 and x.shape[2] == 3
    assert np.all((x >= 0) & (x <= 1))


def is_mask(x):
    assert x.dtype == bool and x.ndim == 2


def is_depth(x):
    d, v = x
    assert d.dtype == np.float32 and d.ndim == 2 and v.dtype == bool and v.shape == d.shape
    assert np.all(np.isfinite(d)) and np.all((d >= 0) & (d <= 100.0)) and np.all(d[~v] == 0)


def is_normals(x):
    n, v = x
    assert n.dtype == np.float32 and n.ndim == 3 and n.shape[2] == 3 and v.shape == n.shape[:2] and v.dtype == bool
    norm = np.linalg.norm(n, axis=-1)
    assert np.allclose(norm[v], 1.0, atol=1e-5) and np.all(norm[~v] == 0)


# file in the valid sequence (or extra encodings) -> the readers that must cope with it
READERS = {
    "0000_color.png": [(read_color, is_color), (read_png, is_image), (read_mask, is_mask)],
    "rgba_color.png": [(read_color, is_color)],
    "0000_occlusion.png": [(read_mask, is_mask), (read_color, is_color)],
    "0001_specular.png": [(read_mask, is_mask)],
    "png16.png": [(read_png, is_image), (read_mask, is_mask)],
    "0000_depth.tiff": [(read_depth, is_depth), (read_tiff, is_image), (read_normals, is_normals)],
    "lzw_depth.tiff": [(read_depth, is_depth), (read_tiff, is_image)],
    "0001_normals.tiff": [(read_normals, is_normals), (read_depth, is_depth)],
    "lzw_normals.tiff": [(read_normals, is_normals)],
}


def test_the_valid_files_read(valid, work):
    """The seeds of the mutations are themselves readable (else the property tests little)."""
    _, files = valid
    for name, readers in READERS.items():
        p = work / name
        p.write_bytes(files[name])
        for read, check in readers[:1]:
            check(read(p))
    assert isinstance(load_folds(valid[0].parent / "folds.json"), Folds)


@FAST
@given(data=st.data(), name=st.sampled_from(sorted(READERS)))
def test_image_readers_read_or_name_the_file(valid, work, data, name):
    _, files = valid
    raw = data.draw(mutations(files[name]), label="bytes")
    path = work / name
    path.write_bytes(raw)
    for read, check in READERS[name]:
        check_reader(read, path, check)


def test_missing_and_folder_paths_name_the_file(work):
    for read in (read_color, read_depth, read_normals, read_mask, read_png, read_tiff):
        with pytest.raises(DataError) as e:
            read(work / "absent_0000.png")
        assert_named_error(e.value, "absent_0000.png")
        (work / "a_folder.tiff").mkdir(exist_ok=True)
        with pytest.raises(DataError) as e:
            read(work / "a_folder.tiff")
        assert_named_error(e.value, "a_folder.tiff")


@pytest.mark.parametrize("name, raw, message", [
    ("0000_depth.tiff", b"II*\x00\x00\x00\x00\x00", "not a readable TIFF (no image in it"),  # a header, no IFD
    ("0000_depth.tiff", b"", "empty file"),
    ("0000_color.png", b"\x89PNG\r\n\x1a\n", "not a readable PNG"),
])
def test_image_examples(work, name, raw, message):
    """Cases found by the property (the first returned an empty 1-D array from read_tiff before)."""
    (work / name).write_bytes(raw)
    read = read_depth if name.endswith("tiff") else read_color
    with pytest.raises(DataError) as e:
        read(work / name)
    assert str(e.value).startswith(f"{name}: {message}")


def test_png_header_with_a_wrong_checksum_is_a_problem_of_that_file(valid, work):
    root = fresh_copy(valid, work)
    raw = bytearray(valid[1]["0000_color.png"])
    raw[19] ^= 0x10  # the width in IHDR: without the CRC check, a wrong size and a misleading message
    (root / "0000_color.png").write_bytes(bytes(raw))
    with pytest.raises(DataError, match=r"0000_color\.png: not a readable PNG \(the header's checksum is wrong"):
        open_sequence(root)


# -- pose.txt and meta.json through open_sequence ----------------------------------------------------


def check_sequence(root: Path, named: str) -> None:
    """open_sequence + read_frame of every frame: a Sequence of Frames, or a DataError naming ``named``."""
    try:
        seq = open_sequence(root)
        assert isinstance(seq, Sequence)
        assert seq.world_T_cam.shape == (len(seq), 4, 4) and np.all(np.isfinite(seq.world_T_cam))
        assert len(seq.view_types) == len(seq)
        for i in range(len(seq)):
            fr = seq.read_frame(i)
            assert isinstance(fr, Frame) and fr.rgb.shape == (seq.size[1], seq.size[0], 3)
    except Exception as e:  # noqa: BLE001
        assert_named_error(e, named)


def fresh_copy(valid, work) -> Path:
    root = work / "seq"
    if root.exists():
        shutil.rmtree(root)
    shutil.copytree(valid[0], root)
    return root


@SLOW
@given(data=st.data(), name=st.sampled_from(["pose.txt", "meta.json", "0000_color.png", "0001_depth.tiff",
                                             "0000_normals.tiff", "0001_occlusion.png", "0000_specular.png"]))
def test_open_sequence_with_a_damaged_file_reads_or_names_it(valid, work, data, name):
    root = fresh_copy(valid, work)
    (root / name).write_bytes(data.draw(mutations(valid[1][name]), label="bytes"))
    check_sequence(root, name)


def json_values():
    """Any JSON value, NaN and +-Infinity included (Python's json writes and reads them)."""
    scalars = st.none() | st.booleans() | st.integers(-10**20, 10**20) | st.floats() | st.text(max_size=8)
    return st.recursive(scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4),
                        max_leaves=10)


def replace_somewhere(data, doc):
    """``doc`` with one value (at any depth) replaced by a random JSON value, or one key removed."""
    path, node = [], doc
    while isinstance(node, (dict, list)) and node and data.draw(st.booleans(), label="deeper"):
        key = data.draw(st.sampled_from(sorted(node) if isinstance(node, dict) else list(range(len(node)))), label="key")
        path.append(key)
        node = node[key]
    if not path:
        return data.draw(json_values(), label="document")
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    if isinstance(parent, dict) and data.draw(st.booleans(), label="remove"):
        del parent[path[-1]]
    else:
        parent[path[-1]] = data.draw(json_values(), label="value")
    return doc


@SLOW
@given(data=st.data())
def test_open_sequence_with_odd_meta_json_values(valid, work, data):
    root = fresh_copy(valid, work)
    doc = replace_somewhere(data, json.loads(valid[1]["meta.json"]))
    (root / "meta.json").write_text(json.dumps(doc))
    check_sequence(root, "meta.json")


def is_poses(p):
    assert p.dtype == np.float64 and p.ndim == 3 and p.shape[1:] == (4, 4) and np.all(np.isfinite(p))
    R = p[:, :3, :3]
    assert np.allclose(np.swapaxes(R, 1, 2) @ R, np.eye(3), atol=1e-2) and np.all(p[:, 3] == [0, 0, 0, 1])


def pose_texts(valid_text: str):
    numbers = st.one_of(st.floats(), st.integers(), st.sampled_from(["nan", "inf", "-inf", "1e400", "1_0", "", "x", "0x10"]))
    line = st.lists(numbers.map(str), min_size=0, max_size=18).map(",".join)
    return st.one_of(
        st.text(max_size=200),
        st.lists(line, max_size=3).map("\n".join),
        mutations(valid_text.encode()).map(lambda b: b.decode("utf-8", "replace")),
    )


@FAST
@given(data=st.data())
def test_parse_poses_reads_or_names_the_source(valid, data):
    text = data.draw(pose_texts(valid[1]["pose.txt"].decode()), label="text")
    try:
        is_poses(parse_poses(text, "seq_7/pose.txt"))
    except Exception as e:  # noqa: BLE001
        assert_named_error(e, "seq_7/pose.txt")


# -- folds.json --------------------------------------------------------------------------------------


def check_folds(path: Path) -> None:
    try:
        f = load_folds(path)
    except Exception as e:  # noqa: BLE001
        assert_named_error(e, path.name)
        return
    assert isinstance(f, Folds) and f.k >= 1
    for part in (f.sequences, *f.train, *f.test):
        assert isinstance(part, tuple) and all(isinstance(s, str) for s in part)
    for fold in (-1, 0, f.k - 1, f.k, 9):
        for which in ("train", "test"):
            try:
                names = f.split(fold, which)
            except Exception as e:  # noqa: BLE001
                assert_named_error(e, path.name)
                assert f"0..{f.k - 1}" in str(e)
                assert not 0 <= fold < f.k
            else:
                assert 0 <= fold < f.k and isinstance(names, tuple)


@FAST
@given(data=st.data())
def test_load_folds_reads_or_names_the_file(valid, work, data):
    path = work / "my_folds.json"
    path.write_bytes(data.draw(mutations(valid[1]["folds.json"]), label="bytes"))
    check_folds(path)


@FAST
@given(data=st.data())
def test_load_folds_with_odd_values(valid, work, data):
    path = work / "odd_folds.json"
    doc = replace_somewhere(data, json.loads(valid[1]["folds.json"]))
    path.write_text(json.dumps(doc))
    check_folds(path)


GOOD_FOLDS = {"format": "colonorm-folds", "seed": 0, "test_per_fold": 1, "sequences": ["a", "b"],
              "folds": [{"fold": 0, "train": ["b"], "test": ["a"]}]}


@pytest.mark.parametrize("change, message", [
    ({"seed": float("inf")}, "seed: expected an integer, got inf"),  # was an OverflowError
    ({"folds": []}, "folds: expected a non-empty list"),  # was read, then IndexError "expected 0..-1"
    ({"folds": [{"train": [1, 2], "test": ["a"]}]}, "folds[0].train: expected a list of sequence names, got [1, 2]"),
    ({"sequences": "ab"}, "sequences: expected a list of sequence names, got 'ab'"),  # was read as ('a', 'b')
    ({"seed": None}, "seed: expected an integer, got None"),
])
def test_folds_examples(tmp_path, change, message):
    (tmp_path / "ex_folds.json").write_text(json.dumps({**GOOD_FOLDS, **change}))
    with pytest.raises(DataError) as e:
        load_folds(tmp_path / "ex_folds.json")
    assert str(e.value).startswith("ex_folds.json: not a colonorm folds file (") and message in str(e.value)


def test_folds_nested_too_deeply(tmp_path):
    (tmp_path / "deep_folds.json").write_text("[" * 100_000)  # was a RecursionError
    with pytest.raises(DataError, match=r"^deep_folds\.json: not readable JSON"):
        load_folds(tmp_path / "deep_folds.json")


def test_split_out_of_range_is_a_data_error_and_an_index_error(tmp_path):
    (tmp_path / "two.json").write_text(json.dumps(GOOD_FOLDS))
    f = load_folds(tmp_path / "two.json")
    for bad in (1, -1, 9):
        with pytest.raises(DataError) as e:
            f.split(bad, "test")
        assert isinstance(e.value, IndexError)  # callers that index folds keep working
        assert str(e.value) == f"two.json: fold: expected 0..0, got {bad} (the file holds 1 fold)"
    with pytest.raises(DataError, match=r"^two\.json: fold: expected an integer in 0\.\.0, got '0'"):
        f.split("0", "test")
    assert make_folds(["a", "b", "c"], k=1, test=1).source is None  # folds made in memory name "folds"
    with pytest.raises(DataError, match=r"^folds: fold: expected 0\.\.0, got 3"):
        make_folds(["a", "b", "c"], k=1, test=1).split(3, "train")


# -- examples through the CLI --------------------------------------------------------------------------


def test_fold_out_of_range_is_one_cli_line_naming_the_folds_file(valid, tmp_path, capsys):
    from colonorm.cli import main

    folds = tmp_path / "my_folds.json"
    folds.write_bytes(valid[1]["folds.json"])  # 2 folds
    with pytest.raises(SystemExit) as e:
        main(["train-nd", "--data", str(tmp_path), "--folds", str(folds), "--fold", "9", "--out", str(tmp_path / "run")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("colonorm: error: ") and err.count("\n") == 1, err
    assert "my_folds.json" in err and "fold: expected 0..1, got 9" in err
    assert not (tmp_path / "run").exists()


def test_binary_folds_file_is_one_cli_line(tmp_path, capsys):
    from colonorm.cli import main

    folds = tmp_path / "binary_folds.json"
    folds.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    with pytest.raises(SystemExit) as e:
        main(["train-nd", "--data", str(tmp_path), "--folds", str(folds), "--out", str(tmp_path / "run")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("colonorm: error: ") and err.count("\n") == 1 and "binary_folds.json" in err, err


# -- every JSON reader: one reader, one line naming the file --------------------------------------------

DEEP = "[" * 100_000 + "]" * 100_000
"""Nested too deeply for Python's JSON parser (a RecursionError, not a ValueError, from json.loads)."""

CALIBRATION = json.dumps({"mu": 2.5, "intensity": 300.0, "source": {"sequence": "s", "true_light": {"profile": "cos"}}}).encode()


def _json_readers():
    """``name -> (file name, reader, error type)`` of every JSON file colonorm and simlab read."""
    from colonorm.layout import read_meta
    from colonorm.layout.codecs import read_json
    from colonorm.lightfield import LightModelError, read_calibration
    from colonorm.run import read_log

    return {
        "read_json": ("any.json", read_json, DataError),
        "meta.json": ("meta.json", read_meta, DataError),
        "folds.json": ("folds.json", load_folds, DataError),
        "calibration.json": ("calibration.json", read_calibration, LightModelError),
        "log.jsonl": ("log.jsonl", read_log, DataError),
    }


@pytest.mark.parametrize("reader", list(_json_readers()))
def test_json_nested_too_deeply_is_one_line_naming_the_file(tmp_path, reader):
    """Reproduction: train-nr --light deep.json printed a 43-line RecursionError traceback."""
    name, read, error = _json_readers()[reader]
    path = tmp_path / name
    path.write_text(DEEP)
    with pytest.raises(error) as e:
        read(path)
    msg = str(e.value)
    assert name in msg and "nested too deeply" in msg and "\n" not in msg, msg


def test_a_checkpoints_config_nested_too_deeply_names_the_checkpoint(tmp_path):
    import torch

    from colonorm.files import CheckpointError
    from colonorm.train import load_checkpoint

    torch.save({"model": {}, "config": DEEP, "step": 1}, tmp_path / "deep.pt")
    with pytest.raises(CheckpointError, match=r"deep\.pt"):
        load_checkpoint(tmp_path / "deep.pt")


@FAST
@given(data=st.data())
def test_any_json_reads_or_names_the_file(work, data):
    from colonorm.layout.codecs import read_json

    raw = data.draw(st.one_of(mutations(CALIBRATION), st.integers(1, 3000).map(lambda n: (b"[" * n + b"]" * n) * 40)),
                    label="bytes")
    path = work / "any.json"
    path.write_bytes(raw)
    try:
        read_json(path)
    except DataError as e:
        assert str(e).startswith(f"{path}: ") and "\n" not in str(e)


@FAST
@given(data=st.data())
def test_calibration_json_reads_or_names_the_file(work, data):
    from colonorm.lightfield import LightModel, LightModelError, read_calibration

    path = work / "calibration.json"
    path.write_bytes(data.draw(mutations(CALIBRATION), label="bytes"))
    try:
        assert isinstance(read_calibration(path), LightModel)
    except LightModelError as e:
        assert str(e).startswith(f"light: {path}") and "\n" not in str(e), str(e)
