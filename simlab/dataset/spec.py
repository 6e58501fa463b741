"""The spec: a TOML file naming presets, seeds, sizes and sweeps, read and checked (:func:`load_spec`),
and the name and config of each sequence it names.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from colonorm.layout.codecs import read_json, to_jsonable
from colonorm.layout.seeds import LEGACY_SEED_SCHEME, SEED_SCHEME, check_scheme
from simlab.config import SPP_MAX, ConfigError, preset_names, preset_path
from simlab.validation import is_int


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
        return {
            "name": self.name,
            "presets": [dataclasses.asdict(p) for p in self.presets],
            "seeds": {"train": list(self.train_seeds), "test": list(self.test_seeds), "replacement_stride": self.seed_stride},
            "frames": self.frames,
            "resolution": to_jsonable(self.resolution),
            "spp": self.spp,
            "override": {s: {k: to_jsonable(v) for k, v in fields} for s, fields in self.override},
            "sweep": {k: to_jsonable(v) for k, v in self.sweep},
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
    from simlab.config import load_scene, override, short_transition

    cfg = spec.bases[preset_index] if spec.bases else load_scene(spec.presets[preset_index].path)
    for section, fields in spec.override:
        cfg = override(cfg, section, **dict(fields))
    own = dict(dict(spec.override).get("trajectory", ()))
    if spec.frames is not None and cfg.trajectory.kind == "transition" and "transition_frames" not in own:
        cfg = override(cfg, "trajectory", n_frames=spec.frames, transition_frames=short_transition(spec.frames))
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
