"""simlab's camera config: the nested ``[camera.omni]`` section and the flat layout it replaced.

Oracles: a TOML preset and a meta.json config written in the flat layout (``omni_*`` keys and
``max_half_angle_deg`` in ``[camera]``, as the c3vd_like preset and simlab's meta.json had them) read
as the same config as today's nested one; the flat dict of a pinhole config written out by hand as
simlab's ``to_dict`` gave it before the nesting; the same camera built by hand from the calibration.
"""

import math

import pytest

from colonorm.layout.cameras import C3VD_AFFINE, C3VD_CENTER, C3VD_POLY, OmniCamera
from simlab.camera_config import LEGACY_CAMERA_KEYS, CameraConfig, OmniConfig, legacy_camera_dict, make_camera, upgrade_camera_dict
from simlab.config import SCENES, ConfigError, load_preset, load_scene, override, scene_from_dict, to_dict

# the [camera] section of scenes/c3vd_like.toml before [camera.omni] existed
OLD_C3VD_LIKE_CAMERA = '''
[camera]
model = "omni"
width = 1350
height = 1080
max_half_angle_deg = 80.0
# C3VD's ground-truth renderer reads the affine (c, d, e) as glm::mat2(c, d, e, 1) = [[c, e], [d, 1]]
omni_affine_convention = "c3vd-renderer"
'''

# simlab.config.to_dict(SceneConfig())["camera"] before the nesting (a pinhole camera)
OLD_PINHOLE_DICT = {
    "model": "pinhole", "width": 320, "height": 256, "fov_deg": 100.0, "fx": None, "fy": None, "cx": None, "cy": None,
    "omni_calib_size": [1350, 1080], "omni_center": [678.544839263292, 542.975887548343],
    "omni_poly": [769.243600037458, 0.0, -0.000812770624150226, 6.25674244578925e-07, -1.1966218214428e-09],
    "omni_affine": [0.99998688224999, 0.00288273829525059, -0.00296316513429569],
    "omni_affine_convention": "c3vd-renderer", "max_half_angle_deg": 80.0,
}


def test_an_old_flat_preset_reads_as_the_nested_one(tmp_path):
    text = (SCENES / "c3vd_like.toml").read_text()
    start = text.index("[camera]\n")
    end = text.index("[trajectory]")
    old = tmp_path / "c3vd_like.toml"
    old.write_text(text[:start] + OLD_C3VD_LIKE_CAMERA.lstrip() + "\n" + text[end:])
    assert "[camera.omni]" not in old.read_text() and "omni_affine_convention" in old.read_text()
    assert load_scene(old) == load_preset("c3vd_like")


def test_an_old_meta_json_config_reads_and_writes_back_flat():
    new = to_dict(load_preset("c3vd_like"))
    flat = {**new, "camera": legacy_camera_dict(new["camera"])}
    assert set(flat["camera"]) >= set(LEGACY_CAMERA_KEYS) and "omni" not in flat["camera"]
    assert scene_from_dict(flat) == load_preset("c3vd_like")
    assert legacy_camera_dict(to_dict(CameraConfig())) == OLD_PINHOLE_DICT
    assert upgrade_camera_dict(OLD_PINHOLE_DICT) == to_dict(CameraConfig())


def test_the_omni_section_builds_the_calibrated_camera():
    cfg = CameraConfig(model="omni", width=270, height=216, omni=OmniConfig(max_half_angle_deg=60.0))
    by_hand = OmniCamera(1350, 1080, *C3VD_CENTER, C3VD_POLY, C3VD_AFFINE, math.radians(60.0)).resized(270, 216)
    assert make_camera(cfg) == by_hand
    old = override(override(load_preset("barrel"), "camera", model="omni", width=270, height=216), "camera", max_half_angle_deg=60.0)
    assert old.camera == cfg  # override takes the old flat names too


@pytest.mark.parametrize("camera, message", [
    ({"omni_poly": [700.0, 0.0], "omni": {"poly": [700.0, 0.0]}}, r"camera\.omni_poly and omni\.poly: the same setting given twice"),
    ({"omni": {"polynomial": [1.0]}}, r"camera\.omni\.polynomial: unknown key \(known keys: calib_size, center, poly"),
    ({"omni": 3}, r"camera\.omni: expected a table, got 3"),
    ({"model": "omni", "omni": {"poly": [-1.0, 0.0]}}, r"camera\.omni\.poly: expected >= 2 coefficients with a0 > 0"),
])
def test_bad_omni_sections_name_the_field(camera, message):
    with pytest.raises(ConfigError, match=message):
        scene_from_dict({"camera": camera})


@pytest.mark.parametrize("name", ["barrel", "c3vd_like"])
def test_an_old_sequences_config_is_the_same_config_for_resume_and_the_dataset(name):
    """Oracle: the config as meta.json recorded it before the nesting (camera flat) compares equal to the
    config now, for ``simlab render``'s resume and ``simlab dataset``'s keep-or-render decision."""
    from simlab.dataset import config_json
    from simlab.sequence import same_config, with_legacy_sections

    cfg = load_preset(name)
    old = config_json(cfg)
    old["camera"] = legacy_camera_dict(old["camera"])
    assert "omni" not in old["camera"] and old["camera"]["omni_poly"] == list(cfg.camera.omni.poly)
    assert with_legacy_sections(old) == config_json(cfg) and same_config(old, cfg)
    changed = {**old, "camera": {**old["camera"], "omni_affine_convention": "c3vd-python-loader"}}
    assert same_config(changed, cfg) == (cfg.camera.model == "pinhole")  # a pinhole camera ignores the omni section
