"""The format layer (:mod:`colonorm.layout`): light to import, written once, and the same for every array module.

Oracles: a fresh interpreter's ``sys.modules`` after the import (what the layer loads, and that
simlab's modules load no torch and colonorm's no Mitsuba); object identity of the names each
package re-exports (one implementation, not two that agree today); the numpy rays against torch's
(float64, the same formula); a pinhole ray by hand; meta.json written by :func:`meta_entries` read
back by the layer's readers; the messages of bad inputs.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import colonorm.layout as layout
from colonorm.layout import (
    DataError,
    OmniCamera,
    PinholeCamera,
    c3vd_camera,
    camera_from_meta,
    frame_name,
    meta_camera,
    meta_color_encoding,
    meta_entries,
    meta_view_types,
    parse_frame_name,
    read_meta,
)

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("torch", "mitsuba", "drjit", "kornia", "cv2", "tifffile", "simlab")


def loaded_after(code: str, names) -> list[str]:
    probe = f"import sys\n{code}\nprint(sorted(m for m in {tuple(names)!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().replace("'", '"'))


def test_importing_the_layer_loads_neither_torch_nor_mitsuba():
    """The layer is numpy only: not torch, not mitsuba/drjit, not even OpenCV or tifffile (the byte
    codecs import those when first called), and nothing of simlab."""
    assert loaded_after("import colonorm.layout", HEAVY) == []
    assert loaded_after("from colonorm.layout import cameras, codecs, meta, poses", HEAVY) == []


def test_simlab_side_loads_no_torch_and_colonorm_side_no_mitsuba():
    simlab_side = "import simlab.c3vd, simlab.camera_config, simlab.config, simlab.sequence, simlab.calibrate"
    assert loaded_after(simlab_side, ("torch", "kornia", "colonorm.data")) == []
    colonorm_side = "import colonorm.layout.cameras, colonorm.data, colonorm.evaluate, colonorm.predict"
    assert loaded_after(colonorm_side, ("mitsuba", "drjit", "simlab")) == []


def test_both_packages_export_the_one_implementation():
    import colonorm.layout.cameras
    import colonorm.data.c3vd as cdata
    import colonorm.files
    import simlab.c3vd as sdata
    import simlab.camera_config
    import simlab.config
    import simlab.trajectory

    for name in ("DEPTH_RANGE_MM", "decode_depth", "decode_normals", "encode_depth", "encode_normals", "format_poses",
                 "parse_poses", "frame_name"):
        assert getattr(sdata, name) is getattr(cdata, name) is getattr(layout, name), name
    for name in ("Camera", "PinholeCamera", "OmniCamera", "AFFINE_CONVENTIONS", "C3VD_AFFINE", "affine_matrix"):
        assert getattr(simlab.camera_config, name) is getattr(colonorm.layout.cameras, name) is getattr(layout, name), name
    assert sdata.png_bytes is layout.png_bytes and sdata.tiff_bytes is colonorm.files.tiff_bytes is layout.tiff_bytes
    assert simlab.config.QUANTIZERS is sdata.QUANTIZERS is layout.QUANTIZERS
    assert simlab.config.COLOR_ENCODINGS is layout.COLOR_ENCODINGS and simlab.config.LIGHT_PROFILES is layout.LIGHT_PROFILES
    assert set(simlab.trajectory.VIEW_TYPES) < set(cdata.VIEW_TYPES) and cdata.VIEW_TYPES is layout.VIEW_TYPES


def test_frame_names_take_the_kind():
    assert frame_name(3, "depth") == "0003_depth.tiff" and frame_name(12, "color") == "0012_color.png"
    assert parse_frame_name("0003_depth.tiff") == (3, "depth", "tiff") and parse_frame_name("0003_depth.tif")[2] == "tif"
    assert parse_frame_name("pose.txt") is None and parse_frame_name("0003_depth.tiff.tmp") is None
    with pytest.raises(ValueError, match=r"kind: expected one of \('color', 'depth'.*got 'depth\.tiff'"):
        frame_name(3, "depth.tiff")  # the extension is the layout's to choose


CAMERAS = [
    PinholeCamera(64, 48, 40.0, 42.0, 31.5, 23.0),
    c3vd_camera(270, 216),
    c3vd_camera(300, 200, affine_convention="c3vd-python-loader"),
]


@pytest.mark.parametrize("cam", CAMERAS, ids=["pinhole", "omni-renderer", "omni-loader-anisotropic"])
def test_rays_are_the_same_for_numpy_and_torch(cam):
    rng = np.random.default_rng(0)
    u, v = rng.uniform(-0.5, cam.width - 0.5, 200), rng.uniform(-0.5, cam.height - 0.5, 200)
    want = np.stack(cam.rays(u, v), axis=-1)
    got = cam.rays(torch.from_numpy(u), torch.from_numpy(v), xp=torch)
    assert all(isinstance(c, torch.Tensor) and c.dtype == torch.float64 for c in got)
    assert np.max(np.abs(torch.stack(got, dim=-1).numpy() - want)) < 1e-12
    assert np.allclose(np.linalg.norm(want, axis=-1), 1.0, atol=1e-12)
    z = torch.from_numpy(want[:, 2])
    assert np.array_equal(cam.in_fov(z).numpy(), cam.valid(want))


def test_pinhole_ray_by_hand():
    cam = CAMERAS[0]
    x, y, z = cam.rays(31.5 + 40.0, 23.0 - 42.0)  # one focal length right, one up
    assert np.allclose([x, y, z], np.array([1.0, -1.0, 1.0]) / math.sqrt(3), atol=1e-15)


@pytest.mark.parametrize("cam", CAMERAS, ids=["pinhole", "omni-renderer", "omni-loader-anisotropic"])
def test_meta_entries_read_back(tmp_path, cam):
    meta = meta_entries(cam, 3, "srgb", ["barrel", "enface", "unknown"], quantize="truncate", normals="flat face")
    (tmp_path / "meta.json").write_text(json.dumps(meta))
    back = read_meta(tmp_path / "meta.json")
    assert meta_camera(back) == cam and camera_from_meta(back["intrinsics"]) == cam
    assert meta_color_encoding(back) == "srgb" and meta_view_types(back, 3) == ("barrel", "enface", "unknown")
    assert back["depth_encoding"].startswith("uint16 floor(") and "flat face normals" in back["normal_encoding"]
    assert meta_view_types({}, 2) == ("unknown", "unknown") and meta_color_encoding({}) == "linear"
    if isinstance(cam, OmniCamera):
        assert back["intrinsics"]["affine_convention"] == cam.affine_convention


def test_meta_errors_name_the_file_and_field(tmp_path):
    p = tmp_path / "meta.json"
    for raw, message in [(b"\xff\xfe", "not UTF-8 text"), (b"{", "not readable JSON"), (b"[1]", "expected a JSON object, got list")]:
        p.write_bytes(raw)
        with pytest.raises(DataError, match=f"^seq/meta.json: {message}"):
            read_meta(p, "seq/meta.json")
    with pytest.raises(DataError, match=r"^meta.json: view_type: expected a list of 2 labels \(one per frame\), got 1"):
        meta_view_types({"view_type": ["barrel"]}, 2)
    with pytest.raises(DataError, match=r"^meta.json: view_type: unknown labels \['side'\]"):
        meta_view_types({"view_type": ["barrel", "side"]}, 2)
    with pytest.raises(DataError, match=r"^x: color_encoding: expected one of linear, srgb, gamma, table, unknown, got 'log'"):
        meta_color_encoding({"color_encoding": "log"}, "x")
    with pytest.raises(DataError, match=r"^meta.json: no 'intrinsics' entry"):
        meta_camera({})
    with pytest.raises(DataError, match=r"^meta.json: unknown camera model 'fisheye'"):
        meta_camera({"intrinsics": {"model": "fisheye"}})
