"""The light NR assumes (colonorm.lightfield.LightModel, train-nr --light) and its record in NR models.

Oracles: the mu of a hand-written calibration.json (simlab calibrate's format) is the mu of the light
field the trained model's normal net sees (its A channel equals the hand-computed A of that mu up to
one factor, and is not the default mu's); sequences' meta.json lights are used when they agree and
refused, naming both, when they do not; a model's record survives model.pt and load_refiner, and a
model saved before the record loads with the light it was trained with; every malformed calibration
file gives one line naming the file (also through the command line, exit 2).
"""

import dataclasses
import json
import math
import re

import pytest
import torch

from colonorm.cli import main
from colonorm.data.dataset import TupleConfig
from colonorm.data.regrid import ViewConfig
from colonorm.files import CheckpointError
from colonorm.geometry import resize_intrinsics
from colonorm.lightfield import LightModel, LightModelError, calibration_fields, common_light, light_field, read_calibration
from colonorm.config_io import REFINER_MODEL_LEGACY
from colonorm.models.refine import NormalDepthRefiner, RefineConfig
from colonorm.run import config_changes
from colonorm.train_nr import (
    LEGACY_LIGHT_SOURCE,
    _RESUMABLE_CHANGES,
    TrainNRConfig,
    _upgrade_run_config,
    fit_nr,
    load_refiner,
    resolve_light,
)
from tests.colonorm.test_evaluate import write_sequence
from tests.colonorm.test_train_nr import SMALL, H, W, K, item


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def calibration(mu=3.25, intensity=512.0, true_light=None, **extra) -> dict:
    """A calibration.json as simlab.calibrate.result_json writes it (every top-level key)."""
    source = {"sequence": "out/seq", "frames": [0, 1], "downscale": 1, "resolution": [56, 48]}
    if true_light is not None:
        source["true_light"] = true_light
    return {"mu": mu, "intensity": intensity, "init_mu": 1.0, "init_intensity": 300.0, "final_loss": 1e-4, "coupling": -0.8,
            "n_pixels": 5000, "n_saturated": 12, "timing_s": {"total": 1.0, "per_iteration_median": 0.01, "first_iteration": 0.1},
            "config": {"iterations": 150, "lr": 0.1}, "source": source, "history": {"mu": [mu], "intensity": [intensity], "loss": [1e-4]},
            "versions": {"simlab": "0"}, "git_revision": None, **extra}


def write_json(path, data):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    return path


def short_run(tmp_path, name="run", **kw):
    kw.setdefault("model", SMALL)
    return TrainNRConfig(out=tmp_path / name, steps=(1, 0, 0), batch_size=1, progress=False, amp=False, channels_last=False, **kw)


def seen_A(model) -> tuple[torch.Tensor, torch.Tensor]:
    """The A channel the normal net receives at the first step (flat init), and the flat depth and K there."""
    seen = []
    hook = model.normal_net.register_forward_pre_hook(lambda m, args: seen.append(args[0].detach().clone()))
    try:
        with torch.no_grad():
            model(torch.rand(1, 3, H, W), K()[None])
    finally:
        hook.remove()
    x = seen[0]
    h, w = x.shape[-2:]
    return x[:, 6:7], resize_intrinsics(K()[None], w / W, h / H)


def constant_ratio(a, b) -> float:
    r = a / b
    return float(r.std() / r.mean())


# ----------------------------------------------------------------------------------------------
# calibration.json
# ----------------------------------------------------------------------------------------------


def test_calibration_json_gives_the_model_its_mu(tmp_path):
    cal = write_json(tmp_path / "cal" / "calibration.json", calibration(3.25, 512.0, {"mu": 3.0, "intensity": 500.0, "profile": "cos"}))
    light = read_calibration(cal)
    assert (light.mu, light.intensity, light.profile, light.co_located) == (3.25, 512.0, "cos", True)
    assert light.source == f"calibration {cal}"
    assert read_calibration(tmp_path / "cal") == light  # the calibration's output folder names the same file
    fit_nr(short_run(tmp_path, light=str(cal)), dataset=[item()])
    conf = json.loads((tmp_path / "run" / "config.json").read_text())["config"]
    assert conf["light"] == str(cal) and conf["model"]["mu"] == 3.25
    assert conf["light_model"] == {"mu": 3.25, "profile": "cos", "offset_mm": [0.0, 0.0, 0.0], "intensity": 512.0,
                                   "source": f"calibration {cal}"}
    model = load_refiner(tmp_path / "run" / "model.pt")
    assert model.cfg.mu == 3.25 and model.light == light
    # the light field the network sees is that of mu 3.25, not of the default 2
    A, K_s = seen_A(model)
    flat = torch.ones_like(A)
    assert constant_ratio(A, light_field(flat, K_s, 3.25)[1]) < 1e-5
    assert constant_ratio(A, light_field(flat, K_s, 2.0)[1]) > 0.05


def test_calibration_profile_and_offset_come_from_the_file_when_it_records_them(tmp_path):
    with_profile = write_json(tmp_path / "a.json", calibration(1.5, 100.0, {"mu": 1.4, "intensity": 90.0, "profile": "exp"}))
    light, given = calibration_fields(with_profile)
    assert (light.profile, given) == ("exp", {"mu", "profile"})
    bare = write_json(tmp_path / "b.json", calibration(1.5, 100.0))
    light, given = calibration_fields(bare)
    assert (light.profile, light.offset_mm, given) == ("cos", (0.0, 0.0, 0.0), {"mu"})
    # what the file does not record (the offset) comes from the model config
    got = resolve_light(str(bare), [], RefineConfig(light_offset=(1.0, 0.0, 0.0)))
    assert got.mu == 1.5 and got.offset_mm == (1.0, 0.0, 0.0)
    # a model value that contradicts the file is refused, one that agrees is fine
    with pytest.raises(LightModelError, match=re.escape(f"light: calibration {bare} gives mu 1.5 but --model.mu sets 3.0")):
        resolve_light(str(bare), [], RefineConfig(mu=3.0))
    assert resolve_light(str(bare), [], RefineConfig(mu=1.5)).mu == 1.5
    assert resolve_light("assumed", [], RefineConfig(mu=3.0)) == LightModel(mu=3.0, source="assumed")


BAD_CALIBRATIONS = [
    ("missing", None, "does not exist"),
    ("not json", "{mu: 2", "is not a readable JSON file"),
    ("a list", "[1, 2]", "expected a JSON object"),
    ("nested too deeply", "[" * 100_000 + "]" * 100_000, "is not a readable JSON file (nested too deeply)"),
    ("no mu", calibration(mu=None), "no 'mu' entry"),
    ("negative mu", calibration(mu=-0.5), "mu: expected a finite number >= 0, got -0.5"),
    ("mu as text", calibration(mu="2"), "mu: expected a finite number >= 0, got '2'"),
    ("mu as bool", calibration(mu=True), "mu: expected a finite number >= 0, got True"),
    ("NaN mu", calibration(mu=float("nan")), "mu: expected a finite number >= 0, got nan"),
    ("no intensity", calibration(intensity=None), "no 'intensity' entry"),
    ("zero intensity", calibration(intensity=0.0), "intensity: expected a finite number > 0, got 0.0"),
    ("bad source", {**calibration(), "source": "seq"}, "source: expected an object"),
    ("bad profile", calibration(true_light={"mu": 2, "intensity": 1, "profile": "spot"}), "source.true_light.profile: expected one of"),
    ("bad offset", calibration(offset_mm=[1.0, 2.0]), "offset_mm: expected 3 finite numbers"),
]


@pytest.mark.parametrize("label, content, message", BAD_CALIBRATIONS, ids=[b[0] for b in BAD_CALIBRATIONS])
def test_bad_calibration_file_gives_one_line_naming_the_file(tmp_path, label, content, message):
    path = tmp_path / "calibration.json"
    if content is not None:
        if isinstance(content, dict):
            content = {k: v for k, v in content.items() if v is not None}
            content = json.dumps(content)
        path.write_text(content)
    with pytest.raises(LightModelError) as e:
        read_calibration(path)
    msg = str(e.value)
    assert msg.startswith(f"light: {path}") and message in msg and "\n" not in msg, msg


def test_bad_calibration_through_the_command_line_is_one_line_and_writes_nothing(tmp_path, capsys):
    write_sequence(tmp_path / "data" / "plane")
    bad = write_json(tmp_path / "calibration.json", calibration(mu=-1.0))
    with pytest.raises(SystemExit) as e:
        main(["train-nr", "--data", str(tmp_path / "data" / "plane"), "--light", str(bad), "--out", str(tmp_path / "run"),
              "--no-progress"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == f"colonorm: error: light: {bad}: mu: expected a finite number >= 0, got -1.0"
    assert not (tmp_path / "run").exists()


def test_light_that_is_a_folder_without_a_calibration_says_so(tmp_path):
    (tmp_path / "calib").mkdir()
    with pytest.raises(LightModelError, match=r"calib is a folder without a calibration\.json"):
        read_calibration(tmp_path / "calib")


@pytest.mark.parametrize("case", ["huge mu", "deep light", "missing npz", "object npz"])
def test_bad_light_or_init_through_the_command_line_leaves_no_run_folder(tmp_path, capsys, case):
    """Reproduction: these failed in one line but left config.json and tensorboard/ behind (and a deep --light
    printed a RecursionError traceback; an object-array .npz's message did not name the file)."""
    import numpy as np

    write_sequence(tmp_path / "data" / "plane")
    light, init = "assumed", "flat"
    if case == "huge mu":
        light = str(write_json(tmp_path / "calibration.json", calibration(mu=1e308)))
    elif case == "deep light":
        light = str(tmp_path / "deep.json")
        (tmp_path / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    else:
        pre = tmp_path / "pre" / "plane"
        pre.mkdir(parents=True)
        if case == "object npz":
            for i in range(4):
                np.savez(pre / f"{i:04d}.npz", depth_mm=np.array([{"a": 1}], dtype=object))
        init = f"precomputed:{tmp_path / 'pre'}"
    with pytest.raises(SystemExit) as e:
        main(["train-nr", "--data", str(tmp_path / "data" / "plane"), "--light", light, "--init", init, "--out",
              str(tmp_path / "run"), "--no-progress", "--steps", "1", "1", "1", "--device", "cpu"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and err[0].startswith("colonorm: error: "), err
    expected = {"huge mu": "mu: expected", "deep light": "deep.json is not a readable JSON file (nested too deeply)",
                "missing npz": "0000.npz' is missing", "object npz": "0000.npz"}[case]
    assert expected in err[0], err
    assert not (tmp_path / "run").exists()


# ----------------------------------------------------------------------------------------------
# the sequences' meta.json
# ----------------------------------------------------------------------------------------------


def light_sequence(root, name, light):
    d = root / name
    write_sequence(d)
    meta = json.loads((d / "meta.json").read_text())
    if light is not None:
        meta["light"] = light
    (d / "meta.json").write_text(json.dumps(meta))
    return d


SIMLAB_LIGHT = {"profile": "cos", "mu": 4.0, "intensity": 300.0, "offset_mm": [0.0, 0.0, 0.0], "cutoff_deg": 85.0,
                "formula": "cos(theta)^mu / d^2"}
PLANE_VIEW = TupleConfig(k=1, view=ViewConfig(resolution=(32, 24)))
PLANE_MODEL = dataclasses.replace(SMALL, coarsest=12)


def test_sequence_meta_light_is_used(tmp_path):
    a = light_sequence(tmp_path / "data", "a", SIMLAB_LIGHT)
    b = light_sequence(tmp_path / "data", "b", SIMLAB_LIGHT)
    fit_nr(short_run(tmp_path, data=(a, b), light="sequence", tuples=PLANE_VIEW, model=PLANE_MODEL))
    model = load_refiner(tmp_path / "run" / "model.pt")
    assert model.cfg.mu == 4.0 and model.cfg.light_offset is None
    assert model.light == LightModel(mu=4.0, profile="cos", intensity=300.0, source="sequence meta.json (a, b)")


def test_sequences_that_disagree_or_record_no_light_are_refused(tmp_path):
    a = light_sequence(tmp_path / "data", "a", SIMLAB_LIGHT)
    b = light_sequence(tmp_path / "data", "b", {**SIMLAB_LIGHT, "mu": 3.0})
    c = light_sequence(tmp_path / "data", "c", None)
    for data, message in [((a, b), "light: the training sequences disagree: a has mu 4, cos, offset [0.0, 0.0, 0.0] mm but b has "
                                    "mu 3, cos, offset [0.0, 0.0, 0.0] mm"),
                          ((a, c), "light: sequence c records no light (no meta.json light entry, as in real C3VD)")]:
        with pytest.raises(LightModelError, match=re.escape(message)):
            fit_nr(short_run(tmp_path, data=data, light="sequence", tuples=PLANE_VIEW, model=PLANE_MODEL))
    assert not (tmp_path / "run").exists()  # refused before anything is written
    # differing intensities alone are not a disagreement (NR does not use the intensity)
    d = light_sequence(tmp_path / "data", "d", {**SIMLAB_LIGHT, "intensity": 900.0})
    from colonorm.data import open_sequence

    both = common_light([open_sequence(a), open_sequence(d)])
    assert both.mu == 4.0 and both.intensity is None
    with pytest.raises(LightModelError, match="holds no sequences"):
        resolve_light("sequence", [item()], SMALL)
    with pytest.raises(LightModelError, match=re.escape("light: sequence x: meta.json light.mu: expected a finite number >= 0")):
        common_light([type("S", (), {"name": "x", "light": {"mu": "high"}})()])


def test_an_offset_light_needs_the_flat_init_to_have_a_scale(tmp_path):
    """The light field of an offset light depends on the depth's scale: with the flat init and its
    default 1 mm depth the offset would be read against a 1 mm scene, so it is refused; with the
    scene's depth given, the offset reaches the model."""
    off = {**SIMLAB_LIGHT, "offset_mm": [2.0, 0.0, 0.0]}
    a = light_sequence(tmp_path / "data", "a", off)
    with pytest.raises(LightModelError, match="is offset from the camera centre.*set --model.flat-depth"):
        fit_nr(short_run(tmp_path, data=(a,), light="sequence", tuples=PLANE_VIEW, model=PLANE_MODEL))
    fit_nr(short_run(tmp_path, data=(a,), light="sequence", tuples=PLANE_VIEW, model=dataclasses.replace(PLANE_MODEL, flat_depth=40.0)))
    model = load_refiner(tmp_path / "run" / "model.pt")
    assert model.cfg.light_offset == (2.0, 0.0, 0.0) and model.light.offset_mm == (2.0, 0.0, 0.0)


# ----------------------------------------------------------------------------------------------
# the record in saved models
# ----------------------------------------------------------------------------------------------


def test_models_saved_before_the_record_load_with_the_light_they_had(tmp_path):
    """An old model.pt (no light_model, no FastNFPS fields in its model config) loads with the light of
    its model config - mu 2.0 by default, or the mu it was given - and the same outputs as its networks."""
    torch.manual_seed(0)
    for mu in (2.0, 3.0):
        net = NormalDepthRefiner(dataclasses.replace(SMALL, mu=mu, grazing_eps=REFINER_MODEL_LEGACY["grazing_eps"]))  # as they were
        model_cfg = {k: v for k, v in dataclasses.asdict(net.cfg).items() if k not in REFINER_MODEL_LEGACY}
        path = tmp_path / f"old{mu:g}" / "model.pt"
        path.parent.mkdir()
        torch.save({"version": 1, "model": net.state_dict(), "config": {"model": model_cfg, "init": "flat"}}, path)
        loaded = load_refiner(path)
        assert loaded.light == LightModel(mu=mu, source=LEGACY_LIGHT_SOURCE)
        assert loaded.cfg == net.cfg
        with torch.no_grad():
            rgb = torch.rand(1, 3, H, W)
            assert torch.equal(loaded(rgb, K()[None]).depth, net(rgb, K()[None]).depth)


def test_a_record_that_contradicts_the_model_config_is_refused(tmp_path):
    net = NormalDepthRefiner(SMALL)
    path = tmp_path / "model.pt"
    light = LightModel(mu=5.0, source="calibration x").to_dict()
    torch.save({"model": net.state_dict(), "config": {"model": dataclasses.asdict(SMALL), "light_model": light}}, path)
    with pytest.raises(CheckpointError, match=re.escape(f"model: {path} does not hold a usable train-nr model (light: mu 5")):
        load_refiner(path)
    torch.save({"model": net.state_dict(), "config": {"model": dataclasses.asdict(SMALL), "light_model": {"mu": 2.0, "colour": 1}}},
               path)
    with pytest.raises(CheckpointError, match="unknown light record fields"):
        load_refiner(path)


def test_a_run_from_before_the_record_resumes_as_it_was(tmp_path):
    """Oracle: a saved config stripped of the light fields and the FastNFPS fields, upgraded, shows no
    change against the config of the same run today (so a resume goes on), while another light does."""
    # a run of before had the legacy value of every later model field (a run of today with another one is refused)
    fit_nr(short_run(tmp_path, model=dataclasses.replace(SMALL, grazing_eps=REFINER_MODEL_LEGACY["grazing_eps"])), dataset=[item()])
    now = json.loads((tmp_path / "run" / "config.json").read_text())["config"]
    old = {k: v for k, v in now.items() if k not in ("light", "light_model")}
    old["model"] = {k: v for k, v in now["model"].items() if k not in REFINER_MODEL_LEGACY}
    up = _upgrade_run_config(old)
    assert up["model"] == now["model"] and up["light_model"] == now["light_model"]
    assert config_changes(up, now, _RESUMABLE_CHANGES) == ""
    other = {**now, "light": "sequence", "light_model": LightModel(mu=4.0, source="sequence meta.json (a)").to_dict()}
    assert config_changes(up, other, _RESUMABLE_CHANGES).startswith("light: 'assumed' -> 'sequence'")


def test_light_model_validates_and_describes_itself():
    assert LightModel().describe() == "mu 2, profile cos, co-located (assumed)"
    assert LightModel(offset_mm=(1.0, 0.0, -0.5)).describe() == "mu 2, profile cos, offset (1, 0, -0.5) mm (assumed)"
    assert LightModel.from_dict(LightModel(mu=1.5, intensity=2.0).to_dict(), "x") == LightModel(mu=1.5, intensity=2.0)
    for kwargs, message in [(dict(mu=-1.0), "mu: expected a finite angular attenuation >= 0"), (dict(mu=math.inf), "mu: expected"),
                            (dict(profile="spot"), "profile: expected one of"), (dict(offset_mm=(1.0,)), "offset_mm: expected 3"),
                            (dict(intensity=0.0), "intensity: expected a finite intensity > 0")]:
        with pytest.raises(LightModelError, match=re.escape(message)):
            LightModel(**kwargs)
    assert LightModel(mu=2.0).same_field(LightModel(mu=2.0, intensity=5.0, source="other"))
    assert not LightModel(mu=2.0).same_field(LightModel(mu=2.0, offset_mm=(0.0, 0.0, 1.0)))
