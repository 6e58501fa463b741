"""A scene of many shapes: bubbles, fluid and the mucus film, checked against closed forms and the colon-only scene.

Oracles: the z-depth and normal of a ray-sphere intersection computed here (a bubble is an exact sphere);
the plane of a pool (every fluid pixel's depth is the ray's intersection with the horizontal plane at the
pool's level, computed here from the wall's vertices); the colon-only render of the same config (tissue
pixels keep its depth and face ids, other shapes lie in front of it); the SHA-256 of frames rendered
before shapes existed (same bytes with the new sections off); the one-line error contract of ``simlab``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import platform
from pathlib import Path

import numpy as np
import pytest

from simlab.camera_config import CameraConfig, make_camera
from simlab.config import LightConfig, MaterialConfig, RenderConfig, apply_overrides, load_preset, override
from simlab.objects import OBJECT_IDS, gravity
from simlab.render import Renderer
from simlab.scene import Shape, Sphere, tissue_shape
from simlab.shapes import plane
from simlab.simulation import Simulation
from tests.simlab.test_cli import run_error

DIFFUSE = MaterialConfig(model="diffuse", albedo=(0.5, 0.5, 0.5), vessel_density=0.0)
GT_ONLY = RenderConfig(spp=1, max_depth=2)
CAMERA = make_camera(CameraConfig(model="pinhole", width=32, height=24, fov_deg=90.0))


def tiny(preset: str = "barrel", **sections) -> object:
    """The preset at 32x24, 1 spp, 2 frames, no denoiser, with ``sections`` ({name: {field: value}}) overridden; at
    seed scheme 1, the colons and camera paths these checks were written for (a pool and bubbles in view)."""
    cfg = override(apply_overrides(load_preset(preset), frames=2, resolution=(32, 24), spp=1), "render", denoise="off")
    cfg = dataclasses.replace(cfg, seed_scheme=1)
    for name, fields in sections.items():
        cfg = override(cfg, name, **fields)
    return cfg


def test_a_bubbles_depth_and_normals_are_the_spheres():
    centre, radius = np.array([3.0, -2.0, 40.0]), 12.0
    bubble = Shape("bubble", Sphere(tuple(centre), radius), {"type": "thindielectric", "int_ior": 1.33}, 3, False)
    r = Renderer([tissue_shape(plane(200.0), DIFFUSE, 0), bubble], CAMERA, DIFFUSE, LightConfig(), GT_ONLY)
    r.set_pose(np.eye(4))
    gt = r.ground_truth()
    d = CAMERA.pixel_rays()[0].reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    a, b, c = np.sum(d * d, 1), -d @ centre, centre @ centre - radius**2  # |t d - centre|^2 = r^2
    disc = b * b - a * c
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    hit = (disc > 0.05 * radius**2).reshape(24, 32)  # clearly inside the silhouette
    miss = (disc < -0.05 * radius**2).reshape(24, 32)
    z = (t * d[:, 2]).reshape(24, 32)
    n = (t[:, None] * d - centre) / radius
    assert hit.sum() > 50 and miss.sum() > 50
    assert np.all(gt.object_id[hit] == 3) and np.all(gt.object_id[miss] == 1)
    assert np.max(np.abs(gt.depth_mm[hit] - z[hit])) < 1e-3
    assert np.max(np.abs(gt.normals_cam[hit] - n.reshape(24, 32, 3)[hit])) < 1e-3
    assert np.all(gt.face_id[hit] == -1) and np.all(gt.face_id[miss] >= 0)  # face ids are the colon's
    assert not gt.tissue[hit].any() and gt.tissue[miss].all()
    assert np.max(np.abs(gt.depth_mm[miss] - 200.0)) < 1e-2  # the plane z = 200 behind (z-depth)


def test_a_pools_depth_is_its_horizontal_plane():
    cfg = tiny(fluid={"fill_mm": 5.0, "segments": (0.0, 0.35)})
    sim = Simulation.from_config(cfg)
    colon, poses = sim.colon, sim.trajectory.world_T_cam
    down = gravity(poses)
    n_rings, cols = len(colon.arclength), cfg.colon.n_around + 1
    wall = colon.vertices[: n_rings * cols].reshape(n_rings, cols, 3)
    in_pool = colon.arclength <= 0.35 * colon.arclength[-1]
    level = float((wall[in_pool] @ down).max()) - 5.0  # the pool's surface: p . down = level
    r = sim.renderer
    seen = 0
    for pose in poses:
        r.set_pose(pose)
        gt = r.ground_truth()
        fluid = gt.object_id == OBJECT_IDS["fluid"]
        seen += fluid.sum()
        d_cam = sim.camera.pixel_rays()[0][fluid]
        d_world = d_cam @ pose[:3, :3].T
        t = (level - pose[:3, 3] @ down) / (d_world @ down)
        assert np.max(np.abs(gt.depth_mm[fluid] - t * d_cam[:, 2])) < 1e-3 * np.max(t * d_cam[:, 2]) + 1e-3
        assert np.allclose(gt.normals_cam[fluid], pose[:3, :3].T @ -down, atol=1e-4)
    assert seen > 20, "the pool is not in view: the test checks nothing"


def test_tissue_pixels_keep_the_colon_only_depth_and_other_shapes_lie_in_front():
    extra = tiny(fluid={"fill_mm": 5.0, "segments": (0.0, 0.35)}, bubbles={"count": 60, "radius_mm": (1.0, 3.0)})
    plain = Simulation.from_config(tiny())
    sim = Simulation.from_config(extra)
    assert [s.name for s in sim.shapes][:2] == ["surface", "fluid"] and len(sim.shapes) > 3
    counts = np.zeros(4, dtype=int)
    for pose in sim.trajectory.world_T_cam:
        plain.renderer.set_pose(pose)
        sim.renderer.set_pose(pose)
        a, b = plain.renderer.ground_truth(), sim.renderer.ground_truth()
        counts += np.bincount(b.object_id.ravel(), minlength=4)
        colon = b.object_id == 1
        assert np.array_equal(colon, b.tissue) and np.array_equal(b.valid, b.object_id > 0)
        assert np.max(np.abs(a.depth_mm[colon] - b.depth_mm[colon]), initial=0) < 1e-4
        assert np.array_equal(a.face_id[colon], b.face_id[colon]) and np.all(b.face_id[~colon] == -1)
        other = b.object_id > 1
        assert np.all(b.depth_mm[other] <= a.depth_mm[other] + 1e-4)
    assert counts[1] > 0 and counts[2] > 0 and counts[3] > 0, f"object ids seen: {counts}"


def test_a_varying_film_only_weakens_the_specular():
    uniform = Simulation.from_config(tiny())
    varied = Simulation.from_config(tiny(mucus={"film_variation": 1.0, "scale_mm": 3.0}))
    pose = uniform.trajectory.world_T_cam[0]
    uniform.renderer.set_pose(pose)
    varied.renderer.set_pose(pose)
    a, b = uniform.renderer.ground_truth(), varied.renderer.ground_truth()
    assert np.array_equal(a.depth_mm, b.depth_mm) and np.array_equal(a.object_id, b.object_id)
    lit = a.specular > 1e-3
    assert lit.sum() > 20
    assert np.all(b.specular[lit] <= a.specular[lit] * (1 + 1e-4) + 1e-6)
    assert np.mean(b.specular[lit]) < 0.9 * np.mean(a.specular[lit])


# SHA-256 of frame 0 of `simlab render barrel --frames 1 --resolution 32 24 --spp 1 --render.denoise off`,
# rendered by simlab before scenes held more than one shape (llvm_ad_rgb on x86-64), and before the seed registry:
# seed scheme 1 (`--seed-scheme 1`) renders the same bytes. drjit's LLVM backend compiles for the host's vector
# units, and the normals' last bits (so their uint16 file) depend on them: the normals hash is per vector ISA, each
# recorded from the code before the shapes (d21e2bd) on that CPU (AMD EPYC with AVX2; AMD EPYC with AVX-512).
BEFORE_SHAPES = {
    "color": "e5752b6788d7c25641625e82280baac6beaf21e752812751a647964c12bac63c",
    "depth": "b212e2fc362f89a9ef11641e98e5e991f01301088ea1ba0acf6c44f4e0ec81bc",
    "normals": {"AVX2": "fc1647e2ed06a7028d3d9b0fbfa95a5ab017cce0ab1eaa41356fce6e0c83de61",
                "AVX-512": "28d44b540a516df7c304b216345be0ad3d362c548b27e1e998c96b0b21e07cff"},
    "occlusion": "4af1d72e01b3f8d94c7c732b370e7f5d28546e3c528cff6f5f0ea2e66fcc34c8",
    "specular": "b5970aa042beaa0313bd42b2c233281f6f0a3275f5a720973cff03499a64f056",
}


def vector_isa() -> str:
    """'AVX-512' where the CPU has AVX-512F (the widest vectors drjit's LLVM backend then uses), else 'AVX2'."""
    flags = next((line.split(":", 1)[1].split() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("flags")), []) if Path("/proc/cpuinfo").is_file() else []
    return "AVX-512" if "avx512f" in flags else "AVX2"


def test_with_the_new_sections_off_a_preset_renders_the_same_bytes(tmp_path):
    """Oracle: the stored hashes of a render made before the new sections and the seed registry (at seed scheme 1)."""
    from simlab.backend import mitsuba
    from simlab.sequence import render_sequence

    off = override(override(override(tiny(), "fluid", fill_mm=0.0), "bubbles", count=0), "mucus", film_variation=0.0)
    cfg = dataclasses.replace(apply_overrides(off, frames=1), seed_scheme=1)
    render_sequence(cfg, tmp_path / "seq", progress=False)
    names = sorted(p.name for p in (tmp_path / "seq").iterdir() if p.name.startswith("0000_"))
    assert names == [f"0000_{k}.{'tiff' if k in ('depth', 'normals') else 'png'}" for k in sorted(BEFORE_SHAPES)]
    assert "objects" not in json.loads((tmp_path / "seq" / "meta.json").read_text())
    if mitsuba().variant() != "llvm_ad_rgb" or platform.machine() != "x86_64":
        pytest.skip("the stored hashes are of the llvm_ad_rgb variant on x86-64")
    got = {n.split("_")[1].split(".")[0]: hashlib.sha256((tmp_path / "seq" / n).read_bytes()).hexdigest() for n in names}
    assert got == {k: v[vector_isa()] if isinstance(v, dict) else v for k, v in BEFORE_SHAPES.items()}


@pytest.mark.slow
def test_a_scene_with_extras_writes_the_object_mask_and_names_its_ids(tmp_path):
    from colonorm.data import open_sequence
    from simlab.sequence import render_sequence

    cfg = apply_overrides(tiny(colon={"length_mm": 100.0}, fluid={"fill_mm": 5.0, "segments": (0.0, 0.8)},
                               bubbles={"count": 30, "radius_mm": (1.0, 3.0)}), frames=1)
    render_sequence(cfg, tmp_path / "seq", progress=False)
    meta = json.loads((tmp_path / "seq" / "meta.json").read_text())
    assert meta["objects"] == {"1": {"name": "colon", "tissue": True}, "2": {"name": "fluid", "tissue": False},
                               "3": {"name": "bubbles", "tissue": False}}
    seq = open_sequence(tmp_path / "seq")
    f = seq.read_frame(0)
    assert seq.has_objects and seq.tissue_ids == (1,)
    assert set(np.unique(f.objects)) <= {0, 1, 2, 3} and (f.objects == 2).any()
    assert np.all(f.depth_mm[f.objects == 0] == 0) and np.all(f.objects[f.depth_valid] > 0)  # 0 = no hit
    assert np.array_equal(f.tissue, f.objects == 1)
    stats = render_sequence(cfg, tmp_path / "seq", progress=False)  # resumes: every frame verifies, mask included
    assert stats.frames_resumed == 1 and stats.frames_rendered == 0


@pytest.mark.parametrize("args, message", [
    (["--fluid.fill-mm", "-1"], "fluid.fill_mm: expected a value in [0, 100] mm, got -1.0"),
    (["--fluid.segments", "0.5", "0.2"], "fluid.segments: expected pairs (start, end) of fractions in [0, 1] with start < end, got (0.5, 0.2)"),
    (["--fluid.segments", "0.1"], "fluid.segments: expected pairs (start, end) of fractions in [0, 1] with start < end, got (0.1,)"),
    (["--fluid.model", "oil"], "fluid.model: expected one of ('glossy', 'dielectric'), got 'oil'"),
    (["--fluid.albedo", "2", "0", "0"], "fluid.albedo: expected 3 values in [0, 1], got (2.0, 0.0, 0.0)"),
    (["--fluid.roughness", "0"], "fluid.roughness: expected a value in [0.001, 1], got 0.0"),
    (["--fluid.ior", "1"], "fluid.ior: expected a value in (1, 3), got 1.0"),
    (["--bubbles.count", "-3"], "bubbles.count: expected an integer in [0, 10000], got -3"),
    (["--bubbles.radius-mm", "0", "1"], "bubbles.radius_mm: expected (min, max) with 0 < min <= max <= 20 mm, got (0.0, 1.0)"),
    (["--bubbles.radius-mm", "2", "1"], "bubbles.radius_mm: expected (min, max) with 0 < min <= max <= 20 mm, got (2.0, 1.0)"),
    (["--bubbles.model", "foam"], "bubbles.model: expected one of ('glossy', 'thin'), got 'foam'"),
    (["--bubbles.albedo", "0", "0", "-1"], "bubbles.albedo: expected 3 values in [0, 1], got (0.0, 0.0, -1.0)"),
    (["--bubbles.roughness", "2"], "bubbles.roughness: expected a value in [0.001, 1], got 2.0"),
    (["--bubbles.ior", "3"], "bubbles.ior: expected a value in (1, 3), got 3.0"),
    (["--mucus.film-variation", "1.5"], "mucus.film_variation: expected a value in [0, 1], got 1.5"),
    (["--mucus.scale-mm", "0"], "mucus.scale_mm: expected > 0, got 0.0"),
    (["--fluid.fill-mm", "60", "--seed-scheme", "1"], "fluid.fill_mm: 60 mm of liquid in the stretch (0, 1) reaches the camera's path; "
                                "lower it or choose other fluid.segments"),
])
def test_a_bad_value_of_a_new_field_is_one_line_naming_it(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    err = run_error(["render", "barrel", "--out", str(out), "--frames", "2", "--resolution", "32", "24", *args], capsys)
    assert err == f"simlab: error: {message}"
    assert not out.exists()


def test_a_sequence_rendered_before_the_new_sections_resumes_and_one_with_them_does_not_match_without():
    """Oracle: meta.json configs written by hand: without the three sections (as every sequence rendered before
    they existed), they read as off; a sequence with fluid is another config than one without."""
    from simlab.config import SceneConfig, to_dict
    from simlab.sequence import same_config, with_legacy_sections

    cfg = tiny()
    old = {k: v for k, v in json.loads(json.dumps(to_dict(cfg))).items() if k not in ("fluid", "bubbles", "mucus")}
    assert same_config(old, cfg)
    assert with_legacy_sections(old)["bubbles"] == json.loads(json.dumps(to_dict(SceneConfig())))["bubbles"]
    assert not same_config(old, override(cfg, "fluid", fill_mm=4.0))
    wet = json.loads(json.dumps(to_dict(override(cfg, "bubbles", count=3))))
    assert not same_config(wet, cfg) and same_config(wet, override(cfg, "bubbles", count=3))
