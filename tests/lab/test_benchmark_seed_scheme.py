"""The benchmarks with committed results build every scene, calibration and training config at the seed scheme
those results were made with (``simset.COMMITTED_SEED_SCHEME``, benchmarks/simset.py).

Nothing is rendered or trained: each function a benchmark hands a config to (``render_sequence``,
``Simulation.from_config``, ``build_colon``, ``train_nd``, ``fit_nr``, ``calibrate_sequence``, ...) is replaced by a
:class:`Recorder` that notes the seed scheme of the call (its ``seed_scheme`` argument, given or default, else that
of the config passed) and stops the benchmark there. Oracle: the constant. The recorder is checked on hand-made
calls that leave the pin out (they are flagged) and on one that pins (it is not).
"""

from __future__ import annotations

import inspect
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import denoise  # noqa: E402
import enface_vs_barrel  # noqa: E402
import evaluation_page  # noqa: E402
import learning_curve  # noqa: E402
import lightfield  # noqa: E402
import mu_sweep  # noqa: E402
import normal_head  # noqa: E402
import normdepth_coupling  # noqa: E402
import nr_spikes  # noqa: E402
import precision  # noqa: E402
import recon  # noqa: E402
import shapes_picture  # noqa: E402
import simset  # noqa: E402
from simset import COMMITTED_SEED_SCHEME, SimSetConfig, committed  # noqa: E402

from colonorm.configs import preset_config  # noqa: E402
from colonorm.layout.seeds import SEED_SCHEME  # noqa: E402
from simlab.calibrate import CalibrationConfig  # noqa: E402
from simlab.colon import ColonConfig  # noqa: E402
from simlab.config import load_preset, to_dict  # noqa: E402
from simlab.simulation import Simulation  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


class Stop(Exception):
    """Raised by a recorded call that ends the benchmark's run."""


def call_scheme(signature: inspect.Signature, args, kwargs):
    """The seed scheme of a call: its ``seed_scheme`` argument (given or the default), else the ``seed_scheme`` of
    the first argument that has one (a scene, calibration, training or simulated-set config); None if neither."""
    bound = signature.bind(*args, **kwargs)
    bound.apply_defaults()
    if "seed_scheme" in bound.arguments:
        return bound.arguments["seed_scheme"]
    return next((v.seed_scheme for v in bound.arguments.values() if hasattr(v, "seed_scheme")), None)


class Recorder:
    """Stands in for the functions given to :meth:`watch`, recording ``(name, seed scheme)`` of each call."""

    def __init__(self, monkeypatch):
        self.monkeypatch, self.seen = monkeypatch, []

    def watch(self, owner, name: str, stop: bool = True, returns=None):
        """Replace ``owner.name``; a call records its scheme, then raises :class:`Stop` or returns ``returns``."""
        signature = inspect.signature(getattr(owner, name))

        def stand_in(*args, **kwargs):
            self.seen.append((name, call_scheme(signature, args, kwargs)))
            if stop:
                raise Stop
            return returns

        self.monkeypatch.setattr(owner, name, stand_in)

    def run(self, fn, *args, **kwargs):
        """Call ``fn`` until a recorded call stops it; the records so far."""
        with pytest.raises(Stop):
            fn(*args, **kwargs)
        return self.seen

    def unpinned(self) -> list:
        """The records at another scheme than :data:`COMMITTED_SEED_SCHEME` (or without one)."""
        return [(name, scheme) for name, scheme in self.seen if scheme != COMMITTED_SEED_SCHEME]


@pytest.fixture
def rec(monkeypatch):
    return Recorder(monkeypatch)


def stub(monkeypatch, module, **values):
    for name, value in values.items():
        monkeypatch.setattr(module, name, value)


def test_the_constant_is_table1s_and_the_committed_one():
    assert COMMITTED_SEED_SCHEME == 1 and enface_vs_barrel.TABLE1_SEED_SCHEME == COMMITTED_SEED_SCHEME
    assert enface_vs_barrel.SMALL.sim.seed_scheme == enface_vs_barrel.FULL.sim.seed_scheme == COMMITTED_SEED_SCHEME
    assert SEED_SCHEME != COMMITTED_SEED_SCHEME  # else the hand-made cases below could not tell the two apart


def test_the_recorder_flags_configs_built_without_the_pin(rec, tmp_path):
    rec.watch(Simulation, "from_config", stop=False)
    rec.watch(nr_spikes, "build_colon", stop=False)
    rec.watch(enface_vs_barrel, "train_nd", stop=False)
    Simulation.from_config(load_preset("barrel"))  # a benchmark that forgot the pin
    nr_spikes.build_colon(ColonConfig(), seed=3)  # the default seed_scheme of build_colon
    enface_vs_barrel.train_nd(preset_config("normdepth", data=(tmp_path,), folds=tmp_path / "folds.json", out=tmp_path / "run"))
    assert rec.unpinned() == [("from_config", SEED_SCHEME), ("build_colon", SEED_SCHEME), ("train_nd", SEED_SCHEME)]
    rec.seen.clear()
    Simulation.from_config(committed(load_preset("barrel")))
    assert rec.seen == [("from_config", COMMITTED_SEED_SCHEME)] and rec.unpinned() == []


def test_simset_renders_at_the_scheme_of_its_config(rec, tmp_path):
    rec.watch(simset, "planning_error")
    assert rec.run(simset.build, tmp_path, SimSetConfig(seed_scheme=COMMITTED_SEED_SCHEME), progress=False) == [
        ("planning_error", COMMITTED_SEED_SCHEME)]


@pytest.mark.parametrize("call", [
    lambda: lightfield.shading_sweep("barrel", (0,), (16, 16), 1),
    lambda: recon.ground_truth(ROOT / "scenes" / "barrel.toml", 4, 16, 16),
    lambda: denoise._frames(ROOT / "scenes" / "barrel.toml", 1, 16, 16, None),
], ids=["lightfield", "recon", "denoise"])
def test_simulated_scenes_are_pinned(rec, call):
    rec.watch(Simulation, "from_config")
    assert len(rec.run(call)) == 1 and rec.unpinned() == []


def test_recon_records_the_pinned_scenes():
    assert recon.scene(ROOT / "scenes" / "barrel.toml", 4, 16, 16).seed_scheme == COMMITTED_SEED_SCHEME


def test_lightfield_specular_texture_is_pinned(rec, monkeypatch):
    sim = SimpleNamespace(colon=None, trajectory=SimpleNamespace(world_T_cam=[None]), camera=None)
    rec.watch(Simulation, "from_config", stop=False, returns=sim)
    stub(monkeypatch, lightfield, Surface=SimpleNamespace(from_mesh=lambda colon: colon))
    rec.watch(lightfield, "tissue_shape")
    assert [n for n, _ in rec.run(lightfield.specular_detection, "barrel", (0,), (16, 16), 1)] == ["from_config", "tissue_shape"]
    assert rec.unpinned() == []


def test_pictures_are_pinned(rec, tmp_path):
    rec.watch(Simulation, "from_config")
    rec.watch(evaluation_page, "render_sequence")
    rec.run(shapes_picture.main, tmp_path / "shapes.png")
    rec.run(evaluation_page.make_data, tmp_path / "work")
    assert [n for n, _ in rec.seen] == ["from_config", "render_sequence"] and rec.unpinned() == []


def test_nr_spikes_colon_and_path_are_pinned(rec):
    rec.watch(nr_spikes, "build_colon", stop=False)
    rec.watch(nr_spikes, "make_trajectory")
    assert [n for n, _ in rec.run(nr_spikes.colon_frame)] == ["build_colon", "make_trajectory"] and rec.unpinned() == []


def test_table1_set_and_trainings_are_pinned(rec, tmp_path, monkeypatch):
    rec.watch(enface_vs_barrel, "train_nd")
    rec.run(enface_vs_barrel.train_all, tmp_path / "w", tmp_path / "data", enface_vs_barrel.SMALL, 1, seed=0)
    for preset in enface_vs_barrel.ND_PRESETS:  # finished networks: on to NR
        (tmp_path / "w" / "train" / preset).mkdir(parents=True)
        (tmp_path / "w" / "train" / preset / "checkpoint.pt").write_bytes(b"")
    stub(monkeypatch, enface_vs_barrel, load_checkpoint=lambda path: (None, None, 10**9))
    rec.watch(enface_vs_barrel, "fit_nr")
    rec.run(enface_vs_barrel.train_all, tmp_path / "w", tmp_path / "data", enface_vs_barrel.SMALL, 1, seed=0)
    assert [n for n, _ in rec.seen] == ["train_nd", "fit_nr"] and rec.unpinned() == []


def test_learning_curve_trainings_are_pinned(rec, tmp_path, monkeypatch):
    args = (tmp_path / "w", tmp_path / "data", enface_vs_barrel.SMALL, (250,), 1, 0)
    rec.watch(learning_curve, "train_nd")
    rec.run(learning_curve.run_seed, *args)
    stub(monkeypatch, learning_curve, advance=lambda cfg, budget, snapshot: snapshot)  # the trajectory is done: on to NR
    rec.watch(learning_curve, "fit_nr")
    rec.run(learning_curve.run_seed, *args)
    assert [n for n, _ in rec.seen] == ["train_nd", "fit_nr"] and rec.unpinned() == []


def test_precision_set_and_trainings_are_pinned(rec, tmp_path):
    rec.watch(precision, "build", stop=False)
    rec.watch(precision, "train_nd")
    rec.run(precision.learning, tmp_path, steps=1, seeds=1, threads=1, width=64, height=64)
    assert [n for n, _ in rec.seen] == ["build", "train_nd"] and rec.unpinned() == []


def test_normal_head_set_and_training_are_pinned(rec, tmp_path, monkeypatch):
    decoder_run = tmp_path / "runs" / "normdepth_bf16_s0"  # precision.py's run, read as it is
    decoder_run.mkdir(parents=True)
    (decoder_run / "checkpoint.pt").write_bytes(b"")
    stub(monkeypatch, normal_head, inference_speed=lambda *a: {}, FrameTupleDataset=SimpleNamespace(from_folds=lambda *a: None),
         load_checkpoint=lambda path: (None, None, 1), choose_precision=lambda device: SimpleNamespace(model=lambda m: None),
         validate=lambda *a, **k: {"abs_rel": 0.0})
    rec.watch(normal_head, "build", stop=False)
    rec.watch(normal_head, "train_nd")
    rec.run(normal_head.main, out=tmp_path / "out", work=tmp_path, steps=1, seeds=1, threads=1, width=64, height=64)
    assert [n for n, _ in rec.seen] == ["build", "train_nd"] and rec.unpinned() == []


def test_normdepth_coupling_set_and_trainings_are_pinned(rec, tmp_path, monkeypatch):
    stub(monkeypatch, normdepth_coupling, FrameTupleDataset=SimpleNamespace(from_folds=lambda *a: None),
         constant_score=lambda val: 0.0)
    rec.watch(normdepth_coupling, "build", stop=False)
    rec.watch(normdepth_coupling, "train_nd")
    rec.run(normdepth_coupling.main, out=tmp_path / "out", work=tmp_path, steps=1, threads=1)
    assert [n for n, _ in rec.seen] == ["build", "train_nd"] and rec.unpinned() == []


def test_mu_sweep_renders_calibrations_and_training_are_pinned(rec, tmp_path, monkeypatch):
    root = tmp_path / "mu4"
    (root / "barrel_s103").mkdir(parents=True)
    (root / "barrel_s103" / "meta.json").write_text(json.dumps({"light": {"intensity": 1.0}}))
    (root / "folds.json").write_text("{}")
    stub(monkeypatch, mu_sweep, split=lambda work, which: ["barrel_s103"], rerender=lambda work, names, mu: root)
    rec.watch(mu_sweep, "calibrate_sequence")
    rec.watch(mu_sweep, "calibrate_folder")
    rec.watch(mu_sweep, "fit_nr")
    rec.run(mu_sweep.calibration_across_mu, tmp_path, iterations=1)
    rec.run(mu_sweep.light_paths, tmp_path, mu_sweep.SMALL, {"normdepth": tmp_path / "nd.pt"}, 4.0, 1)
    (root / "calibration").mkdir()
    (root / "calibration" / "calibration.json").write_text(json.dumps({"mu": 4.0, "intensity": 1.0}))
    rec.run(mu_sweep.light_paths, tmp_path, mu_sweep.SMALL, {"normdepth": tmp_path / "nd.pt"}, 4.0, 1)
    assert [n for n, _ in rec.seen] == ["calibrate_sequence", "calibrate_folder", "fit_nr"] and rec.unpinned() == []


def test_mu_sweep_rerenders_at_the_scheme_the_set_was_rendered_with(rec, tmp_path, monkeypatch):
    (tmp_path / "data" / "barrel_s103").mkdir(parents=True)
    meta = {"config": to_dict(committed(load_preset("barrel")))}  # the set's meta.json (scheme 1 is left out of it)
    (tmp_path / "data" / "barrel_s103" / "meta.json").write_text(json.dumps(meta))
    rec.watch(mu_sweep, "render_sequence")
    assert rec.run(mu_sweep.rerender, tmp_path, ["barrel_s103"], 4.0) == [("render_sequence", COMMITTED_SEED_SCHEME)]


def test_the_calibration_is_simlab_calibrates_default_at_the_pin():
    """(d)'s config is the one ``simlab calibrate`` builds from its default flags, only the scheme pinned."""
    cli = inspect.signature(__import__("simlab.cli", fromlist=["calibrate"]).calibrate).parameters
    fields = {k: cli[k].default for k in ("lr", "lr_final", "init_mu", "spp", "saturation", "seed")}
    assert committed(CalibrationConfig(iterations=7)) == CalibrationConfig(iterations=7, seed_scheme=COMMITTED_SEED_SCHEME,
                                                                           init_intensity=None, decorrelate=True, **fields)
