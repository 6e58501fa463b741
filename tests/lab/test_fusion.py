"""Validation lab: TSDF fusion of simlab's exact ground truth reproduces the rendered colon where it was
seen, and ``evaluate()`` end to end on a tiny rendered sequence (ground truth as a "prediction" and a
perturbed one)."""

import simlab  # noqa: F401  (before drjit / mitsuba: picks the libLLVM)

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import tifffile

from simlab.config import apply_overrides, load_scene, override
from simlab.sequence import render_sequence
from simlab.simulation import Simulation

from colonorm.data import format_poses, parse_poses
from colonorm.evaluate import EvalSettings, EvaluationError, evaluate
from colonorm.metrics import ChamferConfig, surface_distance
from colonorm.recon import FusionConfig, fuse

ROOT = Path(__file__).resolve().parents[2]
VOXEL = 1.0


def gt_frames(preset: str, frames: int, resolution=(160, 128)):
    """Exact ground truth of a preset's trajectory: depth maps, poses, K and the mesh of the faces seen within 100 mm."""
    cfg = apply_overrides(load_scene(ROOT / "scenes" / f"{preset}.toml"), frames=frames, resolution=resolution)
    sim = Simulation.from_config(cfg)
    colon, traj, cam, r = sim.colon, sim.trajectory, sim.camera, sim.renderer
    depths, seen = [], np.zeros(len(colon.faces), dtype=np.int64)
    for T in traj.world_T_cam:
        r.set_pose(T)
        gt = r.ground_truth(extras=False)
        depths.append(np.where(gt.valid, gt.depth_mm, 0).astype(np.float32))
        seen[np.unique(gt.face_id[(gt.face_id >= 0) & (gt.depth_mm < 100)])] += 1
    mesh = colon.to_trimesh()
    return np.stack(depths), traj.world_T_cam, cam.K, mesh.submesh([np.flatnonzero(seen > 0)], append=True)


@pytest.mark.parametrize("preset", ["barrel", "enface"])
def test_fusing_ground_truth_reproduces_the_seen_surface(preset):
    depths, poses, K, seen_mesh = gt_frames(preset, frames=16)
    cfg = FusionConfig(voxel_mm=VOXEL, trunc_mm=3 * VOXEL, cpu_threads=1)
    fused = fuse(depths, poses, K, cfg, progress=False).mesh
    d = surface_distance(seen_mesh, fused, ChamferConfig(gt_points=30_000))
    assert d.chamfer_mm < 1.5 * VOXEL
    assert d.recall["2"] > 0.95
    # the same check fails when the poses are off by 4 mm, sideways and forwards (it can tell a wrong fusion)
    shifted = poses.copy()
    shifted[:, :3, 3] += (poses[:, :3, 0] + poses[:, :3, 2]) * (4.0 / np.sqrt(2))
    wrong = fuse(depths, shifted, K, cfg, progress=False).mesh
    assert surface_distance(seen_mesh, wrong, ChamferConfig(gt_points=30_000)).chamfer_mm > 1.5 * VOXEL


@pytest.fixture(scope="module")
def eval_root(tmp_path_factory):
    """Two copies of a tiny rendered transition sequence (barrel, transition, en face frames), folds, predictions."""
    root = tmp_path_factory.mktemp("eval")
    cfg = apply_overrides(load_scene(ROOT / "scenes" / "transition.toml"), resolution=(80, 64), spp=1)
    cfg = override(cfg, "trajectory", n_frames=9, transition_frames=3)
    render_sequence(cfg, root / "data" / "seqA", progress=False)
    shutil.copytree(root / "data" / "seqA", root / "data" / "seqB")
    rng = np.random.default_rng(0)
    for s in ("seqA", "seqB"):
        for method in ("gt", "perturbed"):
            d = root / "pred" / method / s
            d.mkdir(parents=True)
            for p in sorted((root / "data" / s).glob("*_depth.tiff")):
                raw = tifffile.imread(p)
                if method == "perturbed":  # half the scale, 5 % noise: scale-free metrics see only the noise
                    z = raw * (100 / 65535) * 0.5 * (1 + 0.05 * rng.standard_normal(raw.shape))
                    raw = np.where(raw > 0, np.round(65535 * np.clip(z / 100, 0, 1)), 0).astype(np.uint16)
                tifffile.imwrite(d / p.name, raw)
            # predicted poses: the true ones, and for the perturbed row at the same half scale as its depth
            P = parse_poses((root / "data" / s / "pose.txt").read_text())
            P[:, :3, 3] *= 0.5 if method == "perturbed" else 1.0
            (d / "pose.txt").write_text(format_poses(P))
    folds = {"format": "colonorm-folds", "seed": 0, "test_per_fold": 1, "sequences": ["seqA", "seqB"],
             "folds": [{"fold": 0, "train": ["seqB"], "test": ["seqA"]}, {"fold": 1, "train": ["seqA"], "test": ["seqB"]}]}
    (root / "folds.json").write_text(json.dumps(folds))
    return root


SETTINGS = EvalSettings(fusion=FusionConfig(voxel_mm=VOXEL, trunc_mm=3 * VOXEL, cpu_threads=1),
                        chamfer=ChamferConfig(gt_points=20_000))


def test_evaluate_end_to_end(eval_root):
    out = eval_root / "out"
    rep = evaluate(eval_root / "data", eval_root / "folds.json", (eval_root / "pred" / "gt", eval_root / "pred" / "perturbed"),
                   out, settings=SETTINGS, figure_frames=1, progress=False, poses="predicted")  # each row's pose.txt
    gt, pert = rep["methods"]["gt"]["overall"], rep["methods"]["perturbed"]["overall"]
    assert gt["depth"]["abs_rel"]["mean"] < 1e-4 and gt["depth"]["rmse_mm"]["mean"] < 0.01  # uint16 rounding only
    assert gt["frames"] == 18 and gt["depth"]["abs_rel"]["n"] == 2  # two folds
    assert 0.02 < pert["depth"]["abs_rel"]["mean"] < 0.06  # ~ 5 % noise
    assert gt["chamfer_mm"]["mean"] < 1.5 * VOXEL and gt["chamfer_mm"]["n"] == 2
    assert pert["chamfer_mm"]["mean"] > gt["chamfer_mm"]["mean"]
    seq = rep["methods"]["perturbed"]["sequences"]["seqA"]
    assert seq["pre_alignment"]["scale"] == pytest.approx(2.0, rel=1e-6)  # poses at half scale, aligned back
    assert seq["pose"]["ate_rmse_mm"] < 1e-6
    # fusing what the camera saw covers the seen surface and leaves most never-seen area open
    cov = rep["methods"]["gt"]["sequences"]["seqA"]["coverage"]
    assert cov["seen_covered_fraction"] > 0.99 and cov["hole_precision"] > 0.99 and cov["hole_recall"] > 0.8
    assert cov["status_area_mm2"]["seen_missed"] < 0.01 * cov["seen_area_mm2"]
    views = rep["methods"]["gt"]["by_view_type"]
    assert {k: v["frames"] for k, v in views.items()} == {"barrel": 6, "enface": 6, "transition": 6}
    assert views["barrel"]["chamfer_mm"]["n"] == 0  # no sequence is all barrel
    table = (out / "table1.md").read_text()
    assert "| gt | 0.000 | 0.000 | 0.000 | 0.000 |" in table and "| perturbed |" in table and "### enface (6 frames)" in table
    saved = json.loads((out / "results.json").read_text())
    assert saved["provenance"]["versions"]["torch"] and "git_revision" in saved["provenance"]
    assert saved["provenance"]["settings"]["fusion"]["voxel_mm"] == VOXEL
    for name in ("seqA_recon.ply", "seqA_coverage.ply"):
        assert (out / "meshes" / "gt" / name).stat().st_size > 1000
    figs = sorted(p.name for p in (out / "figures" / "gt").iterdir())
    assert figs == ["seqA_0000_depth.png", "seqA_mesh.png", "seqB_0000_depth.png", "seqB_mesh.png"]
    assert seq["figure_errors"] == []
    # a rerun reuses the cached per-sequence results
    cache = out / "cache" / "gt" / "seqA.json"
    stamp = cache.stat().st_mtime_ns
    rep2 = evaluate(eval_root / "data", eval_root / "folds.json", (eval_root / "pred" / "gt",), out, settings=SETTINGS,
                    figure_frames=1, progress=False, poses="predicted")
    assert cache.stat().st_mtime_ns == stamp
    assert rep2["methods"]["gt"]["overall"]["chamfer_mm"] == gt["chamfer_mm"]


def test_evaluate_rejects_mismatched_frame_counts(eval_root):
    bad = eval_root / "pred_short"
    shutil.copytree(eval_root / "pred" / "gt", bad)
    (bad / "seqB" / "0004_depth.tiff").unlink()
    with pytest.raises(EvaluationError, match=r"seqB: mismatched frame counts: 8 predicted depth frames, the ground truth has 9 \(missing 0004\)"):
        evaluate(eval_root / "data", eval_root / "folds.json", (bad,), eval_root / "out_bad", settings=SETTINGS,
                 figures=False, progress=False)
