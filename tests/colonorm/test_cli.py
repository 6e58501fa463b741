"""The ``colonorm`` command line: ``folds`` and ``inspect``, and the one-line error path (exit 2)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from colonorm.cli import main
from tests.colonorm.test_data_c3vd import truncate, write_c3vd_fixture
from tests.colonorm.test_data_folds import C3VD_NAMES, make_root

ROOT = Path(__file__).resolve().parents[2]


def run_error(argv, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("colonorm: error: ") and "\n" not in err, err
    return err


def test_folds_writes_the_protocol_and_says_what_it_did(tmp_path, capsys):
    root = make_root(tmp_path / "c3vd", C3VD_NAMES)
    main(["folds", str(root), "--k", "5", "--test", "3", "--seed", "1"])
    out = capsys.readouterr().out
    assert "23 sequences, seed 1: 5 folds of 3 test / 20 train sequences" in out
    assert "8 sequences are never in a test set" in out and f"wrote {root / 'folds.json'}" in out
    d = json.loads((root / "folds.json").read_text())
    assert d["format"] == "colonorm-folds" and d["seed"] == 1 and d["k"] == 5 and d["data_root"] == str(root)
    tests = [s for f in d["folds"] for s in f["test"]]
    assert len(tests) == 15 == len(set(tests))
    main(["folds", str(root), "--seed", "1", "--out", str(tmp_path / "again.json")])
    assert json.loads((tmp_path / "again.json").read_text())["folds"] == d["folds"]  # seeded


def test_folds_with_few_sequences(tmp_path, capsys):
    root = make_root(tmp_path / "sim", ["barrel", "enface", "transition", "c3vd_like"])
    main(["folds", str(root)])
    out = capsys.readouterr().out
    assert "4 sequences, seed 0: 1 fold of 3 test / 1 train sequences" in out
    assert "note: asked for 5 folds of 3 test sequences but there are only 4 sequences: made 1 fold" in out


@pytest.mark.parametrize("setup, args, message", [
    (None, ["folds", "{tmp}/nowhere"], "{tmp}/nowhere: no such folder"),
    ("empty", ["folds", "{tmp}/root"], "{tmp}/root: no sequence folders found"),
    ("one", ["folds", "{tmp}/root"], "1 sequence: cross-validation needs at least 2"),
    ("one", ["folds", "{tmp}/root/only"], "is itself a sequence folder"),
    ("two", ["folds", "{tmp}/root", "--test", "0"], "test: expected an integer >= 1, got 0"),
    (None, ["inspect", "{tmp}/nowhere"], "{tmp}/nowhere: no such folder"),
    ("two", ["inspect", "{tmp}/root"], "holds no frames but 2 sequence folders (a, b); inspect one of them"),
])
def test_error_path(tmp_path, capsys, setup, args, message):
    if setup == "empty":
        (tmp_path / "root").mkdir()
    elif setup == "one":
        make_root(tmp_path / "root", ["only"])
    elif setup == "two":
        make_root(tmp_path / "root", ["a", "b"])
    err = run_error([a.format(tmp=tmp_path) for a in args], capsys)
    assert message.format(tmp=tmp_path) in err


def test_inspect_good_and_bad(tmp_path, capsys):
    seq = write_c3vd_fixture(tmp_path / "trans_t1_a")
    main(["inspect", str(seq), "--json-out", str(tmp_path / "report.json")])
    out = capsys.readouterr().out
    assert "frames     3 (0000-0002), 135x108" in out and "problems   none" in out and "camera     omni" in out
    assert json.loads((tmp_path / "report.json").read_text())["n_frames"] == 3
    assert out.strip().splitlines()[-1] == f"wrote {tmp_path / 'report.json'}"  # the last line names what it wrote
    bad = Path(shutil.copytree(seq, tmp_path / "bad"))
    (bad / "0001_normals.tiff").unlink()
    truncate(bad / "0002_depth.tiff")
    with pytest.raises(SystemExit) as e:
        main(["inspect", str(bad)])
    assert e.value.code == 1  # problems found: listed, not an error of the command line
    out = capsys.readouterr().out
    assert "problems   2:" in out and "  - 0001_normals.tiff: missing" in out and "  - 0002_depth.tiff: not a readable TIFF" in out


def test_console_script_runs(tmp_path):
    exe = Path(sys.executable).with_name("colonorm")
    r = subprocess.run([str(exe), "folds", str(tmp_path / "nowhere")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip() == f"colonorm: error: {tmp_path / 'nowhere'}: no such folder"


@pytest.mark.parametrize("argv", [["colonorm", "--help"], ["colonorm", "evaluate", "--help"], ["simlab", "render", "--help"],
                                  ["colonorm", "inspect", "{tmp}/trans_t1_a", "--no-progress"]])
def test_a_closed_stdout_ends_quietly(argv, tmp_path):
    """``colonorm --help | head``: the reader closed the pipe before the command wrote. Oracle: nothing on
    stderr and the status a shell gives a tool the closed pipe ended (128 + SIGPIPE), not an error line."""
    import os
    import sys

    from colonorm.files import CLOSED_STDOUT_STATUS

    write_c3vd_fixture(tmp_path / "trans_t1_a")
    tool, *args = argv
    read, write = os.pipe()
    os.close(read)  # every write to the pipe fails with EPIPE
    try:
        r = subprocess.run([sys.executable, "-m", f"{tool}.cli", *(a.format(tmp=tmp_path) for a in args)], stdout=write,
                           stderr=subprocess.PIPE, text=True, timeout=120, cwd=ROOT,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
    finally:
        os.close(write)
    assert (r.returncode, r.stderr) == (CLOSED_STDOUT_STATUS, "")


@pytest.mark.parametrize("old, new", [
    (["--width", "64", "--height", "96", "--k", "2"], ["--resolution", "64", "96", "--frame-offset", "2"]),
    (["--height=96", "--width=64", "--k=3"], ["--resolution", "64", "96", "--frame-offset=3"]),
])
def test_train_nd_reads_its_old_flag_names_with_a_notice(old, new, capsys):
    """Oracle: the config the new names give; one stderr line per old name, naming the new one."""
    from colonorm.config_io import config_from_cli

    want = config_from_cli(new, "colonorm train-nd")
    assert capsys.readouterr().err == ""
    got = config_from_cli(old, "colonorm train-nd")
    err = capsys.readouterr().err.strip().splitlines()
    assert got == want and (got.width, got.height) == (64, 96)
    assert err == ["colonorm: warning: --k is deprecated and goes in the next release; use --frame-offset",
                   "colonorm: warning: --width/--height is deprecated and goes in the next release; use --resolution WIDTH HEIGHT"]


def test_old_names_of_train_nr_and_predict_are_read_and_a_half_given_one_refused(capsys):
    """Oracle: the arguments parse_only finds for the new names; a lone --width (or three of predict's
    four intrinsics) is refused with one line naming the new flag, and nothing runs."""
    from colonorm.clitools import parse_only
    from colonorm.cli import commands
    from colonorm.vocabulary import translate

    nr_old = translate("train-nr", ["--tuples.k", "2"])
    assert parse_only(commands(), "colonorm", ["train-nr", *nr_old]) == parse_only(commands(), "colonorm", ["train-nr", "--tuples.frame-offset", "2"])
    assert parse_only(commands(), "colonorm", ["train-nr", *nr_old])[1]["cfg"].tuples.k == 2
    pr = ["predict", "ck.pt", "v.mp4", "--out", "o"]
    got = parse_only(commands(), "colonorm", pr[:1] + translate("predict", pr[1:] + ["--fx", "1", "--fy", "2", "--cx", "3", "--cy", "4"]))
    assert got[1]["video_intrinsics"] == (1.0, 2.0, 3.0, 4.0)
    assert "use --tuples.frame-offset" in capsys.readouterr().err
    for argv, new in ((["train-nd", "--width", "64"], "--resolution"), (pr + ["--fx", "1", "--fy", "2", "--cx", "3"], "--video-intrinsics")):
        with pytest.raises(SystemExit) as e:
            main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(err) == 1 and err[0].startswith("colonorm: error: ") and f"use {new}" in err[0]
