"""Every simlab reader either reads or raises the project's error naming the file (data safety).

Property (the oracle): fed random bytes, a valid file truncated anywhere, or a valid file with bytes
flipped, ``simlab.config.load_scene`` (TOML presets), ``simlab.c3vd.parse_poses`` (pose.txt) and
``simlab.calibrate.read_sequence_folder`` (meta.json, pose.txt, colour frames of a sequence folder)
return a value of the documented type, or raise the project's error (``ConfigError``,
``CalibrationError``; ``ValueError`` for ``parse_poses``) whose one-line message names the file.
Anything else (UnicodeDecodeError, AttributeError, ...) fails the test.

The valid files are the presets in ``scenes/`` and a sequence folder written with ``simlab.c3vd``'s
encoders; nothing here renders.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.strategies import Seeds, mutations

from simlab import c3vd
from simlab.calibrate import CalibrationError, SequenceFiles, read_sequence_folder
from simlab.config import ConfigError, SceneConfig, load_scene, to_dict

ROOT = Path(__file__).resolve().parents[2]
PRESETS = sorted(p.name for p in (ROOT / "scenes").glob("*.toml"))
W, H = 16, 12
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def assert_named_error(err: BaseException, types, name: str) -> None:
    assert isinstance(err, types), f"{type(err).__name__} escaped: {err}"
    msg = str(err)
    assert name in msg, f"the message does not name {name}: {msg}"
    assert "\n" not in msg, f"not one line: {msg!r}"


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """One folder the examples write into (hypothesis reuses fixtures, so each example overwrites it)."""
    return tmp_path_factory.mktemp("work")


# -- TOML presets ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def presets():
    return Seeds({name: (ROOT / "scenes" / name).read_bytes() for name in PRESETS})


def test_the_presets_load(presets):
    assert len(presets) >= 4
    for name in presets:
        assert isinstance(load_scene(ROOT / "scenes" / name), SceneConfig)


def check_scene(path: Path) -> None:
    try:
        cfg = load_scene(path)
    except Exception as e:  # noqa: BLE001 -- the property: only a ConfigError naming the file
        assert_named_error(e, ConfigError, path.name)
    else:
        assert isinstance(cfg, SceneConfig)


@FAST
@given(data=st.data(), name=st.sampled_from(PRESETS))
def test_load_scene_reads_or_names_the_file(presets, work, data, name):
    path = work / f"damaged_{name}"
    path.write_bytes(data.draw(mutations(presets[name]), label="bytes"))
    check_scene(path)


def toml_value(v) -> str:
    """A TOML literal of a JSON-like value (enough for these tests: no dates, tables inline)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"


def toml_text(doc: dict) -> str:
    top = [f"{json.dumps(k)} = {toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    tables = [f"[{json.dumps(k)}]\n" + "\n".join(f"{json.dumps(kk)} = {toml_value(vv)}" for kk, vv in v.items())
              for k, v in doc.items() if isinstance(v, dict)]
    return "\n".join(top) + "\n\n" + "\n\n".join(tables) + "\n"


def values():
    scalars = st.booleans() | st.integers(-10**20, 10**20) | st.floats() | st.text(max_size=8)
    return st.recursive(scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=3),
                        max_leaves=8)


@FAST
@given(data=st.data(), name=st.sampled_from(PRESETS))
def test_load_scene_with_odd_values(presets, work, data, name):
    """A preset with one key's value replaced by any TOML value (or a key added): reads or names the file."""
    import tomllib

    doc = tomllib.loads(presets[name].decode())
    section = data.draw(st.sampled_from(sorted(doc)), label="section")
    table = doc[section] if isinstance(doc[section], dict) else doc
    key = data.draw(st.sampled_from(sorted(table)) | st.text(min_size=1, max_size=6), label="key")
    table[key] = data.draw(values(), label="value")
    path = work / f"odd_{name}"
    path.write_text(toml_text(doc))
    check_scene(path)


def test_binary_toml_is_one_cli_line_naming_the_file(tmp_path, capsys):
    from simlab.cli import main

    preset = tmp_path / "binary.toml"
    preset.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe\x80")
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        main(["render", str(preset), "--out", str(out)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("simlab: error: ") and err.count("\n") == 1, err
    assert "binary.toml" in err and "not UTF-8" in err
    assert not out.exists()


def test_preset_nested_too_deeply_names_it(tmp_path):
    (tmp_path / "deep.toml").write_text("a = " + "[" * 5000)  # was a RecursionError
    with pytest.raises(ConfigError, match=r"deep\.toml: invalid TOML: nested too deeply"):
        load_scene(tmp_path / "deep.toml")


def test_preset_that_is_a_folder_names_it(tmp_path):
    (tmp_path / "folder.toml").mkdir()
    with pytest.raises(ConfigError, match=r"folder\.toml' is not a file"):
        load_scene(tmp_path / "folder.toml")


# -- pose.txt --------------------------------------------------------------------------------------


def poses() -> np.ndarray:
    p = np.tile(np.eye(4), (3, 1, 1))
    c, s = math.cos(0.4), math.sin(0.4)
    p[1, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    p[:, :3, 3] = [[0.5, -1.0, 2.0], [1.0, 0.0, 3.5], [2.0, 1.0, 5.0]]
    return p


def pose_texts():
    numbers = st.one_of(st.floats(), st.integers(), st.sampled_from(["nan", "inf", "-inf", "1e400", " 2 ", "", "x", "1,5"]))
    line = st.lists(numbers.map(str), min_size=0, max_size=18).map(",".join)
    return st.one_of(
        st.text(max_size=200),
        st.lists(line, max_size=3).map("\n".join),
        mutations(c3vd.format_poses(poses()).encode()).map(lambda b: b.decode("utf-8", "replace")),
    )


@FAST
@given(text=pose_texts())
def test_parse_poses_reads_or_names_the_source_and_line(text):
    try:
        p = c3vd.parse_poses(text, "seq_3/pose.txt")
    except Exception as e:  # noqa: BLE001
        assert_named_error(e, ValueError, "seq_3/pose.txt: line ")
    else:
        assert p.dtype == np.float64 and p.ndim == 3 and p.shape[1:] == (4, 4) and np.all(np.isfinite(p))


@pytest.mark.parametrize("line, message", [
    ("1,0,0,0,0,1,0,0,0,0,1,0,abc,0,0,1", "pose.txt: line 2: 'abc' is not a number"),
    ("1,0,0,0,0,1,0,0,0,0,1,0,nan,0,0,1", "pose.txt: line 2 has NaN/inf values"),
    ("1,0,0,0,0,1,0,0,0,0,1,0,0,0,inf,1", "pose.txt: line 2 has NaN/inf values"),
    ("1,0,0,0,0,1,0,0,0,0,1,0,0,0,0", "pose.txt: line 2 has 15 values, expected 16"),
])
def test_parse_poses_bad_line_examples(line, message):
    text = c3vd.format_poses(poses()[:1]) + line + "\n"
    with pytest.raises(ValueError) as e:
        c3vd.parse_poses(text)
    assert str(e.value) == message
    assert np.allclose(c3vd.parse_poses(c3vd.format_poses(poses())), poses())  # the round trip still reads


# -- a sequence folder for simlab calibrate -----------------------------------------------------------


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    """meta.json (config of a tiny scene), pose.txt and two colour frames, written with simlab.c3vd."""
    import dataclasses

    from simlab.camera_config import CameraConfig

    root = tmp_path_factory.mktemp("calib") / "seq"
    root.mkdir()
    cfg = dataclasses.replace(SceneConfig(name="tiny"), camera=CameraConfig(model="pinhole", width=W, height=H, fov_deg=90.0))
    meta = {"format": "simlab", "color_encoding": "srgb", "config": to_dict(cfg), "light": {"mu": 2.0}}
    c3vd.atomic_write_text(root / "meta.json", json.dumps(meta, indent=1))
    c3vd.atomic_write_text(root / "pose.txt", c3vd.format_poses(poses()[:2]))
    rng = np.random.default_rng(1)
    for i in range(2):
        rgb = rng.uniform(0, 1.2, (H, W, 3))  # some pixels clip (saturated)
        c3vd.atomic_write_bytes(root / c3vd.frame_name(i, "color"), c3vd.png_bytes(c3vd.encode_color(rgb, "srgb")))
    return root, Seeds({p.name: p.read_bytes() for p in root.iterdir()})


def check_read(root: Path, name: str, downscale: int) -> None:
    try:
        got = read_sequence_folder(root, frames=(0, 1), downscale=downscale)
    except Exception as e:  # noqa: BLE001
        assert_named_error(e, CalibrationError, name)
    else:
        assert isinstance(got, SequenceFiles) and got.frames == (0, 1)
        assert got.poses_all.shape[1:] == (4, 4) and len(got.poses_all) >= 2 and np.all(np.isfinite(got.poses_all))
        h, w = got.config.camera.height // downscale, got.config.camera.width // downscale
        assert got.targets.shape == (2, h, w, 3) and got.targets.dtype == np.float32
        assert np.all((got.targets >= 0) & (got.targets <= 1)) and got.saturated.shape == (2, h, w)


def fresh_copy(sequence, work) -> Path:
    root = work / "seq"
    if root.exists():
        shutil.rmtree(root)
    shutil.copytree(sequence[0], root)
    return root


def test_the_sequence_reads(sequence):
    got = read_sequence_folder(sequence[0], frames=(0, 1), downscale=2)
    assert got.targets.shape == (2, H // 2, W // 2, 3) and got.saturated.any() and not got.saturated.all()
    np.testing.assert_allclose(got.poses_all, poses()[:2], atol=1e-9)


@SLOW
@given(data=st.data(), name=st.sampled_from(["meta.json", "pose.txt", "0000_color.png", "0001_color.png"]),
       downscale=st.sampled_from([1, 2]))
def test_read_sequence_folder_reads_or_names_the_file(sequence, work, data, name, downscale):
    root = fresh_copy(sequence, work)
    (root / name).write_bytes(data.draw(mutations(sequence[1][name]), label="bytes"))
    check_read(root, name, downscale)


@SLOW
@given(data=st.data())
def test_read_sequence_folder_with_odd_meta_values(sequence, work, data):
    """meta.json with one value (at any depth, the scene config included) replaced, or a key removed."""
    root = fresh_copy(sequence, work)
    doc = json.loads(sequence[1]["meta.json"])
    path, node = [], doc
    while isinstance(node, dict) and node and data.draw(st.booleans(), label="deeper"):
        key = data.draw(st.sampled_from(sorted(node)), label="key")
        path.append(key)
        node = node[key]
    if not path:
        doc = data.draw(values(), label="document")
    else:
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        if data.draw(st.booleans(), label="remove"):
            del parent[path[-1]]
        else:
            parent[path[-1]] = data.draw(values() | st.none(), label="value")
    (root / "meta.json").write_text(json.dumps(doc))
    check_read(root, "meta.json", 1)


def test_non_numeric_pose_txt_in_calibrate_names_the_file_and_line(sequence, work, capsys):
    from simlab.cli import main

    root = fresh_copy(sequence, work)
    (root / "pose.txt").write_text("1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1\n1,0,0,0,0,1,0,0,0,0,1,0,x,0,0,1\n")
    with pytest.raises(CalibrationError) as e:
        read_sequence_folder(root, frames=(0,))
    assert str(e.value) == f"{root / 'pose.txt'}: line 2: 'x' is not a number"
    out = work / "cal_out"
    with pytest.raises(SystemExit) as ex:
        main(["calibrate", str(root), "--out", str(out), "--no-progress"])
    assert ex.value.code == 2
    err = capsys.readouterr().err
    assert err == f"simlab: error: {root / 'pose.txt'}: line 2: 'x' is not a number\n"
    assert not out.exists()


@pytest.mark.parametrize("raw, message", [
    (b"\xff\xfe{\x00", "not UTF-8 text"),  # was a UnicodeDecodeError (its message names no file)
    (b"[" * 100_000, "not readable JSON"),  # was a RecursionError
    (b'{"config": null}', "config: expected an object"),  # was an AttributeError
    (b'{"config": {}, "color_encoding": 3}', "color_encoding: expected one of linear, srgb, gamma, table, unknown, got 3"),
])
def test_bad_meta_json_in_calibrate_names_the_file(sequence, work, raw, message):
    root = fresh_copy(sequence, work)
    (root / "meta.json").write_bytes(raw)
    with pytest.raises(CalibrationError) as e:
        read_sequence_folder(root)
    assert str(e.value).startswith(f"{root / 'meta.json'}: {message}")


def test_an_unprintable_unknown_key_is_named_on_one_line(tmp_path):
    """Reproduction: hypothesis drew the TOML key "\\n"; the error then spanned two lines."""
    from simlab.config import ConfigError, scene_from_dict

    for data in ({"camera": {"\n": 1}}, {"\n": 1}):
        with pytest.raises(ConfigError) as e:
            scene_from_dict(data)
        assert "\n" not in str(e.value) and "'\\n': unknown key" in str(e.value)
