"""The run layer both trainings use (colonorm.run): config.json's schema, versioned checkpoints, the
resume guard, validation's targets and means, and the curves picture."""

import json

import numpy as np
import pytest
import torch

from colonorm.files import CheckpointError, OwnedFolder, torch_bytes
from colonorm.metrics import depth_metrics
from colonorm.run import (
    CHECKPOINT_VERSION,
    ValidationScore,
    checkpoint_bytes,
    evaluating,
    load_run_checkpoint,
    plot_curves,
    resume_guard,
    validation_batches,
    write_run_config,
)


def test_config_json_schema(tmp_path):
    """Oracle: the record written is the given config and fields, plus units and provenance."""
    with OwnedFolder(tmp_path / "run", "colonorm test").open() as folder:
        write_run_config(folder, "colonorm test", {"lr": 0.1}, device="cpu", resumed_from_step=3)
    info = json.loads((tmp_path / "run" / "config.json").read_text())
    assert set(info) == {"tool", "config", "device", "resumed_from_step", "units", "provenance"}
    assert info["tool"] == "colonorm test" and info["config"] == {"lr": 0.1} and info["resumed_from_step"] == 3
    assert info["provenance"]["versions"]["torch"] == torch.__version__ and "git_revision" in info["provenance"]


def test_checkpoints_are_versioned(tmp_path):
    """Oracle: what checkpoint_bytes writes loads back with its entries, the version, RNG state and
    thread count; a missing entry, another version or no version (unless allowed) is refused by name."""
    path = tmp_path / "ck.pt"
    path.write_bytes(checkpoint_bytes(step=4, model={"w": torch.ones(2)}))
    ck = load_run_checkpoint(path, "colonorm test", ("step", "model"), "cpu")
    assert ck["step"] == 4 and torch.equal(ck["model"]["w"], torch.ones(2)) and ck["version"] == CHECKPOINT_VERSION
    assert ck["threads"] == torch.get_num_threads() and torch.equal(ck["rng"]["torch"], torch.get_rng_state())
    with pytest.raises(CheckpointError, match=r"is not a colonorm test checkpoint \(expected the entries step, optimizer\)"):
        load_run_checkpoint(path, "colonorm test", ("step", "optimizer"), "cpu")
    path.write_bytes(torch_bytes({"version": CHECKPOINT_VERSION + 1, "step": 1}))
    with pytest.raises(CheckpointError, match=f"has checkpoint version {CHECKPOINT_VERSION + 1}, expected {CHECKPOINT_VERSION}"):
        load_run_checkpoint(path, "colonorm test", ("step",), "cpu")
    path.write_bytes(torch_bytes({"step": 1}))
    with pytest.raises(CheckpointError, match="has checkpoint version None"):
        load_run_checkpoint(path, "colonorm test", ("step",), "cpu")
    assert load_run_checkpoint(path, "colonorm test", ("step",), "cpu", unversioned=True)["step"] == 1


def test_resume_guard_refuses_other_config_and_data(capsys):
    """Oracle: a changed field outside the allowed ones, or other sequences, is refused naming it; an
    allowed change goes on, and a checkpoint without a data record goes on with a warning."""
    data = {"train": [["a", 6]], "val": [], "folds_sha256": None}
    ck = {"data": json.dumps(data), "threads": torch.get_num_threads()}
    resume_guard(ck, "ck.pt", {"lr": 0.1, "steps": 5}, {"lr": 0.1, "steps": 9}, {"steps"}, data)
    with pytest.raises(ValueError, match=r"trained with another config \(lr: 0.1 -> 0.2\); .*\(checkpoint: ck.pt\)"):
        resume_guard(ck, "ck.pt", {"lr": 0.1}, {"lr": 0.2}, {"steps"}, data)
    other = {**data, "train": [["b", 6]]}
    with pytest.raises(ValueError, match=r"ck.pt was trained on other data \(train sequences: 1 -> 1, no longer a, now also b\)"):
        resume_guard({"data": data}, "ck.pt", {}, {}, (), other)
    resume_guard({}, "ck.pt", {}, {}, (), data)
    assert "predates data records" in capsys.readouterr().err


def test_validation_targets_and_means():
    """Oracle: the targets are spread evenly and those without ground truth are left out; the summary
    is the mean of each image's depth_metrics, images without usable ground truth not counted."""
    items = [{"i": i, "has_gt": i != 3} for i in range(10)]
    batches = list(validation_batches(items, 4, 3))
    assert [[it["i"] for it in b] for b in batches] == [[0, 6], [9]]
    rng = np.random.default_rng(0)
    gt = [rng.uniform(10, 50, (8, 8)) for _ in range(2)]
    pred = [g * rng.uniform(0.8, 1.2, g.shape) for g in gt]
    score = ValidationScore()
    assert score.summary() == {"n_images": 0}
    assert score.add_depth(pred[0], gt[0], np.ones((8, 8), bool)) and score.add_depth(pred[1], gt[1], np.ones((8, 8), bool))
    assert not score.add_depth(pred[0], gt[0], np.zeros((8, 8), bool))
    score.add_angle(2.0)
    score.add_angle(4.0)
    expect = [depth_metrics(p, g, mask=np.ones((8, 8), bool)).to_dict() for p, g in zip(pred, gt)]
    got = score.summary()
    assert got["n_images"] == 2 and got["normal_deg"] == 3.0
    for k in ("abs_rel", "sq_rel", "rmse_mm", "log_rmse", "delta1"):
        assert got[k] == pytest.approx((expect[0][k] + expect[1][k]) / 2, rel=1e-12)


def test_evaluating_restores_the_mode():
    """Oracle: eval inside the block, the earlier mode after it, also when the block raises."""
    m = torch.nn.Linear(1, 1)
    for mode in (True, False):
        m.train(mode)
        with pytest.raises(RuntimeError), evaluating(m):
            assert not m.training
            raise RuntimeError
        assert m.training == mode


def test_plot_curves_writes_a_png(tmp_path):
    """Oracle: the bytes are a PNG, written as loss_curves.png into the run folder, also without validation."""
    with OwnedFolder(tmp_path / "run", "colonorm test").open() as folder:
        png = plot_curves({"total": [(1, 0.5), (2, 0.25)], "unused": [(1, 0.0)]}, [], "step", "loss", folder=folder)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and (tmp_path / "run" / "loss_curves.png").read_bytes() == png
