"""Evaluating an omnidirectional (C3VD-like) sequence in an undistorted pinhole view.

Predictions for real C3VD are made in the networks' undistorted view, not on the 1350x1080 fisheye
image; ``EvalSettings.view`` re-grids the ground truth to that view. Oracle: a pinhole render of the
same poses and scene (simlab) written as the "prediction" scores Abs Rel ~ 0, and its fusion lands on
the ground-truth surface (Chamfer below 1.5 voxels); without the view the omni sequence has no
Chamfer distance and a note says why.
"""

from __future__ import annotations

import simlab  # noqa: F401  (before any drjit/mitsuba import: chooses libLLVM)

import dataclasses
import json
from pathlib import Path

import numpy as np
import tifffile

from colonorm.data.regrid import ViewConfig
from colonorm.evaluate import EvalSettings, evaluate
from colonorm.metrics import ChamferConfig
from colonorm.recon import FusionConfig
from simlab.config import apply_overrides, load_scene, override
from simlab.sequence import render_sequence
from simlab.simulation import Simulation

ROOT = Path(__file__).resolve().parents[2]
PIN_W, PIN_H, PIN_FOV, VOXEL = 128, 96, 90.0, 1.0


def test_omni_sequence_is_evaluated_in_the_undistorted_view(tmp_path):
    cfg = apply_overrides(load_scene(ROOT / "scenes" / "c3vd_like.toml"), frames=6, resolution=(270, 216), spp=1)
    cfg = dataclasses.replace(cfg, seed_scheme=1)  # the colon and camera path the bounds below were measured on
    render_sequence(cfg, tmp_path / "data" / "omni", progress=False)
    pin_cfg = override(cfg, "camera", model="pinhole", width=PIN_W, height=PIN_H, fov_deg=PIN_FOV)
    pinhole = Simulation.from_config(cfg, camera=pin_cfg.camera).renderer
    poses = np.loadtxt(tmp_path / "data" / "omni" / "pose.txt", delimiter=",").reshape(-1, 4, 4).transpose(0, 2, 1)
    pred = tmp_path / "pred" / "omni"
    pred.mkdir(parents=True)
    for i, pose in enumerate(poses):
        pinhole.set_pose(pose)
        tifffile.imwrite(pred / f"{i:04d}_depth.tiff", pinhole.ground_truth(extras=False).depth_mm.astype(np.float32) * 0.5)
    (tmp_path / "folds.json").write_text(json.dumps({"format": "colonorm-folds", "seed": 0, "test_per_fold": 1, "sequences": ["omni"],
                                                     "folds": [{"fold": 0, "train": [], "test": ["omni"]}]}))
    base = EvalSettings(fusion=FusionConfig(voxel_mm=VOXEL, trunc_mm=3 * VOXEL, cpu_threads=1), chamfer=ChamferConfig(gt_points=20_000))
    settings = dataclasses.replace(base, view=ViewConfig(resolution=(PIN_W, PIN_H), fov_deg=PIN_FOV))
    rep = evaluate(tmp_path / "data", tmp_path / "folds.json", (tmp_path / "pred",), tmp_path / "out", settings=settings,
                   progress=False, figure_frames=1)
    seq = rep["methods"]["pred"]["sequences"]["omni"]
    assert seq["depth"]["abs_rel"]["mean"] < 5e-3  # the same surface; uint16 rounding and re-gridding at fold edges differ
    assert seq["chamfer_mm"] < 1.5 * VOXEL
    assert seq["figure_errors"] == []
    # in the sequence's own (fisheye) frame the prediction does not fit, and there is no Chamfer distance
    rep2 = evaluate(tmp_path / "data", tmp_path / "folds.json", (tmp_path / "pred",), tmp_path / "out2",
                    settings=dataclasses.replace(base, resize_predictions=True), progress=False, figures=False)
    seq2 = rep2["methods"]["pred"]["sequences"]["omni"]
    assert seq2["depth"]["abs_rel"]["mean"] > 10 * seq["depth"]["abs_rel"]["mean"]
    assert "chamfer_mm" not in seq2 and any("pinhole" in n for n in seq2["notes"])
