"""simlab's camera config (the ``[camera]`` section of a scene preset) and the camera it describes.

The camera models themselves (pinhole and the omnidirectional Scaramuzza model of the C3VD
colonoscope, both readings of its affine ``(c, d, e)``, pixel and ray conventions, and what adding a
model takes) are the format layer's, :mod:`colonorm.layout.cameras`: one implementation that
colonorm reads back from ``meta.json``. Its ``rays(u, v, xp=...)`` is written once for any array
module with ``sqrt``, so the ground-truth pass (numpy, exact pixel centres) and the Mitsuba sensor
(drjit, jittered film samples, :mod:`simlab.render`) share the same formula. Importing the layer
loads numpy only (never torch).

The section holds what every model has (``model``, ``width``, ``height``), the pinhole's parameters
(``fov_deg`` or ``fx``, ``fy``, ``cx``, ``cy``), and one sub-section per other model, named by the
model (:data:`MODEL_SECTIONS`)::

    [camera]
    model = "omni"
    width = 1350
    height = 1080
    [camera.omni]            # OmniConfig: the calibration, C3VD's by default
    affine_convention = "c3vd-renderer"

A model's sub-section builds its camera (``camera(width, height)``); a pinhole camera ignores them.
Configs written before the sub-section existed name its fields flat (``omni_poly``, ...,
``max_half_angle_deg``): :data:`LEGACY_CAMERA_KEYS` reads them (:func:`upgrade_camera_dict`), and
:func:`legacy_camera_dict` writes that layout back (the one content hashes are taken of).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from colonorm.layout.cameras import (  # noqa: F401  (re-exported)
    AFFINE_CONVENTIONS,
    C3VD_AFFINE,
    C3VD_CENTER,
    C3VD_MAX_HALF_ANGLE_DEG,
    C3VD_POLY,
    C3VD_SIZE,
    CAMERA_MODELS,
    Camera,
    OmniCamera,
    PinholeCamera,
    affine_matrix,
    focal_from_fov,
)


@dataclass(frozen=True)
class OmniConfig:
    """Omni camera: the Scaramuzza calibration (C3VD's by default) and its field of view."""

    calib_size: tuple[int, int] = C3VD_SIZE
    """Image size (width, height) the calibration below refers to; rendering scales it."""
    center: tuple[float, float] = C3VD_CENTER
    """Distortion centre (cx, cy) in pixels of calib_size."""
    poly: tuple[float, ...] = C3VD_POLY
    """Polynomial a0..a4 of the ray's z component as a function of rho (pixels)."""
    affine: tuple[float, float, float] = C3VD_AFFINE
    """Affine sensor parameters (c, d, e)."""
    affine_convention: str = "c3vd-renderer"
    """How (c, d, e) form the stretch matrix A: 'c3vd-renderer' ``[[c, e], [d, 1]]`` (what C3VD's
    ground-truth renderer uses, so what real C3VD depth and normals follow) or 'c3vd-python-loader'
    ``[[c, d], [e, 1]]`` (C3VD's example loader; what simlab rendered before this field existed)."""
    max_half_angle_deg: float = C3VD_MAX_HALF_ANGLE_DEG
    """Rays further than this from the optical axis are masked (the black corners of C3VD)."""

    def __post_init__(self):
        if self.affine_convention not in AFFINE_CONVENTIONS:
            raise ValueError(f"affine_convention: expected one of {AFFINE_CONVENTIONS}, got {self.affine_convention!r}")
        if len(self.poly) < 2 or self.poly[0] <= 0:
            raise ValueError(f"poly: expected >= 2 coefficients with a0 > 0, got {self.poly}")
        if not (0.0 < self.max_half_angle_deg < 180.0):
            raise ValueError(f"max_half_angle_deg: expected 0 < angle < 180, got {self.max_half_angle_deg}")

    def check_size(self, width: int, height: int) -> None:
        """The calibration scales to ``width x height`` (isotropically); a ``ValueError`` naming ``width`` if not."""
        sx, sy = width / self.calib_size[0], height / self.calib_size[1]
        if abs(sx - sy) > 1e-3 * sx:
            raise ValueError(f"width: the omni calibration is {self.calib_size[0]}x{self.calib_size[1]} and scales "
                             f"only isotropically, got {width}x{height}")

    def camera(self, width: int, height: int) -> OmniCamera:
        """The calibration at ``calib_size``, resized to ``width x height``
        (:meth:`colonorm.layout.cameras.OmniCamera.resized`: pixel centres map as
        ``u' = s (u + 0.5) - 0.5`` and ``a_k -> a_k s^(1 - k)``), so C3VD's at ``W x H`` is
        :func:`colonorm.layout.cameras.c3vd_camera` ``(W, H)`` exactly."""
        full = OmniCamera(*self.calib_size, *(float(c) for c in self.center), tuple(float(a) for a in self.poly),
                          tuple(float(a) for a in self.affine), math.radians(self.max_half_angle_deg),
                          self.affine_convention)
        return full if (width, height) == tuple(self.calib_size) else full.resized(width, height)


MODEL_SECTIONS = {"omni": "omni"}
"""Camera model -> the field of :class:`CameraConfig` holding its parameters (the pinhole's are the
section's own ``fov_deg``, ``fx``, ``fy``, ``cx``, ``cy``)."""


@dataclass(frozen=True)
class CameraConfig:
    """Intrinsics of the rendered camera (extrinsics come from the trajectory)."""

    model: str = "pinhole"
    """'pinhole' or 'omni' (Scaramuzza omnidirectional model, C3VD calibration by default)."""
    width: int = 320
    """Image width in pixels."""
    height: int = 256
    """Image height in pixels."""
    fov_deg: float = 100.0
    """Pinhole: horizontal field of view in degrees (ignored when fx is given)."""
    fx: float | None = None
    """Pinhole: focal length along x in pixels (overrides fov_deg)."""
    fy: float | None = None
    """Pinhole: focal length along y in pixels (default: fx)."""
    cx: float | None = None
    """Pinhole: principal point x in pixels (default: image centre, (width - 1) / 2)."""
    cy: float | None = None
    """Pinhole: principal point y in pixels (default: (height - 1) / 2)."""
    omni: OmniConfig = field(default_factory=OmniConfig)
    """Omni: the calibration ([camera.omni]; a pinhole camera ignores it)."""

    def __post_init__(self):
        if self.model not in CAMERA_MODELS:
            raise ValueError(f"model: expected one of {CAMERA_MODELS}, got {self.model!r}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 2:
                raise ValueError(f"{name}: expected an integer >= 2, got {v!r}")
        if self.model == "pinhole":
            if self.fx is None and not (0.0 < self.fov_deg < 180.0):
                raise ValueError(f"fov_deg: expected 0 < fov_deg < 180 for a pinhole camera, got {self.fov_deg}")
            for name in ("fx", "fy"):
                v = getattr(self, name)
                if v is not None and not (v > 0 and math.isfinite(v)):
                    raise ValueError(f"{name}: expected a positive focal length in pixels, got {v}")
        else:
            getattr(self, MODEL_SECTIONS[self.model]).check_size(self.width, self.height)

    @staticmethod
    def upgrade_keys(values: dict) -> dict:
        """The ``[camera]`` values of a config, flat legacy keys read as today's (:func:`upgrade_camera_dict`)."""
        return upgrade_camera_dict(values)


def make_camera(cfg: CameraConfig) -> Camera:
    """The camera a config describes, at the config's resolution (a model's sub-section builds its own)."""
    if cfg.model == "pinhole":
        fx = cfg.fx if cfg.fx is not None else focal_from_fov(cfg.width, cfg.fov_deg)
        fy = cfg.fy if cfg.fy is not None else fx
        cx = cfg.cx if cfg.cx is not None else (cfg.width - 1) / 2.0
        cy = cfg.cy if cfg.cy is not None else (cfg.height - 1) / 2.0
        return PinholeCamera(cfg.width, cfg.height, float(fx), float(fy), float(cx), float(cy))
    return getattr(cfg, MODEL_SECTIONS[cfg.model]).camera(cfg.width, cfg.height)


LEGACY_CAMERA_KEYS = {
    "omni_calib_size": ("omni", "calib_size"),
    "omni_center": ("omni", "center"),
    "omni_poly": ("omni", "poly"),
    "omni_affine": ("omni", "affine"),
    "omni_affine_convention": ("omni", "affine_convention"),
    "max_half_angle_deg": ("omni", "max_half_angle_deg"),
}
"""The flat ``[camera]`` keys of configs (TOML presets, ``meta.json``) written before the model
sub-sections existed -> (sub-section, field) they are now."""


def upgrade_camera_dict(values: dict) -> dict:
    """``[camera]`` values with the flat legacy keys (:data:`LEGACY_CAMERA_KEYS`) moved into their
    sub-section (a dict, or the sub-section's dataclass as :func:`simlab.config.override` passes it).
    A key given both ways is a ``ValueError`` naming both."""
    if not isinstance(values, dict) or not any(k in LEGACY_CAMERA_KEYS for k in values):
        return values
    out, subs = {}, {}
    for key, value in values.items():
        if key in LEGACY_CAMERA_KEYS:
            section, name = LEGACY_CAMERA_KEYS[key]
            subs.setdefault(section, {})[name] = (key, value)
        else:
            out[key] = value
    for section, moved in subs.items():
        current = out.get(section, {})
        if dataclasses.is_dataclass(current):
            current = {f.name: getattr(current, f.name) for f in dataclasses.fields(current)}
            merged = {**current, **{name: v for name, (_, v) in moved.items()}}
        elif isinstance(current, dict):
            both = [f"{key} and {section}.{name}" for name, (key, _) in moved.items() if name in current]
            if both:
                raise ValueError(f"{both[0]}: the same setting given twice (the first is its old name)")
            merged = {**current, **{name: v for name, (_, v) in moved.items()}}
        else:
            return values  # not a table: build_section names it
        out[section] = merged
    return out


def legacy_camera_dict(values: dict) -> dict:
    """Inverse of :func:`upgrade_camera_dict`: ``[camera]`` values (as :func:`simlab.config.to_dict`
    writes them) in the flat layout of :data:`LEGACY_CAMERA_KEYS`, keys in that layout's order."""
    out = {k: v for k, v in values.items() if k not in {s for s, _ in LEGACY_CAMERA_KEYS.values()}}
    for key, (section, name) in LEGACY_CAMERA_KEYS.items():
        if isinstance(values.get(section), dict) and name in values[section]:
            out[key] = values[section][name]
    return out
