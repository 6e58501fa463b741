"""colonorm.evaluate on a hand-written C3VD-layout sequence (a plane seen by a sliding camera): numbers,
clear errors for bad predictions, and picture failures reported instead of aborting."""

import json

import cv2
import numpy as np
import pytest
import tifffile
import trimesh

from colonorm.data import encode_depth, encode_normals, format_poses
from colonorm.evaluate import EvalSettings, EvaluationError, decode_prediction, evaluate
from colonorm.metrics import ChamferConfig
from colonorm.pictures import PictureError, mesh_pair_picture
from colonorm.recon import FusionConfig

H, W, N = 24, 32, 4
K = np.array([[20.0, 0.0, (W - 1) / 2], [0.0, 20.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
Z = 40.0
SETTINGS = EvalSettings(fusion=FusionConfig(voxel_mm=1.0, trunc_mm=3.0, cpu_threads=1), chamfer=ChamferConfig(gt_points=5000))


def poses():
    T = np.tile(np.eye(4), (N, 1, 1))
    T[:, 0, 3] = np.arange(N) * 3.0
    T[:, 1, 3] = [0.0, 1.0, -1.0, 0.5]
    return T


def write_sequence(d):
    """A camera sliding over the plane z = 40 mm, in the C3VD layout with a simlab-like meta.json."""
    d.mkdir(parents=True)
    depth = np.full((H, W), Z, np.float32)
    normals = np.zeros((H, W, 3), np.float32)
    normals[..., 2] = -1.0
    for i in range(N):
        cv2.imwrite(str(d / f"{i:04d}_color.png"), np.full((H, W, 3), 120, np.uint8))
        tifffile.imwrite(d / f"{i:04d}_depth.tiff", encode_depth(depth))
        tifffile.imwrite(d / f"{i:04d}_normals.tiff", encode_normals(normals))
        cv2.imwrite(str(d / f"{i:04d}_occlusion.png"), np.zeros((H, W), np.uint8))
    (d / "pose.txt").write_text(format_poses(poses()))
    (d / "meta.json").write_text(json.dumps({"format": "simlab-c3vd", "intrinsics": {"model": "pinhole", "width": W, "height": H, "K": K.tolist()},
                                             "view_type": ["enface"] * N, "color_encoding": "linear"}))
    plane = trimesh.creation.box((60.0, 40.0, 1e-3))
    top = plane.submesh([np.flatnonzero(plane.face_normals[:, 2] < -0.5)], append=True)  # the face looking at the cameras
    top.apply_translation([4.5, 0.0, Z - top.vertices[:, 2].mean()])
    # keep the part every camera sees fully (inside all frusta), so the fused plane covers it
    xs = [(-(W - 1) / 2 / 20 * Z + 3 * i, (W - 1) / 2 / 20 * Z + 3 * i) for i in range(N)]
    lo, hi = max(a for a, _ in xs) + 1, min(b for _, b in xs) - 1
    grid = trimesh.creation.box((hi - lo, 2 * ((H - 1) / 2 / 20 * Z - 2), 1e-3))
    grid = grid.submesh([np.flatnonzero(grid.face_normals[:, 2] < -0.5)], append=True)
    grid = grid.subdivide().subdivide().subdivide()
    grid.apply_translation([(lo + hi) / 2, 0.0, Z - grid.vertices[:, 2].mean()])
    (d / "coverage_mesh.obj").write_text(grid.export(file_type="obj"))


@pytest.fixture()
def root(tmp_path):
    write_sequence(tmp_path / "data" / "plane")
    pred = tmp_path / "pred" / "plane"
    pred.mkdir(parents=True)
    for i in range(N):
        tifffile.imwrite(pred / f"{i:04d}_depth.tiff", encode_depth(np.full((H, W), Z / 3, np.float32)))  # any scale
    folds = {"format": "colonorm-folds", "seed": 0, "test_per_fold": 1, "sequences": ["plane"],
             "folds": [{"fold": 0, "train": [], "test": ["plane"]}]}
    (tmp_path / "folds.json").write_text(json.dumps(folds))
    return tmp_path


def run(root, preds=None, **kw):
    kw.setdefault("figures", False)
    return evaluate(root / "data", root / "folds.json", preds or (root / "pred",), root / "out", settings=SETTINGS, progress=False, **kw)


def test_plane_prediction_is_exact_after_median_scaling(root):
    rep = run(root)
    m = rep["methods"]["pred"]
    assert m["overall"]["depth"]["abs_rel"]["mean"] < 1e-4
    seq = m["sequences"]["plane"]
    assert all(f["depth"]["scale"] == pytest.approx(3.0, rel=1e-3) for f in seq["frames"])
    assert seq["chamfer_mm"] < 0.3 and seq["fusion_poses"].startswith("ground truth")
    assert any("no coverage" in n for n in seq["notes"])  # no colon.ply / face_seen_count.npy here
    assert "| pred | 0.000 | 0.000 | 0.000 | 0.000 |" in (root / "out" / "table1.md").read_text()
    assert list(m["by_view_type"]) == ["enface"]


def test_nested_sequences_with_one_last_name_keep_their_own_results(tmp_path):
    """Reproduction: the cache and mesh of p2/plane were written over p1/plane's (both end in 'plane').
    Oracle: p1's prediction is exact after median scaling, p2's has a known error ramp; each keeps its
    own numbers, cache file and mesh folder, also when read back from the cache."""
    for seq, ramp in (("p1/plane", 0.0), ("p2/plane", 0.5)):
        write_sequence(tmp_path / "data" / seq)
        pred = tmp_path / "pred" / seq
        pred.mkdir(parents=True)
        for i in range(N):
            d = (Z / 3) * (1 + ramp * np.arange(W) / W) * np.ones((H, 1))
            tifffile.imwrite(pred / f"{i:04d}_depth.tiff", encode_depth(d.astype(np.float32)))
    folds = {"format": "colonorm-folds", "seed": 0, "test_per_fold": 2, "sequences": ["p1/plane", "p2/plane"],
             "folds": [{"fold": 0, "train": [], "test": ["p1/plane", "p2/plane"]}]}
    (tmp_path / "folds.json").write_text(json.dumps(folds))
    for _ in range(2):  # scored, then from the cache
        seqs = run(tmp_path)["methods"]["pred"]["sequences"]
        p1, p2 = (np.mean([f["depth"]["abs_rel"] for f in seqs[s]["frames"]]) for s in ("p1/plane", "p2/plane"))
        assert p1 < 1e-4 and p2 > 0.05
    assert {f.name for f in (tmp_path / "out" / "cache" / "pred").iterdir()} == {"p1__plane.json", "p2__plane.json"}
    meshes = {f.name for f in (tmp_path / "out" / "meshes" / "pred").iterdir()}
    assert {"p1__plane_recon.ply", "p2__plane_recon.ply"} <= meshes and not any(m.startswith("plane") for m in meshes)


def test_missing_or_mismatched_predictions_give_clear_errors(root):
    pred = root / "pred" / "plane"
    (pred / "0002_depth.tiff").unlink()
    with pytest.raises(EvaluationError, match=r"mismatched frame counts: 3 predicted depth frames, the ground truth has 4 \(missing 0002\)"):
        run(root)
    tifffile.imwrite(pred / "0002_depth.tiff", encode_depth(np.full((H + 1, W), Z, np.float32)))
    with pytest.raises(EvaluationError, match=rf"0002_depth.tiff: {W}x{H + 1} pixels, expected {W}x{H} like the ground truth"):
        run(root)
    tifffile.imwrite(pred / "0002_depth.tiff", encode_depth(np.full((2 * H, 2 * W), Z, np.float32)))  # twice the size
    rep = evaluate(root / "data", root / "folds.json", (root / "pred",), root / "out_resized", progress=False, figures=False,
                   settings=EvalSettings(fusion=SETTINGS.fusion, chamfer=SETTINGS.chamfer, resize_predictions=True))
    assert rep["methods"]["pred"]["sequences"]["plane"]["frames"][2]["depth"]["abs_rel"] < 1e-4
    nan = np.full((H, W), Z, np.float32)
    nan[3, 4] = np.nan
    tifffile.imwrite(pred / "0002_depth.tiff", nan)
    with pytest.raises(EvaluationError, match="0002_depth.tiff: expected finite depth, got 1 NaN/inf pixels"):
        run(root)
    tifffile.imwrite(pred / "0002_depth.tiff", encode_depth(np.full((H, W), Z, np.float32)))
    (pred / "pose.txt").write_text(format_poses(poses()[:3]))
    with pytest.raises(EvaluationError, match="pose.txt: mismatched frame counts: 3 predicted poses, the ground truth has 4 frames"):
        run(root)
    with pytest.raises(EvaluationError, match="missing prediction folder for this sequence"):
        (root / "empty").mkdir()
        run(root, preds=(root / "empty",))  # a method folder without <sequence>/ inside
    with pytest.raises(EvaluationError, match=r"names: expected one per prediction folder, checkpoint and refiner row \(1\), got 2"):
        run(root, names=("a", "b"))
    folds = json.loads((root / "folds.json").read_text())
    folds["folds"][0]["test"] = ["nowhere"]
    (root / "folds.json").write_text(json.dumps(folds))
    with pytest.raises(EvaluationError, match="nowhere: test sequence of folds.json not found under the data root"):
        run(root)


def test_decode_prediction_reads_c3vd_and_float():
    raw = np.array([[0, 65535], [32768, 1]], np.uint16)
    d = decode_prediction(raw, "x")
    assert d[0, 0] == 0 and d[0, 1] == pytest.approx(100.0) and d[1, 0] == pytest.approx(32768 * 100 / 65535)
    assert np.array_equal(decode_prediction(np.array([[1.5, -2.0]], np.float32), "x"), np.array([[1.5, 0.0]], np.float32))
    with pytest.raises(EvaluationError, match="x: expected uint16 \\(C3VD encoding\\) or float32 depth, got int32"):
        decode_prediction(raw.astype(np.int32), "x")


def test_picture_failure_is_a_clear_error_and_evaluate_carries_on(root, monkeypatch):
    import pyvista

    def broken(*a, **k):
        raise RuntimeError("no OpenGL context")

    monkeypatch.setattr(pyvista, "Plotter", broken)
    box = trimesh.creation.box()
    with pytest.raises(PictureError, match=r"m.png: could not render the mesh picture with pyvista off-screen \(RuntimeError: no OpenGL context\)"):
        mesh_pair_picture(root / "m.png", box, box)
    rep = run(root, figures=True, figure_frames=1)
    seq = rep["methods"]["pred"]["sequences"]["plane"]
    assert any("no OpenGL context" in e for e in seq["figure_errors"])
    assert (root / "out" / "figures" / "pred" / "plane_0000_depth.png").is_file()  # matplotlib pictures still drawn


def test_checkpoints_are_predicted_then_evaluated_like_prediction_folders(root):
    """A train-nd checkpoint is run on every test sequence (colonorm predict) and scored exactly as
    its prediction folder would be; its training config goes into the provenance."""
    import dataclasses

    import torch

    from colonorm.models import ModelConfig, NormDepth
    from colonorm.files import atomic_torch_save
    from colonorm.train import TrainConfig, config_to_dict

    torch.manual_seed(0)
    cfg = TrainConfig(width=64, height=64, model=ModelConfig())
    run_dir = root / "runs" / "tiny"
    run_dir.mkdir(parents=True)
    atomic_torch_save({"model": NormDepth(cfg.model).state_dict(), "config": json.dumps(config_to_dict(cfg)), "step": 0},
                      run_dir / "checkpoint.pt")
    (run_dir / "config.json").write_text(json.dumps(config_to_dict(cfg)))
    settings = dataclasses.replace(SETTINGS, resize_predictions=True, surfaces=False)
    rep = evaluate(root / "data", root / "folds.json", (), root / "out_ck", checkpoints=(run_dir / "checkpoint.pt",),
                   settings=settings, progress=False, figures=False)
    assert set(rep["methods"]) == {"tiny"}
    assert (root / "out_ck" / "predictions" / "tiny" / "plane" / "0000_depth.tiff").is_file()
    assert rep["provenance"]["checkpoints"]["tiny"]["config"]["width"] == 64
    same = evaluate(root / "data", root / "folds.json", (root / "out_ck" / "predictions" / "tiny",), root / "out_dir",
                    names=("tiny",), settings=settings, progress=False, figures=False)
    a, b = rep["methods"]["tiny"]["overall"]["depth"], same["methods"]["tiny"]["overall"]["depth"]
    assert a["abs_rel"]["mean"] == pytest.approx(b["abs_rel"]["mean"], rel=1e-12) and a["abs_rel"]["mean"] > 0
    with pytest.raises(EvaluationError, match="nope.pt: checkpoint does not exist"):
        evaluate(root / "data", root / "folds.json", (), root / "out_x", checkpoints=(root / "nope.pt",), progress=False)


def test_refiners_are_run_as_trained_and_evaluated_per_iteration_count(root):
    """A train-nr model (flat init here) predicts every test sequence for each iteration count; the
    rows are named '<run> <n>xNR' and score exactly as their prediction folders."""
    import dataclasses

    import torch

    from colonorm.models.refine import NormalDepthRefiner, RefineConfig

    from colonorm.data.dataset import TupleConfig
    from colonorm.data.regrid import ViewConfig
    from colonorm.lightfield import LightModel
    from colonorm.train_nr import TrainNRConfig, run_config

    torch.manual_seed(0)
    model = NormalDepthRefiner(RefineConfig(width=8, resblocks=1, integrator_width=4))
    run_dir = root / "runs" / "nr"
    run_dir.mkdir(parents=True)
    cfg = TrainNRConfig(model=model.cfg, init="flat", tuples=TupleConfig(view=ViewConfig(resolution=(64, 64), fov_deg=100.0)))
    config = run_config(cfg, LightModel.of(model.cfg))  # the record train-nr writes, as it writes it
    # a model of before the light was recorded: the same record without its light fields
    del config["light"], config["light_model"]
    torch.save({"model": model.state_dict(), "config": config}, run_dir / "model.pt")
    settings = dataclasses.replace(SETTINGS, resize_predictions=True, surfaces=False)
    rep = evaluate(root / "data", root / "folds.json", (), root / "out_nr", refiners=(run_dir / "model.pt",),
                   refiner_iterations=(1, 2), settings=settings, progress=False, figures=False)
    assert set(rep["methods"]) == {"nr 1xNR", "nr 2xNR"}
    assert rep["provenance"]["checkpoints"]["nr 2xNR"]["iterations"] == 2
    one = root / "out_nr" / "predictions" / "nr_1xNR"  # folder names: whitespace as '_'
    assert not list((root / "out_nr").rglob("* *"))
    assert (one / "plane" / "0000_depth.tiff").is_file()
    # a model saved without a light record ran with its config's mu (2.0), and says so
    from colonorm.train_nr import LEGACY_LIGHT_SOURCE

    for where in (rep["provenance"]["checkpoints"]["nr 2xNR"]["light"], json.loads((one / "plane" / "predict.json").read_text())["light"]):
        assert where == {"mu": 2.0, "profile": "cos", "offset_mm": [0.0, 0.0, 0.0], "intensity": None, "source": LEGACY_LIGHT_SOURCE}
    same = evaluate(root / "data", root / "folds.json", (one,), root / "out_nr_dir", names=("x",), settings=settings,
                    progress=False, figures=False)
    assert rep["methods"]["nr 1xNR"]["overall"]["depth"]["abs_rel"]["mean"] == pytest.approx(
        same["methods"]["x"]["overall"]["depth"]["abs_rel"]["mean"], rel=1e-12)
    with pytest.raises(EvaluationError, match="refiner model does not exist"):
        evaluate(root / "data", root / "folds.json", (), root / "out_y", refiners=(root / "nope.pt",), progress=False)


def test_evaluate_records_the_light_each_refiner_assumed(root):
    """A model whose record says mu 3.5 from a calibration: results.json, the prediction's predict.json
    and table1.md carry that light, and the prediction is the one of a mu-3.5 light field (it differs
    from the same networks run at mu 2)."""
    import dataclasses

    import tifffile
    import torch

    from colonorm.data.dataset import TupleConfig
    from colonorm.data.regrid import ViewConfig
    from colonorm.lightfield import LightModel
    from colonorm.models.refine import NormalDepthRefiner, RefineConfig, refine
    from colonorm.train_nr import TrainNRConfig, run_config

    torch.manual_seed(0)
    cfg = RefineConfig(width=8, resblocks=1, integrator_width=4, mu=3.5)
    model = NormalDepthRefiner(cfg)
    with torch.no_grad():  # large residuals, so the light field visibly matters
        model.normal_net.tail.weight.mul_(50.0)
    light = LightModel(mu=3.5, intensity=420.0, source="calibration cal/calibration.json")
    run_dir = root / "runs" / "calibrated"
    run_dir.mkdir(parents=True)
    config = run_config(TrainNRConfig(model=cfg, init="flat", light="cal/calibration.json",
                                      tuples=TupleConfig(view=ViewConfig(resolution=(W, H), fov_deg=100.0))), light)
    torch.save({"model": model.state_dict(), "config": config}, run_dir / "model.pt")
    settings = dataclasses.replace(SETTINGS, resize_predictions=True, surfaces=False)
    rep = evaluate(root / "data", root / "folds.json", (), root / "out_cal", refiners=(run_dir / "model.pt",), settings=settings,
                   progress=False, figures=False, amp=False)
    assert rep["provenance"]["checkpoints"]["calibrated 1xNR"]["light"] == light.to_dict()
    pred = root / "out_cal" / "predictions" / "calibrated_1xNR" / "plane"
    assert json.loads((pred / "predict.json").read_text())["light"] == light.to_dict()
    table = (root / "out_cal" / "table1.md").read_text()
    assert "- calibrated 1xNR: NR assumed the light mu 3.5, profile cos, offset [0.0, 0.0, 0.0] mm (calibration cal/calibration.json)" in table
    rgb = torch.from_numpy(cv2.imread(str(root / "data" / "plane" / "0000_color.png"))[..., ::-1].astype(np.float32) / 255).permute(2, 0, 1)[None]
    K_t = torch.from_numpy(K.astype(np.float32))[None]
    with torch.no_grad():
        at = {mu: refine(rgb, K_t, model.normal_net, model.integrator, dataclasses.replace(cfg, mu=mu)).depth[0, 0].numpy() for mu in (3.5, 2.0)}
    written = tifffile.imread(pred / "0000_depth.tiff")
    assert np.abs(written - at[3.5]).max() < 0.01 * np.abs(at[2.0] - at[3.5]).max()


def test_score_on_tissue_leaves_out_the_pixels_of_other_shapes(root):
    """Oracle: the left half of every frame is marked fluid (object id 2) and predicted 5x too far; scored on
    tissue only, the prediction is exact (the plane case above), scored on all pixels it is not."""
    import dataclasses

    seq, pred = root / "data" / "plane", root / "pred" / "plane"
    ids = np.ones((H, W), np.uint8)
    ids[:, : W // 2] = 2
    for i in range(N):
        cv2.imwrite(str(seq / f"{i:04d}_objects.png"), ids)
        depth = np.full((H, W), Z / 3, np.float32)
        depth[:, : W // 2] *= 5
        tifffile.imwrite(pred / f"{i:04d}_depth.tiff", encode_depth(depth))
    meta = json.loads((seq / "meta.json").read_text())
    meta["objects"] = {"1": {"name": "colon", "tissue": True}, "2": {"name": "fluid", "tissue": False}}
    (seq / "meta.json").write_text(json.dumps(meta))
    scores = {}
    for score_on in ("all", "tissue"):
        settings = dataclasses.replace(SETTINGS, score_on=score_on, surfaces=score_on == "tissue")  # fusion of tissue only
        rep = evaluate(root / "data", root / "folds.json", (root / "pred",), root / f"out_{score_on}", settings=settings,
                       progress=False, figures=False)
        scores[score_on] = rep["methods"]["pred"]["overall"]["depth"]["abs_rel"]["mean"]
        assert rep["provenance"]["settings"]["score_on"] == score_on
        table = (root / f"out_{score_on}" / "table1.md").read_text()
        assert ("Scored on tissue pixels only" in table) == (score_on == "tissue")
    assert scores["tissue"] < 1e-4 < 0.1 < scores["all"]
    assert rep["methods"]["pred"]["sequences"]["plane"]["scored_on"] == "tissue"
    # only the right halves (tissue) are fused: camera i at x = 3i sees them at x >= 3i, so nothing left of x = 0
    recon = trimesh.load(root / "out_tissue" / "meshes" / "pred" / "plane_recon.ply")
    assert len(recon.vertices) > 100 and recon.vertices[:, 0].min() > -2.0


def test_one_pose_source_fuses_every_row_and_the_table_names_it(root):
    """Oracle: the ground-truth depth as prediction. Fused through the ground-truth poses it gives back the
    plane (Chamfer ~0) whatever pose.txt says; through a predicted trajectory that no similarity maps onto the
    true one (cameras pushed 5 mm in and out along their axis) the Chamfer grows; a predicted trajectory equal to
    the truth up to scale (depth at the same scale) gives the plane again; and a row without pose.txt gets no Chamfer with 'predicted'."""
    preds = {}
    for name, shift in (("exact", None), ("twisted", [0.0, 5.0, -5.0, 5.0]), ("scaled", [0.0] * N)):
        d = root / name / "plane"
        d.mkdir(parents=True)
        for i in range(N):
            # the scaled row predicts depth and trajectory at one (twice the true) scale, as a monocular method does
            tifffile.imwrite(d / f"{i:04d}_depth.tiff", encode_depth(np.full((H, W), Z * (2 if name == "scaled" else 1), np.float32)))
        if shift is not None:
            T = poses()
            T[:, 2, 3] += shift
            T[:, :3, 3] *= 2.0 if name == "scaled" else 1.0
            (d / "pose.txt").write_text(format_poses(T))
        preds[name] = root / name
    rows = tuple(preds.values())
    gt_rep = evaluate(root / "data", root / "folds.json", rows, root / "out_gt", settings=SETTINGS, progress=False, figures=False)
    pr_rep = evaluate(root / "data", root / "folds.json", rows, root / "out_pred", settings=SETTINGS, progress=False, figures=False,
                      poses="predicted")
    gt_ch = {m: v["sequences"]["plane"].get("chamfer_mm") for m, v in gt_rep["methods"].items()}
    pr_ch = {m: v["sequences"]["plane"].get("chamfer_mm") for m, v in pr_rep["methods"].items()}
    assert all(c < 0.3 for c in gt_ch.values()), gt_ch
    assert pr_ch["scaled"] < 0.3 and pr_ch["twisted"] > 1.0 and pr_ch["exact"] is None, pr_ch
    assert any("poses 'predicted' and the prediction has no pose.txt" in n for n in pr_rep["methods"]["exact"]["sequences"]["plane"]["notes"])
    assert {v["sequences"]["plane"]["fusion_poses"].split()[0] for v in gt_rep["methods"].values()} == {"ground"}
    assert gt_rep["poses"] == "ground-truth" and pr_rep["poses"] == "predicted"
    assert json.loads((root / "out_pred" / "results.json").read_text())["provenance"]["settings"]["poses"] == "predicted"
    gt_md, pr_md = ((root / o / "table1.md").read_text() for o in ("out_gt", "out_pred"))
    assert "| Chamfer (mm, ground-truth poses) |" in gt_md and "| Chamfer (mm, predicted poses) |" in pr_md
    assert "every row fused through the ground-truth poses" in gt_md
    # one test sequence: the Chamfer cells name n instead of a spread over one value
    assert "+- 0.000" not in gt_md and f"{gt_ch['exact']:.3f} (n = 1)" in gt_md
    with pytest.raises(EvaluationError, match="poses: expected one of ground-truth, predicted, got 'aligned'"):
        evaluate(root / "data", root / "folds.json", rows, root / "out_bad", settings=SETTINGS, progress=False, poses="aligned")
    assert not (root / "out_bad").exists()


def _scores(x):
    """A result without its wall-clock timings (integrate_s_total, extract_s)."""
    if isinstance(x, dict):
        return {k: _scores(v) for k, v in x.items() if k not in ("integrate_s_total", "extract_s")}
    if isinstance(x, list):
        return [_scores(v) for v in x]
    return x


@pytest.mark.slow
def test_pictures_drawn_in_the_background_leave_results_and_pictures_as_drawn_in_place(root):
    """Oracle: the same sequence evaluated with the pictures drawn in place (no background thread): the same
    numbers, byte-identical pictures, and the same recorded failure when the mesh picture cannot be drawn."""
    from colonorm.evaluate import _jsonable, _Pictures, evaluate_sequence

    def once(folder, pictures):
        r = evaluate_sequence(root / "data" / "plane", root / "pred" / "plane", SETTINGS, out_mesh=folder / "m",
                              fig_dir=folder / "fig", figure_frames=1, label="x", pictures=pictures)
        if pictures is not None:
            assert r["figure_errors"] == []  # failures are recorded when settled, not before
            pictures.settle(r)
        return _scores(_jsonable(r)), {p.name: p.read_bytes() for p in sorted((folder / "fig").iterdir())}

    in_place = once(root / "a", None)
    with _Pictures() as pictures:
        background = once(root / "b", pictures)
    assert background == in_place
    assert sorted(in_place[1]) == ["plane_0000_depth.png", "plane_mesh.png"]


def test_a_failed_background_picture_is_recorded_like_one_drawn_in_place(root, monkeypatch):
    import pyvista

    from colonorm.evaluate import _Pictures, evaluate_sequence

    monkeypatch.setattr(pyvista, "Plotter", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("no OpenGL context")))
    errors = []
    for pictures in (None, _Pictures()):
        r = evaluate_sequence(root / "data" / "plane", root / "pred" / "plane", SETTINGS, fig_dir=root / "fig", figure_frames=0,
                              pictures=pictures)
        if pictures is not None:
            pictures.settle()
            pictures.pool.shutdown()
        errors.append(r["figure_errors"])
    assert errors[0] == errors[1] and len(errors[0]) == 1 and "no OpenGL context" in errors[0][0]


def test_a_second_ctrl_c_waits_for_the_picture_being_drawn_before_the_folder_is_released(tmp_path, monkeypatch):
    """Oracle: the order of events. A first Ctrl-C ends the block while a picture is being drawn, a second one
    (a real SIGINT to the main thread) arrives while it is waited for; the picture is written before the output
    folder is sealed and released, its manifest record matches it, the picture not started yet is never drawn,
    and the first Ctrl-C is the one raised."""
    import signal
    import threading
    import time

    from colonorm.evaluate import _Pictures
    from colonorm.files import OwnedFolder

    events, second = [], threading.Event()

    def on_sigint(signum, frame):
        events.append("second ctrl-c")
        second.set()
        raise KeyboardInterrupt("second")

    release = OwnedFolder.close
    monkeypatch.setattr(OwnedFolder, "close", lambda self: (events.append("folder released"), release(self))[1])
    started, main = threading.Event(), threading.main_thread().ident

    def picture(path):
        started.set()
        time.sleep(0.5)  # the main thread is waiting for this picture by now
        signal.pthread_kill(main, signal.SIGINT)
        assert second.wait(10)
        time.sleep(0.3)
        path.write_bytes(b"picture")
        events.append("written")

    old = signal.signal(signal.SIGINT, on_sigint)
    try:
        with pytest.raises(KeyboardInterrupt, match="first"):
            with OwnedFolder(tmp_path / "out", "colonorm evaluate") as f, _Pictures() as p:
                p.draw({}, lambda: picture(f.claim("figures/a.png")))
                p.draw({}, lambda: events.append("not started yet, drawn"))
                assert started.wait(10)
                raise KeyboardInterrupt("first")
    finally:
        signal.signal(signal.SIGINT, old)
    assert events == ["second ctrl-c", "written", "folder released"]
    with OwnedFolder(tmp_path / "out", "colonorm evaluate") as g:
        assert g.verified("figures/a.png")


def test_the_cache_is_keyed_by_content_not_by_times_or_the_revision(root):
    """Oracle: the key of the folders as written; touched files, a copied folder and a meta.json rewritten with
    another git revision and timing keep it; one changed depth value (same file size) changes it, and so does a
    changed meta.json entry that is scored."""
    import os
    import shutil

    from colonorm.evaluate import _Cache

    def key(gt, pred):
        return _Cache(None, SETTINGS, False, 0).key(gt, pred)

    gt, pred = root / "data" / "plane", root / "pred" / "plane"
    k0 = key(gt, pred)
    for p in [*gt.iterdir(), *pred.iterdir()]:
        os.utime(p, ns=(10**18, 10**18))
    meta = json.loads((gt / "meta.json").read_text())
    (gt / "meta.json").write_text(json.dumps({**meta, "git_revision": "0123abcd", "timing_s": {"render": 9.5}}))
    (gt / "manifest.jsonl").write_text('{"format": "colonorm-lab manifest"}\n')  # the writing tool's bookkeeping
    shutil.copytree(gt, root / "copy" / "plane")
    assert key(gt, pred) == k0 == key(root / "copy" / "plane", pred)
    d = tifffile.imread(pred / "0002_depth.tiff")
    d[3, 4] += 1
    tifffile.imwrite(pred / "0002_depth.tiff", d)
    k1 = key(gt, pred)
    assert k1 != k0
    (gt / "meta.json").write_text(json.dumps({**meta, "view_type": ["barrel"] * N}))  # what is scored changed
    assert key(gt, pred) != k1


def test_a_rerun_on_touched_files_is_read_from_the_cache(root, monkeypatch):
    import os

    import colonorm.evaluate as ev

    first = run(root)
    for p in (root / "data" / "plane").iterdir():
        os.utime(p, ns=(10**18, 10**18))
    monkeypatch.setattr(ev, "evaluate_sequence", lambda *a, **k: pytest.fail("scored again"))
    again = run(root)
    assert again["methods"] == first["methods"]


def test_a_result_read_from_the_cache_names_the_folders_evaluated_now(root, monkeypatch):
    """Oracle: the folders passed. The ground truth and the prediction copied elsewhere and evaluated into the same
    out: the scores come from the cache, the sequence and prediction folders named are the copies."""
    import shutil

    import colonorm.evaluate as ev

    first = run(root)
    shutil.copytree(root / "data", root / "moved" / "data")
    shutil.copytree(root / "pred", root / "moved" / "pred")
    (root / "moved" / "folds.json").write_bytes((root / "folds.json").read_bytes())
    monkeypatch.setattr(ev, "evaluate_sequence", lambda *a, **k: pytest.fail("scored again"))
    again = evaluate(root / "moved" / "data", root / "moved" / "folds.json", (root / "moved" / "pred",), root / "out",
                     settings=SETTINGS, progress=False, figures=False)
    seq = json.loads((root / "out" / "results.json").read_text())["methods"]["pred"]["sequences"]["plane"]
    assert seq["sequence_dir"] == str(root / "moved" / "data" / "plane")
    assert seq["prediction_dir"] == str(root / "moved" / "pred" / "plane")
    assert again["methods"]["pred"]["sequences"]["plane"] == seq
    old = first["methods"]["pred"]["sequences"]["plane"]
    assert {k: v for k, v in seq.items() if not k.endswith("_dir")} == {k: v for k, v in old.items() if not k.endswith("_dir")}


def test_the_cache_key_holds_the_c3vd_calibration_file_a_sequence_without_meta_json_reads(root):
    """Oracle: :func:`c3vd_calibration_path` (the file the sequence reader takes the camera from). Without meta.json,
    the values file beside the sequence's folder is part of the key (another file content, another key; the same
    content in the other place C3VD's download unpacks to, the same key); with meta.json it is not read, nor keyed."""
    from colonorm.data.c3vd import C3VD_CALIBRATION_FOLDER, c3vd_calibration_path
    from colonorm.evaluate import _Cache
    from colonorm.layout.cameras import C3VD_CALIBRATION_FILE

    def key(gt):
        return _Cache(None, SETTINGS, False, 0).key(gt, root / "pred" / "plane")

    gt, data = root / "data" / "plane", root / "data"
    with_meta = key(gt)
    (data / C3VD_CALIBRATION_FILE).write_text("1350 1080 679.5 544.0 769.2 -0.0008 6.3e-07 -1.2e-09 1.0 0.003 -0.003\n")
    assert key(gt) == with_meta  # meta.json's camera is the one read
    (gt / "meta.json").unlink()
    assert c3vd_calibration_path(gt) == data / C3VD_CALIBRATION_FILE
    k1 = key(gt)
    assert "calibration" in k1 and k1["gt"] != with_meta["gt"]
    (data / C3VD_CALIBRATION_FILE).write_text("1350 1080 679.5 544.0 769.2 -0.0008 6.3e-07 -1.2e-09 1.0 0.003 -0.004\n")
    k2 = key(gt)
    assert k2 != k1 and k2["gt"] == k1["gt"]
    (data / C3VD_CALIBRATION_FOLDER).mkdir()
    (data / C3VD_CALIBRATION_FILE).rename(data / C3VD_CALIBRATION_FOLDER / C3VD_CALIBRATION_FILE)
    assert c3vd_calibration_path(gt) == data / C3VD_CALIBRATION_FOLDER / C3VD_CALIBRATION_FILE
    assert key(gt) == k2
    (data / C3VD_CALIBRATION_FOLDER / C3VD_CALIBRATION_FILE).unlink()
    assert c3vd_calibration_path(gt) is None and "calibration" not in key(gt)  # the built-in calibration


def test_fusion_gives_the_same_surface_with_any_torch_thread_count():
    """Oracle: the same fusion with 1 and 2 torch threads (evaluate fuses with one); the thread count is restored."""
    import torch

    from colonorm.evaluate import _fusion_threads
    from colonorm.recon import fuse

    depth = np.full((N, H, W), Z, np.float32) + np.linspace(0, 2, W, dtype=np.float32)
    meshes = []
    old = torch.get_num_threads()
    for threads in (1, 2):
        torch.set_num_threads(threads)
        meshes.append(fuse(depth, poses(), K, SETTINGS.fusion.__class__(voxel_mm=1.0, trunc_mm=3.0), progress=False).mesh)
    torch.set_num_threads(2)
    with _fusion_threads(FusionConfig()):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2
    torch.set_num_threads(old)
    assert np.array_equal(meshes[0].vertices, meshes[1].vertices) and np.array_equal(meshes[0].faces, meshes[1].faces)


def test_method_labels_become_folder_names_without_spaces(root):
    """Oracle: the documented rule (whitespace -> '_', '/' -> '__'): the label "my method" keeps its name in
    the results and writes figures/my_method/; two labels meeting in one folder name are refused."""
    import dataclasses

    settings = dataclasses.replace(SETTINGS, surfaces=False)
    rep = evaluate(root / "data", root / "folds.json", (root / "pred",), root / "out", names=("my method",), settings=settings,
                   progress=False, figure_frames=1)
    assert set(rep["methods"]) == {"my method"}
    assert (root / "out" / "figures" / "my_method" / "plane_0000_depth.png").is_file()
    assert not [p for p in (root / "out").rglob("*") if " " in p.name]
    with pytest.raises(EvaluationError, match="names: expected distinct method names"):
        run(root, preds=(root / "pred", root / "pred"), names=("a b", "a_b"))
