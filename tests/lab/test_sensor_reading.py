"""colonorm reads what simlab's camera pipeline writes: the colour linearised by the sequence's own curve,
the recorded gain divided out when asked, the settings listed by ``colonorm inspect``.

Oracles: the same scene rendered with the identity pipeline (same seed, so the same radiance) read as
linear values, within the 8-bit quantisation's bound through each curve's slope; the gain each frame's
record holds; the one-line error contract of the format layer.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from colonorm.data.c3vd import open_sequence
from colonorm.data.dataset import FrameTupleDataset, TupleConfig
from colonorm.data.regrid import ViewConfig
from colonorm.data.inspection import inspect_sequence
from colonorm.layout import DataError, linearize_color, meta_response, read_sensor_frames
from simlab.config import apply_overrides, load_scene, override

ROOT = Path(__file__).resolve().parents[2]
SIZE = (32, 24)


def tiny(**sensor):
    cfg = apply_overrides(load_scene(ROOT / "scenes" / "barrel.toml"), frames=3, resolution=SIZE, spp=1)
    return override(cfg, "sensor", **sensor) if sensor else cfg


def target_rgb(folder, **tuples) -> list[np.ndarray]:
    """The ``rgb`` of each tuple (the target frame), (H, W, 3), as the losses and networks see it."""
    ds = FrameTupleDataset([folder], TupleConfig(k=1, view=ViewConfig(resolution=SIZE), ground_truth=False, **tuples))
    return [ds[i]["rgb"].permute(1, 2, 0).numpy() for i in range(len(ds))]


def test_a_gamma_sequence_is_read_as_linear_radiance(tiny_sequence):
    plain = tiny_sequence(tiny())
    gamma = tiny_sequence(tiny(response="gamma", gamma=2.2))
    seq = open_sequence(gamma)
    assert seq.color_encoding == "gamma" and seq.response == {"curve": "gamma", "gamma": 2.2}
    want = target_rgb(plain)
    got = target_rgb(gamma)
    stored = target_rgb(gamma, linearize=False)
    for w, g, s in zip(want, got, stored):
        bound = 0.5 / 255 * 2.2 * np.clip(w, 1e-3, 1) ** (1 - 1 / 2.2) + 0.5 / 255  # both frames' quantisation
        assert np.all(np.abs(g - w) <= bound * 1.05 + 1e-6)
        assert np.abs(s - w).max() > 0.1  # as stored, the values are the curve's, not the radiance
    assert target_rgb(plain, linearize=False)[0].tobytes() == want[0].tobytes()  # a linear sequence: unchanged


def test_gain_normalisation_divides_by_the_recorded_gain(tiny_sequence):
    plain = tiny_sequence(tiny())
    auto = tiny_sequence(tiny(exposure="auto", agc_target=0.05, agc_gain_min=0.1))
    gains = open_sequence(auto).frame_gains()
    recs = read_sensor_frames(auto / "sensor_frames.jsonl", 3)
    assert np.array_equal(gains, [r["gain"] for r in recs]) and len(set(gains)) == 3 and np.all(gains != 1)
    assert np.array_equal(open_sequence(plain).frame_gains(), np.ones(3))
    want = target_rgb(plain)[0]  # the tuple's target is frame 1
    raw = target_rgb(auto)[0]
    norm = target_rgb(auto, gain_normalize=True)[0]
    assert np.allclose(norm * gains[1], raw, rtol=1e-6, atol=1e-7)
    ok = (want < 0.99) & (want * gains[1] < 0.99)  # clipped in neither frame
    assert np.abs(norm[ok] - want[ok]).max() <= (0.5 / 255 / gains[1] + 0.5 / 255) * 1.05
    with pytest.raises(ValueError, match="^gain_normalize: expected linearize on"):
        TupleConfig(gain_normalize=True, linearize=False)
    with pytest.raises(ValueError, match="^unknown_encoding: expected one of linear, srgb, gamma, got 'table'"):
        TupleConfig(unknown_encoding="table")


def test_unknown_encoding_is_read_as_configured():
    rgb = np.array([[[0.5, 0.25, 1.0]]], np.float32)
    assert np.array_equal(linearize_color(rgb, {"curve": "unknown"}), rgb)  # the default: as stored
    assert np.allclose(linearize_color(rgb, {"curve": "unknown"}, "gamma"), rgb.astype(np.float64) ** 2.2)


def test_inspect_lists_the_sensor_settings(tiny_sequence):
    folder = tiny_sequence(tiny(exposure="auto", full_well_e=4000.0, read_noise_e=2.0, vignetting="cos4", response="srgb"))
    rep = inspect_sequence(folder, decode=False)
    line = next(x for x in rep.format().splitlines() if x.startswith("sensor"))
    assert line.startswith("sensor     active: response srgb, auto exposure (mean to 0.35")
    assert "noise (full well 4000 e-, read 2 e-)" in line and "vignetting cos4" in line
    lo, hi = rep.sensor_gain_range
    assert f"recorded gain {lo:.3g}-{hi:.3g}" in line
    assert rep.ok and rep.to_dict()["sensor"]["settings"]["full_well_e"] == 4000.0
    plain = inspect_sequence(tiny_sequence(tiny()), decode=False)
    assert "sensor     off: response linear" in plain.format()


def test_bad_sensor_records_name_the_file_and_field(tmp_path):
    p = tmp_path / "sensor_frames.jsonl"
    p.write_text('{"frame": 0, "gain": 1.0}\n{"frame": 1, "gain": -2}\n')
    with pytest.raises(DataError, match=r"^s.jsonl: line 2: gain: expected a number > 0, got -2$"):
        read_sensor_frames(p, 2, "s.jsonl")
    p.write_text('{"frame": 0, "gain": 1.0}\n')
    with pytest.raises(DataError, match=r"^s.jsonl: no record of frame 1 \(1 of 2 frames missing\)$"):
        read_sensor_frames(p, 2, "s.jsonl")
    with pytest.raises(DataError, match=r"^m: sensor.response.gamma: expected a number > 0 for color_encoding 'gamma', got None$"):
        meta_response({"color_encoding": "gamma"}, "m")
    with pytest.raises(DataError, match=r"^m: sensor.response.table: expected a strictly increasing list"):
        meta_response({"color_encoding": "table", "sensor": {"response": {"table": [0.0, 0.6, 0.5]}}}, "m")
    assert meta_response(json.loads('{"color_encoding": "srgb"}')) == {"curve": "srgb"}
