"""Bad input gives a one-line error that names the field, and writes nothing."""

from pathlib import Path

import pytest

from simlab.cli import main

ROOT = Path(__file__).resolve().parents[2]
PRESET = ROOT / "scenes" / "barrel.toml"


def run_error(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("simlab: error: ") and "\n" not in err, err
    return err


@pytest.mark.parametrize(
    "section, line, message",
    [
        ("colon", "fold_heigth_mm = 3.0", "bad.toml: colon.fold_heigth_mm: unknown key"),
        ("camera", "fov_deg = 180.0", "camera.fov_deg: expected 0 < fov_deg < 180"),
        ("light", "mu = -1.0", "light.mu: expected a finite value >= 0, got -1.0"),
        ("render", "spp = 0", "render.spp: expected an integer >= 1, got 0"),
        ("render", "spp = 'many'", "render.spp: expected an integer, got 'many'"),
        ("light", "profile = 'linear'", "light.profile: expected one of ('cos', 'exp'), got 'linear'"),
        ("camera", "model = 'kannala'", "camera.model: expected one of ('pinhole', 'omni'), got 'kannala'"),
        ("lights", "mu = 1.0", "lights: unknown key"),
    ],
)
def test_bad_preset_values(tmp_path, capsys, section, line, message):
    bad = tmp_path / "bad.toml"
    bad.write_text(f"name = 'bad'\n[{section}]\n{line}\n")
    out = tmp_path / "out"
    err = run_error(["render", str(bad), "--out", str(out)], capsys)
    assert message in err
    assert not out.exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--mu", "-0.5"], "light.mu: expected a finite value >= 0, got -0.5"),
        (["--spp", "0"], "render.spp: expected an integer >= 1, got 0"),
        (["--frames", "0"], "trajectory.n_frames"),
        (["--resolution", "300", "300", "--camera-model", "omni"], "camera.width: the omni calibration is 1350x1080"),
    ],
)
def test_bad_command_line_values(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    err = run_error(["render", str(PRESET), "--out", str(out), *args], capsys)
    assert message in err
    assert not out.exists()


def test_unwritable_output(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        import os

        if os.access(locked, os.W_OK):  # root ignores permission bits: use a path under a file instead
            target = tmp_path / "afile"
            target.write_text("x")
            out = target / "seq"
            err = run_error(["render", str(PRESET), "--out", str(out)], capsys)
            assert "out:" in err
        else:
            err = run_error(["render", str(PRESET), "--out", str(locked / "seq")], capsys)
            assert "out:" in err and "not writable" in err
            assert not (locked / "seq").exists()
    finally:
        locked.chmod(0o700)


def test_missing_preset(tmp_path, capsys):
    err = run_error(["render", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")], capsys)
    assert "nope.toml" in err and "does not exist" in err


def test_too_few_frames_for_a_transition_shorten_its_turn_as_dataset_does(capsys):
    """Oracle: the transition preset turns over 20 frames, which needs at least 22. --frames 6 alone shortens the turn
    to a third of the frames (2), the value simlab dataset and the demo give a 6-frame transition
    (``short_transition``), with a notice naming the flag; --frames 30 keeps the preset's 20."""
    from simlab.cli import render_config
    from simlab.config import short_transition

    cfg = render_config(["render", "transition", "--out", "x", "--frames", "6"])
    assert cfg.trajectory.n_frames == 6 and cfg.trajectory.transition_frames == short_transition(6) == 2
    assert "--trajectory.transition-frames sets it" in capsys.readouterr().err
    assert render_config(["render", "transition", "--out", "x", "--frames", "30"]).trajectory.transition_frames == 20


def test_a_turn_set_by_its_flag_that_does_not_fit_is_refused_naming_the_flag(tmp_path, capsys):
    """Oracle: --trajectory.transition-frames 5 needs 7 frames; the one-line refusal of --frames 6 names the flag and
    the largest value that fits (4), and nothing is written."""
    out = tmp_path / "out"
    err = run_error(["render", "transition", "--out", str(out), "--frames", "6", "--trajectory.transition-frames", "5"], capsys)
    assert "trajectory.n_frames: expected an int >= transition_frames + 2 = 7" in err
    assert "--trajectory.transition-frames, at most 4" in err and err.endswith("got 6")
    assert not out.exists()
