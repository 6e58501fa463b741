"""``simlab dataset SPEC.toml --out ROOT``: many sequences, their folds and pictures, from one spec.

A **spec** (TOML) names the presets, the seeds (and which are held out for testing), the size of
every sequence, and optional sweeps; each combination is one sequence::

    name = "small"                                  # optional (default: the spec file's name)
    presets = ["barrel", "enface"]                  # scenes/<name>.toml, or paths (relative to the spec)
    seeds = {first = 100, count = 4, test = 1}      # per preset: 100..103, the last 1 held out
    # seeds = {train = [100, 101, "105-109"], test = [200, "300-301"]}   (lists; "A-B" = A..B)
    frames = 24                                     # optional: trajectory.n_frames of every preset
    resolution = [160, 128]                         # optional: camera width and height
    spp = 8                                         # optional: render.spp
    [override]                                      # optional: any preset field, for every preset
    render = {denoise = "off"}
    [sweep]                                         # optional: one sequence per combination
    mu = [1.0, 2.8]                                 # light.mu
    light_offset_mm = [[0, 0, 0], [3.5, 0, 0]]      # light.offset_mm (camera frame, mm)
    camera_model = ["pinhole", "omni"]              # camera.model

With ``frames``, a transition preset turns over a third of the frames (``transition_frames =
frames // 3``, as ``benchmarks/simset.py`` and the demo do). Sequences are named
``<preset>_s<seed>[_mu<mu>][_off<x>_<y>_<z>][_<camera model>]`` and rendered into ``ROOT/<name>/`` by
:func:`simlab.sequence.render_sequence` (the C3VD layout of ``simlab render``).

**Seeds depend only on the spec.** A seed whose colon or trajectory cannot be planned (simlab refuses
it with a ``ValueError`` before writing anything) is replaced by ``seed + W``, then ``seed + 2 W``, ...
(at most :data:`MAX_REPLACEMENTS` times), where ``W`` is the width of the spec's seed span
(``max - min + 1`` over train and test seeds): replacements never meet another seed, and train and
test seeds stay disjoint (they differ modulo ``W``). Planning is deterministic, so every way of
running a spec (serially, with a pool, on Ray) renders the same seeds, byte for byte.

``ROOT`` gets, besides one folder per sequence:

* ``folds.json``: one fold in colonorm's folds format (:mod:`colonorm.data.folds`, written here
  without importing it: that package imports torch): test = every sequence of a test seed;
* ``dataset.json``: the resolved spec, versions, and per sequence its preset, view type, seed,
  split, sweep values, replaced seeds and status; what depends on the run (attempts, frames rendered
  or kept, timings, the mode) is under the ``run`` keys only;
* ``contact_sheets/<name>.png``: a few frames of each sequence (RGB | depth | normals | specular).

**Ownership, nested.** ``ROOT`` is an :class:`colonorm.files.OwnedFolder` of ``simlab dataset`` (its
lock is held for the whole run; its manifest lists dataset.json, folds.json, the contact sheets, and
each sequence folder as a sub-folder owned by ``simlab render``, recorded before it is rendered).
Each sequence folder is locked and recorded by ``simlab render``'s own machinery, in the worker
that renders it. A folder holding files neither command wrote is refused.

**Resume.** A sequence whose meta.json says complete, with the spec's config, and whose every
file matches its manifest (size, SHA-256) is not dispatched again; any other sequence goes to
:func:`render_sequence`, which keeps the frames that verify and renders the rest. A worker that dies
(killed, out of memory) has its sequence retried (``retries`` times); the retry resumes per frame.

**Parallel.** ``workers = 1`` renders in this process; ``workers = N > 1`` starts N worker processes
(spawned, one Mitsuba scene each, reused across sequences) with ``threads`` drjit threads each
(default ``cores // N``, set with ``drjit.set_thread_count``, so N workers never oversubscribe the
cores); ``ray = ADDRESS`` submits the same jobs as Ray tasks (``num_cpus = threads``, and one GPU
each when simlab renders with a CUDA variant; each task writes its sequence folder itself, so on a
cluster ROOT must be on a file system that every node mounts at the same path). Frames are rendered with seeds that depend only on the
sequence, and drjit's result does not depend on its thread count, so every mode writes the same bytes.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
import os
import platform
import re
import signal
import threading
import time
import tomllib
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from colonorm.files import MANIFEST, FolderError, Interruptible, Interrupted, OwnedFolder

TOOL = "simlab dataset"
FORMAT = "simlab-dataset"
FORMAT_VERSION = 1
FOLDS_FORMAT = "colonorm-folds"  # colonorm.data.folds.FOLDS_FORMAT (importing that package loads torch)
MAX_REPLACEMENTS = 10
CONTACT_FRAMES = 4
SCENES = Path(__file__).resolve().parent.parent / "scenes"
SPEC_KEYS = ("name", "presets", "seeds", "frames", "resolution", "spp", "override", "sweep")
SWEEP_KEYS = ("mu", "light_offset_mm", "camera_model")
SECTIONS = ("colon", "material", "light", "camera", "trajectory", "render")
# fields that a top-level key or a sweep sets; the override table may not set them as well
_CONFLICTS = {("trajectory", "n_frames"): "frames", ("camera", "width"): "resolution", ("camera", "height"): "resolution",
              ("render", "spp"): "spp", ("light", "mu"): "sweep.mu", ("light", "offset_mm"): "sweep.light_offset_mm",
              ("camera", "model"): "sweep.camera_model"}
_RANGE = re.compile(r"^\s*(\d+)\s*-\s*(\d+)\s*$")
_MAX_SEEDS = 100_000


class SpecError(ValueError):
    """A dataset spec is wrong; the message names the file and the key."""


class DatasetError(ValueError):
    """Some sequences could not be rendered (the message names them; ``ROOT/dataset.json`` has the details)."""


# ----------------------------------------------------------------------------------------------
# The spec
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PresetRef:
    """One preset of a spec."""

    name: str
    """Its name in sequence names: the file's stem."""
    path: str
    """The TOML file (absolute)."""
    sha256: str
    """SHA-256 of the file as read."""


@dataclass(frozen=True)
class DatasetSpec:
    """A resolved dataset spec (:func:`load_spec`)."""

    name: str
    """Name of the data set (recorded in dataset.json)."""
    presets: tuple[PresetRef, ...]
    """The scene presets, in spec order."""
    train_seeds: tuple[int, ...]
    """Seeds rendered for training (every preset, every sweep value)."""
    test_seeds: tuple[int, ...]
    """Seeds held out for testing; disjoint from ``train_seeds``."""
    frames: int | None = None
    """Frames per sequence (None: each preset's ``trajectory.n_frames``)."""
    resolution: tuple[int, int] | None = None
    """Image width and height (None: each preset's camera)."""
    spp: int | None = None
    """Samples per pixel (None: each preset's ``render.spp``)."""
    override: tuple[tuple[str, tuple[tuple[str, object], ...]], ...] = ()
    """``(section, ((field, value), ...))`` applied to every preset, before the keys above."""
    sweep: tuple[tuple[str, tuple[object, ...]], ...] = ()
    """``(key, values)`` in :data:`SWEEP_KEYS` order: one sequence per combination of values."""
    source: str | None = field(default=None, compare=False)
    """The spec file (named in errors)."""
    sha256: str | None = field(default=None, compare=False)
    """SHA-256 of the spec file."""
    bases: tuple = field(default=(), compare=False, repr=False)
    """The presets' :class:`simlab.config.SceneConfig` as read (one per preset; empty: read when needed)."""

    @property
    def seed_stride(self) -> int:
        """``W``: a seed that cannot be planned is replaced by ``seed + W``, ``seed + 2 W``, ..."""
        seeds = self.train_seeds + self.test_seeds
        return max(seeds) - min(seeds) + 1

    def variants(self) -> list[tuple[tuple[str, object], ...]]:
        """Every combination of the sweep values, ``((key, value), ...)``, in spec order (one empty one without sweeps)."""
        out = [()]
        for key, values in self.sweep:
            out = [v + ((key, x),) for v in out for x in values]
        return out

    def to_dict(self) -> dict:
        def plain(x):
            return [plain(v) for v in x] if isinstance(x, (tuple, list)) else x

        return {
            "name": self.name,
            "presets": [dataclasses.asdict(p) for p in self.presets],
            "seeds": {"train": list(self.train_seeds), "test": list(self.test_seeds), "replacement_stride": self.seed_stride},
            "frames": self.frames,
            "resolution": plain(self.resolution),
            "spp": self.spp,
            "override": {s: {k: plain(v) for k, v in fields} for s, fields in self.override},
            "sweep": {k: plain(v) for k, v in self.sweep},
        }


def _short(value, limit: int = 60) -> str:
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _seed_list(value, where: str) -> tuple[int, ...]:
    """Seeds from a list of integers and ``"A-B"`` ranges, or a ``{first, count}`` table."""
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"first", "count"})
        if unknown:
            raise SpecError(f"{where}.{unknown[0]}: unknown key (a range is {{first = SEED, count = N}})")
        first, count = value.get("first"), value.get("count")
        if not (_is_int(first) and first >= 0):
            raise SpecError(f"{where}.first: expected a seed (an integer >= 0), got {_short(first)}")
        if not (_is_int(count) and 1 <= count <= _MAX_SEEDS):
            raise SpecError(f"{where}.count: expected an integer in 1..{_MAX_SEEDS}, got {_short(count)}")
        return tuple(range(first, first + count))
    if not isinstance(value, list) or not value:
        raise SpecError(f"{where}: expected a non-empty list of seeds (integers >= 0 or ranges 'A-B') or "
                        f"{{first = SEED, count = N}}, got {_short(value)}")
    seeds: list[int] = []
    for k, v in enumerate(value):
        m = _RANGE.match(v) if isinstance(v, str) else None
        if _is_int(v) and v >= 0:
            seeds.append(v)
        elif m and int(m[1]) <= int(m[2]) and int(m[2]) - int(m[1]) < _MAX_SEEDS:
            seeds.extend(range(int(m[1]), int(m[2]) + 1))
        else:
            raise SpecError(f"{where}[{k}]: expected a seed (an integer >= 0) or a range 'A-B' with A <= B, got {_short(v)}")
        if len(seeds) > _MAX_SEEDS:
            raise SpecError(f"{where}: expected at most {_MAX_SEEDS} seeds, got more")
    seen, dup = set(), []
    for s in seeds:
        (dup.append(s) if s in seen else seen.add(s))
    if dup:
        raise SpecError(f"{where}: expected each seed once, got {', '.join(map(str, sorted(set(dup))[:5]))} more than once")
    return tuple(seeds)


def _parse_seeds(value) -> tuple[tuple[int, ...], tuple[int, ...]]:
    example = "e.g. seeds = {first = 100, count = 4, test = 1} or seeds = {train = [100, 101, 102], test = [200]}"
    if value is None:
        raise SpecError(f"seeds: missing ({example})")
    if not isinstance(value, dict):
        raise SpecError(f"seeds: expected a table ({example}), got {_short(value)}")
    keys = set(value)
    if keys <= {"first", "count", "test"} and {"first", "count"} <= keys:
        first, count, test = value["first"], value["count"], value.get("test")
        if not (_is_int(first) and first >= 0):
            raise SpecError(f"seeds.first: expected a seed (an integer >= 0), got {_short(first)}")
        if not (_is_int(count) and 2 <= count <= _MAX_SEEDS):
            raise SpecError(f"seeds.count: expected an integer in 2..{_MAX_SEEDS} (at least one train and one test seed), "
                            f"got {_short(count)}")
        if test is None:
            raise SpecError("seeds.test: missing (how many of the seeds are held out for testing, e.g. test = 1)")
        if not (_is_int(test) and 1 <= test <= count - 1):
            raise SpecError(f"seeds.test: expected an integer in 1..{count - 1} (held-out seeds; at least one must be left "
                            f"to train on), got {_short(test)}")
        seeds = tuple(range(first, first + count))
        return seeds[: count - test], seeds[count - test:]
    if keys == {"train", "test"}:
        train, test = _seed_list(value["train"], "seeds.train"), _seed_list(value["test"], "seeds.test")
        both = sorted(set(train) & set(test))
        if both:
            shown = ", ".join(map(str, both[:5])) + (f" and {len(both) - 5} more" if len(both) > 5 else "")
            raise SpecError(f"seeds: expected disjoint train and test seeds, got {shown} in both")
        return train, test
    unknown = sorted(keys - {"first", "count", "test", "train"})
    if unknown:
        raise SpecError(f"seeds.{unknown[0]}: unknown key ({example})")
    raise SpecError(f"seeds: expected either first, count and test, or train and test, got {', '.join(sorted(keys))} ({example})")


def _resolve_preset(entry, k: int, base: Path) -> PresetRef:
    known = ", ".join(sorted(p.stem for p in SCENES.glob("*.toml")))
    if not isinstance(entry, str) or not entry.strip():
        raise SpecError(f"presets[{k}]: expected a preset name ({known}) or a path to a TOML preset, got {_short(entry)}")
    if entry.endswith(".toml") or "/" in entry or os.sep in entry:
        path = Path(entry).expanduser()
        path = path if path.is_absolute() else base / path
        if not path.is_file():
            raise SpecError(f"presets[{k}]: {entry!r}: no such preset file ({path})")
    else:
        path = SCENES / f"{entry}.toml"
        if not path.is_file():
            raise SpecError(f"presets[{k}]: unknown preset {entry!r} (known: {known}; or a path to a TOML preset)")
    path = path.resolve()
    return PresetRef(path.stem, str(path), hashlib.sha256(path.read_bytes()).hexdigest())


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _parse_sweep(value) -> tuple[tuple[str, tuple[object, ...]], ...]:
    if value is None:
        return ()
    if not isinstance(value, dict):
        raise SpecError(f"sweep: expected a table of {', '.join(SWEEP_KEYS)}, got {_short(value)}")
    for key in value:
        if key not in SWEEP_KEYS:
            raise SpecError(f"sweep.{key}: unknown key (known keys: {', '.join(SWEEP_KEYS)})")
    out = []
    for key in SWEEP_KEYS:
        if key not in value:
            continue
        vals = value[key]
        if not isinstance(vals, list) or not vals:
            raise SpecError(f"sweep.{key}: expected a non-empty list of values, got {_short(vals)}")
        clean = []
        for k, v in enumerate(vals):
            if key == "mu" and not _number(v):
                raise SpecError(f"sweep.mu[{k}]: expected a number, got {_short(v)}")
            if key == "light_offset_mm" and not (isinstance(v, list) and len(v) == 3 and all(_number(c) for c in v)):
                raise SpecError(f"sweep.light_offset_mm[{k}]: expected 3 numbers [x, y, z] (mm, camera frame), got {_short(v)}")
            if key == "camera_model" and not isinstance(v, str):
                raise SpecError(f"sweep.camera_model[{k}]: expected 'pinhole' or 'omni', got {_short(v)}")
            clean.append(float(v) if key == "mu" else tuple(float(c) for c in v) if key == "light_offset_mm" else v)
        names = [_variant_suffix(((key, v),)) for v in clean]
        if len(set(names)) != len(names):
            dup = next(n for n in names if names.count(n) > 1)
            raise SpecError(f"sweep.{key}: expected distinct values, got two that both name sequences '...{dup}'")
        out.append((key, tuple(clean)))
    return tuple(out)


def _parse_override(value, spec_keys: dict) -> tuple[tuple[str, tuple[tuple[str, object], ...]], ...]:
    if value is None:
        return ()
    if not isinstance(value, dict):
        raise SpecError(f"override: expected a table of preset sections ({', '.join(SECTIONS)}), got {_short(value)}")
    out = []
    for section, fields in value.items():
        if section not in SECTIONS:
            raise SpecError(f"override.{section}: unknown section (known: {', '.join(SECTIONS)})")
        if not isinstance(fields, dict) or not fields:
            raise SpecError(f"override.{section}: expected a table of {section} fields, got {_short(fields)}")
        for name in fields:
            other = _CONFLICTS.get((section, name))
            if other is not None and spec_keys.get(other.split(".")[-1] if other.startswith("sweep.") else other):
                raise SpecError(f"override.{section}.{name}: also set by {other}; set it in one place")
        out.append((section, tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in fields.items())))
    return tuple(out)


def parse_spec(data: dict, base: Path = Path("."), default_name: str = "dataset") -> DatasetSpec:
    """A :class:`DatasetSpec` from the plain data of a spec file (paths relative to ``base``);
    :class:`SpecError` naming the key otherwise. Every sequence's config is validated here."""
    unknown = [k for k in data if k not in SPEC_KEYS]
    if unknown:
        raise SpecError(f"{unknown[0]}: unknown key (known keys: {', '.join(SPEC_KEYS)})")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name.strip():
        raise SpecError(f"name: expected a non-empty string, got {_short(name)}")
    presets_raw = data.get("presets")
    if not isinstance(presets_raw, list) or not presets_raw:
        raise SpecError(f"presets: expected a non-empty list of preset names or TOML paths, got {_short(presets_raw)}")
    presets = tuple(_resolve_preset(p, k, base) for k, p in enumerate(presets_raw))
    names = [p.name for p in presets]
    for k, n in enumerate(names):
        if names.index(n) != k:
            raise SpecError(f"presets[{k}]: {presets_raw[k]!r}: a second preset named {n!r} (sequence names would collide)")
    train, test = _parse_seeds(data.get("seeds"))
    frames = data.get("frames")
    if frames is not None and not (_is_int(frames) and frames >= 1):
        raise SpecError(f"frames: expected an integer >= 1, got {_short(frames)}")
    res = data.get("resolution")
    if res is not None:
        if not (isinstance(res, list) and len(res) == 2 and all(_is_int(v) and v >= 1 for v in res)):
            raise SpecError(f"resolution: expected [width, height] in pixels, got {_short(res)}")
        res = (res[0], res[1])
    spp = data.get("spp")
    if spp is not None and not (_is_int(spp) and spp >= 1):
        raise SpecError(f"spp: expected an integer >= 1, got {_short(spp)}")
    sweep_raw = data.get("sweep")
    sweep = _parse_sweep(sweep_raw)
    keys_set = {"frames": frames is not None, "resolution": res is not None, "spp": spp is not None,
                **{k: True for k, _ in sweep}}
    override = _parse_override(data.get("override"), keys_set)
    from simlab.config import load_scene

    bases = []
    for k, preset in enumerate(presets):
        try:
            bases.append(load_scene(preset.path))
        except ValueError as e:
            raise SpecError(f"presets[{k}]: {e}") from None
    spec = DatasetSpec(name.strip(), presets, train, test, frames, res, spp, override, sweep, bases=tuple(bases))
    for k, preset in enumerate(presets):  # every config a sequence can get, validated now: nothing is written on bad input
        for variant in spec.variants():
            try:
                sequence_config(spec, k, train[0], variant)
            except ValueError as e:
                raise SpecError(f"preset {preset.name}{_variant_suffix(variant)}: {e}") from None
    return spec


def load_spec(path: str | Path) -> DatasetSpec:
    """Read a spec file; every error is a one-line :class:`SpecError` naming the file and the key."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"spec: {path} {'is not a file' if path.exists() else 'does not exist'}")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise SpecError(f"spec: {path}: cannot read ({e.strerror or e})") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise SpecError(f"{path.name}: not a TOML spec (not UTF-8 text: {e.reason} at byte {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{path.name}: invalid TOML: {' '.join(str(e).split())}") from None
    except RecursionError:
        raise SpecError(f"{path.name}: invalid TOML: nested too deeply") from None
    try:
        spec = parse_spec(data, path.resolve().parent, default_name=path.stem)
    except SpecError as e:
        raise SpecError(f"{path.name}: {e}") from None
    return dataclasses.replace(spec, source=str(path), sha256=hashlib.sha256(raw).hexdigest())


# ----------------------------------------------------------------------------------------------
# Sequences of a spec
# ----------------------------------------------------------------------------------------------


def _variant_suffix(variant) -> str:
    out = ""
    for key, v in variant:
        if key == "mu":
            out += f"_mu{v:g}"
        elif key == "light_offset_mm":
            out += "_off" + "_".join(f"{c:g}" for c in v)
        else:
            out += f"_{v}"
    return out


def sequence_name(preset: str, seed: int, variant=()) -> str:
    """``<preset>_s<seed>[_mu<mu>][_off<x>_<y>_<z>][_<camera model>]``."""
    return f"{preset}_s{seed}{_variant_suffix(variant)}"


def sequence_config(spec: DatasetSpec, preset_index: int, seed: int, variant=()):
    """The :class:`simlab.config.SceneConfig` of one sequence: the preset, then ``override``, then
    frames / resolution / spp, then the sweep values, with ``seed``."""
    from simlab.cli import apply_overrides
    from simlab.config import load_scene, override

    cfg = spec.bases[preset_index] if spec.bases else load_scene(spec.presets[preset_index].path)
    for section, fields in spec.override:
        cfg = override(cfg, section, **dict(fields))
    own = dict(dict(spec.override).get("trajectory", ()))
    if spec.frames is not None and cfg.trajectory.kind == "transition" and "transition_frames" not in own:
        cfg = override(cfg, "trajectory", n_frames=spec.frames, transition_frames=max(1, spec.frames // 3))
    v = dict(variant)
    cfg = apply_overrides(cfg, frames=spec.frames, resolution=spec.resolution, spp=spec.spp, seed=seed,
                          camera_model=v.get("camera_model"), mu=v.get("mu"))
    if "light_offset_mm" in v:
        cfg = override(cfg, "light", offset_mm=tuple(v["light_offset_mm"]))
    return cfg


@dataclass(frozen=True)
class SequenceJob:
    """One sequence to render (what a worker gets)."""

    name: str
    """Folder name under ROOT."""
    path: str
    """The sequence folder (absolute)."""
    preset_index: int
    """Index into the spec's presets."""
    preset: str
    """Preset name."""
    slot_seed: int
    """The seed the spec asked for."""
    seed: int
    """The seed rendered (``slot_seed`` unless it was replaced)."""
    split: str
    """'train' or 'test'."""
    variant: tuple = ()
    """Sweep values ``((key, value), ...)``."""
    replaces: tuple[int, ...] = ()
    """Seeds tried before this one that could not be planned."""
    cfg: object = None
    """The :class:`simlab.config.SceneConfig`."""

    @property
    def view_type(self) -> str:
        return self.cfg.trajectory.kind

    @property
    def n_frames(self) -> int:
        return self.cfg.trajectory.n_frames


def plan_jobs(spec: DatasetSpec, root: Path) -> list[SequenceJob]:
    """Every sequence of ``spec`` at the seeds it asks for, in spec order (preset, seed, sweep values)."""
    jobs = []
    for k, preset in enumerate(spec.presets):
        for split, seeds in (("train", spec.train_seeds), ("test", spec.test_seeds)):
            for seed in seeds:
                for variant in spec.variants():
                    jobs.append(_job(spec, root, k, seed, seed, split, variant, ()))
    return jobs


def _job(spec, root, k, slot_seed, seed, split, variant, replaces) -> SequenceJob:
    name = sequence_name(spec.presets[k].name, seed, variant)
    return SequenceJob(name, str(Path(root).absolute() / name), k, spec.presets[k].name, slot_seed, seed, split,
                       tuple(variant), tuple(replaces), sequence_config(spec, k, seed, variant))


def replacement(spec: DatasetSpec, job: SequenceJob, root: Path) -> SequenceJob | None:
    """The job of the seed that replaces ``job``'s (``seed + W``), or None after :data:`MAX_REPLACEMENTS`."""
    if len(job.replaces) >= MAX_REPLACEMENTS:
        return None
    return _job(spec, root, job.preset_index, job.slot_seed, job.seed + spec.seed_stride, job.split, job.variant,
                job.replaces + (job.seed,))


def config_json(cfg) -> dict:
    """A config as meta.json records it."""
    from simlab.config import to_dict

    return json.loads(json.dumps(to_dict(cfg)))


def sequence_problems(path: Path, config: dict | None = None) -> list[str]:
    """Why the sequence folder ``path`` is not complete and verified (empty list: it is): its manifest is
    simlab render's, nothing else is in it, meta.json says complete (with ``config``, if given), and every
    file the manifest lists, every frame's included, has the size and SHA-256 recorded."""
    from simlab.c3vd import FRAME_FILES, frame_name
    from simlab.sequence import TOOL as RENDER_TOOL

    path = Path(path)
    if not (path / MANIFEST).is_file():
        return ["not rendered" if not path.exists() else f"no {MANIFEST}"]
    with OwnedFolder(path, RENDER_TOOL) as folder:  # the lock: a render running there is refused (FolderError)
        if folder.manifest_tool != RENDER_TOOL:
            return [f"{MANIFEST} is {folder.manifest_tool}'s"]
        foreign = folder.foreign()
        if foreign:
            return [f"holds files simlab render did not write: {', '.join(foreign[:3])}"]
        if not folder.verified("meta.json"):
            return ["meta.json missing or changed"]
        try:
            meta = json.loads((path / "meta.json").read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return ["meta.json unreadable"]
        if not isinstance(meta, dict) or meta.get("complete") is not True:
            return ["incomplete (meta.json)"]
        if config is not None and meta.get("config") != config:
            return ["another config than the spec's"]
        n = meta.get("n_frames")
        problems = [f"{name} missing or changed" for name, e in sorted(folder.entries.items())
                    if "folder" not in e and not folder.verified(name)]
        if not _is_int(n):
            return problems + ["meta.json: no n_frames"]
        problems += [f"{frame_name(i, k)} missing" for i in range(n) for k in FRAME_FILES if not folder.owns(frame_name(i, k))]
        return problems


# ----------------------------------------------------------------------------------------------
# Rendering one sequence (in a worker, a Ray task, or this process)
# ----------------------------------------------------------------------------------------------


def planning_error(cfg) -> str | None:
    """Why ``cfg``'s colon or trajectory cannot be planned (simlab's ValueError), or None when it can."""
    from simlab.colon import build_colon
    from simlab.trajectory import make_trajectory

    try:
        make_trajectory(cfg.trajectory, build_colon(cfg.colon, cfg.seed), cfg.seed)
    except ValueError as e:
        return str(e)
    return None


def set_threads(threads: int | None) -> int | None:
    """Set drjit's (and Mitsuba's: they share it) thread pool and OpenCV's to ``threads``; returns drjit's previous count."""
    if not threads:
        return None
    from simlab.backend import mitsuba

    mitsuba()
    import cv2
    import drjit as dr

    old = dr.thread_count()
    dr.set_thread_count(int(threads))
    cv2.setNumThreads(int(threads))
    return old


def run_job(job: SequenceJob, threads: int | None = None) -> dict:
    """Render one sequence with :func:`render_sequence` (resuming per frame); a result dict with ``status``
    'complete', 'unplannable' (its colon or trajectory cannot be planned: nothing was written),
    'failed' (``retry``: whether another attempt could succeed) or 'interrupted'."""
    import simlab  # noqa: F401  (points drjit at a usable libLLVM before anything imports it)
    from simlab.config import ConfigError
    from simlab.sequence import OutputError, render_sequence

    t0 = time.perf_counter()
    base = {"name": job.name, "worker": f"pid {os.getpid()} on {platform.node()}"}
    old = None
    try:
        old = set_threads(threads)
        stats = render_sequence(job.cfg, job.path, progress=False)
    except Interrupted as e:
        return {**base, "status": "interrupted", "error": str(e)}
    except (OutputError, FolderError, ConfigError) as e:
        return {**base, "status": "failed", "error": str(e), "retry": False}
    except ValueError as e:
        reason = planning_error(job.cfg)
        if reason is not None:
            return {**base, "status": "unplannable", "error": reason}
        return {**base, "status": "failed", "error": str(e), "retry": False}
    except Exception as e:  # noqa: BLE001 - a crash of the renderer: another attempt may succeed
        return {**base, "status": "failed", "error": f"{type(e).__name__}: {e}", "retry": True}
    finally:
        if old is not None:
            set_threads(old)
    return {**base, "status": "complete", "frames_rendered": stats.frames_rendered, "frames_resumed": stats.frames_resumed,
            "timing_s": {**{k: round(v, 3) for k, v in stats.times.items()}, "job": round(time.perf_counter() - t0, 3)}}


# ----------------------------------------------------------------------------------------------
# Where jobs run
# ----------------------------------------------------------------------------------------------


class _SerialRunner:
    """Jobs in this process, one at a time."""

    mode = "serial"

    def __init__(self, threads: int | None):
        self.threads = threads
        self.job = None

    def has_capacity(self) -> bool:
        return self.job is None

    @property
    def busy(self) -> int:
        return int(self.job is not None)

    def submit(self, job: SequenceJob) -> None:
        self.job = job

    def poll(self, timeout: float) -> list[tuple[SequenceJob, dict]]:
        job, self.job = self.job, None
        return [(job, run_job(job, self.threads))] if job is not None else []

    def stop(self, signum: int | None) -> None:
        pass

    def close(self) -> None:
        pass


def _pool_worker(conn, threads: int) -> None:
    """A worker process: set the thread counts once, then render the jobs it is sent until None."""
    # Ctrl-C and SIGTERM are the main process's to handle; while a sequence renders, render_sequence's own handler
    # stops it after the frame being rendered (a signal between two sequences, or as one ends, changes nothing)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    set_threads(threads)
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        conn.send(run_job(job))


class _PoolRunner:
    """Jobs in ``workers`` spawned processes (reused; a dead one is replaced and its job reported as crashed)."""

    mode = "pool"

    def __init__(self, workers: int, threads: int):
        import multiprocessing as mp

        self.ctx = mp.get_context("spawn")  # a fresh interpreter: no drjit/LLVM state copied from this process
        self.threads = threads
        self.slots: list[dict | None] = [None] * workers

    def _start(self, k: int) -> dict:
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=_pool_worker, args=(child, self.threads), name=f"simlab-dataset-worker-{k}", daemon=True)
        proc.start()
        child.close()
        return {"proc": proc, "conn": parent, "job": None}

    def has_capacity(self) -> bool:
        return any(s is None or s["job"] is None for s in self.slots)

    @property
    def busy(self) -> int:
        return sum(1 for s in self.slots if s is not None and s["job"] is not None)

    def submit(self, job: SequenceJob) -> None:
        k = next(i for i, s in enumerate(self.slots) if s is None or s["job"] is None)
        slot = self.slots[k]
        if slot is None or not slot["proc"].is_alive():
            if slot is not None:
                slot["conn"].close()
            slot = self.slots[k] = self._start(k)
        slot["conn"].send(job)
        slot["job"] = job

    def poll(self, timeout: float) -> list[tuple[SequenceJob, dict]]:
        from multiprocessing.connection import wait

        busy = [s for s in self.slots if s is not None and s["job"] is not None]
        if not busy:
            return []
        ready = set(wait([s["conn"] for s in busy] + [s["proc"].sentinel for s in busy], timeout))
        out = []
        for k, slot in enumerate(self.slots):
            if slot is None or slot["job"] is None or not ({slot["conn"], slot["proc"].sentinel} & ready):
                continue
            job, result = slot["job"], None
            try:
                if slot["conn"].poll():
                    result = slot["conn"].recv()
            except (EOFError, OSError):
                result = None
            if result is None:  # the worker died while rendering
                slot["proc"].join(timeout=5)
                code = slot["proc"].exitcode
                why = f"killed by signal {-code}" if code is not None and code < 0 else f"exit status {code}"
                result = {"name": job.name, "status": "failed", "retry": True, "crashed": True,
                          "error": f"worker pid {slot['proc'].pid} died ({why})"}
                slot["conn"].close()
                self.slots[k] = None
            else:
                slot["job"] = None
            out.append((job, result))
        return out

    def stop(self, signum: int | None) -> None:
        if signum == signal.SIGTERM:  # Ctrl-C reached the workers already (same process group); SIGTERM did not
            for s in self.slots:
                if s is not None and s["job"] is not None and s["proc"].is_alive():
                    os.kill(s["proc"].pid, signal.SIGTERM)

    def close(self) -> None:
        for s in self.slots:
            if s is None:
                continue
            try:
                s["conn"].send(None)
            except (OSError, ValueError):
                pass
        for s in self.slots:
            if s is None:
                continue
            s["proc"].join(timeout=10)
            if s["proc"].is_alive():
                s["proc"].terminate()
                s["proc"].join(timeout=5)
            s["conn"].close()
        self.slots = [None] * len(self.slots)


class _RayRunner:
    """Jobs as Ray tasks (``num_cpus = threads``, ``num_gpus = gpus``); Ray's own retries are off: a task
    whose worker died comes back as crashed and is retried like a pool job."""

    mode = "ray"

    def __init__(self, address: str | None, threads: int, gpus: float):
        try:
            import ray
        except ImportError:
            raise DatasetError("ray: --ray needs the ray package: pip install 'colonorm-lab[cluster]'") from None
        self.ray = ray
        self.own = not ray.is_initialized()
        if self.own:
            ray.init(address=None if address in (None, "default") else address, logging_level="WARNING", log_to_driver=False)
        self.threads = threads
        self.task = ray.remote(num_cpus=threads, num_gpus=gpus, max_retries=0)(run_job)
        self.refs: dict = {}

    def has_capacity(self) -> bool:
        return True  # Ray queues what the cluster cannot run yet

    @property
    def busy(self) -> int:
        return len(self.refs)

    def submit(self, job: SequenceJob) -> None:
        self.refs[self.task.remote(job, self.threads)] = job

    def poll(self, timeout: float) -> list[tuple[SequenceJob, dict]]:
        if not self.refs:
            return []
        ready, _ = self.ray.wait(list(self.refs), num_returns=len(self.refs), timeout=timeout)
        out = []
        for ref in ready:
            job = self.refs.pop(ref)
            try:
                result = self.ray.get(ref)
            except self.ray.exceptions.RayError as e:  # the worker died, or the task was cancelled
                first = (str(e).strip().splitlines() or [type(e).__name__])[0]
                result = {"name": job.name, "status": "failed", "retry": True, "crashed": True,
                          "error": f"Ray task failed ({type(e).__name__}: {first[:200]})"}
            out.append((job, result))
        return out

    def stop(self, signum: int | None) -> None:
        for ref in self.refs:
            self.ray.cancel(ref)

    def close(self) -> None:
        if self.own:
            self.ray.shutdown()


class _Stop(Interruptible):
    """:class:`Interruptible` that remembers which signal asked to stop."""

    signum: int | None = None

    def _handler(self, signum, frame):
        self.signum = signum
        super()._handler(signum, frame)


# ----------------------------------------------------------------------------------------------
# Progress: one bar, frames, with the sequences in its postfix
# ----------------------------------------------------------------------------------------------


class _Progress:
    """One tqdm bar over every frame of the data set. Frames of a running sequence are counted as its
    manifest records them (``NNNN_color.png``), polled from a thread; the rest when the sequence ends."""

    _COLOR = re.compile(rb'"path": "(\d+)_color\.png"')

    def __init__(self, total_frames: int, done_frames: int, n_sequences: int, done_sequences: int, enabled: bool):
        from tqdm import tqdm

        self.bar = tqdm(total=total_frames, initial=done_frames, unit="frame", desc="simlab dataset", disable=not enabled,
                        dynamic_ncols=True, smoothing=0.05)
        self.n, self.done = n_sequences, done_sequences
        self.lock = threading.Lock()
        self.state: dict[str, dict] = {}  # per sequence: its manifest, how far it was read, the frames counted
        self.running: set[str] = set()
        self.halt = threading.Event()
        self._postfix()
        self.thread = threading.Thread(target=self._poll_loop, name="simlab-dataset-progress", daemon=True)
        if enabled:
            self.thread.start()

    def _postfix(self) -> None:
        self.bar.set_postfix_str(f"{self.done}/{self.n} sequences", refresh=False)

    def watch(self, job: SequenceJob) -> None:
        """Count ``job``'s frames as they are written (again after a retry: frames counted before stay counted)."""
        with self.lock:
            self.state.setdefault(job.name, {"path": Path(job.path) / MANIFEST, "offset": 0, "seen": set(), "n": job.n_frames})
            self.running.add(job.name)

    def finish(self, job: SequenceJob, complete: bool) -> None:
        """``job`` came back: when complete, the frames not counted yet (kept ones included) count now."""
        with self.lock:
            self.running.discard(job.name)
            if complete:
                w = self.state.pop(job.name, None)
                self.bar.update(job.n_frames - (len(w["seen"]) if w else 0))
                self.done += 1
            self._postfix()
            self.bar.refresh()

    def add(self, frames: int) -> None:
        with self.lock:
            self.bar.total += frames
            self.bar.refresh()

    def _poll_loop(self) -> None:
        while not self.halt.wait(0.5):
            with self.lock:
                for name in self.running:
                    w = self.state[name]
                    try:
                        with open(w["path"], "rb") as f:
                            f.seek(w["offset"])
                            data = f.read()
                    except OSError:
                        continue
                    end = data.rfind(b"\n") + 1
                    w["offset"] += end
                    new = {i for i in map(int, self._COLOR.findall(data[:end])) if i < w["n"]} - w["seen"]
                    if new:
                        w["seen"] |= new
                        self.bar.update(len(new))

    def close(self) -> None:
        self.halt.set()
        if self.thread.is_alive():
            self.thread.join(timeout=2)
        self.bar.close()


# ----------------------------------------------------------------------------------------------
# The data set
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DatasetResult:
    """What :func:`build_dataset` did."""

    root: str
    """The data set folder."""
    sequences: tuple[str, ...]
    """Every sequence of the spec (after replacements), in spec order."""
    train: tuple[str, ...]
    """Training sequences (sorted)."""
    test: tuple[str, ...]
    """Test sequences (sorted)."""
    rendered: int
    """Sequences dispatched to a renderer in this run."""
    kept: int
    """Sequences that were complete and verified already (not dispatched)."""
    frames_rendered: int
    """Frames rendered in this run."""
    replaced: tuple[dict, ...]
    """Seeds that could not be planned, with their replacements."""
    seconds: float
    """Wall time of the run."""
    mode: str
    """'serial', 'pool' or 'ray'."""


def cores() -> int:
    """CPU cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def render_variant() -> str:
    """The Mitsuba variant simlab renders with here (``SIMLAB_VARIANT``, else CUDA when drjit sees a device)."""
    forced = os.environ.get("SIMLAB_VARIANT")
    if forced:
        return forced
    import simlab  # noqa: F401
    from simlab.backend import choose_variant, select_libllvm

    select_libllvm()
    import drjit as dr

    return choose_variant(dr)


def _versions(variant: str) -> dict:
    import importlib.metadata as md

    from simlab import __version__

    out = {"simlab": __version__, "python": platform.python_version(), "variant": variant,
           "libllvm": os.path.basename(os.environ.get("DRJIT_LIBLLVM_PATH", "")) or None}
    for pkg in ("mitsuba", "drjit", "numpy", "trimesh", "opencv-python-headless", "tifffile"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def _ray_version() -> str | None:
    import importlib.metadata as md

    try:
        return md.version("ray")
    except md.PackageNotFoundError:
        return None


def folds_dict(train: list[str], test: list[str]) -> dict:
    """One fold in colonorm's folds format (:meth:`colonorm.data.folds.Folds.to_dict`): test = the held-out seeds' sequences."""
    train, test = sorted(train), sorted(test)
    return {
        "format": FOLDS_FORMAT,
        "rule": "one fold: the test sequences are those of the spec's held-out seeds (seeds.test, every preset and "
                "sweep value), the train sequences all others; no shuffle",
        "seed": 0,
        "k": 1,
        "k_requested": 1,
        "test_per_fold": len(test),
        "test_requested": len(test),
        "sequences": sorted(train + test),
        "folds": [{"fold": 0, "train": train, "test": test}],
        "never_tested": train,
        "notes": ["one fold: the test sequences are held-out colons (seeds never used for training, per view type)",
                  f"{len(train)} sequences are never in a test set: the training sequences"],
    }


def contact_sheet(seq: Path, n: int = CONTACT_FRAMES) -> bytes:
    """PNG of ``n`` evenly spaced frames of a sequence, one row each: RGB | depth | normals | specular."""
    import numpy as np

    from simlab.c3vd import png_bytes, read_frame
    from simlab.pictures import frame_strip

    meta = json.loads((Path(seq) / "meta.json").read_text())
    frames = int(meta["n_frames"])
    picks = sorted(set(np.linspace(0, frames - 1, min(n, frames)).round().astype(int).tolist()))
    views = meta.get("view_type", [])
    titles = [f"#{i} {views[i] if i < len(views) else ''}".strip() for i in picks]
    return png_bytes(frame_strip([read_frame(Path(seq), i) for i in picks], titles))


def build_dataset(spec: DatasetSpec, root: str | Path, workers: int | None = None, threads: int | None = None,
                  ray: str | None = None, gpus_per_task: float | None = None, retries: int = 2,
                  progress: bool = True) -> DatasetResult:
    """Render every sequence of ``spec`` into ``root`` (resuming), then write folds.json, the contact
    sheets and dataset.json; see the module docstring.

    Args:
        spec: The resolved spec (:func:`load_spec`).
        root: The data set folder (an owned folder of ``simlab dataset``).
        workers: Worker processes (default: the cores; 1 with a CUDA variant); 1 renders in this process.
            Not used with ``ray``.
        threads: drjit threads per worker or Ray task (default: cores // workers; 1 per Ray task).
        ray: Run the jobs as Ray tasks: an address for ``ray.init`` ('auto', 'ray://HOST:10001', ...) or
            'default' (Ray's default: RAY_ADDRESS, a running local cluster, or a new local instance).
            An already initialised Ray is used as it is.
        gpus_per_task: GPUs each Ray task requests (default: 1 when simlab renders with a CUDA variant here, else 0).
        retries: Further attempts for a sequence whose worker died or whose renderer crashed.
        progress: One progress bar over all frames, with an ETA.

    Raises :class:`DatasetError` (after writing dataset.json) when a sequence fails, and
    :class:`colonorm.files.Interrupted` when Ctrl-C stopped the run (a rerun continues).
    """
    t_start = time.perf_counter()
    started = datetime.datetime.now().isoformat(timespec="seconds")
    if not (_is_int(retries) and retries >= 0):
        raise ValueError(f"retries: expected an integer >= 0, got {retries!r}")
    if workers is not None and not (_is_int(workers) and workers >= 1):
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
    if threads is not None and not (_is_int(threads) and threads >= 1):
        raise ValueError(f"threads: expected an integer >= 1, got {threads!r}")
    if ray is not None and workers is not None:
        raise ValueError("workers: not used with --ray (Ray runs as many tasks at once as the cluster has CPUs for "
                         "--threads each); give one of them")
    variant = render_variant()
    cuda = variant.startswith("cuda")
    if ray is not None:
        mode, n_workers = "ray", None
        threads = threads or 1
        gpus = float(gpus_per_task) if gpus_per_task is not None else (1.0 if cuda else 0.0)
    else:
        n_workers = workers or (1 if cuda else cores())
        mode = "serial" if n_workers == 1 else "pool"
        threads = threads or (None if mode == "serial" else max(1, cores() // n_workers))
        gpus = None
    root = Path(root).absolute()

    jobs = plan_jobs(spec, root)
    folder = OwnedFolder(root, TOOL).open()
    try:
        folder.refuse_foreign("simlab dataset writes only into an empty folder or one it wrote itself")
        if folder.manifest_tool not in (None, TOOL):
            raise FolderError(f"out: {root} was written by {folder.manifest_tool}, not {TOOL}; choose another folder")
        return _build(spec, folder, jobs, mode, n_workers, threads, gpus, ray, retries, progress, variant, started, t_start)
    finally:
        folder.close()


def _build(spec, folder, jobs, mode, n_workers, threads, gpus, ray, retries, progress, variant, started, t_start):
    from simlab.sequence import TOOL as RENDER_TOOL

    root = folder.path
    for job in jobs:
        folder.own_subfolder(job.name, RENDER_TOOL)
    records: dict[str, dict] = {}  # sequence name -> its record in dataset.json
    order = [(j.preset_index, j.slot_seed, j.variant) for j in jobs]  # the slots of the spec, in spec order
    current: dict[tuple, SequenceJob] = dict(zip(order, jobs))  # slot -> the sequence that fills it (after replacements)
    replaced: list[dict] = []
    unplannable: dict[tuple[int, int], str] = {}

    def record(job, status, run=None, error=None):
        rec = {"name": job.name, "preset": job.preset, "view_type": job.view_type, "seed": job.seed, "split": job.split,
               "sweep": {k: (list(v) if isinstance(v, tuple) else v) for k, v in job.variant},
               "replaces": list(job.replaces), "n_frames": job.n_frames, "status": status}
        if error:
            rec["error"] = error
        rec["run"] = run or {}
        records[job.name] = rec

    todo = deque()
    kept_names = set()
    for job in jobs:
        if not sequence_problems(Path(job.path), config_json(job.cfg)):
            kept_names.add(job.name)
            record(job, "complete", {"attempts": 0, "kept": "complete and verified before this run"})
        else:
            record(job, "pending")
            todo.append(job)

    def write_meta(final: bool, wall: float | None = None):
        seqs = [records[current[k].name] for k in order]
        n_rendered = sum(1 for r in seqs if r["run"].get("attempts"))
        frames = sum(r["run"].get("frames_rendered", 0) for r in seqs)
        doc = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": spec.name,
            "complete": all(r["status"] == "complete" for r in seqs),
            "spec_file": {"name": Path(spec.source).name if spec.source else None, "sha256": spec.sha256},
            "spec": spec.to_dict(),
            "counts": {"sequences": len(seqs), "train": sum(r["split"] == "train" for r in seqs),
                       "test": sum(r["split"] == "test" for r in seqs),
                       "frames": sum(r["n_frames"] for r in seqs),
                       "by_status": {s: sum(r["status"] == s for r in seqs) for s in sorted({r["status"] for r in seqs})}},
            "files": {"folds": "folds.json", "contact_sheets": "contact_sheets/<name>.png", "sequence": "<name>/ (C3VD layout)"},
            "sequences": seqs,
            "unplannable": replaced,
            "versions": _versions(variant),
            "run": {"mode": mode, "workers": n_workers, "threads_per_worker": threads, "gpus_per_task": gpus,
                    "ray_address": ray, "ray_version": _ray_version() if mode == "ray" else None,
                    "git_revision": revision, "host": platform.node(), "root": str(root), "spec_path": spec.source,
                    "started": started, "final": final, "wall_s": round(wall, 3) if wall is not None else None,
                    "sequences_rendered": n_rendered, "frames_rendered": frames,
                    "sequences_per_hour": round(3600 * n_rendered / wall, 2) if wall and n_rendered else None},
        }
        folder.write_text("dataset.json", json.dumps(doc, indent=2) + "\n")

    from simlab.sequence import git_revision

    revision = git_revision()
    write_meta(False)
    n_total_frames = sum(j.n_frames for j in jobs)
    done_frames = sum(j.n_frames for j in jobs if j.name in kept_names)
    bar = _Progress(n_total_frames, done_frames, len(jobs), len(kept_names), progress)
    attempts: dict[str, int] = {}
    errors: dict[str, str] = {}  # the error of a failed attempt that was retried
    failed: list[str] = []
    runner = None
    interrupted = None
    try:
        with _Stop() as stop:
            if todo:
                runner = (_SerialRunner(threads) if mode == "serial" else _PoolRunner(n_workers, threads) if mode == "pool"
                          else _RayRunner(ray, threads, gpus))
            stopping = False
            while todo or (runner is not None and runner.busy):
                if stop.requested and not stopping:
                    stopping = True
                    runner.stop(stop.signum)
                while todo and not stopping and runner.has_capacity():
                    job = todo.popleft()
                    key = (job.preset_index, job.seed)
                    if key in unplannable:  # another sweep value of this colon found it cannot be planned
                        _replace(spec, root, folder, job, unplannable[key], current, records, replaced, todo, failed, bar,
                                 kept_names, record)
                        continue
                    attempts[job.name] = attempts.get(job.name, 0) + 1
                    bar.watch(job)
                    runner.submit(job)
                for job, res in runner.poll(0.25):
                    status = res.get("status")
                    run = {"attempts": attempts.get(job.name, 0), "worker": res.get("worker")}
                    if job.name in errors:
                        run["last_error"] = errors[job.name]
                    if status == "complete":
                        run.update(frames_rendered=res["frames_rendered"], frames_resumed=res["frames_resumed"],
                                   timing_s=res["timing_s"])
                        record(job, "complete", run)
                        bar.finish(job, True)
                        write_meta(False)
                    elif status == "unplannable":
                        bar.finish(job, False)
                        unplannable[(job.preset_index, job.seed)] = res["error"]
                        _replace(spec, root, folder, job, res["error"], current, records, replaced, todo, failed, bar,
                                 kept_names, record, front=True)
                    elif status == "interrupted":
                        bar.finish(job, False)
                        record(job, "interrupted", run, res.get("error"))
                        interrupted = res.get("error")
                        stopping = True
                    elif res.get("retry") and attempts.get(job.name, 0) <= retries and not stopping and not stop.requested:
                        bar.finish(job, False)
                        errors[job.name] = run["last_error"] = res.get("error")
                        record(job, "pending", run)
                        todo.appendleft(job)  # the retry resumes per frame
                    else:
                        bar.finish(job, False)
                        if stopping or stop.requested:
                            record(job, "interrupted", run, res.get("error"))
                        else:
                            record(job, "failed", run, res.get("error"))
                            failed.append(job.name)
                if runner is not None and mode == "serial" and stop.requested:
                    stopping = True
                if stopping and (runner is None or not runner.busy):
                    break
            stopped = stop.requested or stopping
    finally:
        bar.close()
        if runner is not None:
            runner.close()
    wall = time.perf_counter() - t_start

    seqs = [records[current[k].name] for k in order]
    complete = [r for r in seqs if r["status"] == "complete"]
    for r in complete:  # the contact sheets, in spec order
        name = f"contact_sheets/{r['name']}.png"
        if r["name"] in kept_names and folder.verified(name):
            continue
        data = contact_sheet(root / r["name"])
        if not (folder.verified(name) and (root / name).read_bytes() == data):
            folder.write_bytes(name, data)
    if len(complete) == len(seqs):
        train = [r["name"] for r in seqs if r["split"] == "train"]
        test = [r["name"] for r in seqs if r["split"] == "test"]
        folds = folds_dict(train, test)
        folds["written_by"] = f"{TOOL} {_versions(variant)['simlab']}"
        text = json.dumps(folds, indent=2) + "\n"
        if not (folder.verified("folds.json") and (root / "folds.json").read_text() == text):
            folder.write_text("folds.json", text)
    write_meta(True, wall)

    if stopped or interrupted:
        done = len(complete)
        raise Interrupted(f"{root}: stopped with {done} of {len(seqs)} sequences complete (each frame written completely); "
                          "run the same command again to render the rest")
    if failed or len(complete) != len(seqs):
        bad = [r for r in seqs if r["status"] != "complete"]
        shown = "; ".join(f"{r['name']}: {r.get('error', r['status'])}" for r in bad[:3])
        more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
        raise DatasetError(f"{len(bad)} of {len(seqs)} sequences failed ({shown}{more}); {root / 'dataset.json'} lists them; "
                           "run the command again to retry")
    rendered = [r for r in seqs if r["run"].get("attempts")]
    return DatasetResult(str(root), tuple(r["name"] for r in seqs),
                         tuple(sorted(r["name"] for r in seqs if r["split"] == "train")),
                         tuple(sorted(r["name"] for r in seqs if r["split"] == "test")),
                         len(rendered), sum(1 for r in seqs if r["name"] in kept_names),
                         sum(r["run"].get("frames_rendered", 0) for r in seqs), tuple(replaced), wall, mode)


def _replace(spec, root, folder, job, reason, current, records, replaced, todo, failed, bar, kept_names, record, front=False):
    """``job``'s seed cannot be planned: put the job of its replacement seed in its slot."""
    from simlab.sequence import TOOL as RENDER_TOOL

    slot = (job.preset_index, job.slot_seed, job.variant)
    records.pop(job.name, None)
    nxt = replacement(spec, job, root)
    entry = {"preset": job.preset, "seed": job.seed, "split": job.split, "sweep": {k: (list(v) if isinstance(v, tuple) else v)
             for k, v in job.variant}, "replaced_by": nxt.seed if nxt else None, "reason": reason}
    replaced.append(entry)
    replaced.sort(key=lambda e: (e["preset"], e["seed"], json.dumps(e["sweep"])))
    if nxt is None:
        current[slot] = job
        record(job, "failed", {"attempts": 0}, f"seed {job.slot_seed} and its {MAX_REPLACEMENTS} replacements cannot be "
                                               f"planned (last: {reason})")
        failed.append(job.name)
        bar.finish(job, False)
        return
    current[slot] = nxt
    folder.own_subfolder(nxt.name, RENDER_TOOL)
    bar.add(nxt.n_frames - job.n_frames)
    if not sequence_problems(Path(nxt.path), config_json(nxt.cfg)):
        kept_names.add(nxt.name)
        record(nxt, "complete", {"attempts": 0, "kept": "complete and verified before this run"})
        bar.finish(nxt, True)
        return
    record(nxt, "pending")
    (todo.appendleft if front else todo.append)(nxt)


# ----------------------------------------------------------------------------------------------
# Checking a data set
# ----------------------------------------------------------------------------------------------


def verify_dataset(root: str | Path) -> list[str]:
    """Problems of a data set written by :func:`build_dataset` (empty list: none): dataset.json,
    folds.json and the contact sheets match the root manifest, dataset.json says complete, every
    sequence verifies (:func:`sequence_problems`) and train and test seeds are disjoint per view type."""
    root = Path(root)
    problems = []
    with OwnedFolder(root, TOOL) as folder:
        if folder.manifest_tool != TOOL:
            return [f"{root}: not a simlab dataset folder"]
        problems += [f"{name}: not written by {TOOL}" for name in folder.foreign()]
        for name in ("dataset.json", "folds.json"):
            if not folder.verified(name):
                problems.append(f"{name} missing or changed")
        if problems:
            return problems
        doc = json.loads((root / "dataset.json").read_text())
        folds = json.loads((root / "folds.json").read_text())
        if not doc.get("complete"):
            problems.append("dataset.json: not complete")
        for r in doc["sequences"]:
            problems += [f"{r['name']}: {p}" for p in sequence_problems(root / r["name"])]
            if not folder.verified(f"contact_sheets/{r['name']}.png"):
                problems.append(f"contact_sheets/{r['name']}.png missing or changed")
        seeds = {}
        for r in doc["sequences"]:
            seeds.setdefault((r["view_type"], r["split"]), set()).add(r["seed"])
        for view in {v for v, _ in seeds}:
            both = seeds.get((view, "train"), set()) & seeds.get((view, "test"), set())
            if both:
                problems.append(f"{view}: seeds {sorted(both)} in both train and test")
        fold = folds["folds"][0]
        want = folds_dict([r["name"] for r in doc["sequences"] if r["split"] == "train"],
                          [r["name"] for r in doc["sequences"] if r["split"] == "test"])["folds"][0]
        if fold != want:
            problems.append("folds.json does not match dataset.json's splits")
    return problems
