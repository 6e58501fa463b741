"""Configs in and out of their files and command lines, importable without torch: the legacy-upgrade table of
each saved format, config.json read back (:func:`config_from_dict`, :func:`dataclass_from_dict`) and the
command lines of train-nd (its ``--preset`` or ``--config`` giving the defaults) and of a train-nr replay.

Each saved format has one table of the fields added after its first files were written, with the value that
reproduces how those files' runs behaved; a file is read as ``{**table, **file}`` (:func:`upgrade`):

* :data:`TRAIN_ND_CONFIG_LEGACY`: a train-nd ``config.json`` / checkpoint config (and its ``weights``: a lambda
  of L_init the file predates is 0, that run's loss had no such term);
* :data:`TRAIN_NR_CONFIG_LEGACY`: a train-nr ``config.json`` / checkpoint config (and its ``tuples``);
* :data:`REFINER_MODEL_LEGACY`: the model config of a train-nr ``model.pt`` / checkpoint
  (:mod:`colonorm.models.refine` reads it).

A field added to one of these formats gets its row here, with the value its older files behaved as.
"""

from __future__ import annotations

import dataclasses
import sys
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Union

import tyro

from colonorm.layout.seeds import LEGACY_SEED_SCHEME
from colonorm.configs import (
    OrNone,
    TERM_WEIGHTS,
    InitLossWeights,
    ModelConfig,
    RefineConfig,
    TrainConfig,
    TrainNRConfig,
    preset_config,
)

TRAIN_ND_CONFIG_LEGACY = {
    "video_intrinsics": None, "video_every": 1, "amp_cpu": False, "channels_last": False, "compile_loss": False,
    "linearize": False, "unknown_encoding": "linear", "gain_normalize": False, "seed_scheme": LEGACY_SEED_SCHEME,
    "weights": {**dict.fromkeys(TERM_WEIGHTS, 0.0), "orthogonality_to_depth": True, "consistency_to_pose": True,
                "automask_margin": 1e-5, "invalid_projections": "mask", "photo_mean": "masked", "smoothness_scale": "full",
                "smoothness_of": "inverse_depth"},
}
"""train-nd's config.json: the fields added after the first checkpoints were written, as those runs behaved."""

TRAIN_NR_CONFIG_LEGACY = {
    "amp": False, "amp_cpu": False, "channels_last": False, "light": "assumed", "seed_scheme": LEGACY_SEED_SCHEME,
    "tuples": {"linearize": False, "unknown_encoding": "linear", "gain_normalize": False},  # before the colour reading
}
"""train-nr's config.json: the fields added after the first runs, as those runs behaved (its ``model`` is a
refiner model config: :data:`REFINER_MODEL_LEGACY`)."""

REFINER_MODEL_LEGACY = {"detach_between_scales": False, "separate_first_scale": False, "detach_integration": False,
                        "grazing_eps": 1e-3}
"""A train-nr model's config (:class:`colonorm.configs.RefineConfig`): the fields added after the first NR
models were saved, as those models behaved."""


def upgrade(saved: dict, table: dict) -> dict:
    """``saved`` with the fields it predates taken from ``table``; a nested table (a dict) fills the entry of
    the same name where ``saved`` holds a dict there."""
    out = {**{k: v for k, v in table.items() if not isinstance(v, dict)}, **saved}
    for k, sub in table.items():
        if isinstance(sub, dict) and isinstance(out.get(k), dict):
            out[k] = upgrade(out[k], sub)
    return out


def refine_config_from_dict(d: dict) -> RefineConfig:
    """The :class:`RefineConfig` of a saved dict (:data:`REFINER_MODEL_LEGACY` filled in, lists as tuples)."""
    return RefineConfig(**upgrade({k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}, REFINER_MODEL_LEGACY))


@dataclass(frozen=True)
class _Defaults:
    """The flags whose value gives the defaults of every other flag; tyro reads them first and leaves the
    rest of the command line to the full parse (which declares them too, for the help)."""

    preset: OrNone[str] = None
    config: OrNone[Path] = None


def defaults_in(argv: list[str], prog: str) -> _Defaults:
    """``--preset`` and ``--config`` of ``argv`` (the last one wins, as in argparse), None where not given."""
    found, _ = tyro.cli(_Defaults, args=argv, prog=prog, add_help=False, return_unknown_args=True)
    return found


def recorded_config(path: Path, tool: str) -> dict:
    """The resolved config a run's ``config.json`` (``{"tool", "config", ...}``) recorded, refused with a
    line naming the file when another tool wrote it."""
    import json

    path = Path(path)
    if path.is_dir():
        path = path / "config.json"
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"config: {path}: no such file (a run's config.json)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"config: {path}: not JSON ({e})") from None
    if not isinstance(info, dict) or info.get("tool") != tool or not isinstance(info.get("config"), dict):
        raise ValueError(f"config: {path}: not the config.json of a {tool} run")
    return info["config"]


def _default_of(argv: list[str], prog: str) -> TrainConfig:
    """train-nd's defaults: the recorded run of ``--config RUN/config.json``, else the ``--preset``'s (normdepth)."""
    chosen = defaults_in(argv, prog)
    if chosen.config is None:
        return preset_config(chosen.preset or "normdepth")
    if chosen.preset is not None:
        raise ValueError("preset: --config gives every default (the recorded run's networks and loss); drop --preset")
    return config_from_dict(recorded_config(chosen.config, "colonorm train-nd"))


def config_from_cli(argv: list[str] | None, prog: str) -> TrainConfig:
    """The command line's config: the ``--preset``'s defaults, every explicit flag winning over them
    (deprecated flag names are read as their new ones, :mod:`colonorm.vocabulary`)."""
    from colonorm.vocabulary import translate

    argv = translate("train-nd", list(sys.argv[1:] if argv is None else argv), prog.split()[0])
    return tyro.cli(_cli_of(_default_of(argv, prog)), args=argv, prog=prog, description=CLI_DESCRIPTION)


def _cli_of(default: TrainConfig):
    """train-nd's command line over ``default``: every field of :class:`TrainConfig` and --resolution (its
    width and height, named as in every other command)."""

    def train_nd(cfg: Annotated[TrainConfig, tyro.conf.arg(name="")] = default,
                 resolution: Annotated[tuple[int, int], tyro.conf.arg(metavar="WIDTH HEIGHT")] = (default.width, default.height),
                 config: OrNone[Path] = None) -> TrainConfig:
        """train-nd's options.

        Args:
            cfg: The training configuration.
            resolution: Network input width and height in pixels (multiples of 32, >= 64).
            config: A run's config.json: train again as it was recorded (its values the defaults, flags win; give a new --out).
        """
        return dataclasses.replace(cfg, width=resolution[0], height=resolution[1])

    return train_nd


CLI_DESCRIPTION = ("Train NormDepth, its \"- L_norm\" ablation or Monodepth2 self-supervised on frame tuples. "
                   "--preset sets the defaults shown (networks and loss); explicit flags win over them.")


def upgrade_config_dict(d: dict) -> dict:
    """A saved train-nd config dict with the fields it predates filled in as that run behaved
    (:data:`TRAIN_ND_CONFIG_LEGACY`)."""
    return upgrade({**d, "weights": d.get("weights", {})}, TRAIN_ND_CONFIG_LEGACY)


def config_from_dict(d: dict) -> TrainConfig:
    """Inverse of :func:`config_to_dict` (also reads configs saved before newer fields existed)."""
    d = upgrade_config_dict(d)
    d["model"] = ModelConfig(**d["model"])
    d["weights"] = InitLossWeights(**d["weights"])
    for k in ("data", "val_data"):
        d[k] = tuple(Path(p) for p in d[k])
    for k in ("out", "folds", "encoder_weights"):
        d[k] = Path(d[k]) if d[k] is not None else None
    if d.get("video_intrinsics") is not None:
        d["video_intrinsics"] = tuple(d["video_intrinsics"])
    return TrainConfig(**d)


def dataclass_from_dict(cls, d: dict):
    """The config dataclass ``cls`` of a dict :func:`config_to_dict` wrote (nested dataclasses, tuples and
    paths restored from their field types); keys that are not fields of ``cls`` are left out."""
    hints = typing.get_type_hints(cls)
    return cls(**{f.name: _value_of(hints[f.name], d[f.name]) for f in dataclasses.fields(cls) if f.name in d})


def _value_of(tp, v):
    if v is None:
        return None
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Union or origin is types.UnionType:
        kinds = [a for a in args if a is not type(None)]
        tp = next((a for a in kinds if dataclasses.is_dataclass(a)) if isinstance(v, dict) else iter(kinds), kinds[0])
        origin, args = typing.get_origin(tp), typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        return dataclass_from_dict(tp, v)
    if tp is Path:
        return Path(v)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_value_of(args[0], x) for x in v)
        return tuple(_value_of(a, x) for a, x in zip(args, v)) if args else tuple(v)
    return v


def nr_config_from_cli(argv: list[str], prog: str) -> TrainNRConfig:
    """train-nr's command line with ``--config RUN/config.json``: the recorded run's values as the defaults,
    every explicit flag winning over them (the recorded networks are read as :mod:`colonorm.models.refine`
    reads a saved model: fields they predate as those models behaved)."""
    from colonorm.vocabulary import translate

    argv = translate("train-nr", list(argv), prog.split()[0])
    recorded = recorded_config(defaults_in(argv, prog).config, "colonorm train-nr")
    default = dataclass_from_dict(TrainNRConfig, recorded)
    if isinstance(recorded.get("model"), dict):
        default = dataclasses.replace(default, model=refine_config_from_dict(recorded["model"]))

    def train_nr(cfg: Annotated[TrainNRConfig, tyro.conf.arg(name="")] = default, config: OrNone[Path] = None) -> TrainNRConfig:
        """Train NR again as a run recorded it.

        Args:
            cfg: The training configuration.
            config: A run's config.json: train again as it was recorded (its values the defaults, flags win; give a new --out).
        """
        return cfg

    return tyro.cli(train_nr, args=argv, prog=prog)
