"""colonorm predict: C3VD-layout depth, normals and chained poses of a sequence or a video from a train-nd checkpoint.

The checkpoint is ``full_run`` (five train-nd steps on the textured plane of test_train.py); oracles:
the decoded outputs against the network run by hand on the same view (pose chaining), unit normals
facing the camera's rays, depth within the model's range, bfloat16 against float32, the messages of
bad inputs.
"""

import json

import cv2
import numpy as np
import pytest
import torch

from colonorm.data.c3vd import frame_name, parse_poses, read_depth, read_normals
from colonorm.predict import predict
from colonorm.train import load_checkpoint
from tests.colonorm.test_train import F_PX, H, W

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_predict_writes_c3vd_outputs(full_run, plane, tmp_path):
    cfg, _ = full_run
    out = tmp_path / "pred"
    res = predict(cfg.out / "checkpoint.pt", plane, out, batch_size=4, strip_frames=3, amp=False)  # float32: exact oracles below
    assert res.frames == 6
    model, _, _ = load_checkpoint(cfg.out / "checkpoint.pt")
    K = torch.tensor(res.K, dtype=torch.float32)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    ray = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)], -1).numpy()
    for i in range(6):
        depth, valid = read_depth(out / frame_name(i, "depth"))
        assert depth.shape == (H, W) and valid.all()
        assert depth.min() >= model.cfg.min_depth_mm - 0.01 and depth.max() <= model.cfg.max_depth_mm
        n, nvalid = read_normals(out / frame_name(i, "normals"))
        assert nvalid.all() and np.allclose(np.linalg.norm(n, axis=-1), 1, atol=1e-4)
        assert (np.sum(n * ray, -1) <= 1e-3).all()  # facing the camera (up to the 16-bit quantisation)
    poses = parse_poses((out / "pose.txt").read_text())
    assert poses.shape == (6, 4, 4) and np.allclose(poses[0], np.eye(4))
    # chaining: world_T_cam[i] = world_T_cam[i-1] @ prev_T_cur, prev_T_cur from the pose network
    from colonorm.data.c3vd import open_sequence
    from colonorm.data.regrid import View, ViewConfig

    seq = open_sequence(plane)
    view = View(seq.camera, ViewConfig(resolution=(W, H)))
    imgs = [torch.from_numpy(view.apply(seq.read_frame(i, gt=False)).rgb).permute(2, 0, 1)[None] for i in (2, 3)]
    with torch.no_grad():
        prev_T_cur = model.predict_pose(imgs[1], imgs[0], -1)[0].double().numpy()
    assert np.allclose(poses[3], poses[2] @ prev_T_cur, atol=1e-5)
    strip = cv2.imread(str(out / "strip.png"))[..., ::-1]
    # three rows (colour, depth, normals) of the three shown frames, 2-pixel gaps, and the depth colour bar
    assert strip.shape[0] == 3 * H and strip.shape[1] > 3 * W + 4
    frame0 = view.apply(seq.read_frame(0, gt=False)).rgb
    assert np.abs(strip[H // 2:H, :W].astype(float) - np.round(255 * frame0[H // 2:H])).max() <= 1  # below the label
    bar = strip[H:2 * H, 3 * W + 4:]
    assert bar.max() > 0 and not strip[:H, 3 * W + 4:].any()  # the bar beside the depth row only
    info = json.loads((out / "predict.json").read_text())
    assert info["frames"] == 6 and info["normals"] == "predicted" and info["precision"]["networks"] == "float32"


def test_predict_in_bfloat16_is_close_to_float32(full_run, plane, tmp_path):
    """Where the CPU has bfloat16 units, predict runs the networks in bfloat16: the depth differs from
    float32's by well under the 1 % that median-scaled metrics resolve here; elsewhere it is float32."""
    from colonorm.precision import cpu_has_bf16

    cfg, _ = full_run
    predict(cfg.out / "checkpoint.pt", plane, tmp_path / "f32", amp=False)
    predict(cfg.out / "checkpoint.pt", plane, tmp_path / "auto")
    info = json.loads((tmp_path / "auto" / "predict.json").read_text())
    assert info["precision"]["networks"] == ("bfloat16" if cpu_has_bf16() else "float32")
    for i in range(6):
        a, _ = read_depth(tmp_path / "f32" / frame_name(i, "depth"))
        b, _ = read_depth(tmp_path / "auto" / frame_name(i, "depth"))
        assert np.median(np.abs(b - a) / a) < 0.01


def test_predict_errors(full_run, tmp_path):
    cfg, _ = full_run
    with pytest.raises(FileNotFoundError, match="checkpoint: .*nope.pt does not exist"):
        predict(tmp_path / "nope.pt", tmp_path, tmp_path / "o")
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"")
    with pytest.raises(ValueError, match="a video needs the intrinsics"):
        predict(cfg.out / "checkpoint.pt", video, tmp_path / "o")
    with pytest.raises(ValueError, match="missing"):
        predict(cfg.out / "checkpoint.pt", tmp_path / "absent", tmp_path / "o")


def test_predict_video(full_run, plane, tmp_path):
    """A clinical-video input (no ground truth, intrinsics given): one depth map per kept frame, chained poses."""
    cfg, _ = full_run
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    for i in range(6):
        writer.write(cv2.imread(str(plane / frame_name(i, "color"))))
    writer.release()
    out = tmp_path / "pred_video"
    res = predict(cfg.out / "checkpoint.pt", video, out, fx=F_PX, fy=F_PX, cx=(W - 1) / 2, cy=(H - 1) / 2, every=2)
    assert res.frames == 3
    assert sorted(p.name for p in out.glob("*_depth.tiff")) == [frame_name(i, "depth") for i in range(3)]
    assert parse_poses((out / "pose.txt").read_text()).shape == (3, 4, 4)


@pytest.mark.parametrize("planted", ["lock", "manifest"])
def test_predict_refuses_a_symlinked_bookkeeping_file_and_changes_nothing_outside(full_run, plane, tmp_path, capsys, planted):
    """Reproduction: the lock's (manifest's) link target outside the folder was overwritten (appended to).
    Oracle: the target's SHA-256 before and after."""
    import hashlib

    from colonorm.cli import main
    from colonorm.files import LOCK, MANIFEST

    cfg, _ = full_run
    out = tmp_path / "pg"
    if planted == "manifest":
        assert main(["predict", str(cfg.out / "checkpoint.pt"), str(plane), "--out", str(out), "--device", "cpu"]) in (0, None)
    victim = tmp_path / "victim.jsonl"
    victim.write_bytes((out / MANIFEST).read_bytes() if planted == "manifest" else b"the user's\n")
    before = hashlib.sha256(victim.read_bytes()).hexdigest()
    name = LOCK if planted == "lock" else MANIFEST
    out.mkdir(exist_ok=True)
    (out / name).unlink(missing_ok=True)
    (out / name).symlink_to(victim)
    with pytest.raises(SystemExit) as e:
        main(["predict", str(cfg.out / "checkpoint.pt"), str(plane), "--out", str(out), "--overwrite", "--device", "cpu"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and f"{name} is a symbolic link" in err
    assert hashlib.sha256(victim.read_bytes()).hexdigest() == before


@pytest.mark.parametrize("command", [["predict-nr", "model.pt", "seq", "--out", "o"], ["evaluate", "data", "--folds", "f.json"]])
def test_predict_nr_and_evaluate_take_a_device(command):
    """The README promises --device (auto | cpu | cuda) to every command that runs a network."""
    from colonorm.cli import commands
    from colonorm.clitools import parse_only

    name, args = parse_only(commands(), "colonorm", command + ["--device", "cpu"])
    assert name == command[0] and args["device"] == "cpu"
    assert parse_only(commands(), "colonorm", command)[1].get("device", "auto") == "auto"


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_predict_nr_on_a_missing_cuda_is_one_line_and_writes_nothing(tmp_path):
    from colonorm.predict import predict_nr
    from colonorm.train_nr import TrainNRConfig, fit_nr
    from tests.colonorm.test_train_nr import SMALL, item

    cfg = TrainNRConfig(out=tmp_path / "nr", model=SMALL, steps=(1, 0, 0), batch_size=1, progress=False, tensorboard=False)
    fit_nr(cfg, dataset=[item(frame=5)])
    with pytest.raises(ValueError, match="device: 'cuda' asked for, but torch sees no CUDA device"):
        predict_nr(tmp_path / "nr" / "model.pt", tmp_path, tmp_path / "o", device="cuda")
    assert not (tmp_path / "o").exists()
