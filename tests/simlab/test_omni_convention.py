"""simlab's omni camera in both readings of C3VD's affine (c, d, e), against C3VD's own formulas.

Oracles: C3VD's renderer's ray written out from its source (DurrLab/C3VD ``render/Intrinsics.h``:
``glm::mat2(c, d, e, 1)``, GLM fills the columns first; ``render/Render.cu`` ``pixel2Ray``), and its
example loader's ``[[c, d], [e, 1]]``; project(rays(p)) == p; drjit (the Mitsuba sensor) and numpy
give the same rays; the preset that imitates C3VD names the renderer's reading.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from simlab.camera_config import AFFINE_CONVENTIONS, C3VD_AFFINE, C3VD_CENTER, C3VD_POLY, CameraConfig, OmniConfig, make_camera
from simlab.config import ConfigError, load_scene, scene_from_dict

ROOT = Path(__file__).resolve().parents[2]


def renderer_ray(px) -> np.ndarray:
    """C3VD's pixel2Ray: inverse(glm::mat2(c, d, e, 1)) * (px - center), px = (column, row)."""
    c, d, e = C3VD_AFFINE
    stretch = np.array([[c, e], [d, 1.0]])  # columns (c, d) and (e, 1)
    a0, _, a2, a3, a4 = C3VD_POLY
    x, y = np.linalg.solve(stretch, np.subtract(px, C3VD_CENTER))
    rho = math.hypot(x, y)
    r = np.array([x, y, a0 + a2 * rho**2 + a3 * rho**3 + a4 * rho**4])
    return r / np.linalg.norm(r)


def loader_ray(px) -> np.ndarray:
    c, d, e = C3VD_AFFINE
    a0, _, a2, a3, a4 = C3VD_POLY
    x, y = np.linalg.solve([[c, d], [e, 1.0]], np.subtract(px, C3VD_CENTER))
    rho = math.hypot(x, y)
    r = np.array([x, y, a0 + a2 * rho**2 + a3 * rho**3 + a4 * rho**4])
    return r / np.linalg.norm(r)


@pytest.mark.parametrize("px", [(0.0, 540.0), (1349.0, 540.0), (675.0, 1079.0), (150.0, 200.0), (1200.0, 950.0)])
def test_rays_of_both_readings_by_hand(px):
    default = make_camera(CameraConfig(model="omni", width=1350, height=1080))
    assert default.affine_convention == "c3vd-renderer"
    assert np.allclose(np.ravel(default.rays(*px)), renderer_ray(px), atol=1e-12)
    loader = make_camera(CameraConfig(model="omni", width=1350, height=1080, omni=OmniConfig(affine_convention="c3vd-python-loader")))
    assert np.allclose(np.ravel(loader.rays(*px)), loader_ray(px), atol=1e-12)
    assert np.degrees(np.arccos(np.clip(renderer_ray(px) @ loader_ray(px), -1, 1))) < 0.34


@pytest.mark.parametrize("convention", AFFINE_CONVENTIONS)
def test_project_inverts_rays(convention):
    cam = make_camera(CameraConfig(model="omni", width=270, height=216, omni=OmniConfig(affine_convention=convention)))
    d, inside = cam.pixel_rays()
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(float)
    pu, pv, ok = cam.project(d * 9.0)
    assert np.array_equal(ok, inside)
    assert np.max(np.abs(pu[inside] - u[inside])) < 1e-6 and np.max(np.abs(pv[inside] - v[inside])) < 1e-6


@pytest.mark.parametrize("convention", AFFINE_CONVENTIONS)
def test_drjit_rays_equal_numpy_rays(convention):
    """The Mitsuba sensor casts ``camera.rays(u, v, xp=drjit)``: the same reading as the numpy ground truth."""
    import simlab  # noqa: F401  (chooses libLLVM before drjit loads)
    from simlab.backend import mitsuba

    mi = mitsuba()
    import drjit as dr

    cam = make_camera(CameraConfig(model="omni", width=1350, height=1080, omni=OmniConfig(affine_convention=convention)))
    u, v = np.array([10.0, 700.0, 1300.0]), np.array([540.0, 20.0, 1000.0])
    x, y, z = cam.rays(mi.Float(u), mi.Float(v), xp=dr)
    got = np.stack([np.array(x), np.array(y), np.array(z)], -1)
    assert np.allclose(got, np.stack(cam.rays(u, v), -1), atol=1e-5)  # float32


def test_meta_records_the_reading():
    meta = make_camera(CameraConfig(model="omni", width=135, height=108)).to_meta()
    assert meta["affine_convention"] == "c3vd-renderer" and "A = [[c, e], [d, 1]]" in meta["formula"]


def test_c3vd_like_preset_reads_like_c3vds_renderer():
    cfg = load_scene(ROOT / "scenes" / "c3vd_like.toml")
    assert cfg.camera.omni.affine_convention == "c3vd-renderer"
    assert cfg.render.normals == "face" and cfg.render.quantize == "truncate"
    for preset in ("barrel.toml", "enface.toml", "transition.toml"):
        other = load_scene(ROOT / "scenes" / preset)
        assert other.render.normals == "shading" and other.render.quantize == "round"


def test_bad_convention_names_the_field():
    with pytest.raises(ConfigError, match=r"camera.omni.affine_convention: expected one of .*got 'rows'"):
        scene_from_dict({"camera": {"model": "omni", "width": 270, "height": 216, "omni": {"affine_convention": "rows"}}})
    with pytest.raises(ConfigError, match=r"camera.omni.affine_convention: expected one of .*got 'rows'"):  # the old flat key
        scene_from_dict({"camera": {"model": "omni", "width": 270, "height": 216, "omni_affine_convention": "rows"}})
