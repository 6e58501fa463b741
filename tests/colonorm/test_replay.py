"""``colonorm train-nd --config RUN/config.json`` (and train-nr) trains again exactly as the run recorded.

Oracle: the first run's own config.json and log.jsonl: the replay into a new folder records the same
config (apart from its out folder and the provenance) and logs the same losses, bit for bit.
"""

import json

import pytest

from colonorm.cli import main

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ND = ["--resolution", "64", "64", "--batch-size", "2", "--steps", "2", "--num-workers", "0", "--no-progress", "--no-tensorboard",
      "--device", "cpu", "--val-every", "0", "--log-every", "1", "--lr", "3e-4", "--weights.depth", "0.3", "--frame-offset", "2"]
NR = ["--steps", "1", "0", "1", "--batch-size", "2", "--tuples.view.resolution", "64", "64", "--model.width", "8",
      "--model.resblocks", "1", "--model.integrator-width", "4", "--no-progress", "--no-tensorboard", "--device", "cpu",
      "--lr", "3e-4", "--log-every", "1"]


def recorded(run):
    info = json.loads((run / "config.json").read_text())
    del info["provenance"], info["config"]["out"]
    return info


def losses(run):
    return [{k: v for k, v in r.items() if k not in ("time_s", "steps_per_s")} for r in map(json.loads, (run / "log.jsonl").read_text().splitlines())]


@pytest.mark.parametrize("tool, flags", [("train-nd", ND), ("train-nr", NR)])
def test_a_replayed_run_records_the_same_config_and_losses(tool, flags, plane, tmp_path, capsys):
    first, again = tmp_path / "first", tmp_path / "again"
    main([tool, "--data", str(plane), "--out", str(first), *flags])
    main([tool, "--config", str(first / "config.json"), "--out", str(again)])
    assert recorded(again) == recorded(first)
    assert losses(again) == losses(first) and len(losses(first)) >= 2
    # the recorded out folder holds a checkpoint: without --out (or --resume) the replay is refused, as any run there
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main([tool, "--config", str(first)])
    assert e.value.code == 2 and "resume" in capsys.readouterr().err


def test_flags_after_config_win_and_a_preset_is_refused(plane, tmp_path, capsys):
    from colonorm.config_io import config_from_cli

    first = tmp_path / "first"
    main(["train-nd", "--data", str(plane), "--out", str(first), *ND])
    cfg = config_from_cli(["--config", str(first / "config.json"), "--lr", "1e-3", "--out", str(tmp_path / "b")], "colonorm train-nd")
    assert (cfg.lr, cfg.k, cfg.weights.depth, cfg.width, cfg.steps) == (1e-3, 2, 0.3, 64, 2)
    capsys.readouterr()
    for argv, message in ((["--config", str(first), "--preset", "monodepth2"], "preset: --config gives every default"),
                          (["--config", str(tmp_path / "nowhere.json")], "config: ")):
        with pytest.raises(SystemExit) as e:
            main(["train-nd", *argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(err) == 1 and message in err[0], err


def test_a_config_dict_reads_back_as_the_config():
    """Oracle: the config itself, written by config_to_dict and read back (nested, tuples, paths, a union)."""
    from pathlib import Path

    from colonorm.config_io import dataclass_from_dict
    from colonorm.configs import EvalSettings, RefineConfig, TrainNRConfig, TupleConfig, ViewConfig, config_to_dict

    cfg = TrainNRConfig(data=(Path("a"), Path("b")), folds=Path("f.json"), model=RefineConfig(light_offset=(1.0, 2.0, 3.0), mu=3.0),
                        tuples=TupleConfig(k=2, view=ViewConfig(resolution=(64, 32), crop=(1, 2, 30, 20))), steps=(3, 2, 1))
    assert dataclass_from_dict(TrainNRConfig, json.loads(json.dumps(config_to_dict(cfg)))) == cfg
    ev = EvalSettings(view=ViewConfig(resolution=None, fov_deg=90.0))
    assert dataclass_from_dict(EvalSettings, json.loads(json.dumps(config_to_dict(ev)))) == ev
