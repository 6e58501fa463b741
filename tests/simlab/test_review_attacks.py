"""Attacks on simlab's promise that bad input stops before anything is written, each a case it still gets wrong."""

import re
from pathlib import Path

import pytest

from simlab.cli import main

ROOT = Path(__file__).resolve().parents[2]
PRESET = ROOT / "scenes" / "barrel.toml"


@pytest.mark.parametrize("spp", ["4294967296", "100000000000"])
def test_an_spp_beyond_the_samplers_range_is_one_line_and_leaves_no_folder(tmp_path, capsys, spp):
    """Reproduction: `simlab render barrel --out X --frames 2 --resolution 32 24 --spp 4294967296` prints a 41-line
    traceback (Mitsuba: 'Property "sample_count": value 4294967296 is out of bounds, must be in the range
    [0, 4294967295]'), exits 1 and leaves X holding colon.ply, manifest.jsonl, meta.json and pose.txt. In a dataset
    spec (`spp = 4294967296`) every sequence fails and ROOT is left with folds.json, dataset.json and sequence folders.
    The config accepts any integer >= 1.
    Oracle: README: "Every bad input gets one line naming the file or the field, and exit status 2, before any folder
    is made"; the sampler's range is [0, 2^32 - 1]."""
    out = tmp_path / "x"
    with pytest.raises(SystemExit) as e:
        main(["render", str(PRESET), "--out", str(out), "--frames", "2", "--resolution", "32", "24", "--spp", spp,
              "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2, err[-500:]
    assert len(err.splitlines()) == 1 and re.search(r"\bspp: ", err), err[-500:]
    assert not out.exists()


def test_a_dataset_spec_with_an_spp_beyond_the_samplers_range_leaves_no_root(tmp_path, capsys):
    """Reproduction: the same spp in a dataset spec. Oracle: as above; the spec's key is named and ROOT is not made."""
    spec = tmp_path / "spp.toml"
    spec.write_text('presets = ["barrel"]\nseeds = {first = 1, count = 2, test = 1}\nframes = 2\nresolution = [32, 24]\n'
                    "spp = 4294967296\n")
    out = tmp_path / "root"
    with pytest.raises(SystemExit) as e:
        main(["dataset", str(spec), "--out", str(out), "--workers", "1", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and len(err.splitlines()) == 1 and re.search(r"\bspp: ", err), err[-500:]
    assert not out.exists(), sorted(p.name for p in out.iterdir())


def test_a_rerun_keeps_a_folds_file_the_user_edited(tmp_path, capsys):
    """Reproduction: `simlab dataset ok.toml --out ROOT` (2 seeds, 2 frames, 32x24, 1 spp), then the user edits
    ROOT/folds.json, then the same command again: exit 0, and the user's folds.json is silently replaced by the
    generated one (so is an edited dataset.json; `train-nd --resume` likewise replaces an edited config.json). Only a
    render folder refuses a listed file that changed ("meta.json missing or changed ... pass --overwrite"), and
    remove_owned refuses one too ("changed since ... wrote it; nothing was removed").
    Oracle: README: "Nothing is overwritten or deleted that the command did not write"; the edited bytes are the
    user's: without --overwrite the rerun keeps them (and says so in one line, exit 2, or leaves the file as it is)."""
    spec = tmp_path / "ok.toml"
    spec.write_text('presets = ["barrel"]\nseeds = {first = 1, count = 2, test = 1}\nframes = 2\nresolution = [32, 24]\nspp = 1\n')
    out = tmp_path / "root"
    main(["dataset", str(spec), "--out", str(out), "--workers", "1", "--no-progress"])
    edited = b'{"my own protocol": true}\n'
    (out / "folds.json").write_bytes(edited)
    try:
        main(["dataset", str(spec), "--out", str(out), "--workers", "1", "--no-progress"])
    except SystemExit as e:
        assert e.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1
    assert (out / "folds.json").read_bytes() == edited
