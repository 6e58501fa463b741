"""Camera models: pinhole and the omnidirectional (Scaramuzza) model of the C3VD colonoscope.

Conventions (everywhere in this module):

* OpenCV camera frame: +x right, +y down, +z forward (the optical axis).
* Pixel coordinates ``(u, v)``: ``u`` along the width, ``v`` along the height, pixel *centres* at
  integers (pixel ``(0, 0)`` covers ``[-0.5, 0.5]^2``). Mitsuba's film coordinates put centres at
  ``i + 0.5``, so ``u = x_film - 0.5``.
* Ray directions are unit vectors in the camera frame.

The ray math (:meth:`Camera.rays`) is written once for any array module that has ``sqrt``
(numpy or drjit), so the ground-truth pass (numpy, exact pixel centres) and the Mitsuba sensor
(drjit, jittered film samples) share the same formula.

Scaramuzza model (OCamCalib), as used by C3VD: for a pixel ``(u, v)`` (column, row),
``(x', y') = A^-1 (u - cx, v - cy)``, ``rho = |(x', y')|`` and the ray is
``(x', y', a0 + a1 rho + a2 rho^2 + a3 rho^3 + a4 rho^4)``; with C3VD's positive ``a0`` the third
component is the forward (+z) one. The stretch matrix ``A`` comes from the calibration's ``(c, d, e)``
in one of two readings (:data:`AFFINE_CONVENTIONS`), both from C3VD's public code (DurrLab/C3VD):

* ``'c3vd-renderer'`` (default): ``A = [[c, e], [d, 1]]``. C3VD's ground-truth renderer
  (``render/Intrinsics.h``: ``stretchMat = glm::mat2(c,d,e,1.0);``, and GLM fills a matrix column by
  column) casts in ``render/Render.cu`` ``uvpp = glm::inverse(stretchMat)*uvp`` with
  ``uvp = px - center`` and ``px`` = the launch index (x = column, y = row). Real C3VD's depth,
  normals and occlusion were rendered so; the ``c3vd_like`` preset uses it.
* ``'c3vd-python-loader'``: ``A = [[c, d], [e, 1]]``, as C3VD's ``python/exampleDataLoader.py``
  writes it; simlab rendered with this reading before the choice existed (their ``meta.json`` has no
  ``affine_convention`` and colonorm reads it as this one).

With C3VD's calibration the two differ by up to 0.33 degrees (~4.5 px at the 80-degree edge of
1350 x 1080).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# C3VD calibration of the Olympus CF-HQ190L (1350 x 1080), METHOD.md section 4.
C3VD_SIZE = (1350, 1080)
C3VD_CENTER = (678.5448, 542.9759)
C3VD_POLY = (769.2436, 0.0, -8.1277e-4, 6.2567e-7, -1.1966e-9)
C3VD_AFFINE = (0.99998688, 0.0028827, -0.0029632)
CAMERA_MODELS = ("pinhole", "omni")
AFFINE_CONVENTIONS = ("c3vd-renderer", "c3vd-python-loader")
"""How the omni calibration's (c, d, e) form the stretch matrix A (module docstring):
'c3vd-renderer' ``[[c, e], [d, 1]]``, 'c3vd-python-loader' ``[[c, d], [e, 1]]``."""


def affine_matrix(affine, convention: str) -> tuple[tuple[float, float], tuple[float, float]]:
    """The stretch matrix ``A`` (rows) with ``(u - cx, v - cy) = A (x', y')`` for ``affine = (c, d, e)``."""
    c, d, e = (float(a) for a in affine)
    if convention == "c3vd-renderer":
        return (c, e), (d, 1.0)  # GLM's column-major glm::mat2(c, d, e, 1)
    if convention == "c3vd-python-loader":
        return (c, d), (e, 1.0)
    raise ValueError(f"omni_affine_convention: expected one of {AFFINE_CONVENTIONS}, got {convention!r}")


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


class Camera:
    """A calibrated camera: pixel <-> ray in the OpenCV camera frame. Build with :func:`make_camera`."""

    model: str
    width: int
    height: int

    def rays(self, u, v, xp=np):
        """Unit ray directions ``(x, y, z)`` for pixel coordinates ``u, v`` (arrays of any shape)."""
        raise NotImplementedError

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel ``(u, v)`` of camera-frame points ``(..., 3)`` and a mask of points the camera sees."""
        raise NotImplementedError

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Rays through every pixel centre, ``(H, W, 3)`` float64, and the valid-pixel mask ``(H, W)``."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        x, y, z = self.rays(u, v)
        d = np.stack([x, y, z], axis=-1)
        return d, self.valid(d)

    def valid(self, dirs: np.ndarray) -> np.ndarray:
        """Which ray directions ``(..., 3)`` lie inside the field of view."""
        return dirs[..., 2] > 0

    def to_meta(self) -> dict:
        """The intrinsics as plain JSON-able data, for meta.json."""
        raise NotImplementedError


@dataclass(frozen=True)
class PinholeCamera(Camera):
    """Pinhole camera with intrinsics ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = field(default="pinhole", init=False)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def rays(self, u, v, xp=np):
        x = (u - self.cx) / self.fx
        y = (v - self.cy) / self.fy
        inv = 1.0 / xp.sqrt(x * x + y * y + 1.0)
        return x * inv, y * inv, inv

    def project(self, points_cam):
        p = np.asarray(points_cam, dtype=np.float64)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * p[..., 0] / z + self.cx
            v = self.fy * p[..., 1] / z + self.cy
        ok = z > 0
        return u, v, ok

    def to_meta(self):
        return {"model": "pinhole", "width": self.width, "height": self.height, "K": self.K.tolist()}


@dataclass(frozen=True)
class OmniCamera(Camera):
    """Scaramuzza omnidirectional camera (see module docstring for the formula)."""

    width: int
    height: int
    cx: float
    cy: float
    poly: tuple[float, ...]
    affine: tuple[float, float, float]
    max_half_angle: float
    affine_convention: str = "c3vd-renderer"
    """How (c, d, e) form A (:data:`AFFINE_CONVENTIONS`)."""
    model: str = field(default="omni", init=False)

    def __post_init__(self):
        affine_matrix(self.affine, self.affine_convention)  # validates the convention

    @property
    def affine_matrix(self) -> np.ndarray:
        """The stretch matrix ``A`` ``(2, 2)``: ``(u - cx, v - cy) = A (x', y')``."""
        return np.array(affine_matrix(self.affine, self.affine_convention))

    def _inv_affine(self):
        (a, b), (g, h) = affine_matrix(self.affine, self.affine_convention)
        det = a * h - b * g
        return h / det, -b / det, -g / det, a / det  # A^-1, row by row

    def _f(self, rho, xp=np):
        out = self.poly[-1] + 0.0 * rho
        for a in reversed(self.poly[:-1]):
            out = out * rho + a
        return out

    def rays(self, u, v, xp=np):
        i00, i01, i10, i11 = self._inv_affine()
        du, dv = u - self.cx, v - self.cy
        x = i00 * du + i01 * dv
        y = i10 * du + i11 * dv
        rho = xp.sqrt(x * x + y * y)
        z = self._f(rho, xp)
        inv = 1.0 / xp.sqrt(x * x + y * y + z * z)
        return x * inv, y * inv, z * inv

    def valid(self, dirs):
        return dirs[..., 2] > math.cos(self.max_half_angle) - 1e-12

    def _theta_table(self):
        rho = np.linspace(0.0, 2.0 * math.hypot(self.width, self.height), 20001)
        theta = np.arctan2(rho, self._f(rho))
        stop = np.argmax(np.diff(theta) <= 0) if np.any(np.diff(theta) <= 0) else len(theta) - 1
        return rho[: stop + 1], theta[: stop + 1]

    def project(self, points_cam):
        p = np.asarray(points_cam, dtype=np.float64)
        r_xy = np.hypot(p[..., 0], p[..., 1])
        theta = np.arctan2(r_xy, p[..., 2])
        rho_t, theta_t = self._theta_table()
        rho = np.interp(theta, theta_t, rho_t)
        s, c = np.sin(theta), np.cos(theta)
        dpoly = [k * a for k, a in enumerate(self.poly)][1:]
        for _ in range(3):  # Newton on g(rho) = f(rho) sin(theta) - rho cos(theta)
            f = self._f(rho)
            fp = sum(a * rho**k for k, a in enumerate(dpoly))
            rho = rho - (f * s - rho * c) / (fp * s - c)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(r_xy > 0, rho * p[..., 0] / r_xy, 0.0)
            y = np.where(r_xy > 0, rho * p[..., 1] / r_xy, 0.0)
        (a, b), (g, h) = affine_matrix(self.affine, self.affine_convention)
        u = a * x + b * y + self.cx
        v = g * x + h * y + self.cy
        ok = (theta <= min(self.max_half_angle, theta_t[-1])) & np.isfinite(u)
        return u, v, ok

    def to_meta(self):
        return {
            "model": "omni",
            "width": self.width,
            "height": self.height,
            "center": [self.cx, self.cy],
            "poly": list(self.poly),
            "affine": list(self.affine),
            "affine_convention": self.affine_convention,
            "max_half_angle_deg": math.degrees(self.max_half_angle),
            "formula": "ray = (x', y', sum_k poly[k] rho^k), (x', y') = A^-1 (u - cx, v - cy), A = "
                       + ("[[c, e], [d, 1]]" if self.affine_convention == "c3vd-renderer" else "[[c, d], [e, 1]]"),
        }


def make_camera(cfg: CameraConfig) -> Camera:
    """The camera a config describes, at the config's resolution."""
    if cfg.model == "pinhole":
        fx = cfg.fx if cfg.fx is not None else (cfg.width / 2.0) / math.tan(math.radians(cfg.fov_deg) / 2.0)
        fy = cfg.fy if cfg.fy is not None else fx
        cx = cfg.cx if cfg.cx is not None else (cfg.width - 1) / 2.0
        cy = cfg.cy if cfg.cy is not None else (cfg.height - 1) / 2.0
        return PinholeCamera(cfg.width, cfg.height, float(fx), float(fy), float(cx), float(cy))
    # Isotropic rescaling of the calibration: pixel centres map as u' = s (u + 0.5) - 0.5, and the
    # ray (x'/s, y'/s, f(rho/s)) is parallel to (x', y', s f(rho/s)), so a_k -> a_k s^(1 - k).
    s = cfg.width / cfg.omni_calib_size[0]
    cx = s * (cfg.omni_center[0] + 0.5) - 0.5
    cy = s * (cfg.omni_center[1] + 0.5) - 0.5
    poly = tuple(float(a) * s ** (1 - k) for k, a in enumerate(cfg.omni_poly))
    return OmniCamera(cfg.width, cfg.height, cx, cy, poly, tuple(cfg.omni_affine), math.radians(cfg.max_half_angle_deg),
                      cfg.omni_affine_convention)
