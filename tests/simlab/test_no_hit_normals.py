"""render.no_hit_normals: what the normal TIFF holds where a ray hits nothing.

Oracles: the codes themselves, hand-computed: the zero vector encodes as round(65535 / 2) = 32768
(floor: 32767), C3VD's renderer's vec3(-1) as 0 on every channel; every pixel that hits is the same
bytes under either setting; every other file of the frame is byte-for-byte the same.
"""

from __future__ import annotations

import simlab  # noqa: F401  (before any drjit/mitsuba import: chooses libLLVM)

import numpy as np
import pytest
import tifffile

from simlab.camera_config import OmniConfig
from simlab.config import ConfigError, apply_overrides, load_preset as preset, override

from colonorm.data import open_sequence


def omni_barrel(**render):
    cfg = apply_overrides(preset("barrel"), frames=1, resolution=(40, 32), spp=1, camera_model="omni")
    cfg = override(cfg, "render", denoise="off", **render)
    return override(cfg, "camera", omni=OmniConfig(max_half_angle_deg=60.0))


@pytest.mark.parametrize("quantize, zero_code", [("round", 32768), ("truncate", 32767)])
def test_no_hit_normals_codes(tiny_sequence, quantize, zero_code):
    default = tiny_sequence(omni_barrel(quantize=quantize))
    c3vd = tiny_sequence(omni_barrel(quantize=quantize, no_hit_normals="c3vd"))
    a = tifffile.imread(default / "0000_normals.tiff")
    b = tifffile.imread(c3vd / "0000_normals.tiff")
    valid = open_sequence(default).read_frame(0).depth_valid | (tifffile.imread(default / "0000_depth.tiff") == 65535)
    miss = ~valid
    assert 50 < miss.sum() < miss.size - 50  # corners outside the 120-degree field of view
    assert np.all(a[miss] == zero_code) and np.all(b[miss] == 0)
    assert np.array_equal(a[valid], b[valid])
    for name in ("0000_depth.tiff", "0000_color.png", "0000_occlusion.png", "0000_specular.png"):
        assert (default / name).read_bytes() == (c3vd / name).read_bytes(), name
    for out in (default, c3vd):  # both read as "no normal"
        frame = open_sequence(out).read_frame(0)
        assert not frame.normals_valid[miss].any() and np.all(frame.normals_cam[miss] == 0)
        assert frame.normals_valid[valid].all()


def test_no_hit_normals_default_and_bad_value():
    assert preset("barrel").render.no_hit_normals == "zero-vector"
    assert preset("c3vd_like").render.no_hit_normals == "c3vd"
    with pytest.raises(ConfigError, match="no_hit_normals"):
        override(preset("barrel"), "render", no_hit_normals="minus-one")
