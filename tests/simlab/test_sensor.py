"""The camera pipeline (simlab.sensor, ``[sensor]``) in closed form, and what a render with it writes.

Oracles: the Poisson-Gaussian variance ``x / fw + (rn / fw)^2`` on a flat wall (a constant radiance);
the curves' own inverses; the brightness ratio out / in that a frame's recorded gain must equal; the
``cos^4`` of the angle computed by hand from the pinhole's focal length; the mean of sub-frame renders
made by hand at the sub-frame poses; the bytes a render wrote before the pipeline existed (the frame
codec applied to the renderer's radiance directly); the one-line error contract of ``simlab``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from colonorm.layout import encode_color, frame_files, linearize_color, read_color, response_decode, response_encode
from simlab import c3vd
from simlab.camera_config import make_camera
from simlab.config import SceneConfig, apply_overrides, load_scene, override
from simlab.sensor import Sensor, agc_step, brightness, is_identity
from simlab.sequence import frame_seed, pose_at, same_config, subframe_poses, subframe_seed, subframe_times
from tests.simlab.test_cli import run_error

ROOT = Path(__file__).resolve().parents[2]


def tiny(preset="barrel", frames=2, resolution=(32, 24), spp=1, **sensor):
    cfg = apply_overrides(load_scene(ROOT / "scenes" / f"{preset}.toml"), frames=frames, resolution=resolution, spp=spp)
    return override(cfg, "sensor", **sensor) if sensor else cfg


def flat_sensor(width=160, height=128, **sensor) -> Sensor:
    """A pipeline on a pinhole camera (100 degrees across), every pixel in its field of view."""
    cfg = override(SceneConfig(), "camera", width=width, height=height)
    return Sensor(override(cfg, "sensor", **sensor), make_camera(cfg.camera))


# -- closed form --------------------------------------------------------------------------------------


@pytest.mark.parametrize("level", [0.02, 0.1, 0.4])
def test_noise_variance_on_a_flat_wall_is_poisson_gaussian(level):
    fw, rn = 2000.0, 6.0
    s = flat_sensor(400, 300, full_well_e=fw, read_noise_e=rn)
    out, rec = s.process(np.full((300, 400, 3), level, np.float32), noise_seed=7, previous_gain=1.0)
    want = level / fw + (rn / fw) ** 2
    assert abs(out.mean() - level) < 4 * np.sqrt(want / out.size)  # unbiased
    assert abs(out.var() / want - 1) < 0.05, (out.var(), want)
    again, _ = s.process(np.full((300, 400, 3), level, np.float32), noise_seed=7, previous_gain=1.0)
    other, _ = s.process(np.full((300, 400, 3), level, np.float32), noise_seed=8, previous_gain=1.0)
    assert np.array_equal(out, again) and not np.array_equal(out, other) and rec["noise_seed"] == 7


@pytest.mark.parametrize("curve, params", [("srgb", {}), ("gamma", {"gamma": 2.2}), ("gamma", {"gamma": 1.6}),
                                           ("table", {"table": (0.0, 0.3, 0.55, 0.75, 0.9, 1.0)})])
def test_response_curves_invert(curve, params):
    x = np.linspace(0, 1, 1001)
    y = response_encode(x, curve, **params)
    assert np.all(np.diff(y) > 0) and y[0] == pytest.approx(0) and y[-1] == pytest.approx(1)
    assert np.allclose(response_decode(y, curve, **params), x, atol=1e-12)
    # the 8-bit frame read back: within half a step of the encoded value, mapped through the inverse's slope
    q = np.round(255 * y) / 255
    lin = linearize_color(q, {"curve": curve, **params})
    from scipy.ndimage import maximum_filter1d

    slope = maximum_filter1d(np.gradient(x, y), 15)  # the steepest slope within half a step of each value
    assert np.all(np.abs(lin - x) <= 0.5 / 255 * slope * 1.05 + 1e-6)


def test_recorded_gain_is_the_brightness_ratio_it_applied():
    s = flat_sensor(exposure="auto", agc_target=0.05, agc_time_constant_frames=2.0, agc_gain_min=0.1, agc_gain_max=10.0)
    rng = np.random.default_rng(0)
    gain = s.cfg.gain
    for n, level in enumerate([0.02, 0.03, 0.01, 0.04]):
        radiance = (level * (0.5 + rng.random((128, 160, 3)))).astype(np.float32)
        out, rec = s.process(radiance, noise_seed=n, previous_gain=gain)
        ratio = brightness(out, s.fov, s.cfg) / brightness(radiance, s.fov, s.cfg)
        assert rec["gain"] == pytest.approx(ratio, rel=1e-6)  # float32 raw values
        # the AGC's law: a step of 1 - exp(-1/2) of the way to the wanted gain, in log space
        wanted = 0.05 / rec["brightness"]
        a = 1 - np.exp(-1 / 2.0)
        assert np.log(rec["gain"]) == pytest.approx(np.log(gain) + a * (np.log(wanted) - np.log(gain)))
        gain = rec["gain"]
    # a time constant of 0 reaches the target in the frame; the limits hold
    s0 = dataclasses.replace(s.cfg, agc_time_constant_frames=0.0)
    assert agc_step(1.0, 0.02, s0) == pytest.approx(0.05 / 0.02)
    assert agc_step(1.0, 1e-6, s0) == 10.0 and agc_step(1.0, 0.0, s0) == 10.0 and agc_step(1.0, 5.0, s0) == 0.1


def test_vignetting_on_a_flat_white_wall_is_cos4():
    s = flat_sensor(vignetting="cos4")
    out, _ = s.process(np.full((128, 160, 3), 0.8, np.float32), noise_seed=0, previous_gain=1.0)
    f = 80 / np.tan(np.radians(50))  # 100 degrees across 160 pixels
    v, u = np.mgrid[0:128, 0:160]
    r2 = (u - 79.5) ** 2 + (v - 63.5) ** 2
    cos4 = (f * f / (f * f + r2)) ** 2
    assert np.allclose(out[..., 1], 0.8 * cos4, rtol=1e-6)
    assert out[64, 80, 0] == pytest.approx(0.8, rel=1e-3) and out[0, 0, 0] < 0.8 * 0.2  # dark corners
    p = flat_sensor(vignetting="poly", vignetting_poly=(-0.3, 0.05, 0.0))
    out, _ = p.process(np.full((128, 160, 3), 0.8, np.float32), noise_seed=0, previous_gain=1.0)
    rr = r2 / (0.25 * (160 ** 2 + 128 ** 2))
    assert np.allclose(out[..., 0], 0.8 * (1 - 0.3 * rr + 0.05 * rr ** 2), rtol=1e-6)


def test_light_colour_and_flicker_scale_the_radiance():
    s = flat_sensor(light_rgb=(1.0, 0.8, 0.5), flicker=0.1)
    out, rec = s.process(np.full((128, 160, 3), 0.5, np.float32), noise_seed=3, previous_gain=1.0)
    assert 0.9 <= rec["flicker"] <= 1.1 and rec["flicker"] != 1.0
    assert np.allclose(out[0, 0], 0.5 * rec["flicker"] * np.array([1.0, 0.8, 0.5]))
    factors = {flat_sensor(flicker=0.1).process(np.zeros((128, 160, 3), np.float32), n, 1.0)[1]["flicker"] for n in range(20)}
    assert len(factors) == 20 and all(0.9 <= f <= 1.1 for f in factors)


def test_subframe_poses_are_centred_on_the_frame():
    t = subframe_times(5, 0.5, 4)
    assert t.mean() == pytest.approx(5) and t.min() == pytest.approx(4.8125) and t.max() == pytest.approx(5.1875)
    from scipy.spatial.transform import Rotation

    poses = np.stack([np.eye(4)] * 3)
    for i in range(3):
        poses[i, :3, :3] = Rotation.from_rotvec([0, 0, 0.2 * i]).as_matrix()
        poses[i, :3, 3] = [0, 0, 3.0 * i]
    assert np.allclose(pose_at(poses, 1.0), poses[1])
    half = pose_at(poses, 1.5)
    assert np.allclose(half[:3, 3], [0, 0, 4.5]) and np.allclose(Rotation.from_matrix(half[:3, :3]).as_rotvec(), [0, 0, 0.3])
    assert np.allclose(pose_at(poses, -0.5)[:3, 3], [0, 0, -1.5])  # continued before the first frame


# -- renders --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim():
    """The renderer of ``tiny()`` (the camera pipeline does not change what is rendered)."""
    from simlab.simulation import Simulation

    return Simulation.from_config(tiny())


def test_a_blurred_frame_is_the_mean_of_its_subframe_renders(tiny_sequence, sim):
    cfg = tiny(shutter=0.8, blur_samples=2)
    out = tiny_sequence(cfg)
    poses = sim.trajectory.world_T_cam
    r = sim.renderer
    by_hand = []
    for j, p in enumerate(subframe_poses(poses, 1, 0.8, 2)):
        r.set_pose(p)
        by_hand.append(r.rgb(seed=subframe_seed(cfg.seed, 1, j, 2)))
    mean = np.clip(np.mean(by_hand, axis=0), 0, 1)
    stored = read_color(out / c3vd.frame_name(1, "color"))
    assert np.abs(stored - mean).max() <= 0.5 / 255 + 1e-6
    r.set_pose(poses[1])
    sharp = np.clip(r.rgb(seed=frame_seed(cfg.seed, 1)), 0, 1)
    assert np.abs(stored - sharp).max() > 0.05  # the camera moves during the exposure
    # the ground truth is at the frame's own pose (the mid-exposure pose)
    gt = r.ground_truth()
    back = c3vd.read_frame(out, 1)
    ok = back["depth_valid"] & (gt.depth_mm < 99)
    assert ok.sum() > 100 and np.abs(back["depth_mm"][ok] - gt.depth_mm[ok]).max() < 0.01


def test_the_default_pipeline_writes_the_bytes_written_without_it(tiny_sequence, sim):
    """Oracle: the frame codec on the renderer's own radiance and ground truth, as frames were written before
    the pipeline existed; and sensor.response 'srgb' writes what render.color_encoding 'srgb' wrote, to a code."""
    cfg = tiny()
    assert is_identity(cfg.sensor) and cfg.sensor == SceneConfig().sensor
    out = tiny_sequence(cfg)
    r = sim.renderer
    r.set_pose(sim.trajectory.world_T_cam[0])
    gt = r.ground_truth()
    for enc in ("linear", "srgb"):
        want = frame_files(0, r.rgb(seed=frame_seed(cfg.seed, 0)), gt.depth_mm, gt.normals_cam, gt.occlusion,
                           gt.specular > cfg.render.specular_threshold, enc, cfg.render.quantize)
        if enc == "linear":
            for name, data in want.items():
                assert (out / name).read_bytes() == data, name
            assert not (out / "sensor_frames.jsonl").exists()
            meta = json.loads((out / "meta.json").read_text())
            assert meta["sensor"]["active"] is False and meta["color_encoding"] == "linear"
        else:
            srgb = tiny_sequence(tiny(response="srgb"))
            got = c3vd.read_png(srgb / "0000_color.png").astype(int)
            older = encode_color(r.rgb(seed=frame_seed(cfg.seed, 0)), "srgb").astype(int)
            assert np.abs(got - older).max() <= 1  # the pipeline's curve is float32: a code may round the other way
            assert (got == older).mean() > 0.99
            assert (srgb / "0000_depth.tiff").read_bytes() == want["0000_depth.tiff"]
            assert json.loads((srgb / "meta.json").read_text())["color_encoding"] == "srgb"


def test_an_older_render_without_a_sensor_reads_as_the_identity_pipeline():
    from simlab.sequence import _config_json

    cfg = tiny()
    saved = _config_json(cfg)
    saved.pop("sensor")
    assert same_config(saved, cfg)
    assert not same_config(saved, override(cfg, "sensor", full_well_e=1000.0))
    # simlab dataset compares meta.json's config the same way
    from simlab.dataset import config_json
    from simlab.sequence import with_legacy_sections

    assert with_legacy_sections(saved) == config_json(cfg) != saved
    assert with_legacy_sections(saved) != config_json(override(cfg, "sensor", full_well_e=1000.0))


def test_a_resumed_render_continues_the_gain_chain(tmp_path):
    from simlab.sequence import render_sequence

    cfg = tiny(frames=3, exposure="auto", agc_time_constant_frames=2.0, full_well_e=3000.0, read_noise_e=2.0, response="gamma")
    out = tmp_path / "seq"
    render_sequence(cfg, out, progress=False)
    first = {p.name: p.read_bytes() for p in out.iterdir() if p.name.endswith(".png") or p.name == "sensor_frames.jsonl"}
    recs = [json.loads(line) for line in first["sensor_frames.jsonl"].decode().splitlines()]
    assert [r["frame"] for r in recs] == [0, 1, 2] and len({r["gain"] for r in recs}) == 3
    (out / "0001_color.png").unlink()
    stats = render_sequence(cfg, out, progress=False)
    assert stats.frames_rendered == 1 and stats.frames_resumed == 2
    assert {n: (out / n).read_bytes() for n in first} == first


# -- bad input ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("args, message", [
    (["--sensor.full-well-e", "-5"], "sensor.full_well_e: expected a value >= 0 (0 = no noise), got -5.0"),
    (["--sensor.read-noise-e", "-1"], "sensor.read_noise_e: expected a value >= 0, got -1.0"),
    (["--sensor.read-noise-e", "3"], "sensor.read_noise_e: expected 0 while full_well_e is 0 (no sensor noise), got 3.0"),
    (["--sensor.response", "table", "--sensor.response-table", "0", "0.5", "0.4", "1"],
     "sensor.response_table: expected strictly increasing values (a monotone curve), got (0.0, 0.5, 0.4, 1.0)"),
    (["--sensor.response", "table"], "sensor.response_table: expected at least 2 values for response 'table', got ()"),
    (["--sensor.response-table", "0", "2"], "sensor.response_table: expected values in [0, 1], got (0.0, 2.0)"),
    (["--sensor.response", "log"], "sensor.response: expected one of ('linear', 'srgb', 'gamma', 'table'), got 'log'"),
    (["--sensor.gamma", "0"], "sensor.gamma: expected a value in [0.1, 10], got 0.0"),
    (["--sensor.shutter", "1.5"], "sensor.shutter: expected a fraction in [0, 1], got 1.5"),
    (["--sensor.shutter", "0.5"], "sensor.blur_samples: expected >= 2 sub-frames when shutter > 0, got 1"),
    (["--sensor.blur-samples", "0"], "sensor.blur_samples: expected an integer >= 1, got 0"),
    (["--sensor.exposure", "manual"], "sensor.exposure: expected one of ('fixed', 'auto'), got 'manual'"),
    (["--sensor.gain", "0"], "sensor.gain: expected > 0, got 0.0"),
    (["--sensor.agc-metric", "median"], "sensor.agc_metric: expected one of ('mean', 'percentile'), got 'median'"),
    (["--sensor.agc-percentile", "101"], "sensor.agc_percentile: expected a value in [0, 100], got 101.0"),
    (["--sensor.agc-target", "0"], "sensor.agc_target: expected a value in (0, 1], got 0.0"),
    (["--sensor.agc-time-constant-frames", "-1"], "sensor.agc_time_constant_frames: expected >= 0, got -1.0"),
    (["--sensor.agc-gain-min", "0"], "sensor.agc_gain_min: expected > 0, got 0.0"),
    (["--sensor.agc-gain-max", "0.1"], "sensor.agc_gain_max: expected >= agc_gain_min, got 0.1"),
    (["--sensor.vignetting", "cos3"], "sensor.vignetting: expected one of ('none', 'cos4', 'poly'), got 'cos3'"),
    (["--sensor.vignetting-poly", "-2", "0", "0"],
     "sensor.vignetting_poly: expected a factor > 0 for every radius up to the corners, got (-2.0, 0.0, 0.0)"),
    (["--sensor.light-rgb", "1", "0", "1"], "sensor.light_rgb: expected 3 values in (0, 1], got (1.0, 0.0, 1.0)"),
    (["--sensor.flicker", "1"], "sensor.flicker: expected a value in [0, 1), got 1.0"),
    (["--render.color-encoding", "srgb", "--sensor.response", "gamma"],
     "sensor.response: expected 'linear' or 'srgb' while render.color_encoding is 'srgb' (set the curve in one place), got 'gamma'"),
])
def test_a_bad_sensor_value_is_one_line_naming_the_field(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    err = run_error(["render", "barrel", "--out", str(out), *args], capsys)
    assert err == f"simlab: error: {message}"
    assert not out.exists()


def test_a_bad_sensor_value_in_a_preset_names_the_file(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "scenes" / "barrel.toml").read_text() + "\n[sensor]\nfull_well_e = -1.0\n")
    out = tmp_path / "out"
    err = run_error(["render", str(bad), "--out", str(out)], capsys)
    assert err == "simlab: error: bad.toml: sensor.full_well_e: expected a value >= 0 (0 = no noise), got -1.0"
    assert not out.exists()


def test_help_says_motion_blur_costs_k_renders(capsys, monkeypatch):
    from simlab.cli import main

    monkeypatch.setenv("COLUMNS", "200")
    with pytest.raises(SystemExit):
        main(["render", "barrel", "--help"])
    text = " ".join(capsys.readouterr().out.replace("\u2502", " ").split())
    assert "motion blur costs blur_samples renders a frame" in text and "sensor options" in text
