"""Validation lab: ``colonorm view``'s frame-to-frame consistency on a sequence simlab rendered.

Oracles: simlab's exact ground truth, written in the C3VD layout, back-projects onto itself from frame to
frame to within the points' own spacing (measured 0.12 mm at 160x128, 0.41 of a pixel footprint at the
median depth: a point placed at random in a square grid lies, in the median, 0.40 of its spacing from the nearest node);
read row-major (each 4x4 transposed) or inverted (as cam_T_world) the same depth lies more than 5x further
apart (measured 1.1 and 2.1 mm: the scope moves 1.5 mm a frame); a "prediction" equal to the ground truth
at half the scale is put back by median scaling (the same consistency), the same depth in reversed frame
order is not; one made in a coarser view is read through the camera its predict.json names; the picture
with a prediction has the size asked for; the ground-truth files themselves given as a prediction (uint16,
65535 where the lumen runs past 100 mm) give back exactly the ground truth's points and consistency.
"""

from __future__ import annotations

import simlab  # noqa: F401  (before any drjit/mitsuba import: chooses libLLVM)

import dataclasses
import json
from pathlib import Path

import shutil

import cv2
import numpy as np
import pytest
import tifffile

from colonorm.cli import main
from colonorm.data import open_sequence
from colonorm.data.regrid import Regrid
from colonorm.view import build_view
from simlab.config import apply_overrides, load_scene, override
from simlab.sequence import render_sequence

ROOT = Path(__file__).resolve().parents[2]
N = 6


@pytest.fixture(scope="module")
def barrel(tmp_path_factory) -> Path:
    cfg = apply_overrides(load_scene(ROOT / "scenes" / "barrel.toml"), frames=N, resolution=(160, 128), spp=1)
    cfg = override(cfg, "render", denoise="off")  # only the depth is used here
    cfg = dataclasses.replace(cfg, seed_scheme=1)  # the colon and camera path the measured ratios below come from
    out = tmp_path_factory.mktemp("view") / "barrel"
    render_sequence(cfg, out, progress=False)
    return out


def test_rendered_sequence_is_consistent_and_misread_poses_are_not(barrel):
    geo = build_view(barrel, every=1, compare_poses=True)
    assert geo.mesh_source == "colon.ply (the faces seen within 100 mm)"
    good = geo.consistency
    assert good.pairs == N - 1
    assert good.median_mm < 0.25  # measured 0.122 mm
    seq = open_sequence(barrel)
    depth = np.concatenate([seq.read_frame(i).depth_mm[seq.read_frame(i).depth_valid] for i in range(N)])
    footprint_mm = float(np.median(depth)) / seq.camera.fx  # one pixel at the median depth
    assert good.median_mm < 0.6 * footprint_mm  # measured 0.41 of it (0.40 for a random offset of a square grid)
    for reading in ("row-major", "inverted"):
        assert geo.readings[reading].median_mm > 5 * good.median_mm, (reading, geo.readings[reading].median_mm)  # 9x, 17x
    # every other frame shown: each is still measured against the frame before it, with the same numbers
    half = build_view(barrel, every=2, mesh="none").consistency
    assert half.per_frame_mm == pytest.approx({i: good.per_frame_mm[i] for i in (2, 4)})


def write_prediction(folder: Path, depths) -> Path:
    folder.mkdir(parents=True)
    for i, d in enumerate(depths):
        tifffile.imwrite(folder / f"{i:04d}_depth.tiff", d.astype(np.float32))  # float32: depth in any unit
    return folder


def test_prediction_is_median_scaled_and_its_consistency_reported(barrel, tmp_path, capsys):
    seq = open_sequence(barrel)
    gt = [np.where(f.depth_valid, f.depth_mm, 0.0) for f in (seq.read_frame(i) for i in range(N))]
    half = write_prediction(tmp_path / "half", [0.5 * d for d in gt])
    shuffled = write_prediction(tmp_path / "reversed", [0.5 * d for d in gt[::-1]])
    geo = build_view(barrel, every=1, prediction=half, mesh="none")
    truth, pred = geo.clouds[0].consistency, geo.clouds[1].consistency
    assert pred.pairs == truth.pairs and pred.median_mm == pytest.approx(truth.median_mm, rel=1e-4)
    assert any("no predict.json" in n for n in geo.notes)
    wrong = build_view(barrel, every=1, prediction=shuffled, mesh="none").clouds[1].consistency
    assert wrong.median_mm > 5 * truth.median_mm  # measured 0.98 mm
    # a prediction made in a coarser view, named by its predict.json: read through that camera
    small = seq.camera.resized(80, 64)
    regrid = Regrid(seq.camera, small, "nearest")
    coarse = write_prediction(tmp_path / "coarse", [regrid.depth(d, d > 0)[0] for d in gt])
    (coarse / "predict.json").write_text(json.dumps({"intrinsics": small.to_meta()}))
    geo = build_view(barrel, every=1, prediction=coarse, mesh="none")
    assert geo.clouds[1].camera == small and not any("predict.json" in n for n in geo.notes)
    assert geo.clouds[1].consistency.median_mm < 3 * truth.median_mm  # measured 2.2x: half the pixels each way, twice the spacing
    png = tmp_path / "pair.png"
    main(["view", str(barrel), "--every", "2", "--prediction", str(half), "--screenshot", str(png), "--size", "400", "160"])
    out = capsys.readouterr().out
    assert "frame-to-frame consistency, prediction half" in out and out.strip().splitlines()[-1] == f"wrote {png}"
    img = cv2.imread(str(png), cv2.IMREAD_COLOR)
    assert img.shape == (160, 400, 3)
    for panel in (img[:, :200], img[:, 200:]):  # both panels hold a drawing
        assert np.mean(np.any(panel != panel[0, -1], axis=-1)) > 0.02


def test_ground_truth_files_as_a_prediction_give_the_ground_truth(barrel, tmp_path):
    pred = tmp_path / "as_stored"
    pred.mkdir()
    for i in range(N):
        shutil.copy(barrel / f"{i:04d}_depth.tiff", pred)
    saturated = sum(int((tifffile.imread(pred / f"{i:04d}_depth.tiff") == 65535).sum()) for i in range(N))
    assert saturated > 0  # the barrel looks down the lumen past 100 mm: those pixels hold no value
    geo = build_view(barrel, every=1, prediction=pred, mesh="none")
    truth, pred_cloud = geo.clouds
    assert [len(p) for p in pred_cloud.points] == [len(p) for p in truth.points]
    for a, b in zip(truth.points, pred_cloud.points):
        assert np.allclose(a, b, atol=1e-4)  # scale 1: the same values, the same pixels
    assert pred_cloud.consistency.per_frame_mm == pytest.approx(truth.consistency.per_frame_mm, rel=1e-4)
