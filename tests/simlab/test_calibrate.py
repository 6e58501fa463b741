"""Light calibration recovers the mu and intensity a scene was rendered with.

Oracles: the light a target was rendered with (path-traced with ``Renderer.rgb`` or written by
``simlab render``, never the differentiable renderer itself), starting >= 1 away in mu; the
saturation mask on a hand-made image; one-line errors naming the bad input.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from simlab.calibrate import CalibrationConfig, CalibrationError, calibrate_light, saturation_weight, scaled_camera_config
from simlab.camera_config import CameraConfig, make_camera
from simlab.cli import main
from simlab.config import LightConfig, MaterialConfig, RenderConfig, load_scene
from simlab.render import Renderer
from simlab.shapes import cylinder
from tests.simlab.test_cli import run_error

ROOT = Path(__file__).resolve().parents[2]

TINY = """
name = "tiny"
seed = 2
[colon]
segment = "ascending"
length_mm = 70.0
n_bends = 1
n_sessile_polyps = 1
n_pedunculated_polyps = 0
[material]
model = "diffuse"
[light]
profile = "{profile}"
mu = {mu}
intensity = {intensity}
[camera]
model = "pinhole"
width = 128
height = 96
fov_deg = 100.0
[trajectory]
kind = "barrel"
n_frames = 2
start_mm = 15.0
[render]
spp = 8
max_depth = 2
"""




@pytest.fixture(scope="module")
def tiny_sequence(tmp_path_factory):
    """A rendered sequence: textured diffuse colon, exp profile mu 2.8, bright enough to saturate."""
    root = tmp_path_factory.mktemp("calib")
    preset = root / "tiny.toml"
    preset.write_text(TINY.format(profile="exp", mu=2.8, intensity=6000.0))
    seq = root / "seq"
    main(["render", str(preset), "--out", str(seq), "--no-progress"])
    return seq


def test_saturation_weight_drops_clipped_and_invalid_pixels():
    img = np.full((2, 3, 3), 0.5, dtype=np.float32)
    img[0, 0, 1] = 1.0  # one clipped channel is enough
    img[1, 2] = 0.98
    valid = np.ones((2, 3), bool)
    valid[1, 0] = False
    w, n_sat = saturation_weight(img, valid, 0.98)
    assert w.tolist() == [[0, 1, 1], [0, 1, 0]]
    assert n_sat == 2


def test_scaled_camera_config_keeps_the_rays():
    cam = CameraConfig(model="pinhole", width=128, height=96, fx=70.0, cx=60.0, cy=50.0)
    small = make_camera(scaled_camera_config(cam, 2))
    big = make_camera(cam)
    # the centre of low-res pixel (u, v) is the centre of the 2x2 block (2u + 0.5, 2v + 0.5)
    d_small = np.stack(small.rays(np.array([3.0]), np.array([5.0])))
    d_big = np.stack(big.rays(np.array([6.5]), np.array([10.5])))
    np.testing.assert_allclose(d_small, d_big, atol=1e-12)
    with pytest.raises(CalibrationError, match="downscale: expected a factor that divides the 128x96 frames, got 5"):
        scaled_camera_config(cam, 5)


def test_calibrate_light_recovers_mu_and_intensity_on_cylinder():
    """Target path-traced (another seed, more spp) with some pixels clipped at 1; start 1.5 below mu."""
    cam = make_camera(CameraConfig(model="pinhole", width=64, height=48, fov_deg=100.0))
    mat = MaterialConfig(model="diffuse", albedo=(0.5, 0.5, 0.5), vessel_density=0.0)
    true = LightConfig(mu=2.5, intensity=14000.0)
    r = Renderer(cylinder(20.0, z_min_mm=-40.0, z_max_mm=300.0, n_around=192, n_along=120), cam, mat, true,
                 RenderConfig(spp=16, max_depth=2))
    pose = trimesh.transformations.rotation_matrix(math.radians(20.0), [0, 1, 0])
    pose[:3, 3] = [-6.0, 2.0, 0.0]
    r.set_pose(pose)
    raw = r.rgb(seed=99, spp=16)
    assert (raw.max(-1) > 1.0).mean() > 0.02  # some pixels are clipped in the target
    res = calibrate_light(r, pose[None], np.clip(raw, 0.0, 1.0)[None], config=CalibrationConfig(init_mu=1.0, spp=2))
    assert res.n_saturated > 0
    print(f"cylinder: mu {res.mu:.4f}, intensity {res.intensity:.1f}, {res.seconds:.1f} s, {1000 * res.seconds_per_iteration:.0f} ms/it, saturated {res.n_saturated}")
    assert abs(res.mu - 2.5) < 0.05, res.mu
    assert abs(res.intensity / 14000.0 - 1.0) < 0.02, res.intensity
    assert abs(res.init_mu - 2.5) >= 1.0 and res.history["loss"][-1] < 0.1 * res.history["loss"][0]
    assert r.light.mu == 2.5 and len(res.history["mu"]) == 150


def test_cli_calibrate_recovers_light_of_rendered_sequence(tiny_sequence, tmp_path, capsys):
    out = tmp_path / "cal"
    main(["calibrate", str(tiny_sequence), "--out", str(out), "--init-mu", "1.5", "--downscale", "2", "--spp", "2", "--no-progress"])
    data = json.loads((out / "calibration.json").read_text())
    assert abs(data["mu"] - 2.8) < 0.05, data["mu"]
    assert abs(data["intensity"] / 6000.0 - 1.0) < 0.02, data["intensity"]
    assert data["source"]["true_light"] == {"mu": 2.8, "intensity": 6000.0, "profile": "exp"}
    assert data["source"]["resolution"] == [64, 48] and data["n_saturated"] > 0
    assert abs(data["error"]["mu"]) < 0.05 and len(data["history"]["mu"]) == data["config"]["iterations"]
    assert (out / "calibration.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    assert printed.startswith(f"mu = {data['mu']:.4f}, intensity = ") and "vs meta.json: mu" in printed
    err = run_error(["calibrate", str(tiny_sequence), "--out", str(out), "--no-progress"], capsys)
    assert "holds an earlier calibration; pass --overwrite" in err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--frames", "7"], "frames: expected indices in [0, 1] (pose.txt has 2 lines), got 7"),
        (["--iterations", "0"], "iterations: expected an integer >= 1, got 0"),
        (["--init-mu", "-1"], "init_mu: expected a finite value >= 0, got -1.0"),
        (["--downscale", "5"], "downscale: expected a factor that divides the 128x96 frames, got 5"),
        (["--saturation", "1.5"], "saturation: expected a value in (0, 1], got 1.5"),
    ],
)
def test_cli_calibrate_bad_options(tiny_sequence, tmp_path, capsys, args, message):
    out = tmp_path / "cal"
    err = run_error(["calibrate", str(tiny_sequence), "--out", str(out), "--no-progress", *args], capsys)
    assert message in err
    assert not (out / "calibration.json").exists()


def test_cli_calibrate_bad_sequence(tmp_path, capsys):
    err = run_error(["calibrate", str(tmp_path / "nope"), "--out", str(tmp_path / "o")], capsys)
    assert "is not a folder" in err
    (tmp_path / "empty").mkdir()
    err = run_error(["calibrate", str(tmp_path / "empty"), "--out", str(tmp_path / "o")], capsys)
    assert "has no meta.json (expected a folder written by `simlab render`)" in err
    (tmp_path / "empty" / "meta.json").write_text("{not json")
    err = run_error(["calibrate", str(tmp_path / "empty"), "--out", str(tmp_path / "o")], capsys)
    assert "meta.json: not readable JSON" in err


def test_cli_calibrate_missing_frame(tiny_sequence, tmp_path, capsys):
    import shutil

    seq = tmp_path / "seq"
    shutil.copytree(tiny_sequence, seq)
    (seq / "0001_color.png").unlink()
    err = run_error(["calibrate", str(seq), "--out", str(tmp_path / "o"), "--frames", "0", "1"], capsys)
    assert "frames: 0001_color.png is missing" in err


@pytest.mark.slow
def test_cli_calibrate_barrel_preset(tmp_path, capsys):
    """The barrel preset as it is (textured mucus, interreflections, 8-bit frames), two frames at 80x64."""
    seq = tmp_path / "seq"
    main(["render", str(ROOT / "scenes" / "barrel.toml"), "--out", str(seq), "--frames", "2", "--resolution", "80", "64", "--no-progress"])
    out = tmp_path / "cal"
    main(["calibrate", str(seq), "--out", str(out), "--frames", "0", "1", "--init-mu", "3.2", "--no-progress"])
    data = json.loads((out / "calibration.json").read_text())
    truth = load_scene(ROOT / "scenes" / "barrel.toml").light  # the preset's own light, whatever it is
    assert abs(data["mu"] - truth.mu) < 0.05 and abs(data["intensity"] / truth.intensity - 1.0) < 0.02, \
        (data["mu"], data["intensity"], truth)
    assert abs(3.2 - truth.mu) > 0.5, "the fit must start away from the truth for the check to mean anything"


@pytest.mark.slow
def test_unmasked_saturation_biases_the_fit(monkeypatch):
    """The same cylinder fit without the saturation mask misses the intensity by > 2 % (the mask matters)."""
    import simlab.calibrate as calib

    cam = make_camera(CameraConfig(model="pinhole", width=64, height=48, fov_deg=100.0))
    mat = MaterialConfig(model="diffuse", albedo=(0.5, 0.5, 0.5), vessel_density=0.0)
    r = Renderer(cylinder(20.0, z_min_mm=-40.0, z_max_mm=300.0, n_around=192, n_along=120), cam, mat,
                 LightConfig(mu=2.5, intensity=14000.0), RenderConfig(spp=16, max_depth=2))
    pose = trimesh.transformations.rotation_matrix(math.radians(20.0), [0, 1, 0])
    pose[:3, 3] = [-6.0, 2.0, 0.0]
    r.set_pose(pose)
    target = np.clip(r.rgb(seed=99, spp=16), 0.0, 1.0)[None]
    keep_all = calib.saturation_weight
    monkeypatch.setattr(calib, "saturation_weight", lambda t, v, th: keep_all(t, v, 2.0))
    res = calib.calibrate_light(r, pose[None], target, config=CalibrationConfig(init_mu=1.0, spp=2))
    assert abs(res.intensity / 14000.0 - 1.0) > 0.02
