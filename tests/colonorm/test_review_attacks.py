"""Attacks on the data-safety guarantees of the README ("Your data is safe"), each a case that the commands still get wrong.

Every test here reproduces a defect with the README's own commands or their Python equivalents; it fails today and
passes once the command does what the README promises."""

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.colonorm.test_data_safety import KILL_AT_CHECKPOINT_RENAME

REPO = Path(__file__).resolve().parents[2]


def tree_hash(root: Path) -> str:
    """Names, kinds and bytes of everything under ``root`` (the oracle that nothing outside a folder changed)."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        if p.is_symlink():
            h.update(b"L" + os.readlink(p).encode())
        elif p.is_file():
            h.update(b"F" + p.read_bytes())
        else:
            h.update(b"D")
    return h.hexdigest()


_KILL_IN_FIRST_CHECKPOINT = KILL_AT_CHECKPOINT_RENAME + """
from tests.colonorm.test_train import config
from colonorm.train import train_nd
train_nd(config(Path(sys.argv[1]), Path(sys.argv[2]), steps=2, checkpoint_every=1))
"""


@pytest.mark.slow
def test_a_real_kill_during_the_first_checkpoint_is_not_a_dead_end(plane, tmp_path):
    """Reproduction: a train-nd process SIGKILLed while its first checkpoint.pt is being written (its temporary flushed,
    not yet renamed) leaves log.jsonl and the TensorBoard event file recorded but unsealed (no size, no hash: the kill
    came before the folder was closed). The --resume then prints "starting again" and fails: "log.jsonl,
    tensorboard/events... changed since colonorm train-nd wrote them; nothing was removed". It has also deleted the
    temporary, so every later try gets "holds a run's outputs whose checkpoint.pt is gone".
    (The existing test simulates the kill after a clean close, where every file is sealed.)
    Oracle: README: "A run killed while it wrote its first checkpoint (its temporary is the proof) starts again in
    its folder, with or without --resume"; the resumed run reaches step 2."""
    from colonorm.files import load_torch_file
    from colonorm.train import train_nd
    from tests.colonorm.test_train import config

    out = tmp_path / "r"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", _KILL_IN_FIRST_CHECKPOINT, str(plane), str(out)], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -9, proc.stderr[-2000:]
    assert not (out / "checkpoint.pt").exists() and [p for p in out.iterdir() if p.name.startswith(".checkpoint.pt.")]
    cfg = config(plane, out, steps=2, checkpoint_every=1, resume=True)
    errors = []
    for _ in range(2):  # a second try must not be a dead end either (a failed first try must not destroy the proof)
        try:
            train_nd(cfg)
            break
        except ValueError as e:
            errors.append(str(e))
    assert not errors, errors
    assert load_torch_file(out / "checkpoint.pt")["step"] == 2


def _calibration(path: Path, **extra) -> Path:
    path.write_text(json.dumps({"mu": 2.0, "intensity": 1.0, **extra}))
    return path


_KILL_BEFORE_FIRST_CHECKPOINT = """
import os, signal, sys
from pathlib import Path
from colonorm.files import OwnedFolder
real = OwnedFolder.write_many
def write_many(self, files):
    if "checkpoint.pt" in files:  # the run logged and wrote its event file, then is killed before its first checkpoint
        os.kill(os.getpid(), signal.SIGKILL)
    return real(self, files)
OwnedFolder.write_many = write_many
from tests.colonorm.test_train import config
from colonorm.train import train_nd
train_nd(config(Path(sys.argv[1]), Path(sys.argv[2]), steps=2, checkpoint_every=2))
"""


@pytest.mark.slow
@pytest.mark.parametrize("resume", [False, True])
def test_a_run_killed_before_its_first_checkpoint_can_start_again(plane, tmp_path, resume):
    """Reproduction: `colonorm train-nd --data S --out K --steps 1000 ...` killed with SIGKILL (kill -9, the OOM
    killer, a power cut) before its first checkpoint; then the same command (with or without --resume) exits 2:
    "K: log.jsonl, tensorboard/events... changed since colonorm train-nd wrote them; nothing was removed". The log and
    the event file are recorded without size and hash until the folder is closed, which a kill never reaches, and
    remove_owned counts a file without a recorded hash as changed.
    Oracle: README (run.py open_run_folder): a folder holding only the outputs of a run that never checkpointed is
    cleared of them and the run starts again; the rerun reaches step 2."""
    from colonorm.files import load_torch_file
    from colonorm.train import train_nd
    from tests.colonorm.test_train import config

    out = tmp_path / "r"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", _KILL_BEFORE_FIRST_CHECKPOINT, str(plane), str(out)], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -9, proc.stderr[-2000:]
    assert (out / "log.jsonl").is_file() and not (out / "checkpoint.pt").exists()
    train_nd(config(plane, out, steps=2, checkpoint_every=2, resume=resume))
    assert load_torch_file(out / "checkpoint.pt")["step"] == 2


@pytest.mark.parametrize("how", ["calibration offset_mm", "model.light_offset"])
def test_a_light_offset_beyond_float32_is_refused_before_the_run_folder(tmp_path, how):
    """Reproduction: `colonorm train-nr --data S --init flat --model.flat-depth 20 --light cal.json` with
    cal.json {"mu": 2, "intensity": 1, "offset_mm": [1e308, 0, 0]} (or `--model.light-offset 1e308 0 0`) exits 2 with
    "normals: expected finite values, got 12288 NaN/inf" (naming neither the light nor the field) and leaves OUT holding
    config.json, manifest.jsonl and tensorboard/. mu and intensity are checked against float32's range; offset_mm is not.
    Oracle: README: "Every bad input gets one line naming the file or the field ... before any folder is made
    (train-nr checks its light ... first)"; the error names offset_mm and OUT does not exist."""
    from colonorm.train_nr import TrainNRConfig, fit_nr
    from tests.colonorm.test_train_nr import SMALL, item

    out = tmp_path / "nr"
    if how == "model.light_offset":
        model, light = dataclasses.replace(SMALL, light_offset=(1e308, 0.0, 0.0), flat_depth=20.0), "assumed"
    else:
        model, light = dataclasses.replace(SMALL, flat_depth=20.0), str(_calibration(tmp_path / "cal.json", offset_mm=[1e308, 0, 0]))
    cfg = TrainNRConfig(out=out, model=model, light=light, steps=(1, 0, 0), batch_size=1, progress=False, log_every=1)
    with pytest.raises(ValueError, match="offset"):
        fit_nr(cfg, dataset=[item(frame=5)])
    assert not out.exists(), sorted(p.name for p in out.iterdir())


def test_a_view_refuses_a_broken_prediction_frame_it_does_not_show(tmp_path, plane):
    """Reproduction: `colonorm view S --prediction PRED --screenshot v.png` (every 10 frames: frame 1 not shown) with
    PRED/0001_depth.tiff all NaN, or 7x10 pixels, exits 0 and writes v.png; with `--every 1` the same frame is refused
    ("expected finite depth, got 4096 NaN/inf pixels"). A ground-truth frame is refused shown or not.
    Oracle: README: a wrong-size or all-NaN depth frame, "shown or not", is refused in one line; the prediction is the
    same kind of depth input, so view refuses it naming the file, and writes no picture."""
    import tifffile

    from colonorm.view import ViewError, build_view

    pred = tmp_path / "pred"
    pred.mkdir()
    n = len([p for p in plane.iterdir() if p.name.endswith("_depth.tiff")])
    for i in range(n):
        tifffile.imwrite(pred / f"{i:04d}_depth.tiff", np.full((64, 64), 40.0, np.float32))
    tifffile.imwrite(pred / "0001_depth.tiff", np.full((64, 64), np.nan, np.float32))
    with pytest.raises((ViewError, ValueError), match="0001_depth.tiff"):
        build_view(plane, every=10, prediction=pred, mesh="none")
