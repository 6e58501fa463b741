"""RGB denoising (``render.denoise = 'oidn'``): closer to a high-spp render than the raw low-spp
image, guides that match hand-computed albedo and normals, ground truth untouched, the config field
validated, a missing pyoidn named, and meta.json recording the choice."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from simlab.camera_config import CameraConfig, make_camera
from simlab.config import ConfigError, LightConfig, MaterialConfig, RenderConfig, apply_overrides, load_scene, override
from simlab.render import Renderer, denoise_oidn
from simlab.scene import Surface
from simlab.sequence import render_sequence
from simlab.shapes import cylinder, plane

ROOT = Path(__file__).resolve().parents[2]
CAM = make_camera(CameraConfig(model="pinhole", width=64, height=48, fov_deg=100.0))
TEXTURED = MaterialConfig()  # mucus over vessels: detail a blind denoiser would smear
LIGHT = LightConfig(intensity=1000.0)
TUBE = cylinder(8.0, n_around=128, n_along=100)  # seen from its axis: interreflections, hence path-tracing noise
WALL = plane(12.0, half_size_mm=100.0)  # small enough for a quick vessel texture, large enough for the omni view


def psnr(img, ref):
    x, y = np.clip(img, 0, 1), np.clip(ref, 0, 1)
    return float(10 * np.log10(1.0 / np.mean((x - y) ** 2)))


def test_denoised_low_spp_is_closer_to_the_reference():
    r = Renderer(TUBE, CAM, TEXTURED, LIGHT, RenderConfig(spp=2, denoise="oidn"))
    r.set_pose(np.eye(4))
    ref = np.mean([r.rgb(seed=100 + k, spp=256, denoise="off") for k in range(2)], axis=0)  # 512 spp
    raw = r.rgb(seed=1, spp=2, denoise="off")
    den = r.rgb(seed=1)  # the config's: 2 spp, denoised
    assert den.shape == raw.shape == (48, 64, 3) and den.dtype == np.float32 and den.min() >= 0
    gain = psnr(den, ref) - psnr(raw, ref)
    assert gain > 6.0, (psnr(raw, ref), psnr(den, ref))  # about 13 dB here
    # the denoised image is also closer than a plain render at 8x the samples (by about 4.5 dB here)
    assert psnr(den, ref) > psnr(r.rgb(seed=1, spp=16, denoise="off"), ref) + 1.0
    # and keeps the brightness (the light-field model fits absolute radiance)
    assert abs(den.mean() / ref.mean() - 1) < 0.01
    # the guides matter on this textured wall: colour-only denoising is further from the reference (by about 1.7 dB)
    assert psnr(den, ref) > psnr(denoise_oidn(raw), ref) + 0.5


def test_guides_are_the_albedo_and_camera_frame_normals():
    """A uniform diffuse plane z = 30 seen by a camera pitched by angle a: albedo = its reflectance,
    normals = R^T (0, 0, -1) = (0, -sin a, -cos a) in the camera frame, also when the mesh's winding
    (hence Mitsuba's normal) points away from the camera."""
    grey = MaterialConfig(model="diffuse", albedo=(0.5, 0.25, 0.125), vessel_density=0.0)
    a = 0.4
    pose = np.eye(4)
    pose[:3, :3] = [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]
    front = plane(30.0)
    back = Surface(front.vertices, front.faces[:, ::-1].copy(), front.uv, front.uv_scale_mm)
    for surface in (front, back):
        r = Renderer(surface, CAM, grey, LightConfig(), RenderConfig(spp=2))
        r.set_pose(pose)
        albedo, normals = r.aux(seed=3)
        assert np.allclose(albedo, [0.5, 0.25, 0.125], atol=1e-5)
        assert np.allclose(normals, [0.0, -np.sin(a), -np.cos(a)], atol=1e-5)
    # the camera looks away from the plane: nothing is hit, both guides are 0
    r.set_pose(np.diag([1.0, -1.0, -1.0, 1.0]))
    albedo, normals = r.aux(seed=3)
    assert not albedo.any() and not normals.any()


def test_guides_sample_the_same_film_positions_as_the_image():
    """At 1 spp a pixel on a plane's edge is lit in the image exactly where its albedo is non-zero
    (same seed); another seed moves the samples."""
    grey = MaterialConfig(model="diffuse", albedo=(0.5, 0.5, 0.5), vessel_density=0.0)
    r = Renderer(plane(30.0, half_size_mm=10.3), CAM, grey, LightConfig(), RenderConfig(spp=1, max_depth=2))
    r.set_pose(np.eye(4))
    lit = r.rgb(seed=1, denoise="off")[..., 0] > 0
    assert 100 < lit.sum() < lit.size - 100
    assert np.array_equal(lit, r.aux(seed=1)[0][..., 0] > 0)
    assert (lit != (r.aux(seed=11)[0][..., 0] > 0)).sum() > 5


def test_ground_truth_is_never_denoised():
    cfgs = [RenderConfig(spp=2, denoise=d) for d in ("off", "oidn")]
    rs = [Renderer(TUBE, CAM, TEXTURED, LIGHT, c) for c in cfgs]
    gts, rgbs = [], []
    for r in rs:
        r.set_pose(np.eye(4))
        before = r.ground_truth()
        rgbs.append(r.rgb(seed=5))
        gts.append((before, r.ground_truth()))
    fields = ("depth_mm", "normals_cam", "face_id", "occlusion", "specular", "valid")
    for a, b in [(gts[0][0], gts[1][0]), (gts[0][0], gts[0][1]), (gts[1][0], gts[1][1])]:
        for name in fields:
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(rgbs[0], rgbs[1])  # the RGB image did change
    assert np.array_equal(rgbs[0], rs[1].rgb(seed=5, denoise="off"))  # and 'off' is today's image, bit for bit


def test_field_of_view_stays_black_when_denoised():
    omni = make_camera(CameraConfig(model="omni", width=135, height=108))
    r = Renderer(WALL, omni, TEXTURED, LIGHT, RenderConfig(spp=2, denoise="oidn"))
    r.set_pose(np.eye(4))
    _, inside = omni.pixel_rays()
    assert (~inside).sum() > 100
    img = r.rgb(seed=2)
    assert not img[~inside].any() and img[inside].mean() > 0.05


@pytest.mark.parametrize("section_text, message", [
    ("denoise = 'yes'", "render.denoise: expected one of ('off', 'oidn'), got 'yes'"),
    ("denoise = true", "render.denoise: expected a string, got True"),
    ("denoise_quality = 'best'", "render.denoise_quality: expected one of ('high', 'balanced', 'fast'), got 'best'"),
])
def test_config_field_validates(tmp_path, section_text, message):
    (tmp_path / "p.toml").write_text(f"name = 'p'\n[render]\nspp = 2\n{section_text}\n")
    with pytest.raises(ConfigError) as e:
        load_scene(tmp_path / "p.toml")
    assert str(e.value) == f"p.toml: {message}"


def test_rgb_rejects_an_unknown_denoiser():
    with pytest.raises(ValueError, match=r"^denoise: expected one of \('off', 'oidn'\), got 'on'$"):
        Renderer(WALL, CAM, TEXTURED, LIGHT, RenderConfig(spp=1)).rgb(denoise="on")


def test_missing_pyoidn_names_the_field(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyoidn", None)  # `import pyoidn` now raises ImportError
    with pytest.raises(ConfigError, match=r"^render\.denoise: 'oidn' needs the pyoidn package"):
        Renderer(WALL, CAM, TEXTURED, LIGHT, RenderConfig(spp=1, denoise="oidn"))
    r = Renderer(WALL, CAM, TEXTURED, LIGHT, RenderConfig(spp=1))  # off: pyoidn is not needed
    r.set_pose(np.eye(4))
    assert r.rgb(seed=1).mean() > 0
    with pytest.raises(ConfigError, match=r"^render\.denoise: "):
        r.rgb(seed=1, denoise="oidn")


def test_meta_json_records_the_choice_and_ground_truth_files_match(tmp_path):
    base = apply_overrides(load_scene(ROOT / "scenes" / "barrel.toml"), frames=2, resolution=(40, 32), spp=2)
    outs = {}
    for mode in ("off", "oidn"):
        outs[mode] = tmp_path / mode
        render_sequence(override(base, "render", denoise=mode, denoise_quality="fast"), outs[mode], progress=False)
        meta = json.loads((outs[mode] / "meta.json").read_text())
        assert meta["config"]["render"]["denoise"] == mode
        assert meta["config"]["render"]["denoise_quality"] == "fast"
    for i in range(2):
        for suffix in ("depth.tiff", "normals.tiff", "occlusion.png", "specular.png"):
            name = f"{i:04d}_{suffix}"
            assert (outs["off"] / name).read_bytes() == (outs["oidn"] / name).read_bytes(), name
        assert (outs["off"] / f"{i:04d}_color.png").read_bytes() != (outs["oidn"] / f"{i:04d}_color.png").read_bytes()


def test_presets_follow_the_measured_default():
    """Every scenes/*.toml renders as benchmarks/denoise.py decided (its denoise.json)."""
    decision = json.loads((ROOT / "benchmarks" / "results" / "denoise.json").read_text())["decision"]
    for path in sorted((ROOT / "scenes").glob("*.toml")):
        r = load_scene(path).render
        assert r.denoise == decision["denoise"], path.name
        if decision["denoise"] == "oidn":
            assert (r.spp, r.denoise_quality) == (decision["spp"], decision["denoise_quality"]), path.name
