"""train_nd: presets, resolved config, bit-for-bit resume after a kill, DDP with 2 gloo processes, validation.

The data is a textured plane seen by a translating pinhole camera, written in the C3VD layout by
the test itself (colonorm's tests do not import the simulator): :func:`write_plane_sequence`, the
``plane`` and ``full_run`` fixtures of ``tests/colonorm/conftest.py`` (shared with test_predict.py).
"""

import dataclasses
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
import torch

import colonorm.train as train_mod
from colonorm.data.c3vd import encode_depth, encode_normals, format_poses, frame_name
from colonorm.losses import MONODEPTH2, InitLossWeights
from colonorm.models.resnet import ResNet18Encoder
from colonorm.run import read_log
from colonorm.train import TrainConfig, config_from_cli, load_checkpoint, preset_config, train_nd

ROOT = Path(__file__).resolve().parents[2]
W = H = 64
F_PX = 40.0
PLANE_Z = 40.0


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def write_plane_sequence(root: Path, n_frames: int = 6, step_mm=(1.0, 0.3, 1.0)) -> Path:
    """A textured plane z_world = 40 mm; camera i at i * step_mm, axes aligned with the world."""
    root.mkdir(parents=True)
    K = np.array([[F_PX, 0, (W - 1) / 2], [0, F_PX, (H - 1) / 2], [0, 0, 1.0]])
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ray = np.stack([(u - K[0, 2]) / F_PX, (v - K[1, 2]) / F_PX, np.ones_like(u)], -1)
    poses = []
    for i in range(n_frames):
        c = np.asarray(step_mm) * i
        T = np.eye(4)
        T[:3, 3] = c
        poses.append(T)
        z = PLANE_Z - c[2]
        X = c + z * ray
        x, y = X[..., 0], X[..., 1]
        rgb = np.stack([0.5 + 0.3 * np.sin(0.9 * x) * np.cos(0.7 * y), 0.4 + 0.25 * np.sin(0.5 * x + 1.3 * y),
                        0.45 + 0.3 * np.cos(1.1 * y - 0.4 * x)], -1).clip(0, 1)
        cv2.imwrite(str(root / frame_name(i, "color")), cv2.cvtColor((rgb * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR))
        tifffile.imwrite(root / frame_name(i, "depth"), encode_depth(np.full((H, W), z)))
        tifffile.imwrite(root / frame_name(i, "normals"), encode_normals(np.broadcast_to([0.0, 0.0, -1.0], (H, W, 3))))
        cv2.imwrite(str(root / frame_name(i, "occlusion")), np.zeros((H, W), np.uint8))
    (root / "pose.txt").write_text(format_poses(np.stack(poses)))
    meta = {"intrinsics": {"model": "pinhole", "width": W, "height": H, "K": K.tolist()}, "view_type": ["enface"] * n_frames}
    (root / "meta.json").write_text(json.dumps(meta))
    return root


def config(plane, out, **kw):
    base = dict(data=(plane,), out=out, width=W, height=H, batch_size=2, steps=5, lr=1e-4, num_workers=0, progress=False,
                log_every=1, checkpoint_every=3, val_every=0)
    base.update(kw)
    return preset_config(base.pop("preset", "normdepth"), **base)


def params(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def test_presets_set_their_defaults():
    """Oracle: the presets' definitions (docs/METHOD.md section 1): normdepth is the default L_init; the ablation differs by
    lambda_1 = 0 only; monodepth2 is Monodepth2's objective, field by field."""
    w = InitLossWeights()
    nd = preset_config("normdepth")
    assert nd.model.normals and nd.weights == w
    ab = preset_config("normdepth-no-lnorm")
    assert ab.model.normals and ab.weights == dataclasses.replace(w, normal=0.0)
    md = preset_config("monodepth2")
    assert not md.model.normals and md.weights == MONODEPTH2
    assert (MONODEPTH2.normal, MONODEPTH2.depth, MONODEPTH2.orthogonality, MONODEPTH2.smoothness) == (0, 0, 0, 1e-3)
    assert (MONODEPTH2.specular, MONODEPTH2.invalid_projections, MONODEPTH2.photo_mean, MONODEPTH2.smoothness_scale,
            MONODEPTH2.smoothness_of, MONODEPTH2.automask) == (False, "border", "all", "native", "disparity", True)


@pytest.mark.parametrize("argv, expect", [
    (["--preset", "monodepth2", "--weights.depth", "0.3"], {"weights.depth": 0.3, "model.normals": False, "weights.specular": False}),
    (["--preset", "normdepth", "--model.no-normals"], {"model.normals": False, "weights.normal": 0.2}),
    (["--weights.photo-mean", "masked", "--preset=normdepth-no-lnorm"], {"weights.photo_mean": "masked", "weights.normal": 0.0}),
    ([], {"preset": "normdepth", "model.normals": True, "weights.invalid_projections": "mask"}),
])
def test_explicit_flags_win_over_the_preset(argv, expect):
    """Oracle: the flags given; every other field is the preset's default."""
    cfg = config_from_cli(argv, "colonorm train-nd")
    for key, value in expect.items():
        obj = cfg
        for part in key.split("."):
            obj = getattr(obj, part)
        assert obj == value, key


def test_a_preset_name_alone_is_refused():
    """A config labelled monodepth2 that holds normdepth's networks and loss would silently train NormDepth."""
    with pytest.raises(ValueError, match=r"preset: 'monodepth2' labels exactly the normdepth preset's networks and loss .* "
                       r"preset_config\('monodepth2', ...\); on the command line these values are --preset normdepth"):
        TrainConfig(preset="monodepth2")
    # changes to a preset's networks or loss keep the rest of the preset
    md = preset_config("monodepth2", model={"num_scales": 3}, weights={"depth": 0.3})
    assert not md.model.normals and md.model.num_scales == 3
    assert md.weights == dataclasses.replace(MONODEPTH2, depth=0.3)


def test_config_errors():
    with pytest.raises(ValueError, match="width, height: expected multiples of 32 and at least 64, got 80x64"):
        TrainConfig(width=80, height=64)
    with pytest.raises(ValueError, match="preset: expected one of"):
        TrainConfig(preset="monodepth3")
    with pytest.raises(ValueError, match="batch_size: expected an integer >= 1"):
        TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="data: expected at least one sequence folder"):
        train_nd(TrainConfig(data=(), out=Path("/nonexistent/never-written")))


def test_run_outputs(full_run):
    cfg, res = full_run
    out = cfg.out
    assert res.step == 5 and len(res.losses) == 5 and all(np.isfinite(res.losses))
    info = json.loads((out / "config.json").read_text())
    assert info["config"]["preset"] == "normdepth" and info["config"]["weights"]["normal"] == InitLossWeights().normal
    assert info["world_size"] == 1 and info["device"] == "cpu" and info["train_tuples"] == 4
    log = read_log(out / "log.jsonl")
    train_recs = [r for r in log if "loss" in r]
    assert [r["step"] for r in train_recs] == [1, 2, 3, 4, 5]
    assert np.allclose([r["loss"]["total"] for r in train_recs], res.losses, rtol=1e-6)
    assert all(r["steps_per_s"] > 0 and {"photo", "normal", "depth", "orthogonality", "smoothness"} <= set(r["loss"]) for r in train_recs)
    val = [r["val"] for r in log if "val" in r]
    assert len(val) == 1 and val[0]["n_images"] == 4 and 0 <= val[0]["abs_rel"] < 1 and val[0] == res.val
    png = cv2.imread(str(out / "loss_curves.png"))
    assert png is not None and png.shape[0] > 100
    _, saved_cfg, step = load_checkpoint(out / "checkpoint.pt")
    assert step == 5 and saved_cfg == cfg


def test_tensorboard_shows_what_log_jsonl_holds(full_run):
    """Oracle: log.jsonl (the same records), read back through TensorBoard's own event reader."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg, res = full_run
    folder = cfg.out / "tensorboard" / cfg.out.name  # TensorBoard's run is named after the output folder
    files = sorted(folder.glob("events.out.tfevents.*"))
    assert len(files) == 1 and sorted(p.name for p in (cfg.out / "tensorboard").iterdir()) == [cfg.out.name]
    records = [json.loads(line) for line in (cfg.out / "manifest.jsonl").read_text().splitlines()]
    sealed = [r for r in records if r.get("path") == f"tensorboard/{cfg.out.name}/{files[0].name}" and "sha256" in r]
    assert sealed and sealed[-1]["size"] == files[0].stat().st_size  # recorded first, hashed when the run closed
    ea = EventAccumulator(str(files[0]), size_guidance={"images": 0, "scalars": 0})
    ea.Reload()
    log = read_log(cfg.out / "log.jsonl")
    for term in ("total", "photo", "normal", "depth", "orthogonality", "smoothness"):
        got = [(e.step, e.value) for e in ea.Scalars(f"loss/{term}")]
        want = [(r["step"], r["loss"][term]) for r in log if "loss" in r]
        assert [g[0] for g in got] == [w[0] for w in want]
        assert np.allclose([g[1] for g in got], [w[1] for w in want], rtol=1e-6, atol=1e-9)
    assert [e.step for e in ea.Scalars("lr")] == [1, 2, 3, 4, 5]
    assert np.isclose(ea.Scalars("val/abs_rel")[-1].value, res.val["abs_rel"], rtol=1e-6)
    assert "val/n_images" not in ea.Tags()["scalars"] and res.val["n_images"] == 4  # a count in log.jsonl, not a curve


def test_tensorboard_images_are_labelled_with_ground_truth_and_every_scale(full_run):
    """Oracle: the model's scales (cfg.model.num_scales), the input size H x W and the colour bars' width
    (colonorm.layout.drawing, drawn at the same height): each image tag with the shape it must have."""
    import matplotlib
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from colonorm.layout import drawing as pic

    cfg, _ = full_run
    (f,) = (cfg.out / "tensorboard" / cfg.out.name).glob("events.out.tfevents.*")
    ea = EventAccumulator(str(f), size_guidance={"images": 0})
    ea.Reload()
    bar = pic.depth_bar(H, pic.lut(matplotlib.colormaps[pic.DEPTH_CMAP]), 10.0).shape[1]
    err_bar = pic.error_bar(H, pic.lut(matplotlib.colormaps[pic.ERROR_CMAP])).shape[1]
    want = {"val/target": (H, W, 3), "val/depth_gt": (H, W + bar, 3), "val/normals": (H, W, 3), "val/error": (H, W + err_bar, 3),
            **{f"val/depth_scale{s}": (H, W + bar, 3) for s in range(cfg.model.num_scales)}}
    assert sorted(ea.Tags()["images"]) == sorted(want)
    for tag, shape in want.items():
        (img,) = ea.Images(tag)
        picture = cv2.imdecode(np.frombuffer(img.encoded_image_string, np.uint8), cv2.IMREAD_COLOR)
        assert img.step == 5 and picture.shape == shape and picture.std() > 1, tag


def test_validation_is_median_scaled(full_run, plane):
    """On the plane (constant ground truth), a constant prediction of any scale is perfect after median scaling."""
    from colonorm.data.dataset import FrameTupleDataset, TupleConfig
    from colonorm.data.regrid import ViewConfig

    class Constant(torch.nn.Module):
        training = False

        def predict_depth(self, images, K):
            return [torch.full_like(images[:, :1], 3.0)], None

    ds = FrameTupleDataset([plane], TupleConfig(view=ViewConfig(resolution=(W, H))))
    val = train_mod.validate(Constant(), ds, torch.device("cpu"), 8)
    assert val["n_images"] == 4 and val["abs_rel"] < 1e-3 and val["rmse_mm"] < 0.05


def test_resume_after_kill_is_bit_for_bit(full_run, plane, tmp_path, monkeypatch):
    cfg_full, _ = full_run
    full_model, _, _ = load_checkpoint(cfg_full.out / "checkpoint.pt")
    out = tmp_path / "killed"
    cfg = dataclasses.replace(cfg_full, out=out, val_data=(), val_every=0)
    calls = {"n": 0}
    real = train_mod.batch_loss

    def dies_in_step_5(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt("killed")
        return real(*a, **kw)

    monkeypatch.setattr(train_mod, "batch_loss", dies_in_step_5)
    with pytest.raises(KeyboardInterrupt):
        train_nd(cfg)
    monkeypatch.setattr(train_mod, "batch_loss", real)
    _, _, step = load_checkpoint(out / "checkpoint.pt")
    assert step == 3  # checkpoint_every = 3: steps 4 is lost, no more than one interval
    with pytest.raises(ValueError, match="exists; pass --resume"):
        train_nd(cfg)
    with pytest.raises(ValueError, match=r"resume: the checkpoint was trained with another config \(lr: 0.0001 -> 0.001\)"):
        train_nd(dataclasses.replace(cfg, resume=True, lr=1e-3))
    res = train_nd(dataclasses.replace(cfg, resume=True))
    assert res.resumed_from == 3 and res.step == 5 and len(res.losses) == 2
    resumed, _, _ = load_checkpoint(out / "checkpoint.pt")
    a, b = params(full_model), params(resumed)
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, different[:5]
    steps = [r["step"] for r in read_log(out / "log.jsonl") if "loss" in r]
    assert steps == [1, 2, 3, 4, 5]  # the log was cut back to the checkpoint, then continued
    # TensorBoard reads the folder as one run: the resumed file hides the killed run's steps after the checkpoint
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    assert len(list((out / "tensorboard" / out.name).glob("events.out.tfevents.*"))) == 2
    ea = EventAccumulator(str(out / "tensorboard" / out.name), size_guidance={"scalars": 0})
    ea.Reload()
    total = ea.Scalars("loss/total")
    assert [e.step for e in total] == [1, 2, 3, 4, 5]
    want = {r["step"]: r["loss"]["total"] for r in read_log(out / "log.jsonl") if "loss" in r}
    assert np.allclose([e.value for e in total], [want[e.step] for e in total], rtol=1e-6)


def test_monodepth2_preset_trains_without_normals(plane, tmp_path):
    res = train_nd(config(plane, tmp_path / "md2", preset="monodepth2", steps=1))
    model, cfg, _ = load_checkpoint(res.out / "checkpoint.pt")
    assert model.normal_decoder is None and not cfg.model.normals
    rec = [r for r in read_log(res.out / "log.jsonl") if "loss" in r][0]["loss"]
    assert rec["normal"] == 0 and rec["depth"] == 0 and rec["orthogonality"] == 0 and rec["photo"] > 0


def test_encoder_weights_option(plane, tmp_path):
    with pytest.raises(FileNotFoundError, match="encoder weights: .*missing.pth does not exist"):
        train_nd(config(plane, tmp_path / "w", steps=1, encoder_weights=tmp_path / "missing.pth"))
    # Oracle: a torchvision-style file of known values; after one Adam step of lr 1e-7 both encoders hold them
    # (each weight moves by at most ~lr), the depth encoder as given, the pose encoder's conv1 split over its frames
    gen = torch.Generator().manual_seed(5)
    state = {k: torch.randn(v.shape, generator=gen) if v.is_floating_point() else v
             for k, v in ResNet18Encoder(1).state_dict().items()}
    state["fc.weight"] = torch.zeros(1000, 512)  # torchvision's classifier is ignored
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    train_nd(config(plane, tmp_path / "loaded", steps=1, lr=1e-7, encoder_weights=path))
    model, _, _ = load_checkpoint(tmp_path / "loaded" / "checkpoint.pt")
    for name in ("layer3.1.conv2.weight", "conv1.weight"):
        got = model.encoder.state_dict()[name]
        assert torch.allclose(got, state[name], atol=1e-5), name
    pose_conv1 = model.pose_encoder.state_dict()["conv1.weight"]
    frames = pose_conv1.shape[1] // 3
    assert torch.allclose(pose_conv1, state["conv1.weight"].repeat(1, frames, 1, 1) / frames, atol=1e-5)
    train_nd(config(plane, tmp_path / "fresh", steps=1, lr=1e-7))  # without the option: not those values
    fresh, _, _ = load_checkpoint(tmp_path / "fresh" / "checkpoint.pt")
    assert not torch.allclose(fresh.encoder.state_dict()["conv1.weight"], state["conv1.weight"], atol=1e-2)


def test_ddp_two_gloo_processes(plane, tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "colonorm.train",
           "--data", str(plane), "--out", str(out), "--resolution", str(W), str(H), "--batch-size", "1", "--steps", "2",
           "--num-workers", "0", "--no-progress", "--log-every", "1", "--device", "cpu"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)
    try:
        _, stderr = proc.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # torchrun and its workers
        proc.communicate()
        raise
    assert proc.returncode == 0, stderr[-3000:]
    info = json.loads((out / "config.json").read_text())
    assert info["world_size"] == 2
    _, _, step = load_checkpoint(out / "checkpoint.pt")
    assert step == 2
    recs = [r for r in read_log(out / "log.jsonl") if "loss" in r]
    assert [r["step"] for r in recs] == [1, 2]  # one record per step: rank 0 writes, the loss is the mean over ranks


def test_train_on_clinical_video(plane, tmp_path):
    """A video without ground truth trains (the intrinsics given); without them the error says what to pass."""
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    for i in range(6):
        writer.write(cv2.imread(str(plane / frame_name(i, "color"))))
    writer.release()
    with pytest.raises(ValueError, match="a video needs the intrinsics"):
        train_nd(config(video, tmp_path / "no_k", steps=1))
    cfg = config(video, tmp_path / "run", steps=2, video_intrinsics=(F_PX, F_PX, (W - 1) / 2, (H - 1) / 2))
    res = train_nd(cfg)
    assert res.step == 2 and all(np.isfinite(res.losses))
    saved = json.loads((cfg.out / "config.json").read_text())
    assert saved["config"]["video_intrinsics"] == [F_PX, F_PX, (W - 1) / 2, (H - 1) / 2]
    _, again, _ = load_checkpoint(cfg.out / "checkpoint.pt")
    assert again.video_intrinsics == cfg.video_intrinsics


def test_configs_saved_before_newer_fields_load_as_they_ran():
    """A config dict without the gradient-routing flags and video fields (written before they existed) loads
    with the behaviour it was trained with: every gradient path open, no video."""
    from colonorm.train import config_from_dict, config_to_dict

    d = config_to_dict(TrainConfig())
    for k in ("video_intrinsics", "video_every"):
        del d[k]
    for k in ("orthogonality_to_depth", "consistency_to_pose"):
        del d["weights"][k]
    cfg = config_from_dict(d)
    assert cfg.weights.orthogonality_to_depth and cfg.weights.consistency_to_pose
    assert cfg.video_intrinsics is None and cfg.video_every == 1
    assert not TrainConfig().weights.orthogonality_to_depth and not TrainConfig().weights.consistency_to_pose


@pytest.mark.slow
def test_a_run_from_before_the_seed_scheme_resumes_with_scheme_1(plane, tmp_path):
    """Oracle: a straight 5-step run at seed scheme 1. A 3-step run at scheme 1 whose checkpoint's config is
    stripped of ``seed_scheme`` (as written before the field) resumes with the default config (scheme 2) to the
    same weights: the guard does not see it as changed, and it goes on with the scheme it began with."""
    from colonorm.files import OwnedFolder, torch_bytes

    straight = train_nd(config(plane, tmp_path / "straight", seed_scheme=1, tensorboard=False))
    old = config(plane, tmp_path / "old", stop_after=3, seed_scheme=1, tensorboard=False)
    train_nd(old)
    ck = torch.load(old.out / "checkpoint.pt", weights_only=True)
    recorded = json.loads(ck["config"])
    assert recorded["seed_scheme"] == 1
    del recorded["seed_scheme"]
    with OwnedFolder(old.out, train_mod.TOOL) as folder:  # rewritten through the folder's manifest, as that run wrote it
        folder.write_bytes("checkpoint.pt", torch_bytes({**ck, "config": json.dumps(recorded)}))
    res = train_nd(config(plane, tmp_path / "old", tensorboard=False, resume=True))  # seed_scheme: the default, 2
    assert res.resumed_from == 3 and res.step == 5
    assert json.loads((old.out / "config.json").read_text())["config"]["seed_scheme"] == 1
    a, b = params(load_checkpoint(straight.out / "checkpoint.pt")[0]), params(load_checkpoint(old.out / "checkpoint.pt")[0])
    assert not [k for k in a if not torch.equal(a[k], b[k])]


def test_a_config_saved_before_a_loss_term_reads_that_term_as_off(monkeypatch):
    """A lambda of L_init missing from a saved config (its run had no such term) reads as 0, whatever the
    field's default; the fields the table names keep their recorded values. Oracle: the table's rule."""
    from colonorm.config_io import TRAIN_ND_CONFIG_LEGACY
    from colonorm.configs import TERM_WEIGHTS
    from colonorm.train import config_from_dict, config_to_dict

    assert {k: TRAIN_ND_CONFIG_LEGACY["weights"][k] for k in TERM_WEIGHTS} == dict.fromkeys(TERM_WEIGHTS, 0.0)
    d = config_to_dict(TrainConfig())
    del d["weights"]["orthogonality"]
    cfg = config_from_dict(d)
    assert cfg.weights.orthogonality == 0.0 and TrainConfig().weights.orthogonality == 0.1
    assert dataclasses.replace(cfg.weights, orthogonality=0.1) == TrainConfig().weights
    assert config_from_dict(config_to_dict(TrainConfig())) == TrainConfig()
