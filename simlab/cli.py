"""``simlab`` command line: ``simlab render PRESET --out DIR [options]``,
``simlab calibrate SEQUENCE --out DIR [options]`` (recover the light's mu and intensity from frames) and
``simlab dataset SPEC.toml --out ROOT [options]`` (many sequences, their folds and contact sheets).

``simlab render`` starts from the preset's :class:`~simlab.config.SceneConfig` (a registered name such
as ``barrel``, or a TOML path): every field of it is a flag (``--light.mu 4 --colon.n-bends 3``) whose
default is the preset's value, so an explicit flag always wins. The command line is parsed once, with
that preset's values as the defaults (the flags are the same for every preset; only their defaults,
and so the help, differ). tyro builds its parser, help included, from the defaults before it reads a
word, so PRESET is found first by a scan that only counts each flag's values (:func:`render_preset`);
the parsed flags are then validated once, with the shortcuts in place (:func:`scene_config`).

Flags renamed when the camera's model parameters moved to their own section (``--camera.omni-poly`` is
now ``--camera.omni.poly``, :data:`RENAMED_FLAGS`) are still read for this release, with one line on stderr.

Errors in the preset, the options or the output folder print one line naming the field
(``simlab: error: light.mu: expected a finite value >= 0, got -1.0``) and exit with status 2
before anything is written.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import re
import sys
import textwrap
import types
import typing
from pathlib import Path
from typing import Annotated, Callable, Literal

import tyro

from colonorm.clitools import parse_only, run_subcommands
from colonorm.files import one_line_errors
from simlab.backend import BackendError
from simlab.camera_config import CAMERA_MODELS, LEGACY_CAMERA_KEYS
from simlab.config import ConfigError, SceneConfig, load_preset, preset_names, scene_from_dict, short_transition, to_dict

HELP_WIDTH = 90
"""Longest help line of a scene flag (characters): see :func:`help_line`."""


def render(
    preset: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="PRESET")],
    out: Path,
    config: SceneConfig | None = None,
    frames: Annotated[int | None, tyro.conf.DisallowNone] = None,
    resolution: Annotated[tuple[int, int] | None, tyro.conf.DisallowNone] = None,
    spp: Annotated[int | None, tyro.conf.DisallowNone] = None,
    camera_model: Literal[CAMERA_MODELS] | None = None,
    mu: Annotated[float | None, tyro.conf.DisallowNone] = None,
    overwrite: bool = False,
    progress: bool = True,
) -> None:
    """Render a scene preset into a C3VD-layout sequence folder and a picture strip of it (OUT/strip.png).

    OUT/strip.png shows a few frames, one row each: RGB, depth with its colour bar in mm, normals with the key
    of their colours, occlusion and specular.

    PRESET is a registered preset (scenes/<name>.toml) or the path of a TOML preset. Every field of its
    config is a flag (--light.mu 4, --colon.n-bends 3) whose default is the preset's value; the shortcuts
    --frames, --resolution, --spp, --camera-model and --mu override those fields after them.

    Args:
        preset: A registered preset or a TOML preset path.
        out: Output folder (relative to the current folder); an interrupted run of the same config resumes, anything else needs --overwrite.
        config: The scene, starting from the preset's values (None: the preset's config).
        frames: Number of frames (overrides trajectory.n_frames).
        resolution: Image width and height in pixels (overrides camera.width/height).
        spp: Samples per pixel of the RGB image (overrides render.spp).
        camera_model: Camera model (overrides camera.model).
        mu: Angular attenuation exponent of the spot light (overrides light.mu).
        overwrite: Replace an existing sequence in OUT (only files simlab writes are removed).
        progress: Show a progress bar.
    """
    from simlab.sequence import render_sequence

    base = load_preset(preset)
    cfg = scene_config(base if config is None else config, frames, resolution, spp, camera_model, mu,
                       preset_turn=base.trajectory.transition_frames)
    stats = render_sequence(cfg, out, overwrite=overwrite, progress=progress)
    strip = write_sequence_strip(out)
    t = stats.times
    print(f"wrote {out} and {strip.name}: {stats.frames_rendered} frames rendered, {stats.frames_resumed} already there; "
          f"{t['total']:.1f} s (setup {t['setup']:.1f}, ground truth {t['ground_truth']:.1f}, rgb {t['rgb']:.1f}, write {t['write']:.1f})")


def write_sequence_strip(out: Path) -> Path:
    """OUT/strip.png (:func:`simlab.strips.sequence_strip`) of a sequence simlab render has just written,
    recorded in the folder's manifest like its other files."""
    from colonorm.files import OwnedFolder
    from simlab.strips import sequence_strip
    from simlab.sequence import TOOL

    with OwnedFolder(out, TOOL) as folder:
        folder.write_bytes("strip.png", sequence_strip(out))
    return Path(out) / "strip.png"


SHORTCUTS = {"frames": (("trajectory", "n_frames"),), "resolution": (("camera", "width"), ("camera", "height")),
             "spp": (("render", "spp"),), "camera_model": (("camera", "model"),), "mu": (("light", "mu"),)}
""":func:`render`'s shortcut flags -> the ``(section, field)`` each of their values sets."""


def scene_config(config, frames: int | None = None, resolution: tuple[int, int] | None = None, spp: int | None = None,
                 camera_model: str | None = None, mu: float | None = None, preset_turn: int | None = None) -> SceneConfig:
    """The validated :class:`SceneConfig` of :func:`render`'s scene flags (``config``, as parsed) with its
    shortcuts set in place: one validation (:func:`~simlab.config.scene_from_dict`), a bad value a one-line
    :class:`~simlab.config.ConfigError` naming ``section.field``. A transition preset's turn that ``frames`` leaves no
    room for (``preset_turn``, the preset's transition_frames, not changed by a flag) is shortened to a third of the
    frames, as simlab dataset does, with a notice; a turn set by --trajectory.transition-frames is kept (and refused
    naming the flag when it does not fit)."""
    data = to_dict(config)
    given = {"frames": frames, "resolution": resolution, "spp": spp, "camera_model": camera_model, "mu": mu}
    for name, value in given.items():
        if value is not None:
            for (section, key), v in zip(SHORTCUTS[name], value if len(SHORTCUTS[name]) > 1 else (value,)):
                data[section][key] = v
    traj = data.get("trajectory", {})
    if frames is not None and traj.get("kind") == "transition" and traj.get("transition_frames") == preset_turn and \
            isinstance(frames, int) and frames < int(preset_turn) + 2:
        # the preset's turn does not fit: shorten it as simlab dataset and the demo do (a third of the frames)
        short = short_transition(frames)
        print(f"simlab: --frames {frames}: the turn of {traj['transition_frames']} frames does not fit; it takes {short} "
              "(a third, as simlab dataset does; --trajectory.transition-frames sets it)", file=sys.stderr)
        traj["transition_frames"] = short
    return scene_from_dict(data)


def render_config(argv: list[str]) -> SceneConfig:
    """The config that ``simlab render ...`` (``argv`` without ``simlab``) would render, rendering nothing."""
    argv = renamed_flags(argv)
    _, args = parse_only(commands(argv), "simlab", argv)
    turn = load_preset(args["preset"]).trajectory.transition_frames if args.get("preset") else None
    return scene_config(**{k: args[k] for k in ("config", *SHORTCUTS)}, preset_turn=turn)


def _field_docs(cls) -> dict[str, str]:
    """Each field's docstring in ``cls``'s source: the string literal right below the field."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {a.target.id: b.value.value for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name)
            and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)}


def _depths(text: str) -> list[int]:
    """Bracket depth (round and square) before each character of ``text``."""
    depth, out = 0, []
    for c in text:
        depth -= c in ")]"
        out.append(depth)
        depth += c in "(["
    return out


def help_line(doc: str, width: int = HELP_WIDTH) -> str:
    """The first sentence of a field docstring as one line of at most ``width`` characters: while too long,
    its longest outermost `` (...)`` aside goes (short ones, units and symbols, stay); then its tail, after
    the last ``;``, ``,`` or space outside brackets that fits."""
    text = " ".join(doc.replace("``", "").split())
    text = re.split(r"(?<=[a-z0-9)']\.) ", text, maxsplit=1)[0]
    while len(text) > width:
        depth = _depths(text)
        asides = [(i, next(j for j in range(i + 2, len(text)) if text[j] == ")" and depth[j] == 0))
                  for i in range(len(text) - 1) if text[i:i + 2] == " (" and depth[i] == 0]
        asides = [(i, j) for i, j in asides if j - i > 12]  # short ones (units, symbols) stay
        if not asides:
            break
        i, j = max(asides, key=lambda a: a[1] - a[0])
        text = text[:i] + text[j + 1:]
    if len(text) > width:
        depth = _depths(text)
        cuts = [i for i in range(width - 3) if depth[i] == 0 and (text[i:i + 2] in ("; ", ", ") or text[i] == " ")]
        best = [i for i in cuts if text[i] in ";,"] or cuts
        text = text[:best[-1]] + "..."
    return text


def flags_type(cls, defaults):
    """A frozen dataclass with the fields of the config dataclass ``cls`` (its sections likewise), the
    values of ``defaults`` (a ``cls``) as defaults, one short help line per field, and no validation: what
    tyro reads the command line into (:func:`simlab.config.scene_from_dict` then validates it, naming
    ``section.field`` in its errors)."""
    hints = typing.get_type_hints(cls)
    docs = _field_docs(cls)
    fields = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        hint, value = hints[f.name], getattr(defaults, f.name)
        if dataclasses.is_dataclass(hint):
            section = flags_type(hint, value)
            fields.append((f.name, section, dataclasses.field(default=section())))
        else:
            # a field left at None unless given shows its plain type (--camera.fx FLOAT, not {None}|FLOAT)
            extra = (tyro.conf.DisallowNone,) if value is None and type(None) in typing.get_args(hint) else ()
            fields.append((f.name, Annotated[(hint, tyro.conf.arg(help=help_line(docs.get(f.name, ""))), *extra)],
                           dataclasses.field(default=value)))
    doc = help_line(inspect.getdoc(cls) or cls.__name__)
    return dataclasses.make_dataclass(cls.__name__, fields, frozen=True, namespace={"__doc__": doc})


def render_command(defaults: SceneConfig, preset: str | None = None) -> Callable:
    """:func:`render` with ``defaults`` (the config of ``preset``, a name or path; None: simlab's own) as
    the defaults of its scene flags."""
    flags = flags_type(SceneConfig, defaults)
    hints = typing.get_type_hints(render, include_extras=True)
    shown = f"the defaults below are {preset}'s" if preset else "the defaults below are simlab's own (`simlab render barrel --help`: barrel's)"
    hints["preset"] = Annotated[str, tyro.conf.Positional, tyro.conf.arg(
        metavar="PRESET", help=f"A registered preset ({', '.join(preset_names())}) or a TOML preset path; {shown}.")]
    hints["config"] = Annotated[flags, tyro.conf.arg(name="")]
    signature = inspect.signature(render)
    params = [p.replace(annotation=hints[p.name], default=flags() if p.name == "config" else p.default) for p in signature.parameters.values()]

    def command(*args, **kwargs):
        given = signature.bind(*args, **kwargs).arguments["preset"]
        if given != preset:  # the flags' defaults are another preset's values
            raise ConfigError(f"render: the scene flags start from {preset or 'simlab'!r}'s defaults, not {given!r}'s; "
                              "build the command line with simlab.cli.commands(argv)")
        return render(*args, **kwargs)

    command.__name__, command.__qualname__, command.__doc__ = render.__name__, render.__qualname__, render.__doc__
    command.__signature__ = signature.replace(parameters=params)
    command.__annotations__ = hints
    return command


def _value_counts(cls, prefix: str = "--") -> dict[str, int | None]:
    """Flag -> how many values it takes (None: any number) of the fields of ``cls`` (a config dataclass or
    :func:`render`), as tyro names them: ``--section.field-name``, booleans also ``--section.no-field-name``."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)] if dataclasses.is_dataclass(cls) else list(inspect.signature(cls).parameters)
    out: dict[str, int | None] = {}
    for name in names:
        hint, flag = hints[name], prefix + name.replace("_", "-")
        args = [a for a in typing.get_args(hint) if a is not type(None)] if typing.get_origin(hint) in (typing.Union, types.UnionType) else [hint]
        hint = args[0]
        if dataclasses.is_dataclass(hint):
            out.update(_value_counts(hint, flag + "."))
        elif hint is bool:
            out[flag] = out[f"{prefix}no-{name.replace('_', '-')}"] = 0
        elif typing.get_origin(hint) is tuple:
            targs = typing.get_args(hint)
            out[flag] = None if len(targs) == 2 and targs[1] is Ellipsis else len(targs)
        else:
            out[flag] = 1
    return out


def _is_flag(word: str) -> bool:
    if not word.startswith("-"):
        return False
    try:
        float(word)
        return False  # a negative number: a value
    except ValueError:
        return True


def render_preset(argv: list[str] | None) -> str | None:
    """PRESET of ``simlab ARGV`` when it is ``render PRESET ...`` (None for another command, for
    ``render --help`` without one, or when a flag before it is unknown: the parse then names it).

    A scan, not a parse: PRESET is the first word that is neither a flag nor one of a flag's values,
    each flag taking the number of values its type says (every preset has the same flags)."""
    args = list(argv or [])
    if args[:1] != ["render"]:
        return None
    args = args[1:]
    if args and not args[0].startswith("-"):
        return args[0]
    if "-h" in args or "--help" in args:
        return None
    counts = {**_value_counts(render), **_value_counts(SceneConfig)}
    i = 0
    while i < len(args):
        if not _is_flag(args[i]):
            return args[i]
        flag, inline = args[i].split("=", 1)[0].replace("_", "-"), "=" in args[i]
        if flag not in counts:
            return None
        i += 1
        left = 0 if inline else counts[flag]
        while i < len(args) and (left is None or left > 0) and not _is_flag(args[i]):
            i, left = i + 1, None if left is None else left - 1
    return None


RENAMED_FLAGS = {f"--camera.{old.replace('_', '-')}": f"--camera.{section}.{name.replace('_', '-')}"
                 for old, (section, name) in LEGACY_CAMERA_KEYS.items()}
"""``simlab render``'s flags of the flat camera section -> their names in its model sub-sections; read for
this release (:func:`renamed_flags`)."""


def renamed_flags(argv: list[str] | None) -> list[str] | None:
    """``argv`` with ``render``'s old flag names (:data:`RENAMED_FLAGS`, hyphens or underscores) replaced
    by the new ones, one line on stderr for each."""
    if argv is None or argv[:1] != ["render"]:
        return argv
    out = []
    for arg in argv:
        flag, eq, value = arg.partition("=")
        new = RENAMED_FLAGS.get(flag.replace("_", "-")) if arg.startswith("--") else None
        if new is not None:
            print(f"simlab: warning: {flag} is deprecated and goes in the next release; use {new}", file=sys.stderr)
            arg = new + eq + value
        out.append(arg)
    return out


def calibrate(
    sequence: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SEQUENCE")],
    out: Path,
    frames: tuple[int, ...] = (0,),
    iterations: int = 150,
    lr: float = 0.1,
    lr_final: float = 0.001,
    init_mu: float = 1.0,
    init_intensity: Annotated[float | None, tyro.conf.DisallowNone] = None,
    spp: int = 4,
    downscale: int = 1,
    saturation: float = 0.98,
    seed: int = 0,
    plain_adam: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> None:
    """Recover the spot light's mu and intensity from frames of a simlab sequence folder.

    The scene (colon, material, camera, poses) comes from the folder's meta.json and pose.txt; Adam on
    (mu, log intensity) through Mitsuba's differentiable renderer matches the frames' colour images,
    leaving out saturated pixels. Writes OUT/calibration.json and OUT/calibration.png.

    Args:
        sequence: Sequence folder written by `simlab render` (meta.json, pose.txt, NNNN_color.png).
        out: Output folder (relative to the current folder) for calibration.json (result, history, provenance) and calibration.png (convergence).
        frames: Frame indices to fit together.
        iterations: Adam steps.
        lr: Initial learning rate.
        lr_final: Learning rate of the last step (exponential decay).
        init_mu: Starting mu.
        init_intensity: Starting intensity (default: least-squares scale at init_mu).
        spp: Samples per pixel of each differentiable render.
        downscale: Fit at 1/downscale of the frames' resolution (block means of the frames).
        saturation: Leave out pixels with a linear channel at or above this value.
        seed: Seed of the first render.
        plain_adam: Step on (mu, log intensity) as they are, without decorrelating them first.
        overwrite: Replace an existing OUT/calibration.json.
        progress: Show a progress bar.
    """
    from simlab.calibrate import CalibrationConfig, calibrate_folder

    cfg = CalibrationConfig(iterations=iterations, lr=lr, lr_final=lr_final, init_mu=init_mu, init_intensity=init_intensity,
                            spp=spp, saturation=saturation, seed=seed, decorrelate=not plain_adam)
    result, data = calibrate_folder(sequence, out, frames, downscale, cfg, overwrite, progress)
    line = (f"mu = {result.mu:.4f}, intensity = {result.intensity:.5g} (from mu {result.init_mu:g}, intensity {result.init_intensity:.5g}); "
            f"{iterations} iterations in {result.seconds:.1f} s ({1000 * result.seconds_per_iteration:.0f} ms each)")
    if "error" in data:
        line += f"; vs meta.json: mu {data['error']['mu']:+.4f}, intensity {100 * data['error']['intensity_rel']:+.2f} %"
    print(line)
    print(f"wrote {out / 'calibration.json'} and {out / 'calibration.png'}")


def dataset(
    spec: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SPEC")],
    out: Path,
    workers: Annotated[int | None, tyro.conf.DisallowNone] = None,
    threads: Annotated[int | None, tyro.conf.DisallowNone] = None,
    ray: Annotated[str | None, tyro.conf.DisallowNone] = None,
    gpus_per_task: Annotated[float | None, tyro.conf.DisallowNone] = None,
    retries: int = 2,
    prune: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> None:
    """Render every sequence of a dataset spec (TOML) into OUT/<name>/, with OUT/folds.json, OUT/dataset.json
    and OUT/contact_sheets/<name>.png.

    The spec names presets, seeds (and how many are held out for testing), frames, resolution, spp, and
    optional sweeps (mu, light_offset_mm, camera_model); see simlab/dataset/. A rerun finishes what is
    missing: complete, verified sequences are kept as they are, others resume per frame.

    Args:
        spec: Dataset spec TOML file.
        out: Data set folder (relative to the current folder; empty, or written by an earlier run of simlab dataset).
        workers: Worker processes (default: the number of cores); 1 renders in this process.
        threads: drjit threads per sequence (default: the cores, shared by pool workers; 1 per Ray task or for a spp not a power of 2).
        ray: Run the sequences as Ray tasks: --ray alone (RAY_ADDRESS, a running local cluster or a new one) or --ray ADDRESS.
        gpus_per_task: GPUs each Ray task asks for (default: 1 when simlab renders with CUDA here, else 0).
        retries: Further attempts for a sequence whose worker died or crashed (they resume per frame).
        prune: Remove the sequence folders OUT holds that the spec no longer names (only files simlab wrote).
        overwrite: Render again the sequences whose config, Mitsuba variant or version differs (only files simlab wrote), and replace an edited folds.json or dataset.json.
        progress: Show one progress bar over all frames (with an ETA).
    """
    from simlab.dataset import build_dataset, load_spec

    cfg = load_spec(spec)
    result = build_dataset(cfg, out, workers=workers, threads=threads, ray=ray, gpus_per_task=gpus_per_task,
                           retries=retries, prune=prune, overwrite=overwrite, progress=progress)
    rate = f", {3600 * result.rendered / result.seconds:.0f} sequences/hour" if result.rendered else ""
    repl = f"; {len(result.replaced)} seeds replaced (cannot be planned)" if result.replaced else ""
    print(f"wrote {out}: {len(result.sequences)} sequences ({len(result.train)} train, {len(result.test)} test): "
          f"{result.rendered} rendered ({result.frames_rendered} frames), {result.kept} already complete; "
          f"{result.seconds:.1f} s ({result.mode}{rate}){repl}; folds.json, dataset.json, contact_sheets/")


def _bare_ray_flag(argv: list[str] | None) -> list[str]:
    """``simlab dataset ... --ray`` without an address: Ray's default ('default')."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["dataset"]:
        for i, a in enumerate(args):
            if a == "--ray" and (i + 1 == len(args) or args[i + 1].startswith("-")):
                args.insert(i + 1, "default")
                break
    return args


def commands(argv: list[str] | None = None) -> dict:
    """Every subcommand of ``simlab``, ``render`` starting from the preset that ``argv`` (``simlab``'s
    arguments, e.g. ``["render", "barrel", "--out", "o"]``) names: a registered name or a TOML path (an
    unknown name is a one-line :class:`~simlab.config.ConfigError` naming the known ones)."""
    preset = render_preset(argv)
    defaults = SceneConfig() if preset is None else load_preset(preset)
    return {"render": render_command(defaults, preset), "calibrate": calibrate, "dataset": dataset}


def main(argv: list[str] | None = None) -> None:
    try:
        with one_line_errors("simlab"):
            argv = renamed_flags(_bare_ray_flag(argv))
            run_subcommands(commands(argv), "simlab", "Synthetic colonoscopy sequences with exact ground truth.", argv)
    except BackendError as e:  # not a ValueError: no usable libLLVM / Mitsuba variant
        print(f"simlab: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
