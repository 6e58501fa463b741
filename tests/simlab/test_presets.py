"""The preset registry and ``simlab render``'s scene flags: a preset's config is the default, explicit flags win.

Oracles: the TOML files themselves (``load_scene``) with the changed fields replaced by hand
(``dataclasses.replace``), the class defaults the presets differ from, the one-line error contract of
``simlab`` (tests/simlab/test_cli.py), and the meta.json of a rendered one-frame sequence.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import typing
from pathlib import Path

import pytest

from simlab.cli import HELP_WIDTH, _field_docs, help_line, main, render_config
from simlab.config import SCENES, ConfigError, LightConfig, SceneConfig, load_preset, load_scene, preset_names, presets, scene_from_dict
from tests.simlab.test_cli import run_error

ROOT = Path(__file__).resolve().parents[2]
PRESETS = {"barrel", "enface", "transition", "c3vd_like", "clinical_like"}


def barrel() -> SceneConfig:
    return load_scene(ROOT / "scenes" / "barrel.toml")


def test_the_registry_holds_the_five_scenes():
    registry = presets()
    assert set(registry) == set(preset_names()) == PRESETS
    for name, cfg in registry.items():
        assert cfg == load_scene(ROOT / "scenes" / f"{name}.toml")
        assert cfg.name == name  # each file's own name is its registry name
    assert SCENES == ROOT / "scenes"


def test_one_flag_replaces_one_field():
    got = render_config(["render", "barrel", "--out", "o", "--light.mu", "4", "--frames", "2"])
    base = barrel()
    want = dataclasses.replace(base, light=dataclasses.replace(base.light, mu=4.0),
                               trajectory=dataclasses.replace(base.trajectory, n_frames=2))
    assert got == want
    assert base.light.mu != 4.0 and base.trajectory.n_frames != 2  # both flags changed something


def test_flags_of_every_kind():
    got = render_config(["render", "barrel", "--out", "o", "--colon.n-bends", "3", "--colon.radius-mm", "20",
                         "--light.offset-mm", "3.5", "0", "0", "--camera.omni.poly", "700", "0", "-0.0008",
                         "--trajectory.no-enface-between-folds", "--render.denoise", "off", "--seed", "7", "--name", "mine"])
    base = barrel()
    want = dataclasses.replace(
        base, seed=7, name="mine",
        colon=dataclasses.replace(base.colon, n_bends=3, radius_mm=20.0),
        light=dataclasses.replace(base.light, offset_mm=(3.5, 0.0, 0.0)),
        camera=dataclasses.replace(base.camera, omni=dataclasses.replace(base.camera.omni, poly=(700.0, 0.0, -0.0008))),
        trajectory=dataclasses.replace(base.trajectory, enface_between_folds=False),
        render=dataclasses.replace(base.render, denoise="off"))
    assert got == want


def test_a_name_and_its_paths_give_the_same_config(tmp_path):
    mine = tmp_path / "mine.toml"
    shutil.copyfile(ROOT / "scenes" / "barrel.toml", mine)
    want = barrel()
    for spec in ("barrel", "scenes/barrel.toml", str(ROOT / "scenes" / "barrel.toml"), str(mine)):
        assert load_preset(spec) == want, spec
        assert render_config(["render", spec, "--out", "o"]) == want, spec
    # PRESET after the options: found all the same, its values still the defaults
    assert render_config(["render", "--out", "o", "--frames", "2", "barrel"]) == dataclasses.replace(
        want, trajectory=dataclasses.replace(want.trajectory, n_frames=2))


def test_preset_after_flags_of_every_arity_is_found_and_parsed_once(monkeypatch):
    """Oracle: the configs with the fields set by hand; tyro's parser is built and run once per command line."""
    import tyro

    calls = []
    real = tyro.cli
    monkeypatch.setattr(tyro, "cli", lambda *a, **k: calls.append(1) or real(*a, **k))
    got = render_config(["render", "--out", "o", "--camera.omni.poly", "700", "0", "-0.0008", "--no-progress",
                         "--resolution", "270", "216", "--render.spp=3", "c3vd_like"])
    base = load_scene(ROOT / "scenes" / "c3vd_like.toml")
    assert got == dataclasses.replace(base, render=dataclasses.replace(base.render, spp=3), camera=dataclasses.replace(
        base.camera, width=270, height=216, omni=dataclasses.replace(base.camera.omni, poly=(700.0, 0.0, -0.0008))))
    assert len(calls) == 1


def test_the_flat_camera_flags_are_read_with_a_notice(capsys):
    """Oracle: the same command line with the new names; one stderr line per old name."""
    old = render_config(["render", "c3vd_like", "--out", "o", "--camera.omni-poly", "700", "0", "-0.0008",
                         "--camera.max_half_angle_deg=70", "--camera.omni-affine-convention", "c3vd-python-loader"])
    err = capsys.readouterr().err.splitlines()
    new = render_config(["render", "c3vd_like", "--out", "o", "--camera.omni.poly", "700", "0", "-0.0008",
                         "--camera.omni.max-half-angle-deg", "70", "--camera.omni.affine-convention", "c3vd-python-loader"])
    assert old == new and new.camera.omni.max_half_angle_deg == 70.0 and new.camera.omni.affine_convention == "c3vd-python-loader"
    assert err == ["simlab: warning: --camera.omni-poly is deprecated and goes in the next release; use --camera.omni.poly",
                   "simlab: warning: --camera.max_half_angle_deg is deprecated and goes in the next release; use "
                   "--camera.omni.max-half-angle-deg",
                   "simlab: warning: --camera.omni-affine-convention is deprecated and goes in the next release; use "
                   "--camera.omni.affine-convention"]
    assert capsys.readouterr().err == ""


def test_an_explicit_flag_equal_to_simlabs_default_still_wins():
    """c3vd_like's mu is 2.8; ``--light.mu 2.0`` is LightConfig's own default, and must give 2.0 all the same."""
    base = load_scene(ROOT / "scenes" / "c3vd_like.toml")
    assert base.light.mu == 2.8 and LightConfig().mu == 2.0
    got = render_config(["render", "c3vd_like", "--out", "o", "--light.mu", "2.0"])
    assert got == dataclasses.replace(base, light=dataclasses.replace(base.light, mu=2.0))
    # and a field left alone keeps the preset's value, not simlab's
    assert got.light.profile == "exp" != LightConfig().profile


def test_the_shortcuts_override_their_fields():
    got = render_config(["render", "barrel", "--out", "o", "--light.mu", "4", "--mu", "3", "--render.spp", "8", "--spp", "5",
                         "--resolution", "64", "48", "--camera-model", "pinhole"])
    base = barrel()
    assert got == dataclasses.replace(base, light=dataclasses.replace(base.light, mu=3.0),
                                      render=dataclasses.replace(base.render, spp=5),
                                      camera=dataclasses.replace(base.camera, width=64, height=48, model="pinhole"))




def test_an_unknown_preset_is_one_line_naming_the_known_ones(tmp_path, capsys):
    out = tmp_path / "out"
    err = run_error(["render", "barel", "--out", str(out)], capsys)
    assert "unknown preset 'barel'" in err
    assert all(name in err for name in PRESETS)
    assert not out.exists()
    with pytest.raises(ConfigError, match="known presets: barrel, c3vd_like, clinical_like, enface, transition"):
        load_preset("nosuch")


@pytest.mark.parametrize("args, message", [
    (["--light.mu", "-1"], "light.mu: expected a finite value >= 0, got -1.0"),
    (["--colon.n-bends", "-1"], "colon.n_bends: expected an int >= 0, got -1"),
    (["--camera.model", "kannala"], "camera.model: expected one of ('pinhole', 'omni'), got 'kannala'"),
    (["--render.denoise", "maybe"], "render.denoise: expected one of ('off', 'oidn'), got 'maybe'"),
    (["--seed", "-1"], "seed: expected an integer >= 0, got -1"),
])
def test_a_bad_flag_value_is_one_line_naming_the_field(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    err = run_error(["render", "barrel", "--out", str(out), *args], capsys)
    assert err == f"simlab: error: {message}"
    assert not out.exists()


def help_text(argv, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 0
    return capsys.readouterr().out


def flag_default(text: str, flag: str) -> str:
    """The ``(default: ...)`` of ``flag`` in a one-column help text (its box borders and line breaks dropped)."""
    text = " ".join(text.replace("\u2502", " ").split())
    tail = text[text.index(f"{flag} "):]
    return tail[tail.index("(default: ") + len("(default: "):].split(")")[0]


def test_help_shows_the_presets_values_grouped_by_section(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")  # one column
    text = help_text(["render", "barrel", "--help"], capsys)
    assert flag_default(text, "--light.intensity") == "2500.0" and flag_default(text, "--trajectory.speed-mm-per-frame") == "1.5"
    for section in ("colon", "material", "light", "camera", "trajectory", "render"):
        assert f"{section} options" in text
    plain = help_text(["render", "--help"], capsys)
    assert flag_default(plain, "--light.intensity") == str(LightConfig().intensity)


def test_every_flags_help_is_one_short_line():
    sections = [t for t in typing.get_type_hints(SceneConfig).values() if dataclasses.is_dataclass(t)]
    sections += [t for s in sections for t in typing.get_type_hints(s).values() if dataclasses.is_dataclass(t)]  # [camera.omni]
    for section in sections:
        docs = _field_docs(section)
        assert set(docs) == {f.name for f in dataclasses.fields(section)}, section  # every field has its docstring
        for doc in docs.values():
            line = help_line(doc)
            assert 0 < len(line) <= HELP_WIDTH and "\n" not in line, line


def test_help_line_cases():
    assert help_line("Length of the centreline (mm).  More   text here.") == "Length of the centreline (mm)."
    long = "Profile: 'cos' = cos(theta)^mu (the paper's model, long), 'exp' = exp(-mu (1 - cos theta))."
    assert help_line(long, width=70) == "Profile: 'cos' = cos(theta)^mu, 'exp' = exp(-mu (1 - cos theta))."
    assert help_line("alpha, beta; gamma delta epsilon", width=20) == "alpha, beta..."


def test_meta_json_records_the_flags(tmp_path):
    out = tmp_path / "seq"
    main(["render", "barrel", "--out", str(out), "--frames", "1", "--resolution", "32", "24", "--render.spp", "1",
          "--render.denoise", "off", "--light.mu", "4", "--colon.length-mm", "120", "--no-progress"])
    meta = json.loads((out / "meta.json").read_text())
    want = render_config(["render", "barrel", "--out", "o", "--frames", "1", "--resolution", "32", "24", "--render.spp", "1",
                          "--render.denoise", "off", "--light.mu", "4", "--colon.length-mm", "120"])
    assert meta["config"]["light"]["mu"] == 4.0 and meta["config"]["colon"]["length_mm"] == 120.0
    assert scene_from_dict(meta["config"]) == want
    assert meta["preset"] == "barrel" and meta["light"]["mu"] == 4.0


def test_render_from_python_renders_the_named_preset(tmp_path, monkeypatch):
    """Oracle: the config handed to render_sequence (captured) is the preset's, with the shortcut
    applied; a command line parsed against another preset's defaults is refused, never rendered."""
    import simlab.sequence
    from colonorm.clitools import run_subcommands
    from simlab.cli import commands, render

    seen = []

    class Stats:
        frames_rendered = frames_resumed = 0
        times = {k: 0.0 for k in ("total", "setup", "ground_truth", "rgb", "write")}

    monkeypatch.setattr(simlab.sequence, "render_sequence", lambda cfg, out, **kw: seen.append(cfg) or Stats())
    monkeypatch.setattr("simlab.cli.write_sequence_strip", lambda out: out / "strip.png")  # nothing was rendered to draw
    render("enface", tmp_path / "o", frames=3)
    want = load_preset("enface")
    assert seen == [dataclasses.replace(want, trajectory=dataclasses.replace(want.trajectory, n_frames=3))]
    with pytest.raises(ConfigError, match="start from 'simlab''s defaults, not 'barrel''s"):
        run_subcommands(commands(), "simlab", "", ["render", "barrel", "--out", str(tmp_path / "p")])
    assert len(seen) == 1 and not (tmp_path / "p").exists()
