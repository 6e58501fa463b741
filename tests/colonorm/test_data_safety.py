"""colonorm's commands never lose data and never run code from a file (the reproductions of each defect).

predict refuses its own input and folders holding a user's files; train-nd / train-nr refuse a resume
on other data and folders they did not write; corrupt or code-carrying checkpoints give one line;
Ctrl-C checkpoints and exits 130; stale temporaries go; a no-op resume leaves config.json alone;
failed runs leave no empty folders; a failed predicted frame is counted, visibly.

Oracles: byte copies of folders before the command; the step counts in the checkpoint; the CLI's exit
code and its single stderr line; a pickle that would create a file if it ran.
"""

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tifffile
import torch

from colonorm.cli import main
from colonorm.data.c3vd import encode_depth
from colonorm.files import MANIFEST
from colonorm.predict import predict
from colonorm.train import TrainConfig, load_checkpoint, train_nd
from tests.colonorm.test_evaluate import N, SETTINGS, write_sequence
from tests.colonorm.test_train import H, W, config, write_plane_sequence

ROOT = Path(__file__).resolve().parents[2]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def one_line_error(capsys, argv, code=2) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert e.value.code == code, err
    assert "\n" not in err and "Traceback" not in err, err
    return err


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two plane sequences, folds a -> b, and a trained 2-step checkpoint."""
    root = tmp_path_factory.mktemp("root")
    for name, step in (("a", (1.0, 0.3, 1.0)), ("b", (-0.8, 0.5, 0.7))):
        write_plane_sequence(root / "data" / name, step_mm=step)
    folds = {"format": "colonorm-folds", "seed": 0, "test_per_fold": 1, "sequences": ["a", "b"],
             "folds": [{"fold": 0, "train": ["a"], "test": ["b"]}]}
    (root / "folds.json").write_text(json.dumps(folds))
    cfg = config(root / "data" / "a", root / "runs" / "nd", steps=2)
    train_nd(cfg)
    return root, root / "runs" / "nd" / "checkpoint.pt"


# -- predict ---------------------------------------------------------------------------------------


def test_predict_refuses_its_own_input(data, tmp_path, capsys):
    """Reproduction: `predict --inputs g --out g` replaced g's ground-truth depth, normals and pose.txt."""
    root, ckpt = data
    g = tmp_path / "g"
    write_plane_sequence(g)
    before = snapshot(g)
    err = one_line_error(capsys, ["predict", str(ckpt), str(g), "--out", str(g)])
    assert "is the input folder" in err
    err = one_line_error(capsys, ["predict", str(ckpt), str(g), "--out", str(g), "--overwrite"])
    assert "is the input folder" in err
    assert snapshot(g) == before


def test_predict_refuses_a_folder_holding_a_users_files(data, tmp_path, capsys):
    root, ckpt = data
    out = tmp_path / "pred"
    out.mkdir()
    (out / "pose.txt").write_text("my hand-made poses\n")
    for extra in ([], ["--overwrite"]):
        err = one_line_error(capsys, ["predict", str(ckpt), str(root / "data" / "a"), "--out", str(out), *extra])
        assert "holds files colonorm predict did not write (no manifest.jsonl: " in err and "): pose.txt" in err
    assert sorted(p.name for p in out.iterdir()) == ["pose.txt"]
    assert (out / "pose.txt").read_text() == "my hand-made poses\n"


def test_predict_again_needs_overwrite_which_removes_only_its_own_files(data, tmp_path, capsys):
    root, ckpt = data
    out = tmp_path / "pred"
    predict(ckpt, root / "data" / "a", out)
    err = one_line_error(capsys, ["predict", str(ckpt), str(root / "data" / "a"), "--out", str(out)])
    assert "holds an earlier prediction; pass --overwrite" in err
    first = snapshot(out)
    predict(ckpt, root / "data" / "a", out, every=1, overwrite=True)
    assert set(snapshot(out)) == set(first)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="did not write: notes.txt"):
        predict(ckpt, root / "data" / "a", out, overwrite=True)
    assert (out / "notes.txt").read_text() == "mine" and (out / "0000_depth.tiff").is_file()


# -- training run folders --------------------------------------------------------------------------


def test_resume_refuses_other_data(data, tmp_path):
    """Reproduction: a resume after folds.json swapped train and test trained on the other split, silently."""
    root, _ = data
    folds = tmp_path / "folds.json"
    folds.write_text((root / "folds.json").read_text())
    cfg = TrainConfig(data=(root / "data",), folds=folds, out=tmp_path / "run", width=W, height=H, batch_size=2, steps=4,
                      num_workers=0, progress=False, val_every=0, stop_after=2, checkpoint_every=2)
    train_nd(cfg)
    info = json.loads((tmp_path / "run" / "config.json").read_text())
    assert info["data"]["train"] == [["a", 6]] and info["data"]["val"] == [["b", 6]] and len(info["data"]["folds_sha256"]) == 64
    d = json.loads(folds.read_text())
    d["folds"][0]["train"], d["folds"][0]["test"] = ["b"], ["a"]
    folds.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"resume: .*checkpoint.pt was trained on other data \(train sequences: 1 -> 1, no "
                                         r"longer a, now also b; val sequences.*the folds file's content changed\)"):
        train_nd(dataclasses.replace(cfg, resume=True))
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt")[2] == 2


def test_train_nd_refuses_a_users_config_and_log(data, tmp_path):
    """Reproduction: train-nd overwrote config.json and log.jsonl in a folder without a checkpoint."""
    root, _ = data
    out = tmp_path / "mine"
    out.mkdir()
    (out / "config.json").write_text('{"my": "experiment"}')
    (out / "log.jsonl").write_text('{"step": 1}\n')
    before = snapshot(out)
    with pytest.raises(ValueError, match="holds files colonorm train-nd did not write .*config.json, log.jsonl"):
        train_nd(config(root / "data" / "a", out, steps=1))
    assert snapshot(out) == before


def test_no_op_resume_keeps_config_json(data, tmp_path):
    """Reproduction: resuming a finished run rewrote config.json with the new (wrong) step count."""
    root, _ = data
    cfg = config(root / "data" / "a", tmp_path / "done", steps=2)
    train_nd(cfg)
    before = (tmp_path / "done" / "config.json").read_bytes()
    res = train_nd(dataclasses.replace(cfg, resume=True, steps=1))
    assert res.step == 2 and res.losses == []
    assert (tmp_path / "done" / "config.json").read_bytes() == before


def test_a_resume_keeps_a_config_json_the_user_edited(data, tmp_path):
    """Reproduction: train-nd --resume replaced a config.json the user had edited since the run wrote it.
    Oracle: README "Your data is safe": a listed file whose bytes are not the recorded ones is the user's; the resume
    is refused naming it, before any step, and the folder's bytes are unchanged."""
    root, _ = data
    cfg = config(root / "data" / "a", tmp_path / "run", steps=1, checkpoint_every=1)
    train_nd(cfg)
    (tmp_path / "run" / "config.json").write_text('{"my": "notes"}\n')
    before = snapshot(tmp_path / "run")
    with pytest.raises(ValueError, match=r"config\.json changed since colonorm train-nd wrote it"):
        train_nd(dataclasses.replace(cfg, resume=True, steps=2))
    assert snapshot(tmp_path / "run") == before


def test_failed_runs_leave_no_empty_folders(data, tmp_path):
    root, _ = data
    with pytest.raises(ValueError, match="cannot fill one batch"):
        train_nd(config(root / "data" / "a", tmp_path / "nd" / "x", batch_size=64, steps=1))
    assert not (tmp_path / "nd").exists()
    with pytest.raises(ValueError):
        from colonorm.evaluate import evaluate

        evaluate(root / "data", root / "folds.json", (tmp_path / "no_such_pred",), tmp_path / "ev", progress=False)
    assert not (tmp_path / "ev").exists()


def test_resume_removes_its_own_stale_temporaries(data, tmp_path):
    """Reproduction: a kill during a checkpoint write left .checkpoint.pt.*.tmp, even after a resume."""
    root, _ = data
    cfg = config(root / "data" / "a", tmp_path / "r", steps=3, stop_after=1, checkpoint_every=1)
    train_nd(cfg)
    from colonorm.files import TEMP_TOKEN

    stale = tmp_path / "r" / f".checkpoint.pt.{TEMP_TOKEN}k1ll3d00.tmp"  # a kill's temporary carries the run's mark
    stale.write_bytes(b"\0" * 1000)
    train_nd(dataclasses.replace(cfg, resume=True, stop_after=None))
    assert not stale.exists()
    assert not [p.name for p in (tmp_path / "r").iterdir() if p.name.endswith(".tmp")]


# -- corrupt and code-carrying files ----------------------------------------------------------------


@pytest.mark.parametrize("content", ["empty", "truncated", "random"])
def test_corrupt_checkpoints_give_one_line(data, tmp_path, capsys, content):
    root, ckpt = data
    raw = ckpt.read_bytes()
    blob = {"empty": b"", "truncated": raw[: len(raw) // 3], "random": np.random.default_rng(0).bytes(5000)}[content]
    run = tmp_path / "run"
    run.mkdir()
    from colonorm.files import OwnedFolder

    with OwnedFolder(run, "colonorm train-nd") as f:  # a run folder whose checkpoint was damaged afterwards
        f.write_bytes("checkpoint.pt", blob)
    bad = run / "checkpoint.pt"
    a = str(root / "data" / "a")
    cases = [
        ["train-nd", "--data", a, "--out", str(run), "--resolution", str(W), str(H), "--resume", "--num-workers", "0", "--batch-size", "2",
         "--no-progress"],
        ["predict", str(bad), a, "--out", str(tmp_path / "p")],
        ["evaluate", str(root / "data"), "--folds", str(root / "folds.json"), "--checkpoints", str(bad), "--out", str(tmp_path / "e")],
        ["evaluate", str(root / "data"), "--folds", str(root / "folds.json"), "--refiners", str(bad), "--out", str(tmp_path / "e2")],
        ["train-nr", "--data", a, "--init", f"normdepth:{bad}", "--out", str(tmp_path / "nr"), "--no-progress"],
    ]
    for argv in cases:
        err = one_line_error(capsys, argv)
        assert str(bad) in err and re.search(r"is empty|not a readable torch file", err), (argv[0], err)
    assert not (tmp_path / "p").exists() and not (tmp_path / "e").exists() and not (tmp_path / "nr").exists()


class _Payload:
    target = None

    def __reduce__(self):
        return (os.mkdir, (str(_Payload.target),))


def test_a_model_file_carrying_code_is_refused_not_run(data, tmp_path, capsys):
    """Reproduction: `evaluate --refiners` unpickled NR models in full: any pickled callable ran."""
    root, ckpt = data
    _Payload.target = tmp_path / "code_ran"
    evil = tmp_path / "model.pt"
    torch.save({"model": {}, "config": {"model": _Payload()}}, evil)
    err = one_line_error(capsys, ["evaluate", str(root / "data"), "--folds", str(root / "folds.json"), "--refiners", str(evil),
                                  "--out", str(tmp_path / "e")])
    assert "refusing to load it" in err and "posix.mkdir" in err
    evil_ck = tmp_path / "checkpoint.pt"
    torch.save({"model": {}, "config": _Payload(), "step": 1}, evil_ck)
    err = one_line_error(capsys, ["predict", str(evil_ck), str(root / "data" / "a"), "--out", str(tmp_path / "p")])
    assert "refusing to load it" in err
    assert not _Payload.target.exists()


def test_every_saved_file_loads_with_weights_only(data, tmp_path):
    """Checkpoints and models are plain tensors, numbers, strings and dicts: weights_only=True loads them."""
    from colonorm.train_nr import TrainNRConfig, fit_nr

    root, ckpt = data
    assert torch.load(ckpt, weights_only=True)["step"] == 2
    from tests.colonorm.test_train_nr import SMALL, item

    fit_nr(TrainNRConfig(out=tmp_path / "nr", model=SMALL, steps=(1, 1, 1), batch_size=1, progress=False),
           dataset=[item(frame=5)])
    for name in ("checkpoint.pt", "model.pt"):
        assert "model" in torch.load(tmp_path / "nr" / name, weights_only=True)


def test_train_nr_refuses_other_data_and_a_restart_over_its_checkpoint(tmp_path):
    from colonorm.train_nr import TrainNRConfig, fit_nr
    from tests.colonorm.test_train_nr import SMALL, item

    cfg = TrainNRConfig(out=tmp_path / "nr", model=SMALL, steps=(2, 0, 0), batch_size=1, progress=False, checkpoint_every=1, resume=True)
    fit_nr(cfg, dataset=[item(frame=5), item(frame=6)])
    with pytest.raises(ValueError, match=r"trained on other data \(train sequences: 1 -> 1"):
        fit_nr(dataclasses.replace(cfg, steps=(3, 0, 0)), dataset=[item(frame=5), item(frame=6), item(frame=7)])
    with pytest.raises(ValueError, match="checkpoint.pt exists; pass --resume"):
        fit_nr(dataclasses.replace(cfg, resume=False), dataset=[item(frame=5), item(frame=6)])
    before = (tmp_path / "nr" / "config.json").read_bytes()
    fit_nr(cfg, dataset=[item(frame=5), item(frame=6)])  # nothing left to do
    assert (tmp_path / "nr" / "config.json").read_bytes() == before


# -- Ctrl-C --------------------------------------------------------------------------------------------


def test_ctrl_c_in_training_checkpoints_and_exits_130(data, tmp_path):
    root, _ = data
    out = tmp_path / "int"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "colonorm.cli", "train-nd", "--data", str(root / "data" / "a"), "--out", str(out), "--resolution",
           str(W), str(H), "--batch-size", "2", "--steps", "500", "--num-workers", "1", "--no-progress",
           "--log-every", "1", "--checkpoint-every", "400", "--val-every", "0", "--threads", "1"]
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)
    try:
        deadline = time.time() + 180
        while not ((out / "log.jsonl").is_file() and (out / "log.jsonl").read_text().count("\n") >= 2):
            assert proc.poll() is None and time.time() < deadline, proc.stderr.read() if proc.poll() is not None else "timeout"
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group, DataLoader worker included
        err = proc.communicate(timeout=180)[1].strip()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.splitlines()[-1].startswith("colonorm: interrupted:"), err
    step = load_checkpoint(out / "checkpoint.pt")[2]
    assert 2 <= step < 500
    steps = [json.loads(x)["step"] for x in (out / "log.jsonl").read_text().splitlines()]
    assert steps == list(range(1, step + 1))  # the checkpoint holds every logged step


# -- evaluation ------------------------------------------------------------------------------------------


def test_an_all_zero_predicted_frame_is_a_visible_failure(tmp_path):
    """Reproduction: an all-zero frame was dropped from the headline numbers without a note."""
    from colonorm.evaluate import evaluate

    write_sequence(tmp_path / "data" / "plane")
    pred = tmp_path / "pred" / "plane"
    pred.mkdir(parents=True)
    for i in range(N):
        z = 0.0 if i == 2 else 13.0
        tifffile.imwrite(pred / f"{i:04d}_depth.tiff", encode_depth(np.full((24, 32), z, np.float32)))
    (tmp_path / "folds.json").write_text(json.dumps({"format": "colonorm-folds", "seed": 0, "test_per_fold": 1, "sequences": ["plane"],
                                                     "folds": [{"fold": 0, "train": [], "test": ["plane"]}]}))
    rep = evaluate(tmp_path / "data", tmp_path / "folds.json", (tmp_path / "pred",), tmp_path / "out",
                   settings=dataclasses.replace(SETTINGS, surfaces=False), progress=False, figures=False)
    overall = rep["methods"]["pred"]["overall"]
    assert overall["failed_frames"] == 1 and overall["frames"] == N - 1
    assert rep["methods"]["pred"]["by_view_type"]["enface"]["failed_frames"] == 1
    md = (tmp_path / "out" / "table1.md").read_text()
    assert f"**pred: 1 of {N} frames FAILED**" in md
    assert re.search(r"\| pred \| [^\n]* \| \*\*1\*\* \|", md)
    assert json.loads((tmp_path / "out" / MANIFEST).read_text().splitlines()[0])["tool"] == "colonorm evaluate"


def test_folds_and_inspect_reports_replace_a_file_only_when_asked(data, tmp_path, capsys):
    root, _ = data
    mine = tmp_path / "folds.json"
    mine.write_text("my own folds")
    err = one_line_error(capsys, ["folds", str(root / "data"), "--out", str(mine)])
    assert f"{mine}: exists; pass --overwrite" in err and mine.read_text() == "my own folds"
    main(["folds", str(root / "data"), "--out", str(mine), "--overwrite"])
    assert json.loads(mine.read_text())["format"] == "colonorm-folds"
    capsys.readouterr()
    err = one_line_error(capsys, ["inspect", str(root / "data" / "a"), "--json-out", str(tmp_path), "--no-progress"])
    assert f"{tmp_path}: is a folder, expected a file name" in err


def test_predict_refuses_an_output_inside_its_input(data, tmp_path, capsys):
    root, ckpt = data
    g = tmp_path / "g"
    write_plane_sequence(g)
    before = snapshot(g)
    err = one_line_error(capsys, ["predict", str(ckpt), str(g), "--out", str(g / "pred")])
    assert "is inside the input" in err and snapshot(g) == before


def test_a_run_whose_checkpoint_was_deleted_is_not_cleared(data, tmp_path):
    """A user who deleted checkpoint.pt (kept model.pt or the logs) must not lose the rest to a rerun."""
    from colonorm.train_nr import TrainNRConfig, fit_nr
    from tests.colonorm.test_train_nr import SMALL, item

    cfg = TrainNRConfig(out=tmp_path / "nr", model=SMALL, steps=(1, 1, 1), batch_size=1, progress=False)
    fit_nr(cfg, dataset=[item(frame=5)])
    (tmp_path / "nr" / "checkpoint.pt").unlink()
    before = snapshot(tmp_path / "nr")
    with pytest.raises(ValueError, match="whose checkpoint.pt is gone; it is not cleared automatically"):
        fit_nr(dataclasses.replace(cfg, steps=(0, 0, 0)), dataset=[item(frame=5)])
    assert snapshot(tmp_path / "nr") == before


def test_evaluate_with_a_relative_out_writes_inside_it(tmp_path, monkeypatch):
    from colonorm.evaluate import evaluate

    write_sequence(tmp_path / "data" / "plane")
    pred = tmp_path / "pred" / "plane"
    pred.mkdir(parents=True)
    for i in range(N):
        tifffile.imwrite(pred / f"{i:04d}_depth.tiff", encode_depth(np.full((24, 32), 13.0, np.float32)))
    (tmp_path / "folds.json").write_text(json.dumps({"format": "colonorm-folds", "seed": 0, "test_per_fold": 1, "sequences": ["plane"],
                                                     "folds": [{"fold": 0, "train": [], "test": ["plane"]}]}))
    monkeypatch.chdir(tmp_path)
    evaluate(Path("data"), Path("folds.json"), (Path("pred"),), Path("ev"), settings=SETTINGS, progress=False, figure_frames=1)
    assert (tmp_path / "ev" / "meshes" / "pred" / "plane_recon.ply").is_file()
    assert list((tmp_path / "ev" / "figures" / "pred").glob("*.png")) and not (tmp_path / "ev" / "ev").exists()


def test_a_folder_in_use_is_refused_by_every_writer(data, tmp_path):
    """Reproduction: two runs into one folder both ran. Another run's lock (held here by the test) refuses
    train-nd, train-nr, predict and evaluate, before they write anything."""
    from colonorm.evaluate import evaluate
    from colonorm.files import OwnedFolder
    from colonorm.train_nr import TrainNRConfig, fit_nr
    from tests.colonorm.test_train_nr import SMALL, item

    root, ckpt = data
    busy = tmp_path / "busy"
    holder = OwnedFolder(busy, "another run").open()
    try:
        calls = [lambda: train_nd(config(root / "data" / "a", busy, steps=1)),
                 lambda: fit_nr(TrainNRConfig(out=busy, model=SMALL, steps=(1, 0, 0), batch_size=1, progress=False),
                                dataset=[item(frame=5)]),
                 lambda: predict(ckpt, root / "data" / "a", busy),
                 lambda: evaluate(root / "data", root / "folds.json", (), busy, checkpoints=(ckpt,), progress=False)]
        for call in calls:
            with pytest.raises(ValueError, match=rf"{busy} is in use by another run \(pid {os.getpid()} .*another run"):
                call()
        assert sorted(p.name for p in busy.iterdir()) == [".colonorm.lock"]
    finally:
        holder.close()


def test_both_trainings_read_data_root_and_folds_alike(data, tmp_path):
    """Oracle: with --data DATA_ROOT --folds F, train-nd and train-nr train on the fold's training split
    and validate on its test split (the same data record); two paths with --folds are refused; a
    train-nr config from before (folds + data_root) upgrades to the same config as today's."""
    from colonorm.run import config_changes
    from colonorm.train_nr import _RESUMABLE_CHANGES, TrainNRConfig, _upgrade_run_config, fit_nr
    from tests.colonorm.test_train_nr import SMALL

    root, _ = data
    nd = TrainConfig(data=(root / "data",), folds=root / "folds.json", out=tmp_path / "nd", width=W, height=H, batch_size=2,
                     steps=1, num_workers=0, progress=False, val_every=0)
    train_nd(nd)
    nr = TrainNRConfig(data=(root / "data",), folds=root / "folds.json", out=tmp_path / "nr", model=SMALL, steps=(1, 0, 0),
                       batch_size=1, progress=False, val_tuples=1)
    fit_nr(nr)
    nd_info, nr_info = (json.loads((tmp_path / n / "config.json").read_text()) for n in ("nd", "nr"))
    assert nd_info["data"] == nr_info["data"] and nd_info["data"]["train"] == [["a", 6]] and nd_info["data"]["val"] == [["b", 6]]
    assert set(nd_info) == set(nr_info)
    with pytest.raises(ValueError, match="data: with --folds, expected the one data root, got 2 paths"):
        fit_nr(dataclasses.replace(nr, data=(root / "data", root / "data"), out=tmp_path / "nr2"))
    now = nr_info["config"]
    old = {**{k: v for k, v in now.items() if k != "data"}, "data": [], "data_root": str(root / "data")}
    assert config_changes(_upgrade_run_config(old), now, _RESUMABLE_CHANGES) == ""


def _killed_during_the_first_checkpoint(folder: Path) -> None:
    """What a kill in the middle of the first checkpoint write leaves: the manifest lists checkpoint.pt (recorded
    before it is written), the temporary of the write carries the run's recorded mark, no checkpoint.pt."""
    from colonorm.files import TEMP_TOKEN

    (folder / "checkpoint.pt").unlink()
    (folder / f".checkpoint.pt.{TEMP_TOKEN}k1ll3d00.tmp").write_bytes(b"\0" * 1000)


def test_a_kill_during_the_first_checkpoint_is_not_a_dead_end_nd(data, tmp_path):
    """Reproduction: neither a rerun nor --resume continued ("holds a run's outputs whose checkpoint.pt is gone").
    Oracle: the --resume finishes every step from the start, and its log holds each step once (the rerun without
    --resume: the train-nr case below)."""
    from colonorm.files import load_torch_file

    root, _ = data
    cfg = config(root / "data" / "a", tmp_path / "r", steps=2, stop_after=1, checkpoint_every=1)
    train_nd(cfg)
    _killed_during_the_first_checkpoint(tmp_path / "r")
    train_nd(dataclasses.replace(cfg, resume=True, stop_after=None))
    assert load_torch_file(tmp_path / "r" / "checkpoint.pt")["step"] == 2
    steps = [r["step"] for r in map(json.loads, (tmp_path / "r" / "log.jsonl").read_text().splitlines()) if "loss" in r]
    assert steps == [1, 2]
    assert not [p.name for p in (tmp_path / "r").iterdir() if p.name.endswith(".tmp")]


def test_a_kill_during_the_first_checkpoint_is_not_a_dead_end_nr(tmp_path):
    from colonorm.train_nr import TrainNRConfig, fit_nr
    from tests.colonorm.test_train_nr import SMALL, item

    cfg = TrainNRConfig(out=tmp_path / "nr", model=SMALL, steps=(1, 0, 0), batch_size=1, progress=False, tensorboard=False,
                        log_every=1)
    fit_nr(cfg, dataset=[item(frame=5)])
    (tmp_path / "nr" / "model.pt").unlink()  # the kill came before the run got that far
    with open(tmp_path / "nr" / "manifest.jsonl", "a") as f:
        f.write(json.dumps({"path": "model.pt", "removed": True}) + "\n")
    _killed_during_the_first_checkpoint(tmp_path / "nr")
    assert not cfg.resume  # a plain rerun
    res = fit_nr(dataclasses.replace(cfg, steps=(2, 0, 0)), dataset=[item(frame=5)])
    assert res["global_step"] == 2 and (tmp_path / "nr" / "model.pt").is_file()
    logged = [r["global_step"] for r in map(json.loads, (tmp_path / "nr" / "log.jsonl").read_text().splitlines()) if "total" in r]
    assert logged == [1, 2]  # started again: the killed run's records were removed with its other files


KILL_AT_CHECKPOINT_RENAME = """
import os, signal, sys
from pathlib import Path
real = os.replace
def replace(a, b, *args, **kw):
    if str(b).endswith("checkpoint.pt"):  # the checkpoint's temporary is written and flushed: the kill comes now
        os.kill(os.getpid(), signal.SIGKILL)
    return real(a, b, *args, **kw)
os.replace = replace
"""
"""The start of a child script whose process SIGKILLs itself when it renames its first checkpoint into place."""

_KILL_NR_IN_FIRST_CHECKPOINT = KILL_AT_CHECKPOINT_RENAME + """
from colonorm.train_nr import TrainNRConfig, fit_nr
from tests.colonorm.test_train_nr import SMALL, item
fit_nr(TrainNRConfig(out=Path(sys.argv[1]), model=SMALL, steps=(2, 0, 0), batch_size=1, progress=False, log_every=1,
                     checkpoint_every=1), dataset=[item(frame=5)])
"""


@pytest.mark.slow
def test_a_real_kill_during_the_first_nr_checkpoint_is_not_a_dead_end(tmp_path):
    """Reproduction: train-nr SIGKILLed while its first checkpoint.pt is written (temporary flushed, not renamed)
    leaves log.jsonl and the TensorBoard event file recorded without size and hash.
    Oracle: README "What a resume checks": the same run starts again in its folder and writes its model."""
    from colonorm.train_nr import TrainNRConfig, fit_nr
    from tests.colonorm.test_train_nr import SMALL, item

    out = tmp_path / "nr"
    proc = subprocess.run([sys.executable, "-c", _KILL_NR_IN_FIRST_CHECKPOINT, str(out)], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == -9, proc.stderr[-2000:]
    assert (out / "log.jsonl").is_file() and [p for p in out.iterdir() if p.name.startswith(".checkpoint.pt.")]
    cfg = TrainNRConfig(out=out, model=SMALL, steps=(2, 0, 0), batch_size=1, progress=False, log_every=1, checkpoint_every=1)
    fit_nr(cfg, dataset=[item(frame=5)])
    assert (out / "model.pt").is_file()
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]
