"""Reading and writing the model files of colonorm's trainings, below the commands that use them.

``checkpoint.pt`` of ``colonorm train-nd`` (:func:`load_checkpoint`: the NormDepth network, its resolved
config and step) and ``model.pt`` / ``checkpoint.pt`` of ``colonorm train-nr`` (:func:`load_refiner`,
:func:`load_refiner_file`; :func:`refiner_bytes` writes ``model.pt``). Every file is loaded with
``torch.load(..., weights_only=True)`` (:func:`colonorm.files.load_torch_file`); a missing, corrupt or
foreign file is a :class:`~colonorm.files.CheckpointError` naming it. Prediction and evaluation read
models through this module only, never through the training modules (which re-export these names).
"""

from __future__ import annotations

from pathlib import Path

import torch

from colonorm.configs import TrainConfig
from colonorm.config_io import config_from_dict, refine_config_from_dict
from colonorm.files import CheckpointError, load_torch_file, torch_bytes
from colonorm.layout.codecs import parse_json
from colonorm.lightfield import LightModel
from colonorm.models.normdepth import NormDepth
from colonorm.models.refine import NormalDepthRefiner


CHECKPOINT = "checkpoint.pt"


CHECKPOINT_VERSION = 1
"""Format version of every checkpoint and model file a colonorm training writes."""


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[NormDepth, TrainConfig, int]:
    """(model in eval mode, its resolved training config, step) from a ``checkpoint.pt`` of :func:`colonorm.train.train_nd`.

    Loaded with ``weights_only=True``; a missing, corrupt or foreign file is a :class:`CheckpointError` naming it."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint: {path} does not exist (expected OUT/{CHECKPOINT} of colonorm train-nd)")
    ck = load_torch_file(path, "checkpoint", map_location=device)
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck or "step" not in ck:
        raise CheckpointError(f"checkpoint: {path} is not a colonorm train-nd checkpoint (expected 'model', 'config' and 'step' entries)")
    try:
        cfg = config_from_dict(parse_json(ck["config"], f"{path}: config"))
        model = NormDepth(cfg.model)
        model.load_state_dict(ck["model"])
        step = int(ck["step"])
    except (TypeError, ValueError, KeyError, RuntimeError, AttributeError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise CheckpointError(f"checkpoint: {path} does not hold a usable train-nd model ({first[:160]})") from None
    return model.to(device).eval(), cfg, step


LEGACY_LIGHT_SOURCE = "assumed (saved before train-nr recorded its light: the model config's mu, 2.0 unless set)"


def recorded_light(config: dict, path) -> LightModel:
    """The light a saved NR model assumed: its ``light_model`` record, or for a model saved before
    the record, the light of its model config (the behaviour it had; source :data:`LEGACY_LIGHT_SOURCE`)."""
    if "light_model" in config:
        return LightModel.from_dict(config["light_model"], f"model: {path}: light_model")
    return LightModel.of(refine_config_from_dict(config["model"]), LEGACY_LIGHT_SOURCE)


def load_refiner_file(path: str | Path, device: str = "cpu") -> dict:
    """The dict saved in ``model.pt`` (or ``checkpoint.pt``) by :func:`colonorm.train_nr.fit_nr`, loaded with
    ``weights_only=True``; :class:`CheckpointError` naming the file when it is not one."""
    ckpt = load_torch_file(path, "model", map_location=device)
    if not isinstance(ckpt, dict) or "model" not in ckpt or not isinstance(ckpt.get("config"), dict) or "model" not in ckpt["config"]:
        raise CheckpointError(f"model: {path} is not a colonorm train-nr model (expected model.pt of colonorm train-nr)")
    return ckpt


def load_refiner(path: str | Path, device: str = "cpu") -> NormalDepthRefiner:
    """The :class:`NormalDepthRefiner` saved in ``model.pt`` (or ``checkpoint.pt``) by :func:`colonorm.train_nr.fit_nr`,
    with ``light`` the light it recorded (:func:`recorded_light`); config fields added since it was
    saved take the values it was trained with (:data:`colonorm.config_io.REFINER_MODEL_LEGACY`)."""
    ckpt = load_refiner_file(path, device)
    try:
        mcfg = refine_config_from_dict(ckpt["config"]["model"])
        model = NormalDepthRefiner(mcfg, light=recorded_light(ckpt["config"], path)).to(device)
        model.load_state_dict(ckpt["model"])
    except (TypeError, ValueError, KeyError, RuntimeError, AttributeError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise CheckpointError(f"model: {path} does not hold a usable train-nr model ({first[:160]})") from None
    return model


def refiner_bytes(model: NormalDepthRefiner, config: dict, data: dict) -> bytes:
    """The bytes of a train-nr ``model.pt``: the format version, ``model``'s weights, the resolved run
    ``config`` (with its ``light_model``) and the ``data`` record; :func:`load_refiner` reads it back."""
    return torch_bytes({"version": CHECKPOINT_VERSION, "model": model.state_dict(), "config": config, "data": data})
