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
