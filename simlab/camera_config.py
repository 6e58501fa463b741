"""simlab's camera config and the camera it describes.

The camera models themselves (pinhole and the omnidirectional Scaramuzza model of the C3VD
colonoscope, both readings of its affine ``(c, d, e)``, pixel and ray conventions) are the format
layer's, :mod:`colonorm.layout.cameras`: one implementation that colonorm reads back from
``meta.json``. Its ``rays(u, v, xp=...)`` is written once for any array module with ``sqrt``, so the
ground-truth pass (numpy, exact pixel centres) and the Mitsuba sensor (drjit, jittered film samples)
share the same formula. Importing the layer loads numpy only (never torch).

This module keeps what is simlab's: :class:`CameraConfig` (the ``[camera]`` section of a scene
preset) and :func:`make_camera`, and re-exports the models under the names simlab has always used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from colonorm.layout.cameras import (  # noqa: F401  (re-exported)
    AFFINE_CONVENTIONS,
    C3VD_AFFINE,
    C3VD_CENTER,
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
    omni_calib_size: tuple[int, int] = C3VD_SIZE
    """Omni: image size (width, height) the calibration below refers to; rendering scales it."""
    omni_center: tuple[float, float] = C3VD_CENTER
    """Omni: distortion centre (cx, cy) in pixels of omni_calib_size."""
    omni_poly: tuple[float, ...] = C3VD_POLY
    """Omni: polynomial a0..a4 of the ray's z component as a function of rho (pixels)."""
    omni_affine: tuple[float, float, float] = C3VD_AFFINE
    """Omni: affine sensor parameters (c, d, e)."""
    omni_affine_convention: str = "c3vd-renderer"
    """Omni: how (c, d, e) form the stretch matrix A: 'c3vd-renderer' ``[[c, e], [d, 1]]`` (what C3VD's
    ground-truth renderer uses, so what real C3VD depth and normals follow) or 'c3vd-python-loader'
    ``[[c, d], [e, 1]]`` (C3VD's example loader; what simlab rendered before this field existed)."""
    max_half_angle_deg: float = 80.0
    """Omni: rays further than this from the optical axis are masked (the black corners of C3VD)."""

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
            if self.omni_affine_convention not in AFFINE_CONVENTIONS:
                raise ValueError(f"omni_affine_convention: expected one of {AFFINE_CONVENTIONS}, "
                                 f"got {self.omni_affine_convention!r}")
            if len(self.omni_poly) < 2 or self.omni_poly[0] <= 0:
                raise ValueError(f"omni_poly: expected >= 2 coefficients with a0 > 0, got {self.omni_poly}")
            if not (0.0 < self.max_half_angle_deg < 180.0):
                raise ValueError(f"max_half_angle_deg: expected 0 < angle < 180, got {self.max_half_angle_deg}")
            sx = self.width / self.omni_calib_size[0]
            sy = self.height / self.omni_calib_size[1]
            if abs(sx - sy) > 1e-3 * sx:
                raise ValueError(
                    f"width: the omni calibration is {self.omni_calib_size[0]}x{self.omni_calib_size[1]} and scales "
                    f"only isotropically, got {self.width}x{self.height}"
                )


def make_camera(cfg: CameraConfig) -> Camera:
    """The camera a config describes, at the config's resolution.

    omni: the calibration at ``omni_calib_size``, resized to the config's size
    (:meth:`colonorm.layout.cameras.OmniCamera.resized`: pixel centres map as
    ``u' = s (u + 0.5) - 0.5`` and ``a_k -> a_k s^(1 - k)``), so ``c3vd_like`` at ``W x H`` is
    :func:`colonorm.layout.cameras.c3vd_camera` ``(W, H)`` exactly.
    """
    if cfg.model == "pinhole":
        fx = cfg.fx if cfg.fx is not None else focal_from_fov(cfg.width, cfg.fov_deg)
        fy = cfg.fy if cfg.fy is not None else fx
        cx = cfg.cx if cfg.cx is not None else (cfg.width - 1) / 2.0
        cy = cfg.cy if cfg.cy is not None else (cfg.height - 1) / 2.0
        return PinholeCamera(cfg.width, cfg.height, float(fx), float(fy), float(cx), float(cy))
    full = OmniCamera(*cfg.omni_calib_size, *(float(c) for c in cfg.omni_center), tuple(float(a) for a in cfg.omni_poly),
                      tuple(float(a) for a in cfg.omni_affine), math.radians(cfg.max_half_angle_deg),
                      cfg.omni_affine_convention)
    return full if (cfg.width, cfg.height) == tuple(cfg.omni_calib_size) else full.resized(cfg.width, cfg.height)
