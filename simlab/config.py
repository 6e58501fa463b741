"""Scene configuration: frozen dataclasses, TOML presets, and their validation.

A preset (``scenes/*.toml``) has one table per section::

    name = "barrel"
    seed = 0
    [colon]        # simlab.colon.ColonConfig
    [material]     # MaterialConfig
    [light]        # LightConfig
    [camera]       # simlab.camera_config.CameraConfig ([camera.omni]: its omni model's calibration)
    [trajectory]   # simlab.trajectory.TrajectoryConfig
    [render]       # RenderConfig
    [fluid]        # FluidConfig (optional: pools of liquid)
    [bubbles]      # BubblesConfig (optional: bubbles on the wall)
    [mucus]        # MucusConfig (optional: a mucus film of varying strength)
    [sensor]       # SensorConfig (the camera pipeline, simlab.sensor)

Angles are in degrees in TOML (fields named ``*_deg``), lengths in millimetres. Unknown keys and bad
values raise :class:`ConfigError` with a one-line message naming ``section.field``.

The presets of ``scenes/`` form a registry by file name (:func:`presets`): :func:`load_preset` takes
such a name (``"barrel"``) or the path of any TOML preset (``"scenes/barrel.toml"``, a user's own file).
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from colonorm.layout import COLOR_ENCODINGS, LIGHT_PROFILES, QUANTIZERS  # noqa: F401  (the format's vocabularies)
from colonorm.layout.seeds import LEGACY_SEED_SCHEME, SEED_SCHEME, SEED_SCHEMES
from colonorm.layout import to_jsonable
from simlab.camera_config import CameraConfig
from simlab.colon import ColonConfig
from simlab.trajectory import TrajectoryConfig

MATERIAL_MODELS = ("mucus", "diffuse", "emissive")
DENOISERS = ("off", "oidn")
DENOISE_QUALITIES = ("high", "balanced", "fast")
NORMAL_KINDS = ("shading", "face")
NO_HIT_NORMALS = ("zero-vector", "c3vd")


class ConfigError(ValueError):
    """A configuration value or key is wrong; the message names ``section.field``."""


SPP_MAX = 2**32 - 1
"""The most samples per pixel Mitsuba's sampler takes (its sample count is an unsigned 32-bit integer)."""


def _check(cond: bool, name: str, expected: str, got) -> None:
    if not cond:
        raise ValueError(f"{name}: expected {expected}, got {got!r}")


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


@dataclass(frozen=True)
class MaterialConfig:
    """Colon wall: pink diffuse tissue with vessels under a thin specular mucus layer."""

    model: str = "mucus"
    """'mucus' (rough dielectric coating over the diffuse tissue), 'diffuse' (Lambertian only), or
    'emissive' (the wall glows with its albedo texture and reflects nothing: view- and light-independent,
    so frames are exactly photo-consistent; for checking geometry and warping)."""
    albedo: tuple[float, float, float] = (0.78, 0.42, 0.36)
    """Linear RGB diffuse albedo of the tissue between vessels."""
    vessel_albedo: tuple[float, float, float] = (0.60, 0.16, 0.15)
    """Linear RGB albedo at the centre of a blood vessel."""
    vessel_density: float = 1.0
    """Amount of vessel texture (0 = uniform albedo, 1 = typical, up to 3)."""
    vessel_width_mm: float = 0.25
    """Half width of the larger vessels in mm."""
    texel_mm: float = 0.25
    """Size of one texel of the albedo texture in mm (the texture is at most 2048 texels a side)."""
    roughness: float = 0.12
    """GGX roughness (alpha) of the mucus layer."""
    ior: float = 1.37
    """Refractive index of the mucus layer (water-like, 1.33-1.4)."""

    def __post_init__(self):
        _check(self.model in MATERIAL_MODELS, "model", f"one of {MATERIAL_MODELS}", self.model)
        for name in ("albedo", "vessel_albedo"):
            v = getattr(self, name)
            _check(len(v) == 3 and all(_finite(c) and 0 <= c <= 1 for c in v), name, "3 values in [0, 1]", v)
        _check(_finite(self.vessel_density) and 0 <= self.vessel_density <= 3, "vessel_density", "a value in [0, 3]", self.vessel_density)
        _check(_finite(self.vessel_width_mm) and self.vessel_width_mm > 0, "vessel_width_mm", "> 0", self.vessel_width_mm)
        _check(_finite(self.texel_mm) and self.texel_mm > 0, "texel_mm", "> 0", self.texel_mm)
        _check(_finite(self.roughness) and 0.001 <= self.roughness <= 1, "roughness", "a value in [0.001, 1]", self.roughness)
        _check(_finite(self.ior) and 1.0 < self.ior < 3.0, "ior", "a value in (1, 3)", self.ior)


@dataclass(frozen=True)
class LightConfig:
    """The spot light at the scope tip, pointing along the optical axis."""

    profile: str = "cos"
    """Angular profile: 'cos' = cos(theta)^mu (the paper's model), 'exp' = exp(-mu (1 - cos theta))."""
    mu: float = 2.0
    """Angular attenuation exponent mu (>= 0)."""
    intensity: float = 400.0
    """Radiant intensity on the axis, in image units x mm^2 / sr (a white Lambertian plane at d mm
    facing the light has radiance intensity / (pi d^2))."""
    offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Position of the light in the camera frame (OpenCV axes), mm."""
    cutoff_deg: float = 85.0
    """No light beyond this angle from the axis (must be < 90: the profile is a texture in tan space)."""
    texture_size: int = 1025
    """Resolution of the profile texture (odd, so the axis falls on a texel centre)."""

    def __post_init__(self):
        _check(self.profile in LIGHT_PROFILES, "profile", f"one of {LIGHT_PROFILES}", self.profile)
        _check(_finite(self.mu) and self.mu >= 0, "mu", "a finite value >= 0", self.mu)
        _check(_finite(self.intensity) and self.intensity > 0, "intensity", "> 0", self.intensity)
        _check(len(self.offset_mm) == 3 and all(_finite(c) for c in self.offset_mm), "offset_mm", "3 finite values", self.offset_mm)
        _check(_finite(self.cutoff_deg) and 0 < self.cutoff_deg < 90, "cutoff_deg", "0 < cutoff_deg < 90", self.cutoff_deg)
        _check(isinstance(self.texture_size, int) and self.texture_size >= 17, "texture_size", "an integer >= 17", self.texture_size)


@dataclass(frozen=True)
class RenderConfig:
    """How frames are rendered and written."""

    spp: int = 16
    """Samples per pixel of the path-traced RGB image."""
    max_depth: int = 3
    """Longest light path (Mitsuba's max_depth): 2 = direct light only (no interreflections)."""
    color_encoding: str = "linear"
    """'linear' (PNG values proportional to radiance, what the light-field model predicts) or 'srgb'."""
    specular_threshold: float = 0.15
    """Ground-truth specular mask: pixels whose direct specular radiance exceeds this (image units)."""
    occlusion_range_mm: float = 100.0
    """A pixel is occluding when its ray, continued behind the surface, hits another within this depth."""
    write_workers: int = 1
    """Background threads that encode and write finished frames while the next one renders."""
    denoise: str = "off"
    """RGB denoiser: 'off' (the unbiased path-traced image) or 'oidn' (Intel Open Image Denoise on the ``spp`` render, guided by albedo and normal AOVs; needs pyoidn; the scenes/ presets use it); ground truth is never denoised."""
    denoise_quality: str = "high"
    """OIDN filter quality when denoise = 'oidn': 'high', 'balanced' (on the CPU the same as high) or 'fast'."""
    normals: Literal["shading", "face"] = "shading"
    """Ground-truth normals: 'shading' (the interpolated vertex normal, Mitsuba's ``sh_frame.n``: the normal
    the RGB image was shaded with, so the one the light-field model and NR must recover for smooth tissue;
    the default) or 'face' (the flat triangle normal, Mitsuba's ``si.n``: what C3VD's renderer wrote
    for real C3VD, piecewise constant per face; the c3vd_like preset). Either faces the camera. On the
    presets' colon meshes (edges ~0.6-0.9 mm) the two differ by a median 0.7-1.1 degrees, 95th percentile
    3.5-6.9 degrees (barrel, enface, c3vd_like at 160x128 / 270x216, 5 frames each): enough to matter for a
    normal loss, so the images' own shading normals stay the default ground truth."""
    quantize: Literal["round", "truncate"] = "round"
    """Encoding of depth and normal TIFFs: 'round' (``round(65535 x)``, error <= half a step, unbiased;
    the default) or 'truncate' (``floor(65535 x)``, what C3VD's renderer does by assigning the float to a
    uint16: biased by half a step, 0.76 um of depth; the c3vd_like preset)."""
    no_hit_normals: Literal["zero-vector", "c3vd"] = "zero-vector"
    """Normal TIFF where a ray hits nothing: 'zero-vector' (the zero vector encoded, 32768 rounded / 32767 truncated;
    the default) or 'c3vd' (C3VD's renderer's vec3(-1), 0 on all channels; the c3vd_like preset); both read as no normal."""

    def __post_init__(self):
        _check(isinstance(self.spp, int) and self.spp >= 1, "spp", "an integer >= 1", self.spp)
        _check(self.spp <= SPP_MAX, "spp", f"at most {SPP_MAX} (the sampler's range)", self.spp)
        _check(isinstance(self.max_depth, int) and (self.max_depth >= 2 or self.max_depth == -1), "max_depth", "an integer >= 2 (or -1)", self.max_depth)
        _check(self.color_encoding in COLOR_ENCODINGS, "color_encoding", f"one of {COLOR_ENCODINGS}", self.color_encoding)
        _check(_finite(self.specular_threshold) and self.specular_threshold > 0, "specular_threshold", "> 0", self.specular_threshold)
        _check(_finite(self.occlusion_range_mm) and self.occlusion_range_mm > 0, "occlusion_range_mm", "> 0", self.occlusion_range_mm)
        _check(isinstance(self.write_workers, int) and self.write_workers >= 0, "write_workers", "an integer >= 0", self.write_workers)
        _check(self.denoise in DENOISERS, "denoise", f"one of {DENOISERS}", self.denoise)
        _check(self.denoise_quality in DENOISE_QUALITIES, "denoise_quality", f"one of {DENOISE_QUALITIES}", self.denoise_quality)
        _check(self.normals in NORMAL_KINDS, "normals", f"one of {NORMAL_KINDS}", self.normals)
        _check(self.quantize in QUANTIZERS, "quantize", f"one of {QUANTIZERS}", self.quantize)
        _check(self.no_hit_normals in NO_HIT_NORMALS, "no_hit_normals", f"one of {NO_HIT_NORMALS}", self.no_hit_normals)


FLUID_MODELS = ("glossy", "dielectric")
BUBBLE_MODELS = ("glossy", "thin")


def _check_rgb(name: str, v) -> None:
    _check(isinstance(v, tuple) and len(v) == 3 and all(_finite(c) and 0 <= c <= 1 for c in v), name, "3 values in [0, 1]", v)


@dataclass(frozen=True)
class FluidConfig:
    """Pools of liquid: a flat top at a fill height along gravity, in the lower part of the lumen (off by default)."""

    fill_mm: float = 0.0
    """Depth of each pool above the lowest wall point of its stretch of colon, mm (0 = no fluid)."""
    segments: tuple[float, ...] = (0.0, 1.0)
    """Stretches of colon holding a pool, as pairs of arclength fractions (start, end, start, end, ...)."""
    model: str = "glossy"
    """Liquid surface: 'glossy' (murky liquid, a rough plastic with ``albedo``: shows the light's highlight) or
    'dielectric' (clear water, a smooth refracting surface; a spot light casts no light through it)."""
    albedo: tuple[float, float, float] = (0.50, 0.38, 0.16)
    """Linear RGB diffuse albedo of the 'glossy' liquid (a yellowish, bile-stained fluid)."""
    roughness: float = 0.04
    """GGX roughness (alpha) of the 'glossy' liquid's surface."""
    ior: float = 1.33
    """Refractive index of the liquid."""

    def __post_init__(self):
        _check(_finite(self.fill_mm) and 0 <= self.fill_mm <= 100, "fill_mm", "a value in [0, 100] mm", self.fill_mm)
        seg = self.segments
        ok = (isinstance(seg, tuple) and len(seg) >= 2 and len(seg) % 2 == 0 and all(_finite(x) and 0 <= x <= 1 for x in seg)
              and all(seg[i] < seg[i + 1] for i in range(0, len(seg), 2)))
        _check(ok, "segments", "pairs (start, end) of fractions in [0, 1] with start < end", seg)
        _check(self.model in FLUID_MODELS, "model", f"one of {FLUID_MODELS}", self.model)
        _check_rgb("albedo", self.albedo)
        _check(_finite(self.roughness) and 0.001 <= self.roughness <= 1, "roughness", "a value in [0.001, 1]", self.roughness)
        _check(_finite(self.ior) and 1.0 < self.ior < 3.0, "ior", "a value in (1, 3)", self.ior)

    @property
    def enabled(self) -> bool:
        return self.fill_mm > 0


@dataclass(frozen=True)
class BubblesConfig:
    """Small bubbles on the wall: spheres centred on it, so a hemisphere shows (off by default)."""

    count: int = 0
    """Number of bubbles drawn on the wall (0 = none); those within their radius + 1 mm of a camera position are left out."""
    radius_mm: tuple[float, float] = (0.3, 1.5)
    """Smallest and largest bubble radius, mm (uniform in between; > 0)."""
    model: str = "glossy"
    """Bubble film: 'glossy' (an opaque rough plastic with ``albedo``: shows the light's highlight) or 'thin'
    (a thin dielectric film, Mitsuba's thindielectric; a spot light casts no light through it, so the wall seen
    through a bubble is in its shadow)."""
    albedo: tuple[float, float, float] = (0.60, 0.58, 0.55)
    """Linear RGB diffuse albedo of a 'glossy' bubble (whitish, as foam looks under the scope's light)."""
    roughness: float = 0.05
    """GGX roughness (alpha) of a 'glossy' bubble."""
    ior: float = 1.33
    """Refractive index of the bubble's film."""

    def __post_init__(self):
        _check(isinstance(self.count, int) and not isinstance(self.count, bool) and 0 <= self.count <= 10000, "count",
               "an integer in [0, 10000]", self.count)
        r = self.radius_mm
        _check(isinstance(r, tuple) and len(r) == 2 and all(_finite(x) for x in r) and 0 < r[0] <= r[1] <= 20, "radius_mm",
               "(min, max) with 0 < min <= max <= 20 mm", r)
        _check(self.model in BUBBLE_MODELS, "model", f"one of {BUBBLE_MODELS}", self.model)
        _check_rgb("albedo", self.albedo)
        _check(_finite(self.roughness) and 0.001 <= self.roughness <= 1, "roughness", "a value in [0.001, 1]", self.roughness)
        _check(_finite(self.ior) and 1.0 < self.ior < 3.0, "ior", "a value in (1, 3)", self.ior)

    @property
    def enabled(self) -> bool:
        return self.count > 0


@dataclass(frozen=True)
class MucusConfig:
    """How the mucus film's strength varies over the wall (uniform by default)."""

    film_variation: float = 0.0
    """Variation of the mucus layer's specular weight over the wall: 0 = uniform (as before), 1 = from none to full."""
    scale_mm: float = 6.0
    """Size of the patches of thicker and thinner film, mm."""

    def __post_init__(self):
        _check(_finite(self.film_variation) and 0 <= self.film_variation <= 1, "film_variation", "a value in [0, 1]",
               self.film_variation)
        _check(_finite(self.scale_mm) and self.scale_mm > 0, "scale_mm", "> 0", self.scale_mm)


RESPONSES = ("linear", "srgb", "gamma", "table")
EXPOSURES = ("fixed", "auto")
AGC_METRICS = ("mean", "percentile")
VIGNETTINGS = ("none", "cos4", "poly")


@dataclass(frozen=True)
class SensorConfig:
    """The camera pipeline on the converged linear radiance (simlab.sensor); the defaults change nothing."""

    response: str = "linear"
    """Response curve before the 8-bit quantisation: 'linear' (none), 'srgb', 'gamma' or 'table'."""
    gamma: float = 2.2
    """Exponent g of response 'gamma': encoded = linear^(1/g)."""
    response_table: tuple[float, ...] = ()
    """Response 'table': strictly increasing values in [0, 1] at equally spaced inputs 0..1."""
    exposure: str = "fixed"
    """'fixed' (gain on every frame) or 'auto' (an AGC steering the gain to agc_target)."""
    gain: float = 1.0
    """Exposure gain on the radiance (fixed exposure), or the AGC's gain before the first frame."""
    agc_metric: str = "mean"
    """What the AGC measures in the field of view: 'mean' or 'percentile' of the luminance."""
    agc_percentile: float = 95.0
    """Percentile (0-100) measured when agc_metric = 'percentile'."""
    agc_target: float = 0.35
    """Linear brightness (before the curve) that the AGC steers the measured brightness to."""
    agc_time_constant_frames: float = 0.0
    """Time constant of the AGC in frames (0 = it reaches its target within the frame)."""
    agc_gain_min: float = 0.25
    """Lowest gain the AGC may set."""
    agc_gain_max: float = 8.0
    """Highest gain the AGC may set."""
    full_well_e: float = 0.0
    """Electrons of a full-scale raw value, for Poisson shot noise (0 = no sensor noise)."""
    read_noise_e: float = 0.0
    """Gaussian read noise in electrons, standard deviation (needs full_well_e > 0; 0 = none)."""
    vignetting: str = "none"
    """Lens fall-off: 'none', 'cos4' (cos^4 of the pixel ray's angle to the axis) or 'poly'."""
    vignetting_poly: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Vignetting 'poly': factor 1 + a1 r^2 + a2 r^4 + a3 r^6, r = radius / half image diagonal."""
    shutter: float = 0.0
    """Shutter time / frame interval (0-1); motion blur costs blur_samples renders a frame."""
    blur_samples: int = 1
    """Sub-frame renders k averaged for motion blur (>= 2 when shutter > 0)."""
    light_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Light colour: per-channel factors on the radiance, uncorrected (warm LED: blue < 1)."""
    flicker: float = 0.0
    """Light flicker: per-frame intensity factor uniform in [1 - flicker, 1 + flicker]."""

    def __post_init__(self):
        _check(self.response in RESPONSES, "response", f"one of {RESPONSES}", self.response)
        _check(_finite(self.gamma) and 0.1 <= self.gamma <= 10, "gamma", "a value in [0.1, 10]", self.gamma)
        t = self.response_table
        _check(all(_finite(v) and 0 <= v <= 1 for v in t), "response_table", "values in [0, 1]", t)
        _check(all(b > a for a, b in zip(t, t[1:])), "response_table", "strictly increasing values (a monotone curve)", t)
        _check(self.response != "table" or len(t) >= 2, "response_table", "at least 2 values for response 'table'", t)
        _check(self.exposure in EXPOSURES, "exposure", f"one of {EXPOSURES}", self.exposure)
        _check(_finite(self.gain) and self.gain > 0, "gain", "> 0", self.gain)
        _check(self.agc_metric in AGC_METRICS, "agc_metric", f"one of {AGC_METRICS}", self.agc_metric)
        _check(_finite(self.agc_percentile) and 0 <= self.agc_percentile <= 100, "agc_percentile", "a value in [0, 100]", self.agc_percentile)
        _check(_finite(self.agc_target) and 0 < self.agc_target <= 1, "agc_target", "a value in (0, 1]", self.agc_target)
        _check(_finite(self.agc_time_constant_frames) and self.agc_time_constant_frames >= 0, "agc_time_constant_frames", ">= 0",
               self.agc_time_constant_frames)
        _check(_finite(self.agc_gain_min) and self.agc_gain_min > 0, "agc_gain_min", "> 0", self.agc_gain_min)
        _check(_finite(self.agc_gain_max) and self.agc_gain_max >= self.agc_gain_min, "agc_gain_max", ">= agc_gain_min",
               self.agc_gain_max)
        _check(_finite(self.full_well_e) and self.full_well_e >= 0, "full_well_e", "a value >= 0 (0 = no noise)", self.full_well_e)
        _check(_finite(self.read_noise_e) and self.read_noise_e >= 0, "read_noise_e", "a value >= 0", self.read_noise_e)
        _check(self.read_noise_e == 0 or self.full_well_e > 0, "read_noise_e", "0 while full_well_e is 0 (no sensor noise)",
               self.read_noise_e)
        _check(self.vignetting in VIGNETTINGS, "vignetting", f"one of {VIGNETTINGS}", self.vignetting)
        _check(len(self.vignetting_poly) == 3 and all(_finite(a) for a in self.vignetting_poly), "vignetting_poly",
               "3 finite values", self.vignetting_poly)
        a1, a2, a3 = self.vignetting_poly
        squares = [i / 100 for i in range(101)]  # r^2 from the centre (0) to the image corners (1)
        _check(all(1 + a1 * q + a2 * q * q + a3 * q ** 3 > 0 for q in squares), "vignetting_poly",
               "a factor > 0 for every radius up to the corners", self.vignetting_poly)
        _check(_finite(self.shutter) and 0 <= self.shutter <= 1, "shutter", "a fraction in [0, 1]", self.shutter)
        _check(isinstance(self.blur_samples, int) and self.blur_samples >= 1, "blur_samples", "an integer >= 1", self.blur_samples)
        _check(self.shutter == 0 or self.blur_samples >= 2, "blur_samples", ">= 2 sub-frames when shutter > 0", self.blur_samples)
        _check(len(self.light_rgb) == 3 and all(_finite(c) and 0 < c <= 1 for c in self.light_rgb), "light_rgb",
               "3 values in (0, 1]", self.light_rgb)
        _check(_finite(self.flicker) and 0 <= self.flicker < 1, "flicker", "a value in [0, 1)", self.flicker)


@dataclass(frozen=True)
class SceneConfig:
    """A whole simulated sequence: colon, material, light, camera, trajectory, rendering, what else lies in
    the lumen (fluid, bubbles) or on the wall (a mucus film of varying strength), and the camera pipeline (sensor)."""

    name: str = "custom"
    """Preset name, recorded in meta.json."""
    seed: int = 0
    """Seed of every random choice (colon shape, texture, trajectory jitter)."""
    seed_scheme: int = SEED_SCHEME
    """Seed scheme: 2 the seed registry, 1 the formulas of sequences rendered before it (colonorm.layout.seeds)."""
    colon: ColonConfig = field(default_factory=ColonConfig)
    material: MaterialConfig = field(default_factory=MaterialConfig)
    light: LightConfig = field(default_factory=LightConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    fluid: FluidConfig = field(default_factory=FluidConfig)
    bubbles: BubblesConfig = field(default_factory=BubblesConfig)
    mucus: MucusConfig = field(default_factory=MucusConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)

    def __post_init__(self):
        _check(isinstance(self.seed, int) and self.seed >= 0, "seed", "an integer >= 0", self.seed)
        _check(type(self.seed_scheme) is int and self.seed_scheme in SEED_SCHEMES, "seed_scheme",
               f"one of {', '.join(map(str, SEED_SCHEMES))}", self.seed_scheme)
        _check(self.render.color_encoding == "linear" or self.sensor.response in ("linear", "srgb"), "sensor.response",
               f"'linear' or 'srgb' while render.color_encoding is {self.render.color_encoding!r} (set the curve in one place)",
               self.sensor.response)


def _section_types() -> dict[str, type]:
    hints = typing.get_type_hints(SceneConfig)
    return {k: t for k, t in hints.items() if dataclasses.is_dataclass(t)}


def _coerce(value, hint, where: str):
    """Turn TOML values into the field's type (lists -> tuples, ints -> floats, tables -> sub-sections); reject wrong types."""
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return build_section(hint, value, where)
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0])
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], where) for v in value)
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    return value


def _shown(key) -> str:
    """A key as an error message shows it: as written when printable, else quoted (one line, whatever it holds)."""
    return key if isinstance(key, str) and key.isprintable() else repr(key)


def build_section(cls, values: dict, section: str):
    """Instantiate a section dataclass from a dict, naming ``section.field`` in every error (a section's
    ``upgrade_keys`` reads the keys of older configs first)."""
    if hasattr(cls, "upgrade_keys"):
        try:
            values = cls.upgrade_keys(values)
        except ValueError as e:
            raise ConfigError(f"{section}.{e}") from None
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls) if f.init]
    kwargs = {}
    for key, value in values.items():
        if key not in known:
            raise ConfigError(f"{section}.{_shown(key)}: unknown key (known keys: {', '.join(known)})")
        kwargs[key] = _coerce(value, hints[key], f"{section}.{key}")
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(f"{section}.{e}" if section else str(e)) from None


def scene_from_dict(data: dict, seed_scheme: int = LEGACY_SEED_SCHEME) -> SceneConfig:
    """A :class:`SceneConfig` from nested plain data (as read from TOML or meta.json). Data without
    ``seed_scheme`` get ``seed_scheme``: scheme 1 for the dict form of :func:`to_dict` (which leaves
    scheme 1 out) and a meta.json written before the seed registry; :func:`load_scene` passes the
    current scheme for a TOML preset."""
    sections = _section_types()
    top = {"seed_scheme": seed_scheme}
    parts = {}
    for key, value in data.items():
        if key in sections:
            if not isinstance(value, dict):
                raise ConfigError(f"{key}: expected a table, got {value!r}")
            parts[key] = build_section(sections[key], value, key)
        else:
            top[key] = value
    hints = typing.get_type_hints(SceneConfig)
    for key, value in top.items():
        if key not in hints:
            known = ", ".join(f.name for f in dataclasses.fields(SceneConfig))
            raise ConfigError(f"{_shown(key)}: unknown key (known keys: {known})")
        top[key] = _coerce(value, hints[key], key)
    try:
        return SceneConfig(**top, **parts)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None


def parse_toml(raw: bytes, label: str, kind: str, error: type[ValueError]) -> dict:
    """The table of a TOML file's bytes; not UTF-8 text or invalid TOML is a one-line ``error``
    ``"<label>: not a <kind> (...)"`` / ``"<label>: invalid TOML: ..."``."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{label}: not a {kind} (not UTF-8 text: {e.reason} at byte {e.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise error(f"{label}: invalid TOML: {' '.join(str(e).split())}") from None
    except RecursionError:
        raise error(f"{label}: invalid TOML: nested too deeply") from None


def load_scene(path: str | Path) -> SceneConfig:
    """Read a TOML preset; errors name the file and the ``section.field``."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"scene preset {str(path)!r} does not exist")
    if not path.is_file():
        raise ConfigError(f"scene preset {str(path)!r} is not a file")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror or e})") from None
    data = parse_toml(raw, str(path), "TOML preset", ConfigError)
    try:
        return scene_from_dict(data, SEED_SCHEME)  # a preset without seed_scheme renders with the current scheme
    except ConfigError as e:
        raise ConfigError(f"{path.name}: {e}") from None


SCENES = Path(__file__).resolve().parent.parent / "scenes"
"""The folder of the registered presets, one ``<name>.toml`` each."""


def preset_names() -> list[str]:
    """The names of the registered presets (the ``scenes/*.toml`` file names without ``.toml``), sorted."""
    return sorted(p.stem for p in SCENES.glob("*.toml"))


def presets() -> dict[str, SceneConfig]:
    """The registered presets: name -> the :class:`SceneConfig` its ``scenes/<name>.toml`` holds."""
    return {name: load_scene(SCENES / f"{name}.toml") for name in preset_names()}


def preset_path(spec: str | Path) -> Path:
    """The TOML file of ``spec``: a path when it ends with ``.toml`` or holds a ``/`` (as given, not
    checked here), else a registered preset's name; an unknown name is a one-line :class:`ConfigError`
    naming the known presets."""
    text = str(spec)
    if isinstance(spec, Path) or text.endswith(".toml") or "/" in text or os.sep in text:
        return Path(spec).expanduser()
    names = preset_names()
    if text not in names:
        raise ConfigError(f"unknown preset {text!r} (known presets: {', '.join(names)}; or a path to a TOML preset)")
    return SCENES / f"{text}.toml"


def load_preset(spec: str | Path) -> SceneConfig:
    """The :class:`SceneConfig` of a registered preset's name or of a TOML preset's path (see :func:`preset_path`)."""
    return load_scene(preset_path(spec))


def to_dict(cfg) -> dict:
    """Plain nested data (tuples as lists) for JSON (:func:`colonorm.layout.to_jsonable`). A ``seed_scheme`` of 1 is
    left out: the dict (meta.json's ``config``, the hashes and comparisons of configs) of a scheme-1 scene is the one it
    was before the field existed, and :func:`scene_from_dict` reads a dict without it as scheme 1."""
    out = to_jsonable(cfg)
    if out.get("seed_scheme") == LEGACY_SEED_SCHEME:
        del out["seed_scheme"]
    return out


def override(cfg, section: str, **changes):
    """A copy of ``cfg`` with fields of one section replaced (validated like the TOML)."""
    current = getattr(cfg, section)
    merged = {**{f.name: getattr(current, f.name) for f in dataclasses.fields(current) if f.init}, **changes}
    return dataclasses.replace(cfg, **{section: build_section(type(current), merged, section)})


def short_transition(frames: int) -> int:
    """The turn of a transition trajectory of ``frames`` frames when the frame count is set for a short sequence
    (``simlab dataset --frames``, the demo, the benchmarks' sets, and ``simlab render transition --frames N`` when
    the preset's turn would not fit): a third of the frames, at least 1."""
    return max(1, int(frames) // 3)


def apply_overrides(cfg: SceneConfig, frames: int | None = None, resolution: tuple[int, int] | None = None,
                    spp: int | None = None, seed: int | None = None, camera_model: str | None = None,
                    mu: float | None = None) -> SceneConfig:
    """``cfg`` with the common overrides (the command line's --frames, --resolution, --spp, --seed,
    --camera-model, --mu) applied and validated like the TOML; None leaves a field as it is."""
    if frames is not None:
        cfg = override(cfg, "trajectory", n_frames=frames)
    cam = {}
    if camera_model is not None:
        cam["model"] = camera_model
    if resolution is not None:
        cam["width"], cam["height"] = resolution
    if cam:
        cfg = override(cfg, "camera", **cam)
    if spp is not None:
        cfg = override(cfg, "render", spp=spp)
    if mu is not None:
        cfg = override(cfg, "light", mu=mu)
    if seed is not None:
        try:
            cfg = dataclasses.replace(cfg, seed=seed)
        except ValueError as e:
            raise ConfigError(str(e)) from None
    return cfg
