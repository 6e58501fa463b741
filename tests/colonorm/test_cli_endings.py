"""Every colonorm command ends with one line on stdout naming what it wrote and where.

Oracle: the files each command wrote (listed in its output folder after it ran) against the names in
its last stdout line; train-nd's and train-nr's validation numbers against their log.jsonl records.
The data is the textured-plane fixture of ``tests/colonorm/conftest.py``.
"""

import json
import re

import pytest

from colonorm.cli import main

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SMALL_NR = ["--model.width", "8", "--model.resblocks", "1", "--model.integrator-width", "4"]


def last_line(capsys) -> str:
    out = capsys.readouterr().out.strip().splitlines()
    assert out, "the command printed nothing on stdout"
    return out[-1]


def named_files(line: str) -> list[str]:
    """The file and folder names of a "wrote a, b and c to OUT/" line."""
    listed = re.match(r"wrote (.*) to \S+/", line).group(1)
    listed = re.sub(r"^\d+ [a-z ]+ frames( \(\d+x\d+\))?, ", "", listed)
    return [n.strip() for n in re.split(r", | and ", listed)]


def test_train_nd_ends_with_its_files_and_last_validation(plane, tmp_path, capsys):
    out = tmp_path / "nd"
    main(["train-nd", "--data", str(plane), "--val-data", str(plane), "--out", str(out), "--resolution", "64", "64",
          "--batch-size", "2", "--steps", "2", "--num-workers", "0", "--no-progress", "--no-tensorboard", "--device", "cpu",
          "--val-every", "0"])
    line = last_line(capsys)
    assert line.startswith("wrote ") and f"to {out}/ (step 2/2)" in line
    assert all((out / n).is_file() for n in named_files(line.split(" (step")[0]))
    val = [r["val"] for r in map(json.loads, (out / "log.jsonl").read_text().splitlines()) if "val" in r][-1]
    assert f"abs_rel {val['abs_rel']:.4g}" in line and f"delta1 {val['delta1']:.4g}" in line


@pytest.fixture(scope="module")
def nr_run(plane, tmp_path_factory):
    """A train-nr run (phases 1 and 3, one step each) through the command line, and what it printed."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("nr") / "run"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        main(["train-nr", "--data", str(plane), "--val-data", str(plane), "--out", str(out), "--steps", "1", "0", "1",
              "--batch-size", "2", "--tuples.view.resolution", "64", "64", *SMALL_NR, "--no-progress", "--no-tensorboard",
              "--device", "cpu", "--val-tuples", "2"])
    return out, printed.getvalue().strip().splitlines()


def test_train_nr_prints_one_line_not_its_summary(plane, tmp_path, capsys):
    out = tmp_path / "nr2"
    main(["train-nr", "--data", str(plane), "--out", str(out), "--steps", "1", "0", "0", "--batch-size", "2",
          "--tuples.view.resolution", "64", "64", *SMALL_NR, "--no-progress", "--no-tensorboard", "--device", "cpu"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("wrote ") and f"to {out}/ (step 1/1); no validation" in lines[0]
    assert all((out / n).is_file() for n in named_files(lines[0].split(" (step")[0]))


def test_train_nr_names_its_last_validation(nr_run):
    out, lines = nr_run
    val = [r["val"] for r in map(json.loads, (out / "log.jsonl").read_text().splitlines()) if "val" in r]
    assert len(val) == 2 and val[-1]["n_images"] == 2  # the ends of phases 1 and 3: the line shows the last
    assert len(lines) == 1 and f"to {out}/ (step 2/2); last validation (2 images): abs_rel {val[-1]['abs_rel']:.4g}," in lines[0]
    assert f"normal_deg {val[-1]['normal_deg']:.4g}" in lines[0] and val[0]["abs_rel"] != val[-1]["abs_rel"]


def test_predict_and_predict_nr_end_with_their_frames(full_run, nr_run, plane, tmp_path, capsys):
    cfg, _ = full_run
    nr_out, _ = nr_run
    out = tmp_path / "pred"
    main(["predict", str(cfg.out / "checkpoint.pt"), str(plane), "--out", str(out), "--device", "cpu"])
    line = last_line(capsys)
    assert line.startswith("wrote 6 depth and normal frames (64x64), ") and line.endswith(f" to {out}/")
    assert len(list(out.glob("*_depth.tiff"))) == 6 and len(list(out.glob("*_normals.tiff"))) == 6
    assert all((out / n).is_file() for n in named_files(line))
    out_nr = tmp_path / "pred_nr"
    main(["predict-nr", str(nr_out / "model.pt"), str(plane), "--out", str(out_nr), "--device", "cpu"])
    line = last_line(capsys)
    assert line == f"wrote 6 depth frames and predict.json to {out_nr}/"
    assert len(list(out_nr.glob("*_depth.tiff"))) == 6


def test_evaluate_ends_naming_table1(plane, tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    (data / "plane").symlink_to(plane)
    folds = {"format": "colonorm-folds", "seed": 0, "test_per_fold": 1, "sequences": ["plane"],
             "folds": [{"fold": 0, "train": [], "test": ["plane"]}]}
    (tmp_path / "folds.json").write_text(json.dumps(folds))
    out = tmp_path / "eval"
    main(["evaluate", str(data), "--folds", str(tmp_path / "folds.json"), "--predictions", str(data), "--out", str(out),
          "--no-figures", "--no-progress", "--settings.no-surfaces", "--device", "cpu"])
    line = last_line(capsys)
    assert line == f"wrote table1.md, results.json, report.html to {out}/"
    assert all((out / n).is_file() for n in ("table1.md", "results.json", "report.html"))
