"""The CUDA path: train-nd, train-nr, predict and predict-nr with ``--device cuda``, checked against the CPU.

Marked ``cuda`` (``pytest -m cuda``) and skipped, with the reason "needs a CUDA device", where torch
sees none. Each check runs one helper on both devices, so the CPU's run of the same code is the
oracle. Both sides compute in float32: ``--no-amp``, and the fixture ``ieee_float32`` turns off
TF32, which PyTorch lets cuDNN use for float32 convolutions by default (inputs rounded to a 10-bit
mantissa). What remains is the order of the sums: cuDNN's convolution algorithms are not oneDNN's,
and its backward passes add with atomics, so the values agree to float32 rounding (relative 1e-6
per operation), not bit for bit. Adam divides each gradient by its own running magnitude, so where
a gradient is near zero that rounding moves the weights by up to a step of the learning rate: the
tolerances below leave room for it on the five steps of the tiny runs.
"""

import json

import numpy as np
import pytest
import tifffile
import torch

from colonorm.cli import main
from colonorm.data.c3vd import frame_name, parse_poses, read_depth
from colonorm.train import load_checkpoint
from tests.colonorm.test_train import H, W
from tests.colonorm.test_train_nr import SMALL, item

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
              pytest.mark.usefixtures("one_torch_thread", "ieee_float32")]

LOSS_RTOL = 2e-3
"""Training losses of the same steps on the two devices (the first step: same weights, forward only). Measured
on the CPU: the weights of the five train-nd steps perturbed by 1e-6 (relative) move the losses by 6e-8, 8e-6,
1e-4, 2e-4 and 4e-4 and the trained network's depth by 1e-5 (relative), a fifth of this tolerance at most."""
FIRST_LOSS_RTOL = 1e-4
DEPTH_RTOL = 1e-4
"""Depth of the same network on the two devices (forward only)."""
DEPTH_LEVEL_MM = 100.0 / 65535
"""One level of the C3VD uint16 depth predict writes: rounding may land a pixel on the next level."""


@pytest.fixture
def ieee_float32():
    """float32 convolutions and matrix products on CUDA as on the CPU (no TF32 rounding)."""
    conv, matmul = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    yield
    torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = conv, matmul


def _train_nd(device: str, plane, out):
    """Five train-nd steps on the plane (the size of ``full_run``) through the command line's config: the losses."""
    from colonorm.train import config_from_cli, train_nd

    argv = ["--data", str(plane), "--out", str(out), "--resolution", str(W), str(H), "--batch-size", "2", "--steps", "5",
            "--lr", "1e-4", "--num-workers", "0", "--no-progress", "--log-every", "1", "--checkpoint-every", "3",
            "--val-every", "0", "--device", device, "--no-amp"]
    return train_nd(config_from_cli(argv, "colonorm train-nd")).losses


def _train_nr(device: str, out):
    """The three NR phases on the closed-form bowl of test_train_nr.py (its small networks): the log's records."""
    from colonorm.train_nr import NRLossWeights, TrainNRConfig, fit_nr

    data = [item(frame=5), item(src_offset=(-1.0, 2.0, 2.0), frame=6)]
    cfg = TrainNRConfig(out=out, model=SMALL, steps=(2, 1, 1), batch_size=2, log_every=1, checkpoint_every=1, progress=False,
                        weights=NRLossWeights(normal=0.1), device=device, amp=False)
    summary = fit_nr(cfg, dataset=data)
    assert summary["global_step"] == 4
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def _predict(device: str, checkpoint, plane, out):
    """colonorm predict in float32 on ``device``: the depth of every frame (mm) and the chained poses."""
    main(["predict", str(checkpoint), str(plane), "--out", str(out), "--device", device, "--no-amp"])
    depth = np.stack([read_depth(out / frame_name(i, "depth"))[0] for i in range(6)])
    return depth, parse_poses((out / "pose.txt").read_text())


def _predict_nr(device: str, model, plane, out):
    """colonorm predict-nr in float32 on ``device``: the depth of every frame (mm)."""
    main(["predict-nr", str(model), str(plane), "--out", str(out), "--device", device, "--no-amp"])
    return np.stack([tifffile.imread(out / frame_name(i, "depth")) for i in range(6)])


def _state_on_cpu(path) -> dict:
    """The tensors of a checkpoint loaded onto the CPU as a user without a GPU loads it."""
    ck = torch.load(path, map_location="cpu", weights_only=True)
    tensors = [v for v in ck["model"].values() if isinstance(v, torch.Tensor)]
    assert tensors and all(t.device.type == "cpu" for t in tensors)
    return ck


def test_train_nd_on_cuda_takes_the_cpus_steps(plane, tmp_path):
    gpu = _train_nd("cuda", plane, tmp_path / "cuda")
    cpu = _train_nd("cpu", plane, tmp_path / "cpu")
    assert len(gpu) == len(cpu) == 5 and np.isfinite(gpu).all()
    np.testing.assert_allclose(gpu[0], cpu[0], rtol=FIRST_LOSS_RTOL)
    np.testing.assert_allclose(gpu, cpu, rtol=LOSS_RTOL)
    info = json.loads((tmp_path / "cuda" / "config.json").read_text())
    assert info["device"].startswith("cuda") and info["precision"]["networks"] == "float32"
    ck = _state_on_cpu(tmp_path / "cuda" / "checkpoint.pt")
    assert int(ck["step"]) == 5
    model, cfg, step = load_checkpoint(tmp_path / "cuda" / "checkpoint.pt", "cpu")
    assert step == 5 and cfg.device == "cuda" and next(model.parameters()).device.type == "cpu"
    # the CUDA-trained weights, run on the CPU, predict what the CPU-trained ones do
    cpu_model, _, _ = load_checkpoint(tmp_path / "cpu" / "checkpoint.pt", "cpu")
    rgb, K = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(0)), torch.tensor([[[40.0, 0, 31.5], [0, 40.0, 31.5], [0, 0, 1]]])
    with torch.no_grad():
        d_gpu, d_cpu = model.predict_depth(rgb, K)[0][0], cpu_model.predict_depth(rgb, K)[0][0]
    np.testing.assert_allclose(d_gpu.numpy(), d_cpu.numpy(), rtol=LOSS_RTOL)


def test_train_nr_phases_finish_on_cuda(tmp_path):
    gpu = _train_nr("cuda", tmp_path / "cuda")
    cpu = _train_nr("cpu", tmp_path / "cpu")
    assert [(r["phase"], r["step"]) for r in gpu] == [(r["phase"], r["step"]) for r in cpu] == [(1, 1), (1, 2), (2, 1), (3, 1)]
    assert all(np.isfinite(r["total"]) for r in gpu)
    np.testing.assert_allclose(gpu[0]["total"], cpu[0]["total"], rtol=FIRST_LOSS_RTOL)
    np.testing.assert_allclose([r["total"] for r in gpu], [r["total"] for r in cpu], rtol=LOSS_RTOL)
    from colonorm.train_nr import load_refiner

    ck = _state_on_cpu(tmp_path / "cuda" / "checkpoint.pt")
    assert ck["global_step"] == 4
    model = load_refiner(tmp_path / "cuda" / "model.pt", "cpu")
    assert all(v.device.type == "cpu" for v in model.state_dict().values())
    assert all(torch.equal(v, ck["model"][k]) for k, v in model.state_dict().items())  # model.pt: the last checkpoint's weights


def test_predict_on_cuda_gives_the_cpus_depth(full_run, plane, tmp_path):
    cfg, _ = full_run
    d_gpu, poses_gpu = _predict("cuda", cfg.out / "checkpoint.pt", plane, tmp_path / "cuda")
    d_cpu, poses_cpu = _predict("cpu", cfg.out / "checkpoint.pt", plane, tmp_path / "cpu")
    assert d_gpu.shape == (6, H, W) and (d_cpu > 0).all()
    np.testing.assert_allclose(d_gpu, d_cpu, rtol=DEPTH_RTOL, atol=DEPTH_LEVEL_MM)
    np.testing.assert_allclose(poses_gpu, poses_cpu, atol=1e-5)


@pytest.fixture(scope="module")
def nr_model(tmp_path_factory):
    """A train-nr model.pt of the bowl's tiny run, trained on the CPU (flat init), that sees frames at the plane's size."""
    from colonorm.data.dataset import TupleConfig
    from colonorm.data.regrid import ViewConfig
    from colonorm.train_nr import TrainNRConfig, fit_nr

    out = tmp_path_factory.mktemp("nr")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        fit_nr(TrainNRConfig(out=out, model=SMALL, steps=(1, 1, 1), batch_size=1, progress=False, tensorboard=False, amp=False,
                             tuples=TupleConfig(view=ViewConfig(resolution=(W, H))), device="cpu"), dataset=[item(frame=5)])
    finally:
        torch.set_num_threads(threads)
    return out / "model.pt"


def test_predict_nr_on_cuda_gives_the_cpus_depth(nr_model, plane, tmp_path):
    d_gpu = _predict_nr("cuda", nr_model, plane, tmp_path / "cuda")
    d_cpu = _predict_nr("cpu", nr_model, plane, tmp_path / "cpu")
    assert d_gpu.shape == (6, H, W) and d_gpu.dtype == np.float32 and np.isfinite(d_cpu).all() and (d_cpu > 0).all()
    np.testing.assert_allclose(d_gpu, d_cpu, rtol=DEPTH_RTOL)


def test_float32_on_cuda_turns_tf32_off():
    """Oracle: PyTorch's own switches. With amp off on CUDA, choose_precision turns off the TF32 rounding that
    cuDNN and cuBLAS may apply to float32 (set on here first, as PyTorch's default for cuDNN has it)."""
    from colonorm.precision import choose_precision

    conv, matmul = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    try:
        torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = True
        p = choose_precision("cuda", amp=False)
        assert not torch.backends.cudnn.allow_tf32 and not torch.backends.cuda.matmul.allow_tf32
        assert not p.autocast
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = conv, matmul
