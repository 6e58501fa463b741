"""colonorm.layout.to_jsonable, the one converter of configs, metrics and reports to JSON.

Oracle: the JSON text (``json.dumps``) each former converter wrote for a representative input, recorded
before they were replaced by this one (``jsonable_recorded.json`` beside this file): a training config and
a preset's, a train-nr config, evaluation settings, depth, pose and surface metrics, a report row with
numpy scalars, paths and non-finite numbers, a simlab scene config.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

RECORDED = Path(__file__).with_name("jsonable_recorded.json")


def _metrics():
    from colonorm.metrics import depth_metrics, pose_metrics, summarize

    rng = np.random.default_rng(0)
    gt = 10 + 40 * rng.random((12, 16))
    pred = gt * (1.3 + 0.05 * rng.standard_normal(gt.shape))
    poses = np.repeat(np.eye(4)[None], 5, 0)
    poses[:, :3, 3] = np.cumsum(rng.standard_normal((5, 3)), 0)
    moved = poses.copy()
    moved[:, :3, 3] += 0.1 * rng.standard_normal((5, 3))
    return {"depth": depth_metrics(pred, gt), "summary": summarize([1.0, 2.5, np.float32(3.25)]),
            "pose": pose_metrics(moved, poses)}


def _report_row():
    return {"sequence": Path("data/seq_01"), "abs_rel": np.float64(0.125), "frames": np.int64(12), "nan": float("nan"),
            "inf": -math.inf, "np_nan": np.float64("nan"), "per_frame": [np.float32(0.5), 1.0, (2, Path("x"))],
            3: {"nested": (np.int32(7), None, True)}}


def cases() -> dict:
    """name -> (converter's former owner, the value it converted)."""
    from colonorm.configs import EvalSettings, TrainNRConfig, preset_config
    from simlab.config import load_preset

    old = {"seed_scheme": 1}  # the recordings predate the seed scheme (a config without it reads as scheme 1)
    return {"train_nd_config": ("configs", preset_config("normdepth", data=(Path("a"), Path("b")), out=Path("runs/x"),
                                                         video_intrinsics=(1.0, 2.0, 3.0, 4.0), **old)),
            "monodepth2_config": ("configs", preset_config("monodepth2", threads=2, **old)),
            "train_nr_config": ("configs", TrainNRConfig(data=(Path("r"),), steps=(3, 2, 1), **old)),
            "eval_settings": ("evaluate", EvalSettings()),
            **{f"metrics_{k}": ("metrics", v) for k, v in _metrics().items()},
            "report_row": ("evaluate", _report_row()),
            "simlab_scene": ("simlab", dataclasses.replace(load_preset("c3vd_like"), **old))}


def converted(owner: str, value) -> str:
    """The JSON text the converter of ``owner`` writes for ``value`` today."""
    from colonorm.configs import config_to_dict
    from colonorm.evaluate import _jsonable
    from simlab.camera_config import legacy_camera_dict
    from simlab.config import to_dict

    if owner == "configs":
        d = config_to_dict(value)
    elif owner == "metrics":
        d = value.to_dict()
    elif owner == "evaluate":
        d = _jsonable(value)
    else:  # the camera section as it was laid out when recorded (flat omni_* keys; simlab.camera_config)
        d = to_dict(value)
        d["camera"] = legacy_camera_dict(d["camera"])
    return json.dumps(d)


CONFIGS = ("train_nd_config", "monodepth2_config", "train_nr_config")
"""The two trainings' configs: since they share colonorm.configs.RunConfig, its fields lead their config.json
(the same keys and values, in another order); a config.json in the former order reads back as the config."""


@pytest.mark.parametrize("name", sorted(json.loads(RECORDED.read_text()) if RECORDED.exists() else {}))
def test_each_former_converter_writes_the_recorded_bytes(name):
    owner, value = cases()[name]
    recorded = json.loads(RECORDED.read_text())[name]
    if name not in CONFIGS:
        assert converted(owner, value) == recorded
        return
    from colonorm.config_io import TRAIN_NR_CONFIG_LEGACY, config_from_dict, dataclass_from_dict, upgrade

    now = json.loads(converted(owner, value))
    assert now.pop("seed_scheme") == 1  # a training config always records its scheme; the recording predates it
    assert now == json.loads(recorded)
    assert converted(owner, value) != recorded  # the order: RunConfig's fields first
    read = config_from_dict if name != "train_nr_config" else lambda d: dataclass_from_dict(type(value), upgrade(d, TRAIN_NR_CONFIG_LEGACY))
    assert read(json.loads(recorded)) == value


def test_every_case_is_recorded():
    assert sorted(json.loads(RECORDED.read_text())) == sorted(cases())


if __name__ == "__main__":  # records the texts (run once, before a converter changes)
    RECORDED.write_text(json.dumps({k: converted(*v) for k, v in cases().items()}, indent=1) + "\n")
