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
    # seed_scheme = 1                               # optional: the seed scheme (default: ROOT's, 2 for a new ROOT)

With ``frames``, a transition preset turns over a third of the frames (``transition_frames =
frames // 3``, as ``benchmarks/simset.py`` and the demo do). Sequences are named
``<preset>_s<seed>[_mu<mu>][_off<x>_<y>_<z>][_<camera model>]`` (a sweep's -0.0 is read as 0) and rendered into ``ROOT/<name>/`` by
:func:`simlab.sequence.render_sequence` (the C3VD layout of ``simlab render``).

**Seeds depend only on the spec.** A seed whose colon or trajectory cannot be planned (simlab refuses
it with a ``ValueError`` before writing anything) is replaced by ``seed + W``, then ``seed + 2 W``, ...
(at most :data:`MAX_REPLACEMENTS` times), where ``W`` is the width of the spec's seed span
(``max - min + 1`` over train and test seeds): replacements never meet another seed, and train and
test seeds stay disjoint (they differ modulo ``W``). Planning is deterministic, so every way of
running a spec (serially, with a pool, on Ray) renders the same seeds, byte for byte.

``ROOT`` gets, besides one folder per sequence:

* ``folds.json``: one fold in colonorm's folds format (:mod:`colonorm.data.folds`, written here
  without importing it: that package imports torch): test = every sequence of a test seed. It is
  written together with dataset.json (at the start of a run, as sequences are replaced, at the end),
  so the two always name the same sequences and splits; dataset.json's ``complete`` says whether all
  of them are rendered;
* ``dataset.json``: the resolved spec and its SHA-256 (``spec_sha256``), versions, and per sequence its
  preset, view type, seed, split, sweep values, replaced seeds, status, what rendered it
  (``rendered_by``: simlab, Mitsuba and drjit versions and the variant, from its meta.json) and the
  drjit thread count its bytes depend on (``drjit_threads``, see *Same bytes* below); what depends on
  the run (attempts, threads, frames rendered or kept, timings, the mode) is under the ``run`` keys only;
* ``contact_sheets/<name>.png``: a few frames of each sequence (RGB | depth with its colour bar in mm | normals with their key | occlusion | specular).

**Ownership, nested.** ``ROOT`` is an :class:`colonorm.files.OwnedFolder` of ``simlab dataset`` (its
lock is held for the whole run; its manifest lists dataset.json, folds.json, the contact sheets, and
each sequence folder as a sub-folder owned by ``simlab render``, recorded before it is rendered).
Each sequence folder is locked and recorded by ``simlab render``'s own machinery, in the worker
that renders it. A folder holding files neither command wrote is refused.

**Resume, and a spec edited between runs.** Before anything is written, every sequence folder in
ROOT is checked against the spec: a folder the spec no longer names (a preset, seed or sweep value
taken out) is refused, in one line, unless ``prune`` (``--prune``) removes it (only the files simlab
wrote, by their manifests; its contact sheet too); a folder of a sequence the spec names but whose
meta.json records another config, another Mitsuba variant or Mitsuba/drjit version, or whose bytes
depend on another drjit thread count, is refused unless ``overwrite`` (``--overwrite``) renders it
again (again removing only what simlab wrote). A spec that only adds sequences, or changes nothing a
sequence depends on (its name, comments), continues the data set. A sequence whose meta.json says
complete, with the spec's config, and whose every file matches its manifest (size, SHA-256) is not
dispatched again; any other sequence goes to :func:`render_sequence`, which keeps the frames that
verify and renders the rest. A worker that dies (killed, out of memory) has its sequence retried
(``retries`` times); the retry resumes per frame.

**Parallel.** ``workers = 1`` renders in this process; ``workers = N > 1`` starts N worker processes
(spawned once, each reused across sequences; every sequence builds its own Mitsuba scene), each in
its own process group (a Ctrl-C or a SIGTERM to the command's process group reaches only this
process, which asks every worker once, through an event, to stop after its current frame) and, on
Linux, killed with this process (``PR_SET_PDEATHSIG``); ``ray = ADDRESS`` submits the same jobs as Ray
tasks (``num_cpus`` = the job's threads, and one GPU each when simlab renders with a CUDA variant;
each task writes its sequence folder itself, so on a cluster ROOT must be on a file system that
every node mounts at the same path; stopping cancels each task once, which Ray delivers as a Ctrl-C:
the task stops after its frame). Each job carries this process's Mitsuba variant and Mitsuba and
drjit versions: a worker sets that variant, and one that cannot (another variant already set in it,
other versions installed) refuses the job in one line. Each sequence renders with a number of drjit
threads (also OpenCV's and OIDN's, :func:`set_threads`) that is part of its job: ``threads`` if given,
else the mode's (serial: the cores; pool: ``cores // N``; Ray: 1) when its ``spp`` is a power of two,
else 1 in every mode.

**Same bytes.** Frames are rendered with seeds that depend only on the sequence. With the LLVM
variant, drjit sums a pixel's samples in an order that can depend on how its threads split the
image when ``spp`` is not a power of two (measured: last-bit differences in a few float pixels at
160x128 and 5 spp, and at 320x256 and 3 spp, between 1 and 2 threads and even between two runs with 2
threads; none at 64x48, none at any size for 2, 4, 8, 16 spp). So every mode (serial, pool, Ray) and
every rerun writes the same bytes when each sequence's spp is a power of two (any thread count) or it
renders with one drjit thread (the default for other spp); with ``threads`` > 1 and such an spp the
floats may differ in the last bit, which the 8-bit RGB PNG mostly, not always, hides. dataset.json
records that count per sequence (``drjit_threads``: None when any count gives the same bytes). OIDN's
output does not depend on its thread count (measured: 1 and 2). The CUDA variant was not measured here.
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
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from colonorm.files import MANIFEST, FolderError, Interruptible, Interrupted, OwnedFolder
from colonorm.layout import FOLDS_FORMAT
from colonorm.layout.codecs import read_json
from colonorm.layout.seeds import LEGACY_SEED_SCHEME, SEED_SCHEME, check_scheme
from simlab.config import SPP_MAX, ConfigError, preset_names, preset_path
from simlab.validation import check_fits, is_int

TOOL = "simlab dataset"
FORMAT = "simlab-dataset"
FORMAT_VERSION = 1
MAX_REPLACEMENTS = 10
CONTACT_FRAMES = 4
SPEC_KEYS = ("name", "presets", "seeds", "frames", "resolution", "spp", "override", "sweep", "seed_scheme")
SWEEP_KEYS = ("mu", "light_offset_mm", "camera_model")
SECTIONS = ("colon", "material", "light", "camera", "trajectory", "render", "fluid", "bubbles", "mucus", "sensor")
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
    seed_scheme: int | None = None
    """The seed scheme of every sequence (:mod:`colonorm.layout.seeds`); None (the spec does not say): the scheme of
    the data set ROOT holds (scheme 1 when its dataset.json predates the field), the current one for a new ROOT
    (:func:`with_root_scheme`)."""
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
            # scheme 1 is left out: the resolved spec (and its SHA-256) of a data set rendered before the field is unchanged
            **({"seed_scheme": self.seed_scheme} if self.seed_scheme not in (None, LEGACY_SEED_SCHEME) else {}),
        }


def _short(value, limit: int = 60) -> str:
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def _seed_list(value, where: str) -> tuple[int, ...]:
    """Seeds from a list of integers and ``"A-B"`` ranges, or a ``{first, count}`` table."""
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"first", "count"})
        if unknown:
            raise SpecError(f"{where}.{unknown[0]}: unknown key (a range is {{first = SEED, count = N}})")
        first, count = value.get("first"), value.get("count")
        if not (is_int(first) and first >= 0):
            raise SpecError(f"{where}.first: expected a seed (an integer >= 0), got {_short(first)}")
        if not (is_int(count) and 1 <= count <= _MAX_SEEDS):
            raise SpecError(f"{where}.count: expected an integer in 1..{_MAX_SEEDS}, got {_short(count)}")
        return tuple(range(first, first + count))
    if not isinstance(value, list) or not value:
        raise SpecError(f"{where}: expected a non-empty list of seeds (integers >= 0 or ranges 'A-B') or "
                        f"{{first = SEED, count = N}}, got {_short(value)}")
    seeds: list[int] = []
    for k, v in enumerate(value):
        m = _RANGE.match(v) if isinstance(v, str) else None
        if is_int(v) and v >= 0:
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
        if not (is_int(first) and first >= 0):
            raise SpecError(f"seeds.first: expected a seed (an integer >= 0), got {_short(first)}")
        if not (is_int(count) and 2 <= count <= _MAX_SEEDS):
            raise SpecError(f"seeds.count: expected an integer in 2..{_MAX_SEEDS} (at least one train and one test seed), "
                            f"got {_short(count)}")
        if test is None:
            raise SpecError("seeds.test: missing (how many of the seeds are held out for testing, e.g. test = 1)")
        if not (is_int(test) and 1 <= test <= count - 1):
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
    """A spec's preset entry (:func:`simlab.config.preset_path`'s name-or-path rule; a relative path is
    read against the spec's folder) as a :class:`PresetRef`."""
    known = ", ".join(preset_names())
    if not isinstance(entry, str) or not entry.strip():
        raise SpecError(f"presets[{k}]: expected a preset name ({known}) or a path to a TOML preset, got {_short(entry)}")
    try:
        path = preset_path(entry)
    except ConfigError:
        raise SpecError(f"presets[{k}]: unknown preset {entry!r} (known: {known}; or a path to a TOML preset)") from None
    path = path if path.is_absolute() else base / path
    if not path.is_file():
        raise SpecError(f"presets[{k}]: {entry!r}: no such preset file ({path})")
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
            # + 0.0 turns -0.0 into 0.0: the same value names the same sequence (and writes the same config)
            clean.append(float(v) + 0.0 if key == "mu" else tuple(float(c) + 0.0 for c in v) if key == "light_offset_mm"
                         else v)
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
    if frames is not None and not (is_int(frames) and frames >= 1):
        raise SpecError(f"frames: expected an integer >= 1, got {_short(frames)}")
    res = data.get("resolution")
    if res is not None:
        if not (isinstance(res, list) and len(res) == 2 and all(is_int(v) and v >= 1 for v in res)):
            raise SpecError(f"resolution: expected [width, height] in pixels, got {_short(res)}")
        res = (res[0], res[1])
    spp = data.get("spp")
    if spp is not None and not (is_int(spp) and spp >= 1):
        raise SpecError(f"spp: expected an integer >= 1, got {_short(spp)}")
    if spp is not None and spp > SPP_MAX:
        raise SpecError(f"spp: expected at most {SPP_MAX} (the sampler's range), got {_short(spp)}")
    sweep_raw = data.get("sweep")
    sweep = _parse_sweep(sweep_raw)
    keys_set = {"frames": frames is not None, "resolution": res is not None, "spp": spp is not None,
                **{k: True for k, _ in sweep}}
    override = _parse_override(data.get("override"), keys_set)
    scheme = data.get("seed_scheme")
    if scheme is not None:
        try:
            scheme = check_scheme(scheme)
        except ValueError as e:
            raise SpecError(str(e)) from None
    from simlab.config import load_scene

    bases = []
    for k, preset in enumerate(presets):
        try:
            bases.append(load_scene(preset.path))
        except ValueError as e:
            raise SpecError(f"presets[{k}]: {e}") from None
    spec = DatasetSpec(name.strip(), presets, train, test, frames, res, spp, override, sweep, scheme, bases=tuple(bases))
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
    from simlab.config import parse_toml

    data = parse_toml(raw, path.name, "TOML spec", SpecError)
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
    from simlab.config import apply_overrides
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
    if spec.seed_scheme is not None:
        cfg = dataclasses.replace(cfg, seed_scheme=spec.seed_scheme)
    return cfg


def with_root_scheme(spec: DatasetSpec, root: Path) -> DatasetSpec:
    """``spec`` with its seed scheme resolved: the spec's own; else that of the data set in ``root`` (its
    dataset.json's spec; scheme 1 when it has none, the data set predating the field), so a data set resumes with
    the scheme it was rendered with; else (no dataset.json) :data:`colonorm.layout.seeds.SEED_SCHEME`."""
    if spec.seed_scheme is not None:
        return spec
    scheme = SEED_SCHEME
    if (Path(root) / "dataset.json").is_file():
        try:
            recorded = read_json(Path(root) / "dataset.json").get("spec")
            scheme = check_scheme(recorded.get("seed_scheme", LEGACY_SEED_SCHEME))
        except (OSError, ValueError, AttributeError):
            scheme = SEED_SCHEME
    return dataclasses.replace(spec, seed_scheme=scheme)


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
    threads: int | None = None
    """drjit (and OpenCV and OIDN) threads it renders with in this run (None: the process's setting)."""
    pinned_threads: int | None = None
    """The drjit thread count its bytes depend on: ``threads`` when its spp is not a power of two, else None
    (every count gives the same bytes); recorded in dataset.json as ``drjit_threads``."""
    renderer: tuple = ()
    """``(("variant", ...), ("mitsuba", ...), ("drjit", ...))`` of the process that planned it: a worker
    renders with that variant and those versions, or refuses the job (empty: whatever the worker has)."""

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
    """The job of the seed that replaces ``job``'s (``seed + W``), or None after :data:`MAX_REPLACEMENTS`;
    it renders like ``job`` (threads, renderer)."""
    if len(job.replaces) >= MAX_REPLACEMENTS:
        return None
    nxt = _job(spec, root, job.preset_index, job.slot_seed, job.seed + spec.seed_stride, job.split, job.variant,
               job.replaces + (job.seed,))
    return dataclasses.replace(nxt, threads=job.threads, pinned_threads=job.pinned_threads, renderer=job.renderer)


def _power_of_two(n: int) -> bool:
    return n >= 1 and n & (n - 1) == 0


def render_threads(spp: int, threads: int | None, mode_threads: int | None) -> tuple[int | None, int | None]:
    """``(threads, pinned_threads)`` of a sequence rendered at ``spp``: the drjit threads it renders with and
    the count its bytes depend on (see the module docstring, *Same bytes*). ``threads``: the user's setting
    (None: not set); ``mode_threads``: the mode's default (serial: the cores, pool: cores // workers, Ray: 1).
    A power of two renders with ``threads`` or the mode's count, pinned to none; any other spp with
    ``threads`` or 1, pinned to that."""
    if _power_of_two(spp):
        return (threads or mode_threads), None
    return (threads or 1), (threads or 1)


def with_run(job: SequenceJob, threads: int | None, mode_threads: int | None, renderer: tuple = ()) -> SequenceJob:
    """``job`` with the threads (:func:`render_threads`) and renderer it is rendered with."""
    run_threads, pinned = render_threads(job.cfg.render.spp, threads, mode_threads)
    return dataclasses.replace(job, threads=run_threads, pinned_threads=pinned, renderer=tuple(renderer))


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
    from simlab.sequence import with_legacy_sections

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
            meta = read_json(path / "meta.json")
        except (OSError, ValueError):
            return ["meta.json unreadable"]
        if not isinstance(meta, dict) or meta.get("complete") is not True:
            return ["incomplete (meta.json)"]
        if config is not None and with_legacy_sections(meta.get("config")) != config:
            return ["another config than the spec's"]
        n = meta.get("n_frames")
        problems = [f"{name} missing or changed" for name, e in sorted(folder.entries.items())
                    if "folder" not in e and not folder.verified(name)]
        if not is_int(n):
            return problems + ["meta.json: no n_frames"]
        problems += [f"{frame_name(i, k)} missing" for i in range(n) for k in FRAME_FILES if not folder.owns(frame_name(i, k))]
        return problems


# ----------------------------------------------------------------------------------------------
# Rendering one sequence (in a worker, a Ray task, or this process)
# ----------------------------------------------------------------------------------------------


def set_threads(threads: int | None) -> int | None:
    """Set drjit's (and Mitsuba's: they share it), OpenCV's and OIDN's (:func:`simlab.render.set_oidn_threads`)
    thread counts to ``threads``; returns drjit's previous count (None: ``threads`` is None, nothing changed)."""
    if not threads:
        return None
    from simlab.backend import mitsuba

    mitsuba()
    import cv2
    import drjit as dr

    from simlab.render import set_oidn_threads

    old = dr.thread_count()
    dr.set_thread_count(int(threads))
    cv2.setNumThreads(int(threads))
    set_oidn_threads(int(threads))
    return old


def renderer_here(variant: str) -> tuple:
    """``(("variant", variant), ("mitsuba", VERSION), ("drjit", VERSION))``: what :attr:`SequenceJob.renderer`
    asks of the worker (the versions installed here, read without importing Mitsuba)."""
    import importlib.metadata as md

    def version(pkg):
        try:
            return md.version(pkg)
        except md.PackageNotFoundError:
            return None

    return (("variant", variant), ("mitsuba", version("mitsuba")), ("drjit", version("drjit")))


def use_renderer(renderer: tuple) -> str | None:
    """Make this process render with ``renderer``'s variant (when Mitsuba has none set yet); why it cannot
    (another variant set already, other Mitsuba or drjit versions), or None."""
    want = dict(renderer)
    if not want:
        return None
    from simlab.backend import mitsuba, select_libllvm

    select_libllvm()  # before drjit is imported (a no-op after)
    import mitsuba as mi_module

    if mi_module.variant() is None and want.get("variant") in mi_module.variants():
        try:
            mi_module.set_variant(want["variant"])
        except Exception as e:  # noqa: BLE001 - e.g. a CUDA variant on a node without a GPU
            first = (str(e).strip().splitlines() or [type(e).__name__])[0]
            return f"{platform.node()} cannot render with variant {want['variant']} ({first[:160]})"
    mi = mitsuba()
    import drjit as dr

    have = {"variant": mi.variant(), "mitsuba": mi.__version__, "drjit": dr.__version__}
    diff = [k for k in want if want[k] != have.get(k)]
    if not diff:
        return None
    return (f"{platform.node()} renders with {', '.join(f'{k} {have.get(k)}' for k in diff)}, the data set with "
            f"{', '.join(f'{k} {want[k]}' for k in diff)}: install the same Mitsuba and drjit everywhere (a process "
            "keeps the variant it set first)")


def run_job(job: SequenceJob) -> dict:
    """Render one sequence with :func:`render_sequence` (resuming per frame), with the job's threads and
    renderer; a result dict with ``status`` 'complete', 'unplannable' (its colon or trajectory cannot be
    planned: nothing was written), 'failed' (``retry``: whether another attempt could succeed) or 'interrupted'."""
    import simlab  # noqa: F401  (points drjit at a usable libLLVM before anything imports it)
    from simlab.config import ConfigError
    from simlab.sequence import OutputError, render_sequence
    from simlab.simulation import planning_error

    t0 = time.perf_counter()
    base = {"name": job.name, "worker": f"pid {os.getpid()} on {platform.node()}"}
    old = None
    try:
        problem = use_renderer(job.renderer)
        if problem is not None:
            return {**base, "status": "failed", "error": problem, "retry": False}
        old = set_threads(job.threads)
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
            "threads": job.threads,
            "timing_s": {**{k: round(v, 3) for k, v in stats.times.items()}, "job": round(time.perf_counter() - t0, 3)}}


# ----------------------------------------------------------------------------------------------
# Where jobs run
# ----------------------------------------------------------------------------------------------


class _SerialRunner:
    """Jobs in this process, one at a time."""

    mode = "serial"

    def __init__(self):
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
        return [(job, run_job(job))] if job is not None else []

    def stop(self, signum: int | None) -> None:
        pass

    def close(self) -> None:
        pass


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(parent_pid: int) -> None:
    """On Linux, have the kernel SIGKILL this process when its parent dies (``prctl(PR_SET_PDEATHSIG)``, through
    ctypes; elsewhere nothing), and exit now if ``parent_pid`` is no longer the parent (it died first)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:
        os._exit(1)


class _StopWatcher(threading.Thread):
    """In a pool worker: once the parent sets ``event``, ask the sequence being rendered to stop after its
    frame, by one SIGTERM to this process, sent only while render_sequence's handler
    (:class:`colonorm.files.Interruptible`) is installed and has no stop request yet: a second signal would
    interrupt the frame itself."""

    def __init__(self, event):
        super().__init__(name="simlab-dataset-stop", daemon=True)
        self.event = event
        self.rendering = threading.Event()  # set by the worker around each job

    def run(self) -> None:
        self.event.wait()
        while True:
            if self.rendering.is_set():
                owner = getattr(signal.getsignal(signal.SIGTERM), "__self__", None)
                if isinstance(owner, Interruptible):
                    if not owner.requested:
                        os.kill(os.getpid(), signal.SIGTERM)
                    return  # the worker starts no job once the event is set
            time.sleep(0.02)


_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _no_process_locks() -> None:
    """tqdm's bars take a thread lock in a worker, not the multiprocessing lock they create by default: a named
    semaphore that the resource tracker (shared with the parent) reports as leaked when the worker is killed."""
    from tqdm import tqdm

    tqdm.set_lock(threading.RLock())


def _pool_worker(conn, stop, parent_pid: int) -> None:
    """A worker process: render the jobs it is sent until None; once ``stop`` is set, the sequence being
    rendered stops after its frame (:class:`_StopWatcher`) and no other one starts."""
    # its own process group: a Ctrl-C or a SIGTERM to the command's process group reaches only the parent, which
    # sets ``stop``; outside a render the signals are ignored, and during one render_sequence's own handler takes
    # the one SIGTERM the watcher sends
    try:
        os.setpgid(0, 0)
    except OSError:
        pass
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)  # held since the start (_PoolRunner._start): now ignored
    _no_process_locks()
    watcher = _StopWatcher(stop)
    watcher.start()
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        watcher.rendering.set()
        try:
            if stop.is_set():
                result = {"name": job.name, "worker": f"pid {os.getpid()} on {platform.node()}", "status": "interrupted",
                          "error": "stopped before it started"}
            else:
                result = run_job(job)
        finally:
            watcher.rendering.clear()
        conn.send(result)


class _PoolRunner:
    """Jobs in ``workers`` spawned processes (reused; a dead one is replaced and its job reported as crashed)."""

    mode = "pool"
    join_s = 10.0
    """How long :meth:`close` waits for a worker to exit, then again after SIGTERM, before it SIGKILLs it."""

    def __init__(self, workers: int):
        import multiprocessing as mp

        self.ctx = mp.get_context("spawn")  # a fresh interpreter: no drjit/LLVM state copied from this process
        self.stop_event = self.ctx.Event()
        self.slots: list[dict | None] = [None] * workers

    def _start(self, k: int) -> dict:
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=_pool_worker, args=(child, self.stop_event, os.getpid()),
                                name=f"simlab-dataset-worker-{k}", daemon=True)
        # the worker starts with Ctrl-C and SIGTERM blocked (the mask survives exec): one sent to the command's process
        # group while the new interpreter is still importing, before the worker has left the group and ignores them,
        # stays pending and is dropped, instead of killing the worker with the default action
        old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
        try:
            proc.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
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

    @staticmethod
    def _end(proc, wait_s: float) -> None:
        """Wait ``wait_s`` for ``proc`` to exit, then SIGTERM it and wait again, then SIGKILL it."""
        proc.join(timeout=wait_s)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=wait_s)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=wait_s)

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
            if result is None:  # the worker died while rendering (or closed its end: it is ended here)
                self._end(slot["proc"], min(5.0, self.join_s))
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
        self.stop_event.set()  # each worker stops after its frame, asked once (_StopWatcher)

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
            self._end(s["proc"], self.join_s)
            s["conn"].close()
        self.slots = [None] * len(self.slots)


class _RayRunner:
    """Jobs as Ray tasks (``num_cpus`` = the job's threads, ``num_gpus = gpus``); Ray's own retries are off: a
    task whose worker died comes back as crashed and is retried like a pool job."""

    mode = "ray"

    def __init__(self, address: str | None, gpus: float):
        try:
            import ray
        except ImportError:
            raise DatasetError("ray: --ray needs the ray package: pip install 'colonorm-lab[cluster]'") from None
        self.ray = ray
        self.own = not ray.is_initialized()
        if self.own:
            try:
                ray.init(address=None if address in (None, "default") else address, logging_level="WARNING",
                         log_to_driver=False)
            except Exception as e:  # noqa: BLE001 - Ray raises ConnectionError, RuntimeError, ValueError, ...
                first = (str(e).strip().splitlines() or [type(e).__name__])[0]
                raise DatasetError(f"ray: cannot start or reach Ray at {address!r} ({type(e).__name__}: {first[:200]})") from None
        self.task = ray.remote(num_gpus=gpus, max_retries=0)(run_job)
        self.refs: dict = {}
        self.closed = False

    def has_capacity(self) -> bool:
        return True  # Ray queues what the cluster cannot run yet

    @property
    def busy(self) -> int:
        return len(self.refs)

    def submit(self, job: SequenceJob) -> None:
        self.refs[self.task.options(num_cpus=job.threads or 1).remote(job)] = job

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
        for ref in self.refs:  # once each: Ray delivers it to a running task as a Ctrl-C (it stops after its frame)
            self.ray.cancel(ref)

    def close(self) -> None:
        if self.own and not self.closed:
            self.ray.shutdown()
        self.closed = True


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
    """PNG of ``n`` evenly spaced frames of a sequence: :func:`simlab.pictures.sequence_strip`."""
    from simlab.pictures import sequence_strip

    return sequence_strip(seq, n)


@dataclass(frozen=True)
class _RunSettings:
    """How one run of :func:`build_dataset` renders (dataset.json's ``run`` keys)."""

    mode: str
    """'serial', 'pool' or 'ray'."""
    workers: int | None
    """Worker processes (None with Ray)."""
    threads: int
    """drjit threads of each worker (``threads`` if given, else the mode's)."""
    gpus: float | None
    """GPUs each Ray task requests (None without Ray)."""
    ray: str | None
    """The Ray address asked for (None without Ray)."""
    variant: str
    """The Mitsuba variant simlab renders with here."""
    started: str
    """When the run started (ISO date and time, seconds)."""
    t_start: float
    """``time.perf_counter()`` at the start (s)."""


def _check_run_options(retries, workers, threads, ray) -> None:
    """Raise ``ValueError`` (one line) for a bad ``retries``, ``workers`` or ``threads``, or ``workers`` with Ray."""
    if not (is_int(retries) and retries >= 0):
        raise ValueError(f"retries: expected an integer >= 0, got {retries!r}")
    if workers is not None and not (is_int(workers) and workers >= 1):
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
    if threads is not None and not (is_int(threads) and threads >= 1):
        raise ValueError(f"threads: expected an integer >= 1, got {threads!r}")
    if ray is not None and workers is not None:
        raise ValueError("workers: not used with --ray (Ray runs as many tasks at once as the cluster has CPUs for "
                         "--threads each); give one of them")


def _dispatch(variant: str, workers: int | None, ray: str | None,
              gpus_per_task: float | None) -> tuple[str, int | None, int, float | None]:
    """The mode ('serial', 'pool' or 'ray'), its worker processes (None with Ray), the drjit threads of a
    sequence when ``threads`` is not given, and the GPUs of a Ray task (None without Ray); see
    :func:`build_dataset`."""
    cuda = variant.startswith("cuda")
    if ray is not None:
        return "ray", None, 1, float(gpus_per_task) if gpus_per_task is not None else (1.0 if cuda else 0.0)
    n_workers = workers or (1 if cuda else cores())
    mode = "serial" if n_workers == 1 else "pool"
    return mode, n_workers, cores() if mode == "serial" else max(1, cores() // n_workers), None


def build_dataset(spec: DatasetSpec, root: str | Path, workers: int | None = None, threads: int | None = None,
                  ray: str | None = None, gpus_per_task: float | None = None, retries: int = 2,
                  progress: bool = True, prune: bool = False, overwrite: bool = False) -> DatasetResult:
    """Render every sequence of ``spec`` into ``root`` (resuming), then write folds.json, the contact
    sheets and dataset.json; see the module docstring.

    Args:
        spec: The resolved spec (:func:`load_spec`).
        root: The data set folder (an owned folder of ``simlab dataset``).
        workers: Worker processes (default: the cores; 1 with a CUDA variant); 1 renders in this process.
            Not used with ``ray``.
        threads: drjit threads of every sequence, in every mode (default: for a power-of-two spp, the
            cores serially, cores // workers in a pool, 1 per Ray task; for any other spp 1, which keeps
            the bytes the same in every mode).
        ray: Run the jobs as Ray tasks: an address for ``ray.init`` ('auto', 'ray://HOST:10001', ...) or
            'default' (Ray's default: RAY_ADDRESS, a running local cluster, or a new local instance).
            An already initialised Ray is used as it is. Ray is started (or reached) before anything is written.
        gpus_per_task: GPUs each Ray task requests (default: 1 when simlab renders with a CUDA variant here, else 0).
        retries: Further attempts for a sequence whose worker died or whose renderer crashed.
        progress: One progress bar over all frames, with an ETA.
        prune: Remove the sequence folders in ``root`` that the spec no longer names (only files simlab
            wrote; without it such a folder is refused before anything is written).
        overwrite: Render again the sequences whose folder holds another config, or was rendered by another
            Mitsuba variant or version or drjit thread count (only files simlab wrote are removed; without
            it such a folder is refused before anything is written), and replace a ``folds.json`` or
            ``dataset.json`` edited since simlab wrote it (without it, such a file is refused, kept).

    Raises :class:`DatasetError` (after writing dataset.json) when a sequence fails, and
    :class:`colonorm.files.Interrupted` when Ctrl-C stopped the run (a rerun continues).
    """
    t_start = time.perf_counter()
    started = datetime.datetime.now().isoformat(timespec="seconds")
    _check_run_options(retries, workers, threads, ray)
    variant = render_variant()
    mode, n_workers, mode_threads, gpus = _dispatch(variant, workers, ray, gpus_per_task)
    root = Path(root).absolute()
    spec = with_root_scheme(spec, root)
    renderer = renderer_here(variant)
    jobs = [with_run(j, threads, mode_threads, renderer) for j in plan_jobs(spec, root)]
    try:  # before anything is written: a spec this machine cannot render leaves no ROOT behind
        check_fits([(j.cfg.camera.width, j.cfg.camera.height, j.n_frames) for j in jobs], root)
    except ValueError as e:
        raise SpecError(f"{Path(spec.source).name if spec.source else 'spec'}: {e}") from None
    settings = _RunSettings(mode, n_workers, threads or mode_threads, gpus, ray, variant, started, t_start)

    # the runner first (Ray connects here): a Ray that is missing or cannot be reached leaves no folder behind
    runner = _SerialRunner() if mode == "serial" else _PoolRunner(n_workers) if mode == "pool" else _RayRunner(ray, gpus)
    try:
        folder = OwnedFolder(root, TOOL).open()
        try:
            folder.refuse_foreign("simlab dataset writes only into an empty folder or one it wrote itself")
            if folder.manifest_tool not in (None, TOOL):
                raise FolderError(f"out: {root} was written by {folder.manifest_tool}, not {TOOL}; choose another folder")
            folder.replace_changed = overwrite  # an edited folds.json or dataset.json is the user's: refused before rendering
            folder.protect(["folds.json", "dataset.json"], "pass --overwrite to replace it")
            _reconcile(spec, folder, jobs, prune, overwrite)
            return _build(spec, folder, jobs, settings, runner, retries, progress, prune)
        finally:
            folder.close()
    finally:
        runner.close()


# ----------------------------------------------------------------------------------------------
# What ROOT holds already: sequences the spec no longer names, or that another config or renderer wrote
# ----------------------------------------------------------------------------------------------


def _sequence_folders(folder: OwnedFolder) -> list[str]:
    """The sequence folders the root manifest lists that hold something simlab render wrote (its manifest)."""
    from simlab.sequence import TOOL as RENDER_TOOL

    return sorted(n for n, e in folder.entries.items()
                  if e.get("folder") == RENDER_TOOL and (folder.path / n / MANIFEST).is_file())


def _previous_sequences(folder: OwnedFolder) -> dict[str, dict]:
    """The sequence records of the dataset.json an earlier run wrote (empty: none, or changed since)."""
    if not folder.verified("dataset.json"):
        return {}
    try:
        doc = read_json(folder.path / "dataset.json")
        return {r["name"]: r for r in doc.get("sequences", []) if isinstance(r, dict) and "name" in r}
    except (OSError, ValueError, TypeError, AttributeError):
        return {}


def _first_difference(a, b, where: str = "") -> str:
    """The first dotted key where two config dicts differ, with both values."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            if a.get(k) != b.get(k):
                return _first_difference(a.get(k), b.get(k), f"{where}.{k}" if where else str(k))
    return f"{where or 'config'}: {_short(a, 30)} -> {_short(b, 30)}"


def _difference(job: SequenceJob, previous: dict | None) -> str | None:
    """Why the existing folder of ``job`` cannot be kept or resumed by this run (None: it can); a
    :class:`FolderError` when nothing may touch it (files simlab render did not write)."""
    from simlab.sequence import TOOL as RENDER_TOOL
    from simlab.sequence import with_legacy_sections

    path = Path(job.path)
    with OwnedFolder(path, RENDER_TOOL) as sub:  # the lock: a render running there is refused (FolderError)
        if sub.manifest_tool not in (None, RENDER_TOOL):
            raise FolderError(f"out: {path} was written by {sub.manifest_tool}, not {RENDER_TOOL}; move it out of the data set")
        sub.refuse_foreign("simlab renders, keeps or removes only a sequence folder holding nothing else: move them out")
        if not sub.entries:
            return None
        if not sub.verified("meta.json"):
            return "meta.json missing or changed since simlab wrote it"
        try:
            meta = read_json(path / "meta.json")
        except (OSError, ValueError):
            return "meta.json unreadable"
    if not isinstance(meta, dict):
        return "meta.json unreadable"
    want = config_json(job.cfg)
    saved = with_legacy_sections(meta.get("config"))
    if saved != want:
        return f"another config ({_first_difference(saved, want)})"
    have = meta.get("versions") if isinstance(meta.get("versions"), dict) else {}
    diff = [k for k, v in job.renderer if have.get(k) != v]
    if diff:
        return (f"rendered with {', '.join(f'{k} {have.get(k)}' for k in diff)}, this run renders with "
                f"{', '.join(f'{k} {dict(job.renderer)[k]}' for k in diff)}")
    if previous is not None and "drjit_threads" in previous and previous["drjit_threads"] != job.pinned_threads:
        n = previous["drjit_threads"]
        return (f"rendered with {n} drjit thread{'' if n == 1 else 's'} (spp {job.cfg.render.spp}: its bytes depend on "
                f"the count), this run uses {job.pinned_threads} (--threads {n} keeps it)")
    return None


def _removal_problem(folder: OwnedFolder, name: str) -> str | None:
    """Why the sequence folder ``name`` cannot be removed by its manifest (files simlab did not write, or changed)."""
    from simlab.sequence import TOOL as RENDER_TOOL

    path = folder.path / name
    with OwnedFolder(path, RENDER_TOOL) as sub:
        foreign = sub.foreign()
        if foreign:
            return f"{name}/ holds files simlab render did not write ({', '.join(foreign[:3])}); move them out first"
        changed = [n for n, e in sub.entries.items() if "folder" not in e and (path / n).exists() and not sub.verified(n)]
        if changed:
            return f"{name}/{sorted(changed)[0]} changed since simlab wrote it; move or delete it by hand first"
    sheet = f"contact_sheets/{name}.png"
    if (folder.path / sheet).exists() and not folder.verified(sheet):
        return f"{sheet} changed since simlab wrote it; move or delete it by hand first"
    return None


def _remove_sequence(folder: OwnedFolder, name: str) -> None:
    """Remove a sequence folder by its own manifest (:meth:`OwnedFolder.remove_owned`: only files simlab render
    wrote), then the folder itself once nothing but that manifest is left, and its contact sheet."""
    from simlab.sequence import TOOL as RENDER_TOOL

    path = folder.path / name
    with OwnedFolder(path, RENDER_TOOL) as sub:
        sub.remove_owned()
    if path.is_dir() and [p.name for p in path.iterdir()] in ([], [MANIFEST]):
        (path / MANIFEST).unlink(missing_ok=True)  # every file it listed is gone
        path.rmdir()
    sheet = f"contact_sheets/{name}.png"
    if folder.verified(sheet):
        (folder.path / sheet).unlink()  # the root manifest's record stays, for a file no longer there


def _remove_sequences(folder: OwnedFolder, names: list[str]) -> None:
    problems = [p for p in (_removal_problem(folder, n) for n in names) if p]
    if problems:
        raise FolderError(f"out: {folder.path}: {problems[0]}" + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else "")
                          + "; nothing was removed")
    for name in names:
        _remove_sequence(folder, name)


def _listing(names, n: int = 3) -> str:
    return ", ".join(names[:n]) + (f" and {len(names) - n} more" if len(names) > n else "")


def _reconcile(spec: DatasetSpec, folder: OwnedFolder, jobs: list[SequenceJob], prune: bool, overwrite: bool) -> None:
    """Before anything is written: refuse (one line) sequence folders the spec no longer names (unless
    ``prune``) and folders of its sequences that this run cannot keep or resume (unless ``overwrite``);
    with those options, remove them (only files simlab wrote)."""
    candidates: dict[str, tuple[SequenceJob, int]] = {}  # every name a slot can take: its seed + k W, k <= MAX_REPLACEMENTS
    for job in jobs:
        for k in range(MAX_REPLACEMENTS + 1):
            candidates.setdefault(sequence_name(job.preset, job.slot_seed + k * spec.seed_stride, job.variant), (job, k))
    present = _sequence_folders(folder)
    stale = [n for n in present if n not in candidates]
    previous = _previous_sequences(folder)
    changed = []
    for name in present:
        if name not in candidates:
            continue
        job, k = candidates[name]
        for _ in range(k):
            job = replacement(spec, job, folder.path)
        why = _difference(job, previous.get(name))
        if why:
            changed.append((name, why))
    problems = []
    if stale and not prune:
        problems.append(f"holds {len(stale)} sequence{'s' if len(stale) > 1 else ''} the spec does not name "
                        f"({_listing(stale)}); pass --prune to remove {'them' if len(stale) > 1 else 'it'} (only files "
                        "simlab wrote)")
    if changed and not overwrite:
        shown = "; ".join(f"{n}: {why}" for n, why in changed[:2]) + (f"; and {len(changed) - 2} more" if len(changed) > 2 else "")
        problems.append(f"holds {len(changed)} sequence{'s' if len(changed) > 1 else ''} this run would not keep or resume "
                        f"({shown}); pass --overwrite to render {'them' if len(changed) > 1 else 'it'} again (only files "
                        "simlab wrote are replaced)")
    if problems:
        raise DatasetError(f"out: {folder.path} " + ", and ".join(problems) + "; or choose another folder")
    _remove_sequences(folder, (stale if prune else []) + ([n for n, _ in changed] if overwrite else []))


def _rendered_by(path: Path) -> dict | None:
    """simlab, Mitsuba and drjit versions and the variant from a sequence's meta.json (None: unreadable)."""
    try:
        v = read_json(Path(path) / "meta.json").get("versions", {})
    except (OSError, ValueError, AttributeError):
        return None
    return {k: v.get(k) for k in ("simlab", "mitsuba", "drjit", "variant")} if isinstance(v, dict) else None


def _sweep_json(variant) -> dict:
    """A sweep value as dataset.json writes it (tuples as lists)."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in variant}


def _build(spec: DatasetSpec, folder: OwnedFolder, jobs: list[SequenceJob], settings: _RunSettings, runner, retries: int,
           progress: bool, prune: bool) -> DatasetResult:
    """Render ``jobs`` into the open data set ``folder`` on ``runner`` (a serial, pool or Ray runner),
    then write the contact sheets and the final folds.json and dataset.json; see :func:`build_dataset`."""
    run = _DatasetRun(spec, folder, jobs, settings)
    run.start()
    stopped = run.render(runner, retries, progress)
    wall = time.perf_counter() - settings.t_start
    leftover = run.finish(wall, prune)
    run.raise_unless_complete(stopped, leftover)
    return run.result(wall)


class _DatasetRun:
    """One run of :func:`build_dataset` in its open data set folder: per slot of the spec (preset, seed,
    sweep value, in spec order) the sequence that fills it after replacements, the records dataset.json
    lists, and the jobs still to render."""

    def __init__(self, spec: DatasetSpec, folder: OwnedFolder, jobs: list[SequenceJob], settings: _RunSettings):
        from simlab.sequence import TOOL as RENDER_TOOL

        for job in jobs:
            folder.own_subfolder(job.name, RENDER_TOOL)
        self.spec, self.folder, self.root, self.jobs, self.settings = spec, folder, folder.path, jobs, settings
        self.records: dict[str, dict] = {}  # sequence name -> its record in dataset.json
        self.order = [(j.preset_index, j.slot_seed, j.variant) for j in jobs]  # the slots of the spec, in spec order
        self.current: dict[tuple, SequenceJob] = dict(zip(self.order, jobs))  # slot -> the sequence that fills it
        self.replaced: list[dict] = []  # dataset.json's "unplannable"
        self.unplannable: dict[tuple[int, int], str] = {}  # (preset index, seed) -> why it cannot be planned
        self.spec_sha = hashlib.sha256(json.dumps(spec.to_dict(), sort_keys=True).encode()).hexdigest()
        self.extra_run: dict = {}
        self.todo: deque[SequenceJob] = deque()
        self.kept_names: set[str] = set()
        self.attempts: dict[str, int] = {}
        self.errors: dict[str, str] = {}  # the error of a failed attempt that was retried
        self.failed: list[str] = []
        self.interrupted: str | None = None
        self.stopping = False
        self.bar: _Progress | None = None
        self.revision: str | None = None

    # -- the records ---------------------------------------------------------------------------

    def record(self, job: SequenceJob, status: str, run: dict | None = None, error: str | None = None) -> None:
        """Set ``job``'s record in dataset.json: ``status`` ('complete', 'pending', 'failed', 'interrupted'),
        what this run did with it (``run``) and its last error."""
        rec = {"name": job.name, "preset": job.preset, "view_type": job.view_type, "seed": job.seed, "split": job.split,
               "sweep": _sweep_json(job.variant), "replaces": list(job.replaces), "n_frames": job.n_frames,
               "status": status, "drjit_threads": job.pinned_threads,
               "rendered_by": _rendered_by(Path(job.path)) if status == "complete" else None}
        if error:
            rec["error"] = error
        rec["run"] = run or {}
        self.records[job.name] = rec

    def _keep_if_complete(self, job: SequenceJob) -> bool:
        """Record ``job`` complete and kept when its folder already holds it, verified (True), else pending."""
        if not sequence_problems(Path(job.path), config_json(job.cfg)):
            self.kept_names.add(job.name)
            self.record(job, "complete", {"attempts": 0, "kept": "complete and verified before this run"})
            return True
        self.record(job, "pending")
        return False

    def sequences(self) -> list[dict]:
        """The records of the sequences filling the spec's slots, in spec order."""
        return [self.records[self.current[k].name] for k in self.order]

    def write_meta(self, final: bool, wall: float | None = None) -> None:
        """folds.json (when its text changed), then dataset.json."""
        seqs = self.sequences()
        doc = self._document(seqs, final, wall)
        # folds.json first, from the same records: the two never name different sequences or splits
        folds = folds_dict([r["name"] for r in seqs if r["split"] == "train"], [r["name"] for r in seqs if r["split"] == "test"])
        folds["written_by"] = f"{TOOL} {_versions(self.settings.variant)['simlab']}"
        text = json.dumps(folds, indent=2) + "\n"
        if not (self.folder.verified("folds.json") and (self.root / "folds.json").read_text() == text):
            self.folder.write_text("folds.json", text)
        self.folder.write_text("dataset.json", json.dumps(doc, indent=2) + "\n")

    def _document(self, seqs: list[dict], final: bool, wall: float | None) -> dict:
        """dataset.json's content for the records ``seqs``."""
        spec = self.spec
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": spec.name,
            "complete": all(r["status"] == "complete" for r in seqs),
            "spec_file": {"name": Path(spec.source).name if spec.source else None, "sha256": spec.sha256},
            "spec_sha256": self.spec_sha,
            "spec": spec.to_dict(),
            "counts": {"sequences": len(seqs), "train": sum(r["split"] == "train" for r in seqs),
                       "test": sum(r["split"] == "test" for r in seqs),
                       "frames": sum(r["n_frames"] for r in seqs),
                       "by_status": {s: sum(r["status"] == s for r in seqs) for s in sorted({r["status"] for r in seqs})}},
            "files": {"folds": "folds.json", "contact_sheets": "contact_sheets/<name>.png", "sequence": "<name>/ (C3VD layout)"},
            "sequences": seqs,
            "unplannable": self.replaced,
            "versions": _versions(self.settings.variant),
            "run": self._run_entry(seqs, final, wall),
        }

    def _run_entry(self, seqs: list[dict], final: bool, wall: float | None) -> dict:
        """dataset.json's ``run``: how this run rendered, and how much (``wall``: its wall time so far, s)."""
        s = self.settings
        n_rendered = sum(1 for r in seqs if r["run"].get("attempts"))
        frames = sum(r["run"].get("frames_rendered", 0) for r in seqs)
        return {"mode": s.mode, "workers": s.workers, "threads_per_worker": s.threads, "gpus_per_task": s.gpus,
                "ray_address": s.ray, "ray_version": _ray_version() if s.mode == "ray" else None,
                "git_revision": self.revision, "host": platform.node(), "root": str(self.root),
                "spec_path": self.spec.source, "started": s.started, "final": final,
                "wall_s": round(wall, 3) if wall is not None else None,
                "sequences_rendered": n_rendered, "frames_rendered": frames,
                "sequences_per_hour": round(3600 * n_rendered / wall, 2) if wall and n_rendered else None,
                **self.extra_run}

    # -- rendering -----------------------------------------------------------------------------

    def start(self) -> None:
        """Record every sequence kept (complete and verified already) or pending, then write folds.json and
        dataset.json."""
        from simlab.sequence import git_revision

        for job in self.jobs:
            if not self._keep_if_complete(job):
                self.todo.append(job)
        self.revision = git_revision()
        self.write_meta(False)

    def render(self, runner, retries: int, progress: bool) -> bool:
        """Run the pending jobs on ``runner`` until none is left, or until a stop (Ctrl-C, SIGTERM, a job
        interrupted) lets the running ones end; True when the run stopped. Closes ``runner``."""
        n_total_frames = sum(j.n_frames for j in self.jobs)
        done_frames = sum(j.n_frames for j in self.jobs if j.name in self.kept_names)
        self.bar = _Progress(n_total_frames, done_frames, len(self.jobs), len(self.kept_names), progress)
        try:
            with _Stop() as stop:
                while self.todo or runner.busy:
                    if stop.requested and not self.stopping:
                        self.stopping = True
                        runner.stop(stop.signum)
                    self._submit(runner)
                    for job, res in runner.poll(0.25):
                        self._take(job, res, retries, stop)
                    if self.settings.mode == "serial" and stop.requested:
                        self.stopping = True
                    if self.stopping and not runner.busy:
                        break
                return stop.requested or self.stopping
        finally:
            self.bar.close()
            runner.close()

    def _submit(self, runner) -> None:
        """Hand pending jobs to ``runner`` while it has room and the run is not stopping."""
        while self.todo and not self.stopping and runner.has_capacity():
            job = self.todo.popleft()
            key = (job.preset_index, job.seed)
            if key in self.unplannable:  # another sweep value of this colon found it cannot be planned
                self._replace(job, self.unplannable[key])
                continue
            self.attempts[job.name] = self.attempts.get(job.name, 0) + 1
            self.bar.watch(job)
            runner.submit(job)

    def _take(self, job: SequenceJob, res: dict, retries: int, stop: _Stop) -> None:
        """Record what a job's attempt returned (:func:`run_job`): complete; unplannable (its slot goes to a
        replacement seed); interrupted (the run stops); crashed (retried first while attempts <= 1 +
        ``retries`` and no stop is asked); else failed, or interrupted when stopping."""
        status = res.get("status")
        run = {"attempts": self.attempts.get(job.name, 0), "worker": res.get("worker"), "threads": job.threads}
        if job.name in self.errors:
            run["last_error"] = self.errors[job.name]
        if status == "complete":
            run.update(frames_rendered=res["frames_rendered"], frames_resumed=res["frames_resumed"], timing_s=res["timing_s"])
            self.record(job, "complete", run)
            self.bar.finish(job, True)
            self.write_meta(False)
        elif status == "unplannable":
            self.bar.finish(job, False)
            self.unplannable[(job.preset_index, job.seed)] = res["error"]
            self._replace(job, res["error"], front=True)
        elif status == "interrupted":
            self.bar.finish(job, False)
            self.record(job, "interrupted", run, res.get("error"))
            self.interrupted = res.get("error")
            self.stopping = True
        elif res.get("retry") and self.attempts.get(job.name, 0) <= retries and not self.stopping and not stop.requested:
            self.bar.finish(job, False)
            self.errors[job.name] = run["last_error"] = res.get("error")
            self.record(job, "pending", run)
            self.todo.appendleft(job)  # the retry resumes per frame
        else:
            self.bar.finish(job, False)
            if self.stopping or stop.requested:
                self.record(job, "interrupted", run, res.get("error"))
            else:
                self.record(job, "failed", run, res.get("error"))
                self.failed.append(job.name)

    def _replace(self, job: SequenceJob, reason: str, front: bool = False) -> None:
        """``job``'s seed cannot be planned: put the job of its replacement seed in its slot (first in the
        queue when ``front``)."""
        from simlab.sequence import TOOL as RENDER_TOOL

        slot = (job.preset_index, job.slot_seed, job.variant)
        self.records.pop(job.name, None)
        nxt = replacement(self.spec, job, self.root)
        self.replaced.append({"preset": job.preset, "seed": job.seed, "split": job.split, "sweep": _sweep_json(job.variant),
                              "replaced_by": nxt.seed if nxt else None, "reason": reason})
        self.replaced.sort(key=lambda e: (e["preset"], e["seed"], json.dumps(e["sweep"])))
        if nxt is None:
            self.current[slot] = job
            self.record(job, "failed", {"attempts": 0}, f"seed {job.slot_seed} and its {MAX_REPLACEMENTS} replacements "
                                                        f"cannot be planned (last: {reason})")
            self.failed.append(job.name)
            self.bar.finish(job, False)
            return
        self.current[slot] = nxt
        self.folder.own_subfolder(nxt.name, RENDER_TOOL)
        self.bar.add(nxt.n_frames - job.n_frames)
        if self._keep_if_complete(nxt):
            self.bar.finish(nxt, True)
        else:
            (self.todo.appendleft if front else self.todo.append)(nxt)

    # -- the end -------------------------------------------------------------------------------

    def finish(self, wall: float, prune: bool) -> list[str]:
        """Remove (``prune``) the sequence folders of the spec's slots that another choice of seed left (only
        after a change in planning), write the contact sheets and the final dataset.json (``wall``: s);
        returns the leftover folders not removed."""
        names = {r["name"] for r in self.sequences()}
        leftover = [n for n in _sequence_folders(self.folder) if n not in names]
        if leftover and prune:
            _remove_sequences(self.folder, leftover)
            leftover = []
        self._write_contact_sheets()
        self.write_meta(True, wall)
        return leftover

    def _write_contact_sheets(self) -> None:
        """The contact sheet of every complete sequence, in spec order (a kept one's verified sheet stays)."""
        t_sheets = time.perf_counter()
        for r in self.sequences():
            if r["status"] != "complete":
                continue
            name = f"contact_sheets/{r['name']}.png"
            if r["name"] in self.kept_names and self.folder.verified(name):
                continue
            data = contact_sheet(self.root / r["name"])
            if not (self.folder.verified(name) and (self.root / name).read_bytes() == data):
                self.folder.write_bytes(name, data)
        self.extra_run["contact_sheets_s"] = round(time.perf_counter() - t_sheets, 3)

    def raise_unless_complete(self, stopped: bool, leftover: list[str]) -> None:
        """:class:`Interrupted` when the run stopped; :class:`DatasetError` when a sequence is not complete,
        or ``leftover`` sequence folders stay."""
        root, seqs = self.root, self.sequences()
        complete = [r for r in seqs if r["status"] == "complete"]
        if stopped or self.interrupted:
            raise Interrupted(f"{root}: stopped with {len(complete)} of {len(seqs)} sequences complete (each frame written "
                              "completely); run the same command again to render the rest")
        if self.failed or len(complete) != len(seqs):
            bad = [r for r in seqs if r["status"] != "complete"]
            shown = "; ".join(f"{r['name']}: {r.get('error', r['status'])}" for r in bad[:3])
            more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
            raise DatasetError(f"{len(bad)} of {len(seqs)} sequences failed ({shown}{more}); {root / 'dataset.json'} lists "
                               "them; run the command again to retry")
        if leftover:
            raise DatasetError(f"out: {root} holds {len(leftover)} sequence folder{'s' if len(leftover) > 1 else ''} the spec "
                               f"no longer chose ({_listing(leftover)}); pass --prune to remove them (only files simlab wrote)")

    def result(self, wall: float) -> DatasetResult:
        seqs = self.sequences()
        return DatasetResult(str(self.root), tuple(r["name"] for r in seqs),
                             tuple(sorted(r["name"] for r in seqs if r["split"] == "train")),
                             tuple(sorted(r["name"] for r in seqs if r["split"] == "test")),
                             sum(1 for r in seqs if r["run"].get("attempts")),
                             sum(1 for r in seqs if r["name"] in self.kept_names),
                             sum(r["run"].get("frames_rendered", 0) for r in seqs), tuple(self.replaced), wall,
                             self.settings.mode)


# ----------------------------------------------------------------------------------------------
# Checking a data set
# ----------------------------------------------------------------------------------------------


def verify_dataset(root: str | Path) -> list[str]:
    """Problems of a data set written by :func:`build_dataset` (empty list: none): dataset.json,
    folds.json and the contact sheets match the root manifest, dataset.json says complete, every
    sequence verifies (:func:`sequence_problems`), no sequence folder is left that dataset.json does not
    list, and train and test seeds are disjoint per view type."""
    root = Path(root)
    problems = []
    with OwnedFolder(root, TOOL) as folder:
        if folder.manifest_tool != TOOL:
            return [f"{root}: not a simlab dataset folder"]
        problems += [f"{name}: not written by {TOOL}" for name in folder.foreign()]
        listed = set()
        for name in ("dataset.json", "folds.json"):
            if not folder.verified(name):
                problems.append(f"{name} missing or changed")
        if problems:
            return problems
        doc = read_json(root / "dataset.json")
        folds = read_json(root / "folds.json")
        if not doc.get("complete"):
            problems.append("dataset.json: not complete")
        for r in doc["sequences"]:
            listed.add(r["name"])
            problems += [f"{r['name']}: {p}" for p in sequence_problems(root / r["name"])]
            if not folder.verified(f"contact_sheets/{r['name']}.png"):
                problems.append(f"contact_sheets/{r['name']}.png missing or changed")
        problems += [f"{name}: a sequence folder dataset.json does not list (rerun with --prune)"
                     for name in _sequence_folders(folder) if name not in listed]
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
