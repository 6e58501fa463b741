"""`simlab render` end to end: the C3VD layout, ground truth read back, resume, overwrite safety."""

import json
from pathlib import Path

import numpy as np
import pytest
import tifffile
import trimesh

from simlab import c3vd
from simlab.cli import main
from simlab.config import apply_overrides, load_scene
from simlab.camera_config import make_camera
from simlab.sequence import render_sequence
from simlab.simulation import Simulation

ROOT = Path(__file__).resolve().parents[2]
PRESET = ROOT / "scenes" / "barrel.toml"


def small(preset=PRESET, frames=4, **kw):
    return apply_overrides(load_scene(preset), frames=frames, resolution=kw.pop("resolution", (64, 48)), spp=kw.pop("spp", 2), **kw)


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq") / "barrel"
    cfg = small()
    stats = render_sequence(cfg, out, progress=False)
    return cfg, out, stats


def test_layout_and_meta(sequence):
    cfg, out, stats = sequence
    names = {p.name for p in out.iterdir()}
    for i in range(4):
        for kind in c3vd.FRAME_FILES:
            assert c3vd.frame_name(i, kind) in names
    assert {"pose.txt", "meta.json", "colon.ply", "coverage_mesh.obj", "face_seen_count.npy"} <= names
    assert not any(n.endswith(".tmp") for n in names)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] and meta["n_frames"] == 4 and meta["seed"] == cfg.seed and meta["preset"] == "barrel"
    assert meta["light"]["mu"] == cfg.light.mu and meta["intrinsics"]["model"] == "pinhole"
    assert np.allclose(meta["intrinsics"]["K"], make_camera(cfg.camera).K)
    assert meta["view_type"] == ["barrel"] * 4
    assert meta["versions"]["mitsuba"].startswith("3.")
    assert stats.frames_rendered == 4


def test_files_decode_to_rendered_ground_truth(sequence):
    cfg, out, _ = sequence
    sim = Simulation.from_config(cfg)
    poses = c3vd.parse_poses((out / "pose.txt").read_text())
    assert np.allclose(poses, sim.trajectory.world_T_cam, atol=1e-6)
    r = sim.renderer
    r.set_pose(poses[2])
    gt = r.ground_truth()
    fr = c3vd.read_frame(out, 2)
    inrange = gt.valid & (gt.depth_mm < 100)
    assert inrange.mean() > 0.5
    assert np.max(np.abs(fr["depth_mm"][inrange] - gt.depth_mm[inrange])) <= 100 / 65535
    assert np.max(np.abs(fr["normals_cam"][gt.valid] - gt.normals_cam[gt.valid])) <= 1.5 / 65535
    assert np.array_equal(fr["occlusion"], gt.occlusion)
    assert tifffile.imread(out / "0002_depth.tiff").dtype == np.uint16


def test_coverage_counts_faces_seen(sequence):
    cfg, out, _ = sequence
    counts = np.load(out / "face_seen_count.npy")
    full = trimesh.load(out / "colon.ply", process=False)
    cover = trimesh.load(out / "coverage_mesh.obj", process=False)
    assert len(counts) == len(full.faces)
    assert counts.max() <= 4 and (counts > 0).sum() == len(cover.faces) > 0
    # every face hit by a pixel of frame 0 within 100 mm is counted at least once
    r = Simulation.from_config(cfg).renderer
    r.set_pose(c3vd.parse_poses((out / "pose.txt").read_text())[0])
    gt = r.ground_truth()
    ids = np.unique(gt.face_id[(gt.face_id >= 0) & (gt.depth_mm < 100)])
    assert np.all(counts[ids] >= 1)


def test_resume_renders_only_missing_frames(tmp_path):
    cfg = small(frames=3)
    out = tmp_path / "s"
    render_sequence(cfg, out, progress=False)
    before = (out / "0000_color.png").read_bytes()
    (out / "0001_color.png").unlink()
    depth2 = (out / "0002_depth.tiff").read_bytes()
    (out / "0002_depth.tiff").write_bytes(depth2[: len(depth2) // 2])  # truncated by hand: must not be kept
    stats = render_sequence(cfg, out, progress=False)
    assert stats.frames_rendered == 2 and stats.frames_resumed == 1
    assert (out / "0000_color.png").read_bytes() == before
    assert all(c3vd.frame_complete(out, i) for i in range(3))
    assert (out / "0002_depth.tiff").read_bytes() == depth2
    assert json.loads((out / "meta.json").read_text())["complete"]


def test_never_overwrites_without_flag(tmp_path, capsys):
    out = tmp_path / "s"
    render_sequence(small(frames=2), out, progress=False)
    other = ["render", str(PRESET), "--out", str(out), "--frames", "2", "--resolution", "64", "48", "--spp", "3", "--no-progress"]
    with pytest.raises(SystemExit) as e:
        main(other)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "holds another sequence" in err and "--overwrite" in err and "\n" not in err
    main(other + ["--overwrite"])
    assert json.loads((out / "meta.json").read_text())["config"]["render"]["spp"] == 3


@pytest.mark.slow
def test_render_writes_its_strip(tmp_path, capsys):
    """Oracle: the frames' own files (the RGB tile below its label) and the manifest's record of strip.png;
    a rerun with --overwrite writes it again."""
    import hashlib

    import cv2

    out = tmp_path / "s"
    argv = ["render", str(PRESET), "--out", str(out), "--frames", "2", "--resolution", "64", "48", "--spp", "2", "--no-progress"]
    for extra in ([], ["--overwrite"]):
        main(argv + extra)
        assert "strip.png" in capsys.readouterr().out
        img = cv2.imread(str(out / "strip.png"), cv2.IMREAD_COLOR)[..., ::-1]
        assert img.shape[0] == 2 * 48 and img.shape[1] > 5 * 64  # a row per frame: RGB, depth + bar, normals, occlusion, specular
        for row in range(2):
            assert (img[row * 48 + 24:(row + 1) * 48, :64] == c3vd.read_frame(out, row)["rgb"][24:]).all()
        records = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
        sealed = [r for r in records if r.get("path") == "strip.png" and "sha256" in r]
        assert sealed[-1]["sha256"] == hashlib.sha256((out / "strip.png").read_bytes()).hexdigest()


def test_overwrite_refuses_folders_with_foreign_files(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.docx").write_text("precious")
    with pytest.raises(SystemExit):
        main(["render", str(PRESET), "--out", str(out), "--frames", "2", "--resolution", "64", "48", "--overwrite", "--no-progress"])
    assert "did not write" in capsys.readouterr().err
    assert (out / "thesis.docx").read_text() == "precious"


def test_omni_sequence_has_black_corners(tmp_path):
    cfg = small(ROOT / "scenes" / "c3vd_like.toml", frames=1, resolution=(135, 108))
    render_sequence(cfg, tmp_path / "o", progress=False)
    fr = c3vd.read_frame(tmp_path / "o", 0)
    assert fr["rgb"][0, 0].sum() == 0 and fr["depth_mm"][0, 0] == 0
    assert fr["rgb"][54, 67].sum() > 0
    meta = json.loads((tmp_path / "o" / "meta.json").read_text())
    assert meta["intrinsics"]["model"] == "omni" and len(meta["intrinsics"]["poly"]) == 5


def test_same_seed_same_files_other_seed_other_colon(sequence, tmp_path):
    cfg, out, _ = sequence
    render_sequence(cfg, tmp_path / "again", progress=False)
    for i in range(4):
        for kind in c3vd.FRAME_FILES:
            name = c3vd.frame_name(i, kind)
            assert (tmp_path / "again" / name).read_bytes() == (out / name).read_bytes(), name
    assert (tmp_path / "again" / "pose.txt").read_text() == (out / "pose.txt").read_text()
    other = apply_overrides(cfg, seed=cfg.seed + 1)
    render_sequence(other, tmp_path / "other", progress=False)
    assert (tmp_path / "other" / "0000_depth.tiff").read_bytes() != (out / "0000_depth.tiff").read_bytes()


def test_a_render_made_before_newer_fields_resumes_as_what_it_was():
    """Oracle: the values those renders had (shading normals, rounding, no denoiser, the python loader's
    omni affine); a field that changes what is rendered still refuses the resume."""
    import dataclasses

    from simlab.camera_config import legacy_camera_dict
    from simlab.sequence import _config_json, same_config

    def older(cfg, **drop):
        """The config as meta.json held it then: the camera section flat, the fields it predates absent."""
        d = _config_json(cfg)
        d["camera"] = legacy_camera_dict(d["camera"])
        for section, fields in drop.items():
            for f in fields:
                d[section].pop(f)
        return d

    new = {"render": ("normals", "quantize", "denoise", "denoise_quality"), "camera": ("omni_affine_convention",)}
    barrel = dataclasses.replace(small(), render=dataclasses.replace(small().render, denoise="off", denoise_quality="high"))
    assert same_config(older(barrel, **new), barrel)
    assert not same_config(older(small(), **new), small())  # the preset denoises now; that render did not
    face = dataclasses.replace(barrel, render=dataclasses.replace(barrel.render, normals="face"))
    assert not same_config(older(barrel, **new), face)
    # a pinhole camera ignores the omni parameters
    saved = _config_json(barrel)
    saved["camera"]["omni"]["affine"] = [1.0, 0.0, 0.0]
    assert same_config(saved, barrel) and same_config(older(barrel), barrel)
    flat = older(barrel)
    flat["camera"]["omni_affine"] = [1.0, 0.0, 0.0]
    assert same_config(flat, barrel)
    omni = small(ROOT / "scenes" / "c3vd_like.toml", resolution=(135, 108))
    assert not same_config(older(omni, camera=("omni_affine_convention",)), omni)  # the renderer reading now
    assert same_config(older(omni), omni) and same_config(_config_json(omni), omni)  # flat and nested: the same config
    as_loader = dataclasses.replace(omni, camera=dataclasses.replace(
        omni.camera, omni=dataclasses.replace(omni.camera.omni, affine_convention="c3vd-python-loader")))
    assert same_config(older(as_loader, camera=("omni_affine_convention",)), as_loader)
    assert not same_config(None, barrel)
