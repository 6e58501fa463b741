"""The light field of the scope's spot light (Lichy et al.'s near-field model, one light).

For the back-projected point ``X = D K^-1 p`` and the light at ``O`` (the camera centre, or
``light_offset`` in the camera frame) pointing along the optical axis ``z``:

* ``F = (O - X) / |O - X|``: unit direction from the surface to the light, ``(B, 3, H, W)``;
* ``A = profile(cos theta) / |O - X|^2`` with ``cos theta = -F . z``, ``(B, 1, H, W)``;
  ``profile`` is ``cos^mu`` (the paper's model) or ``exp(-mu (1 - cos theta))``.

A Lambertian surface of albedo ``rho`` under a light of radiant intensity ``I0`` then has radiance
``I0 rho / pi * A * max(0, N . F)`` (:func:`lambertian_shading`).

The offset: the light sits at ``O = light_offset`` (mm, camera frame) and points along the camera's
``+z`` (translated, never tilted: simlab's ``light.offset_mm`` means the same). A co-located light
(``O = 0``) gives ``F`` independent of the depth's scale and ``A`` up to one global factor, so NR needs
no metric depth; an offset light does: ``O`` is compared with the depth in mm, so the depth's absolute
scale matters (NR reads it from its initial depth, or ``flat_depth`` for the flat init).

:class:`LightModel` is the light NR assumes, with where it came from: assumed, read from
``simlab calibrate``'s ``calibration.json`` (:func:`read_calibration`), or from the sequences'
``meta.json`` (:func:`sequence_light`, :func:`common_light`). colonorm parses those files itself.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from colonorm.geometry import backproject, check_depth, check_intrinsics, check_tensor
from colonorm.layout.codecs import loads_json
from colonorm.layout import LIGHT_PROFILES as PROFILES  # the profiles meta.json's light.profile names


def _check_mu(mu) -> None:
    m = mu.detach() if isinstance(mu, torch.Tensor) else torch.tensor(float(mu))
    if not torch.isfinite(m).all() or (m < 0).any():
        raise ValueError(f"mu: expected a finite angular attenuation >= 0, got {m.tolist()}")


def angular_profile(cos_theta: torch.Tensor, mu, profile: str = "cos") -> torch.Tensor:
    """Relative intensity of the spot light at ``cos theta`` from its axis (1 on the axis, 0 behind)."""
    if profile not in PROFILES:
        raise ValueError(f"profile: expected one of {PROFILES}, got {profile!r}")
    _check_mu(mu)
    c = cos_theta.clamp(min=0.0)
    if profile == "cos":
        # cos^mu written as exp(mu log cos) so that mu can be a tensor (mu = 0: uniform over the front).
        safe = torch.where(c > 0, c, torch.ones_like(c))
        return torch.where(c > 0, torch.exp(mu * torch.log(safe)), torch.zeros_like(c))
    return torch.where(cos_theta > 0, torch.exp(-mu * (1.0 - c)), torch.zeros_like(c))


def light_field(depth: torch.Tensor, K: torch.Tensor, mu, light_offset=None, profile: str = "cos") -> tuple[torch.Tensor, torch.Tensor]:
    """``F`` ``(B, 3, H, W)`` and ``A`` ``(B, 1, H, W)`` for depth ``(B, 1, H, W)`` in mm.

    ``mu`` is a float or a tensor broadcastable to ``(B, 1, 1, 1)``; ``light_offset`` is the light's
    position in the camera frame, ``(3,)`` or ``(B, 3)`` mm (default: the camera centre).
    """
    check_depth("depth", depth)
    check_intrinsics(K, depth)
    X = backproject(depth, K)
    if light_offset is not None:
        O = torch.as_tensor(light_offset, dtype=depth.dtype, device=depth.device).reshape(-1, 3, 1, 1)
        L = O - X
    else:
        L = -X
    dist2 = (L * L).sum(1, keepdim=True)
    Fdir = L * torch.rsqrt(dist2)
    cos_theta = -Fdir[:, 2:3]
    A = angular_profile(cos_theta, mu, profile) / dist2
    return Fdir, A


def lambertian_shading(normals: torch.Tensor, Fdir: torch.Tensor, A: torch.Tensor, albedo=1.0, intensity=1.0) -> torch.Tensor:
    """Radiance ``I0 rho / pi * A * max(0, N . F)`` of a Lambertian surface, ``(B, C, H, W)``
    (C = channels of ``albedo``, 1 for a scalar)."""
    check_tensor("normals", normals, channels=3)
    check_tensor("F", Fdir, channels=3)
    check_tensor("A", A, channels=1)
    cos_i = (normals * Fdir).sum(1, keepdim=True).clamp(min=0.0)
    return intensity * albedo / math.pi * A * cos_i


# ----------------------------------------------------------------------------------------------
# The light model NR assumes, and where it comes from
# ----------------------------------------------------------------------------------------------


class LightModelError(ValueError):
    """A light description (calibration.json, a sequence's meta.json light, a saved record) that cannot be used."""


def _finite_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


FLOAT32_MAX = 3.4028234663852886e38
"""The largest mu, intensity or offset coordinate a light can have: the light field is computed in float32."""


def _too_large(key: str, v, where: str) -> None:
    if _finite_number(v) and abs(v) > FLOAT32_MAX:
        raise LightModelError(f"{where}: {key}: expected at most {FLOAT32_MAX:.3g} (the light field is computed in float32), got {v!r}")


@dataclass(frozen=True)
class LightModel:
    """The scope's spot light as NR's light field assumes it (see the module docstring).

    ``mu``, ``profile`` and ``offset_mm`` shape ``F`` and ``A``; ``intensity`` is recorded only: NR
    divides each image by its masked mean, so its inputs do not depend on the intensity.
    """

    mu: float = 2.0
    """Angular attenuation exponent (>= 0)."""
    profile: str = "cos"
    """Angular profile: 'cos' (cos^mu) or 'exp' (exp(-mu (1 - cos theta)))."""
    offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Light position in the camera frame, mm (pointing along +z); (0, 0, 0) = co-located."""
    intensity: float | None = None
    """Radiant intensity on the axis when known (image units x mm^2 / sr); not used by NR."""
    source: str = "assumed"
    """Where the values come from: 'assumed', 'calibration PATH', 'sequence meta.json (...)', ..."""

    def __post_init__(self):
        where = f"light ({self.source})"
        if not (_finite_number(self.mu) and self.mu >= 0):
            raise LightModelError(f"{where}: mu: expected a finite angular attenuation >= 0, got {self.mu!r}")
        _too_large("mu", self.mu, where)
        if self.profile not in PROFILES:
            raise LightModelError(f"{where}: profile: expected one of {PROFILES}, got {self.profile!r}")
        off = tuple(self.offset_mm) if isinstance(self.offset_mm, (list, tuple)) else None
        if off is None or len(off) != 3 or not all(_finite_number(c) for c in off):
            raise LightModelError(f"{where}: offset_mm: expected 3 finite numbers (mm), got {self.offset_mm!r}")
        for c in off:
            _too_large("offset_mm", c, where)
        object.__setattr__(self, "offset_mm", tuple(float(c) for c in off))
        if self.intensity is not None and not (_finite_number(self.intensity) and self.intensity > 0):
            raise LightModelError(f"{where}: intensity: expected a finite intensity > 0 or None, got {self.intensity!r}")
        if not isinstance(self.source, str) or not self.source:
            raise LightModelError(f"light: source: expected a description, got {self.source!r}")

    @property
    def co_located(self) -> bool:
        """Whether the light sits at the camera centre."""
        return all(c == 0.0 for c in self.offset_mm)

    @property
    def light_offset(self) -> tuple[float, float, float] | None:
        """The offset as :class:`colonorm.models.refine.RefineConfig` holds it (None when co-located)."""
        return None if self.co_located else self.offset_mm

    def same_field(self, other: "LightModel") -> bool:
        """Whether two models give the same light field (mu, profile, offset; intensity and source aside)."""
        return (math.isclose(self.mu, other.mu, rel_tol=1e-9, abs_tol=1e-12) and self.profile == other.profile
                and all(math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12) for a, b in zip(self.offset_mm, other.offset_mm)))

    def describe(self) -> str:
        """One line: ``mu 2, profile cos, co-located (assumed)``."""
        where = "co-located" if self.co_located else "offset (" + ", ".join(f"{c:g}" for c in self.offset_mm) + ") mm"
        return f"mu {self.mu:g}, profile {self.profile}, {where} ({self.source})"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["offset_mm"] = list(self.offset_mm)
        return d

    @classmethod
    def from_dict(cls, d, where: str) -> "LightModel":
        """The model saved by :meth:`to_dict`; :class:`LightModelError` naming ``where`` when it is not one."""
        if not isinstance(d, dict) or "mu" not in d:
            raise LightModelError(f"{where}: expected a light record with mu, profile, offset_mm, intensity, source; got {d!r:.120}")
        unknown = sorted(set(d) - {"mu", "profile", "offset_mm", "intensity", "source"})
        if unknown:
            raise LightModelError(f"{where}: unknown light record fields {unknown}")
        try:
            return cls(**d)
        except (LightModelError, TypeError) as e:
            raise LightModelError(f"{where}: {e}") from None

    @classmethod
    def of(cls, cfg, source: str = "assumed", intensity: float | None = None) -> "LightModel":
        """The light of a config holding ``mu``, ``profile`` and ``light_offset`` (a RefineConfig)."""
        off = getattr(cfg, "light_offset", None)
        return cls(mu=float(cfg.mu), profile=cfg.profile, offset_mm=tuple(off) if off is not None else (0.0, 0.0, 0.0),
                   intensity=intensity, source=source)


def _field(data: dict, key: str, path, expected: str, ok) -> object:
    if key not in data:
        raise LightModelError(f"light: {path}: no {key!r} entry (expected calibration.json of simlab calibrate)")
    v = data[key]
    if not ok(v):
        raise LightModelError(f"light: {path}: {key}: expected {expected}, got {v!r:.80}")
    return v


def read_calibration(path: str | Path) -> LightModel:
    """The light in ``simlab calibrate``'s ``calibration.json``: its fitted ``mu`` and ``intensity``.

    The fit renders with the sequence's own profile and offset; the file records the profile under
    ``source.true_light.profile`` when the sequence had a light (or as a top-level ``profile``), and no
    offset (a top-level or ``true_light`` ``offset_mm`` is read when present). Fields the file does not
    record take the defaults ('cos', co-located); :func:`calibration_fields` says which ones it gave.
    ``path`` may be the calibration's output folder. Every problem is one :class:`LightModelError`
    line naming the file.
    """
    return _read_calibration(Path(path))[0]


def calibration_fields(path: str | Path) -> tuple[LightModel, set[str]]:
    """:func:`read_calibration` and the set of light-field fields the file itself gave (``mu`` always;
    ``profile``, ``offset_mm`` when recorded)."""
    return _read_calibration(Path(path))


def _read_calibration(p: Path) -> tuple[LightModel, set[str]]:
    if p.is_dir() and (p / "calibration.json").is_file():
        p = p / "calibration.json"
    if p.is_dir():
        raise LightModelError(f"light: {p} is a folder without a calibration.json (expected calibration.json of simlab calibrate, "
                              "its output folder, 'sequence' or 'assumed')")
    if not p.is_file():
        raise LightModelError(f"light: {p} does not exist (expected calibration.json of simlab calibrate, 'sequence' or 'assumed')")
    try:
        data = loads_json(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise LightModelError(f"light: {p} is not a readable JSON file ({first[:120]})") from None
    if not isinstance(data, dict):
        raise LightModelError(f"light: {p}: expected a JSON object (calibration.json of simlab calibrate), got {type(data).__name__}")
    mu = _field(data, "mu", p, "a finite number >= 0", lambda v: _finite_number(v) and v >= 0)
    intensity = _field(data, "intensity", p, "a finite number > 0", lambda v: _finite_number(v) and v > 0)
    _too_large("mu", mu, f"light: {p}")
    _too_large("intensity", intensity, f"light: {p}")
    source = data.get("source", {})
    if not isinstance(source, dict):
        raise LightModelError(f"light: {p}: source: expected an object, got {source!r:.80}")
    truth = source.get("true_light") or {}
    if not isinstance(truth, dict):
        raise LightModelError(f"light: {p}: source.true_light: expected an object, got {truth!r:.80}")
    given = {"mu"}
    profile = data["profile"] if "profile" in data else truth.get("profile")
    if profile is not None:
        if profile not in PROFILES:
            key = "profile" if "profile" in data else "source.true_light.profile"
            raise LightModelError(f"light: {p}: {key}: expected one of {PROFILES}, got {profile!r:.80}")
        given.add("profile")
    offset = data["offset_mm"] if "offset_mm" in data else truth.get("offset_mm")
    if offset is not None:
        if not (isinstance(offset, list) and len(offset) == 3 and all(_finite_number(c) for c in offset)):
            raise LightModelError(f"light: {p}: offset_mm: expected 3 finite numbers (mm), got {offset!r:.80}")
        for c in offset:
            _too_large("offset_mm", c, f"light: {p}")
        given.add("offset_mm")
    model = LightModel(mu=float(mu), profile=profile or "cos", offset_mm=tuple(offset) if offset is not None else (0.0, 0.0, 0.0),
                       intensity=float(intensity), source=f"calibration {p}")
    return model, given


def sequence_light(light, name: str) -> LightModel:
    """The light of one sequence from its ``meta.json`` ``light`` entry (simlab writes profile, mu,
    intensity, offset_mm); :class:`LightModelError` naming the sequence when it is missing or malformed."""
    where = f"light: sequence {name}"
    if light is None:
        raise LightModelError(f"{where} records no light (no meta.json light entry, as in real C3VD); pass --light "
                              "CALIBRATION.json or --light assumed")
    if not isinstance(light, dict):
        raise LightModelError(f"{where}: meta.json light: expected an object, got {light!r:.80}")
    if "mu" not in light:
        raise LightModelError(f"{where}: meta.json light has no 'mu'")
    mu = light["mu"]
    if not (_finite_number(mu) and mu >= 0):
        raise LightModelError(f"{where}: meta.json light.mu: expected a finite number >= 0, got {mu!r:.80}")
    profile = light.get("profile", "cos")
    if profile not in PROFILES:
        raise LightModelError(f"{where}: meta.json light.profile: expected one of {PROFILES}, got {profile!r:.80}")
    offset = light.get("offset_mm", [0.0, 0.0, 0.0])
    if not (isinstance(offset, (list, tuple)) and len(offset) == 3 and all(_finite_number(c) for c in offset)):
        raise LightModelError(f"{where}: meta.json light.offset_mm: expected 3 finite numbers (mm), got {offset!r:.80}")
    intensity = light.get("intensity")
    if intensity is not None and not (_finite_number(intensity) and intensity > 0):
        raise LightModelError(f"{where}: meta.json light.intensity: expected a finite number > 0, got {intensity!r:.80}")
    return LightModel(mu=float(mu), profile=profile, offset_mm=tuple(offset), intensity=None if intensity is None else float(intensity),
                      source=f"sequence {name} meta.json")


def common_light(sources) -> LightModel:
    """The one light of several sequences (objects with ``name`` and ``light``, e.g.
    :class:`colonorm.data.Sequence`); :class:`LightModelError` when one has none or they disagree on
    mu, profile or offset. Differing intensities are allowed (NR does not use them): then None."""
    sources = list(sources)
    if not sources:
        raise LightModelError("light: 'sequence' needs at least one training sequence, got none")
    lights = [(s.name, sequence_light(getattr(s, "light", None), s.name)) for s in sources]
    name0, first = lights[0]
    for name, m in lights[1:]:
        if not m.same_field(first):
            raise LightModelError(f"light: the training sequences disagree: {name0} has mu {first.mu:g}, {first.profile}, offset "
                                  f"{list(first.offset_mm)} mm but {name} has mu {m.mu:g}, {m.profile}, offset {list(m.offset_mm)} mm; "
                                  "train on sequences of one light or pass --light CALIBRATION.json")
    intensities = {m.intensity for _, m in lights}
    names = [n for n, _ in lights]
    listed = ", ".join(names[:3]) + (f", ... ({len(names)} in all)" if len(names) > 3 else "")
    return LightModel(mu=first.mu, profile=first.profile, offset_mm=first.offset_mm,
                      intensity=intensities.pop() if len(intensities) == 1 else None, source=f"sequence meta.json ({listed})")
