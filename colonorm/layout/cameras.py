"""The camera models of the layout: pinhole and the omnidirectional (Scaramuzza) model of C3VD.

One implementation for both packages: simlab's Mitsuba sensor casts :meth:`Camera.rays` with
``xp=drjit``, its ground truth and colonorm's readers with numpy, and a torch caller passes
``xp=torch``; ``meta.json``'s ``intrinsics`` entry is :meth:`Camera.to_meta` / :func:`camera_from_meta`.

Conventions:

* OpenCV camera frame: +x right, +y down, +z forward (the optical axis); lengths in mm.
* Pixel coordinates ``(u, v)``: ``u`` along the width (column), ``v`` along the height (row), pixel
  *centres* at integers (pixel ``(0, 0)`` covers ``[-0.5, 0.5]^2``). Mitsuba's film coordinates put
  centres at ``i + 0.5``, so ``u = x_film - 0.5``. Resizing an image by ``s`` maps
  ``u -> s (u + 0.5) - 0.5``, so ``fx -> s fx`` and ``cx -> s (cx + 0.5) - 0.5``; cropping at
  ``(x0, y0)`` maps ``cx -> cx - x0``.
* Ray directions are unit vectors in the camera frame; angles in radians.
* :meth:`Camera.rays` returns the three components ``(x, y, z)``, each shaped like ``u``: the one
  form every array module has (drjit has no ``stack``); :meth:`Camera.pixel_rays` and numpy callers
  stack them to ``(..., 3)``.

Scaramuzza model (OCamCalib), as used by C3VD: for a pixel ``(u, v)``,
``(x', y') = A^-1 (u - cx, v - cy)``, ``rho = |(x', y')|`` and the ray is
``(x', y', a0 + a1 rho + a2 rho^2 + ...)``; C3VD's ``a0 > 0`` makes the third component the forward
(+z) one. Its inverse (the pixel of a ray) has no closed form: :meth:`OmniCamera.project` inverts
``theta(rho) = atan2(rho, f(rho))`` with a dense table and Newton steps (to ~1e-9 px).

The stretch matrix ``A`` built from the three calibration values ``(c, d, e)`` has two readings in
C3VD's own public code (repository DurrLab/C3VD); :data:`AFFINE_CONVENTIONS` names them:

* ``'c3vd-renderer'`` (the default): ``A = [[c, e], [d, 1]]``. C3VD's ground-truth renderer, which
  wrote every depth, normal and occlusion image of the data set, sets in ``render/Intrinsics.h``
  ``stretchMat = glm::mat2(c,d,e,1.0);``. GLM's ``mat2(x0, y0, x1, y1)`` takes its values column by
  column, so the first column is ``(c, d)`` and the second ``(e, 1)``: as rows, ``[[c, e], [d, 1]]``.
  ``render/Render.cu`` then casts, for the launch index ``px = (optixGetLaunchIndex().x,
  optixGetLaunchIndex().y)`` (column, row: the framebuffer index is ``px.x + px.y * size.x``; integer
  coordinates, so pixel centres at integers as here), ``uvp = px - center`` and
  ``uvpp = glm::inverse(stretchMat)*uvp`` (``pixel2Ray``), and projects with
  ``stretchMat*raw_uv + center`` (``forwardProjectVertex``): the same matrix both ways. Real C3VD's
  depth, normals and occlusion were rendered so; simlab's ``c3vd_like`` preset uses it.
* ``'c3vd-python-loader'``: ``A = [[c, d], [e, 1]]``, as C3VD's example loader
  ``python/exampleDataLoader.py`` writes it (``stretchMat = np.array([[c, d], [e, 1.0]])``, applied
  to ``(ix - cx, iy - cy)``). simlab rendered with this reading before the field existed, so a
  ``meta.json`` without ``affine_convention`` reads as ``'c3vd-python-loader'`` (:func:`camera_from_meta`).

With C3VD's calibration the two differ by up to 0.33 degrees in ray direction (at the 80-degree edge
of the 1350 x 1080 image, ~4.5 px); real C3VD ground truth follows the renderer, so
:func:`c3vd_camera` uses ``'c3vd-renderer'``.

The polynomial's linear term a1: OCamCalib's model has one, and :class:`OmniCamera` evaluates every
coefficient it is given (a1 included). C3VD's renderer does not: ``render/Intrinsics.h`` takes
``a0, a1, a2, a3, a4`` and packs ``polyCoeff = glm::vec4(a0,a2,a3,a4)``, so a1 never reaches a ray, and
the published values file has no a1 at all. For C3VD files the project follows the renderer
(:data:`A1_READINGS`: ``'drop'``, the default of :func:`parse_c3vd_calibration`; ``'keep'`` is the
general model). With C3VD's a1 = 0 the two readings give the same rays.

Calibration precision: the constants below are the published values to their last digit (15
significant digits); a 5-digit rounding of them moves rays by up to 4.6e-4 degrees inside the 80-degree
field of view (6.6e-4 at the image's corners).

Camera models by registry: :data:`CAMERA_CLASSES` maps each model's name to its class, and every
reader and writer chooses through it (``meta.json`` via :func:`camera_from_meta`, simlab's config via
``CAMERA_MODELS``, colonorm's re-gridding via :meth:`Camera.network_view`, its report via
:meth:`Camera.meta_text`). Adding a model takes:

1. one frozen dataclass subclass of :class:`Camera` with its ``model`` name (a field with that default),
   ``META_KEYS`` (the ``intrinsics`` entries it needs), :meth:`~Camera.from_meta` / :meth:`~Camera.to_meta`,
   :meth:`~Camera.rays`, :meth:`~Camera.in_fov`, :meth:`~Camera.project`, :meth:`~Camera.resized`,
   :meth:`~Camera.cropped`, :meth:`~Camera.network_view` (the pinhole the networks see) and
   :meth:`~Camera.meta_text` (the report's one line);
2. its entry in :data:`CAMERA_CLASSES`;
3. its test (pixel -> ray -> pixel round trips, ``to_meta`` / ``camera_from_meta`` round trip);
4. for simlab to render it: its parameters as a section of ``simlab.camera_config.CameraConfig``
   (``[camera.<model>]``), which builds the camera (``make_camera``).

The torch geometry of colonorm (warping, integration, fusion: :mod:`colonorm.integrate`,
:mod:`colonorm.recon`) takes a pinhole ``K`` only: another model reaches it through
:meth:`Camera.network_view`, the pinhole its frames are re-gridded to.

numpy only at import; ``rays`` takes any array module with ``sqrt``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

__all__ = [
    "A1_READINGS", "AFFINE_CONVENTIONS", "C3VD_AFFINE", "C3VD_CALIBRATION_FILE", "C3VD_CENTER", "C3VD_MAX_HALF_ANGLE_DEG", "C3VD_PINHOLE_FIT", "C3VD_POLY",
    "C3VD_SIZE", "CAMERA_CLASSES", "CAMERA_MODELS", "LEGACY_AFFINE_CONVENTION", "AffineConvention", "Camera", "CameraError", "OmniCamera",
    "PinholeCamera", "affine_matrix", "affine_values", "c3vd_camera", "camera_from_meta", "camera_to_meta", "focal_from_fov",
    "parse_c3vd_calibration",
]

AFFINE_CONVENTIONS = ("c3vd-renderer", "c3vd-python-loader")
"""Readings of the omni calibration's ``(c, d, e)`` as the stretch matrix ``A`` (module docstring):
``'c3vd-renderer'``: ``A = [[c, e], [d, 1]]``; ``'c3vd-python-loader'``: ``A = [[c, d], [e, 1]]``."""
AffineConvention = Literal["c3vd-renderer", "c3vd-python-loader"]
LEGACY_AFFINE_CONVENTION = "c3vd-python-loader"
"""The reading of a ``meta.json`` omni camera that has no ``affine_convention`` (written before it existed)."""

# Olympus CF-HQ190L as calibrated by C3VD (docs/METHOD.md section 6), at 1350 x 1080, at the full precision
# of C3VD's published values (cfhq190l_omnidirectional_values.txt; the same digits as its example loader).
# The centre is 0-based (pixel centres at integers): the values file states it 1-based, one more.
C3VD_SIZE = (1350, 1080)
C3VD_CENTER = (678.544839263292, 542.975887548343)
C3VD_POLY = (769.243600037458, 0.0, -0.000812770624150226, 6.25674244578925e-07, -1.19662182144280e-09)
C3VD_AFFINE = (0.999986882249990, 0.00288273829525059, -0.00296316513429569)
C3VD_CALIBRATION_FILE = "cfhq190l_omnidirectional_values.txt"
"""The name of C3VD's published calibration values (in ``cfhq190l_omnidirectional_params.zip``): 11 numbers,
``width height cx cy a0 a2 a3 a4 c d e``, centre 1-based (:func:`parse_c3vd_calibration`)."""
A1_READINGS = ("drop", "keep")
"""What a C3VD calibration's a1 (the polynomial's linear term) becomes: ``'drop'`` (C3VD's renderer packs
``vec4(a0, a2, a3, a4)`` and never reads a1; the reading for C3VD files) or ``'keep'`` (OCamCalib's general model)."""
C3VD_MAX_HALF_ANGLE_DEG = 80.0
"""Field of view assumed for real C3VD (the same as simlab's c3vd_like preset)."""
C3VD_PINHOLE_FIT = {"fx": 802.319, "fy": 801.885, "cx": 668.286, "cy": 547.733}
"""C3VD's pinhole fit at 1350 x 1080 (valid near the image centre only; for reference)."""


class CameraError(ValueError):
    """Intrinsics that cannot describe a camera; the message names the source and the field."""


def _check_size(width, height, source: str) -> None:
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise CameraError(f"{source}: {name}: expected a positive integer, got {v!r}")


def _finite(*values) -> bool:
    try:
        return all(math.isfinite(float(v)) for v in values)
    except (TypeError, ValueError):
        return False


def affine_matrix(affine, convention: str = "c3vd-renderer") -> np.ndarray:
    """The stretch matrix ``A`` ``(2, 2)`` float64 with ``(u - cx, v - cy) = A (x', y')``, for the
    calibration values ``affine = (c, d, e)`` read in ``convention`` (one of :data:`AFFINE_CONVENTIONS`)."""
    c, d, e = (float(a) for a in affine)
    if convention == "c3vd-renderer":
        return np.array([[c, e], [d, 1.0]])  # GLM's column-major glm::mat2(c, d, e, 1)
    if convention == "c3vd-python-loader":
        return np.array([[c, d], [e, 1.0]])
    raise CameraError(f"affine_convention: expected one of {AFFINE_CONVENTIONS}, got {convention!r}")


def affine_values(matrix, convention: str = "c3vd-renderer") -> tuple[float, float, float]:
    """Inverse of :func:`affine_matrix`: ``(c, d, e)`` of a matrix ``[[., .], [., 1]]`` in ``convention``."""
    m = np.asarray(matrix, dtype=np.float64)
    if convention == "c3vd-renderer":
        return float(m[0, 0]), float(m[1, 0]), float(m[0, 1])
    if convention == "c3vd-python-loader":
        return float(m[0, 0]), float(m[0, 1]), float(m[1, 0])
    raise CameraError(f"affine_convention: expected one of {AFFINE_CONVENTIONS}, got {convention!r}")


def focal_from_fov(width: float, fov_deg: float) -> float:
    """Focal length in pixels of a pinhole whose horizontal field of view is ``fov_deg`` over ``width``."""
    return (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)


def _pixels(u, v, xp):
    """numpy: float64 arrays; any other array module: as given."""
    if xp is np:
        return np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
    return u, v


class Camera:
    """A calibrated camera: pixel <-> ray in the OpenCV camera frame (:class:`PinholeCamera`, :class:`OmniCamera`)."""

    model: str
    width: int
    height: int
    META_KEYS: tuple[str, ...] = ("width", "height")
    """The entries of a ``meta.json`` ``intrinsics`` object this model needs (:func:`camera_from_meta`)."""

    @classmethod
    def from_meta(cls, intr: dict) -> "Camera":
        """The camera of an ``intrinsics`` entry holding :attr:`META_KEYS` (size already checked);
        raises :class:`CameraError`, ``TypeError`` or ``ValueError`` (:func:`camera_from_meta` names the source)."""
        raise NotImplementedError

    @staticmethod
    def meta_text(intr: dict) -> str:
        """The intrinsics of an ``intrinsics`` entry in one line (colonorm's data report)."""
        raise NotImplementedError

    def network_view(self, width: int, height: int, fov_deg: float) -> "PinholeCamera":
        """The pinhole camera, ``width x height``, that this camera's frames are re-gridded to for the
        networks; ``fov_deg``: the horizontal field of view of a camera that is not a pinhole."""
        raise NotImplementedError

    @property
    def principal_point(self) -> tuple[float, float]:
        """The pixel the optical axis goes through."""
        raise NotImplementedError

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera for the image resized to ``width x height``."""
        raise NotImplementedError

    def cropped(self, x0: int, y0: int, width: int, height: int) -> "Camera":
        """The same camera for the crop ``[x0, x0 + width) x [y0, y0 + height)`` of its image."""
        raise NotImplementedError

    def rays(self, u, v, xp=np):
        """Unit ray directions ``(x, y, z)`` (three arrays shaped like ``u``) through pixels ``u, v``;
        ``xp``: the array module of ``u, v`` (numpy, drjit, torch: anything with ``sqrt``)."""
        raise NotImplementedError

    def in_fov(self, z):
        """Which unit rays, given by their z components (any array module), lie inside the field of view."""
        raise NotImplementedError

    def valid(self, dirs) -> np.ndarray:
        """Which ray directions ``(..., 3)`` lie inside the field of view."""
        return self.in_fov(np.asarray(dirs)[..., 2])

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Rays through every pixel centre, ``(H, W, 3)`` float64, and the field-of-view mask ``(H, W)``."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        d = np.stack(self.rays(u, v), axis=-1)
        return d, self.valid(d)

    def project(self, points_cam) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel ``(u, v)`` of camera-frame points ``(..., 3)`` and a mask of the points the camera sees."""
        raise NotImplementedError

    def to_meta(self) -> dict:
        """The intrinsics as plain JSON-able data: ``meta.json``'s ``intrinsics`` entry (:func:`camera_from_meta`)."""
        raise NotImplementedError


@dataclass(frozen=True)
class PinholeCamera(Camera):
    """Pinhole camera ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels of a ``width x height`` image."""

    width: int
    """Image width in pixels."""
    height: int
    """Image height in pixels."""
    fx: float
    """Focal length along x in pixels."""
    fy: float
    """Focal length along y in pixels."""
    cx: float
    """Principal point x in pixels (pixel centres at integers)."""
    cy: float
    """Principal point y in pixels."""
    model: str = field(default="pinhole", init=False)
    META_KEYS = ("width", "height", "K")

    def __post_init__(self):
        _check_size(self.width, self.height, "pinhole camera")
        if not (_finite(self.fx, self.fy, self.cx, self.cy) and self.fx > 0 and self.fy > 0):
            raise CameraError(f"pinhole camera: expected finite fx, fy > 0 and cx, cy, got "
                              f"fx={self.fx}, fy={self.fy}, cx={self.cx}, cy={self.cy}")

    @classmethod
    def from_fov(cls, width: int, height: int, fov_deg: float) -> "PinholeCamera":
        """Square pixels, principal point at the image centre, horizontal field of view ``fov_deg``."""
        if not (_finite(fov_deg) and 0.0 < fov_deg < 180.0):
            raise CameraError(f"fov_deg: expected 0 < fov_deg < 180, got {fov_deg}")
        f = focal_from_fov(width, fov_deg)
        return cls(int(width), int(height), f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    @classmethod
    def from_K(cls, K, width: int, height: int) -> "PinholeCamera":
        """From a 3x3 intrinsic matrix (zero skew)."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise CameraError(f"K: expected a finite 3x3 matrix, got shape {K.shape}")
        if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or np.any(np.abs(K[2] - [0, 0, 1]) > 1e-9) or K[1, 0] != 0:
            raise CameraError(f"K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        return cls(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def fov_deg(self) -> tuple[float, float]:
        """(horizontal, vertical) field of view in degrees, edge to edge of the image."""
        h = math.degrees(math.atan((self.cx + 0.5) / self.fx) + math.atan((self.width - 0.5 - self.cx) / self.fx))
        v = math.degrees(math.atan((self.cy + 0.5) / self.fy) + math.atan((self.height - 0.5 - self.cy) / self.fy))
        return h, v

    def rays(self, u, v, xp=np):
        u, v = _pixels(u, v, xp)
        x = (u - self.cx) / self.fx
        y = (v - self.cy) / self.fy
        inv = 1.0 / xp.sqrt(x * x + y * y + 1.0)
        return x * inv, y * inv, inv

    def in_fov(self, z):
        """In front of the camera (z > 0)."""
        return z > 0

    def project(self, points_cam) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel ``(u, v)`` of camera-frame points ``(..., 3)`` and a mask of the points in front (z > 0)."""
        p = np.asarray(points_cam, dtype=np.float64)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * p[..., 0] / z + self.cx
            v = self.fy * p[..., 1] / z + self.cy
        return u, v, z > 0

    def resized(self, width: int, height: int) -> "PinholeCamera":
        """The same camera for the image resized to ``width x height`` (pixel-centre convention)."""
        _check_size(width, height, "resize")
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(int(width), int(height), self.fx * sx, self.fy * sy,
                             sx * (self.cx + 0.5) - 0.5, sy * (self.cy + 0.5) - 0.5)

    def cropped(self, x0: int, y0: int, width: int, height: int) -> "PinholeCamera":
        """The same camera for the crop ``[x0, x0 + width) x [y0, y0 + height)`` of its image."""
        _check_size(width, height, "crop")
        return PinholeCamera(int(width), int(height), self.fx, self.fy, self.cx - x0, self.cy - y0)

    def to_meta(self) -> dict:
        return {"model": "pinhole", "width": self.width, "height": self.height, "K": self.K.tolist()}

    @classmethod
    def from_meta(cls, intr: dict) -> "PinholeCamera":
        return cls.from_K(intr["K"], intr["width"], intr["height"])

    @staticmethod
    def meta_text(intr: dict) -> str:
        K = intr["K"]
        return f"fx {K[0][0]:.2f}, fy {K[1][1]:.2f}, cx {K[0][2]:.2f}, cy {K[1][2]:.2f}"

    def network_view(self, width: int, height: int, fov_deg: float) -> "PinholeCamera":
        """Itself, resized to ``width x height`` (``fov_deg`` is not used: a pinhole keeps its own)."""
        return self.resized(width, height) if (width, height) != (self.width, self.height) else self

    @property
    def principal_point(self) -> tuple[float, float]:
        return float(self.cx), float(self.cy)


@dataclass(frozen=True)
class OmniCamera(Camera):
    """Scaramuzza omnidirectional camera (formula in the module docstring)."""

    width: int
    """Image width in pixels."""
    height: int
    """Image height in pixels."""
    cx: float
    """Distortion centre x in pixels."""
    cy: float
    """Distortion centre y in pixels."""
    poly: tuple[float, ...]
    """a0, a1, ...: the ray's z component as a polynomial of rho (pixels)."""
    affine: tuple[float, float, float]
    """(c, d, e) of the stretch matrix A, read as ``affine_convention`` says."""
    max_half_angle: float
    """Rays further than this from the optical axis (radians) are outside the field of view."""
    affine_convention: AffineConvention = "c3vd-renderer"
    """How (c, d, e) form A: 'c3vd-renderer' ``[[c, e], [d, 1]]`` (C3VD's ground-truth renderer, GLM's
    column-major ``mat2(c, d, e, 1)``) or 'c3vd-python-loader' ``[[c, d], [e, 1]]`` (C3VD's example loader)."""
    model: str = field(default="omni", init=False)
    META_KEYS = ("width", "height", "center", "poly", "affine")

    def __post_init__(self):
        _check_size(self.width, self.height, "omni camera")
        if len(self.poly) < 2 or not _finite(*self.poly) or self.poly[0] <= 0:
            raise CameraError(f"omni camera: poly: expected >= 2 finite coefficients with a0 > 0, got {list(self.poly)}")
        if len(self.affine) != 3 or not _finite(*self.affine) or abs(self.affine[0] - self.affine[1] * self.affine[2]) < 1e-9:
            raise CameraError(f"omni camera: affine: expected 3 finite values (c, d, e) with c - d e != 0, got {list(self.affine)}")
        if not (_finite(self.cx, self.cy) and _finite(self.max_half_angle) and 0 < self.max_half_angle < math.pi):
            raise CameraError(f"omni camera: expected a finite centre and 0 < max_half_angle < pi, got "
                              f"({self.cx}, {self.cy}), {self.max_half_angle}")
        if self.affine_convention not in AFFINE_CONVENTIONS:
            raise CameraError(f"omni camera: affine_convention: expected one of {AFFINE_CONVENTIONS}, "
                              f"got {self.affine_convention!r}")

    @property
    def affine_matrix(self) -> np.ndarray:
        """The stretch matrix ``A`` ``(2, 2)``: ``(u - cx, v - cy) = A (x', y')``."""
        return affine_matrix(self.affine, self.affine_convention)

    @property
    def focal_px(self) -> float:
        """Pixels per radian at the distortion centre (``a0``), for choosing resampling scales."""
        return float(self.poly[0])

    def _f(self, rho):
        """``a0 + a1 rho + ...`` (Horner), for ``rho`` of any array module."""
        out = self.poly[-1] + 0.0 * rho
        for a in reversed(self.poly[:-1]):
            out = out * rho + a
        return out

    def _df(self, rho):
        out = np.zeros_like(rho, dtype=np.float64)
        for k in range(len(self.poly) - 1, 0, -1):
            out = out * rho + k * self.poly[k]
        return out

    def rays(self, u, v, xp=np):
        u, v = _pixels(u, v, xp)
        (a, b), (g, h) = self.affine_matrix.tolist()
        det = a * h - b * g
        du, dv = u - self.cx, v - self.cy
        x = (h / det) * du + (-b / det) * dv  # A^-1 (du, dv)
        y = (-g / det) * du + (a / det) * dv
        z = self._f(xp.sqrt(x * x + y * y))
        inv = 1.0 / xp.sqrt(x * x + y * y + z * z)
        return x * inv, y * inv, z * inv

    def in_fov(self, z):
        """Within ``max_half_angle`` of the optical axis."""
        return z >= math.cos(self.max_half_angle) - 1e-12

    def _theta_table(self) -> tuple[np.ndarray, np.ndarray]:
        """theta(rho) sampled densely over the range where it increases (the invertible part)."""
        rho = np.linspace(0.0, 2.0 * math.hypot(self.width, self.height), 20001)
        theta = np.arctan2(rho, self._f(rho))
        bad = np.flatnonzero(np.diff(theta) <= 0)
        stop = bad[0] if len(bad) else len(theta) - 1
        return rho[: stop + 1], theta[: stop + 1]

    def project(self, points_cam) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel ``(u, v)`` of camera-frame points ``(..., 3)`` and a mask of points in the field of view."""
        p = np.asarray(points_cam, dtype=np.float64)
        r_xy = np.hypot(p[..., 0], p[..., 1])
        theta = np.arctan2(r_xy, p[..., 2])
        rho_t, theta_t = self._theta_table()
        rho = np.interp(theta, theta_t, rho_t)
        s, co = np.sin(theta), np.cos(theta)
        for _ in range(3):  # Newton on g(rho) = f(rho) sin(theta) - rho cos(theta) = 0
            rho = rho - (self._f(rho) * s - rho * co) / (self._df(rho) * s - co)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(r_xy > 0, rho * p[..., 0] / np.where(r_xy > 0, r_xy, 1.0), 0.0)
            y = np.where(r_xy > 0, rho * p[..., 1] / np.where(r_xy > 0, r_xy, 1.0), 0.0)
        (a, b), (g, h) = self.affine_matrix
        u = a * x + b * y + self.cx
        v = g * x + h * y + self.cy
        ok = (theta <= min(self.max_half_angle, theta_t[-1])) & np.isfinite(u) & np.isfinite(v)
        return u, v, ok

    def resized(self, width: int, height: int) -> "OmniCamera":
        """The same camera for the image resized to ``width x height``, exact also when not isotropic.

        With ``sx, sy`` the scales, ``(u' - cx', v' - cy') = diag(sx, sy) A (x', y')``
        ``= A' (sy x', sy y')`` with ``A'`` = ``A`` with its first row times ``sx/sy`` (its ``[1, 1]``
        stays 1), and the ray ``(x', y', f(rho))`` is parallel to ``(sy x', sy y', sy f(sy rho / sy))``:
        so ``a_k -> a_k sy^(1-k)``, and the (c, d, e) of ``A'`` in the same convention (renderer:
        ``c, e -> c sx/sy, e sx/sy``; python loader: ``c, d -> c sx/sy, d sx/sy``).
        """
        _check_size(width, height, "resize")
        sx, sy = width / self.width, height / self.height
        m = self.affine_matrix
        m[0] *= sx / sy
        return OmniCamera(int(width), int(height), sx * (self.cx + 0.5) - 0.5, sy * (self.cy + 0.5) - 0.5,
                          tuple(float(a) * sy ** (1 - k) for k, a in enumerate(self.poly)),
                          affine_values(m, self.affine_convention), self.max_half_angle, self.affine_convention)

    def cropped(self, x0: int, y0: int, width: int, height: int) -> "OmniCamera":
        """The same camera for the crop ``[x0, x0 + width) x [y0, y0 + height)`` of its image."""
        _check_size(width, height, "crop")
        return OmniCamera(int(width), int(height), self.cx - x0, self.cy - y0, self.poly, self.affine,
                          self.max_half_angle, self.affine_convention)

    def to_meta(self) -> dict:
        A = "[[c, e], [d, 1]]" if self.affine_convention == "c3vd-renderer" else "[[c, d], [e, 1]]"
        return {"model": "omni", "width": self.width, "height": self.height, "center": [self.cx, self.cy],
                "poly": list(self.poly), "affine": list(self.affine), "affine_convention": self.affine_convention,
                "max_half_angle_deg": math.degrees(self.max_half_angle),
                "formula": f"ray = (x', y', sum_k poly[k] rho^k), (x', y') = A^-1 (u - cx, v - cy), A = {A}"}

    @classmethod
    def from_meta(cls, intr: dict) -> "OmniCamera":
        """An entry without ``affine_convention`` reads as :data:`LEGACY_AFFINE_CONVENTION` (:func:`camera_from_meta`)."""
        center = [float(c) for c in intr["center"]]
        affine = tuple(float(a) for a in intr["affine"])
        if len(center) != 2:
            raise CameraError(f"center: expected [cx, cy], got {intr['center']}")
        convention = intr.get("affine_convention", LEGACY_AFFINE_CONVENTION)
        if convention not in AFFINE_CONVENTIONS:
            raise CameraError(f"affine_convention: expected one of {AFFINE_CONVENTIONS}, got {convention!r}")
        return cls(int(intr["width"]), int(intr["height"]), center[0], center[1], tuple(float(a) for a in intr["poly"]),
                   affine, math.radians(float(intr.get("max_half_angle_deg", C3VD_MAX_HALF_ANGLE_DEG))), convention)

    @staticmethod
    def meta_text(intr: dict) -> str:
        return (f"centre ({intr['center'][0]:.2f}, {intr['center'][1]:.2f}), a0 {intr['poly'][0]:.3f}, "
                f"{len(intr['poly'])} coefficients, max half angle {intr['max_half_angle_deg']:.1f} deg")

    def network_view(self, width: int, height: int, fov_deg: float) -> "PinholeCamera":
        """The pinhole of horizontal field of view ``fov_deg``, principal point at the image centre (undistortion)."""
        return PinholeCamera.from_fov(width, height, fov_deg)

    @property
    def principal_point(self) -> tuple[float, float]:
        return float(self.cx), float(self.cy)


CAMERA_CLASSES: dict[str, type[Camera]] = {cls.model: cls for cls in (PinholeCamera, OmniCamera)}
"""The camera models: name (``meta.json``'s ``intrinsics.model``, simlab's ``camera.model``) -> class."""
CAMERA_MODELS = tuple(CAMERA_CLASSES)
"""The names of the camera models, in :data:`CAMERA_CLASSES`'s order."""


def c3vd_camera(width: int = C3VD_SIZE[0], height: int = C3VD_SIZE[1],
                max_half_angle_deg: float = C3VD_MAX_HALF_ANGLE_DEG,
                affine_convention: AffineConvention = "c3vd-renderer") -> OmniCamera:
    """The C3VD calibration (docs/METHOD.md section 6), rescaled to images of ``width x height``.

    ``affine_convention`` defaults to 'c3vd-renderer', the reading of C3VD's ground-truth renderer,
    which rendered the data set's depth and normals (module docstring); 'c3vd-python-loader' gives
    the reading of C3VD's example loader (up to 0.33 degrees away at the edge of the field of view).
    """
    cam = OmniCamera(*C3VD_SIZE, *C3VD_CENTER, C3VD_POLY, C3VD_AFFINE, math.radians(max_half_angle_deg), affine_convention)
    return cam if (width, height) == C3VD_SIZE else cam.resized(width, height)


def parse_c3vd_calibration(text: str, source: str = C3VD_CALIBRATION_FILE, a1: str = "drop",
                           max_half_angle_deg: float = C3VD_MAX_HALF_ANGLE_DEG,
                           affine_convention: AffineConvention = "c3vd-renderer") -> OmniCamera:
    """The camera of C3VD's calibration values file (:data:`C3VD_CALIBRATION_FILE`), at its own size.

    The file holds whitespace-separated numbers: the published 11, ``width height cx cy a0 a2 a3 a4 c d e``,
    or 12 with a1 after a0 (the order of C3VD's renderer's ``Intrinsics``). The centre is 1-based
    (OCamCalib's MATLAB pixels) and becomes ``(cx - 1, cy - 1)``, as C3VD's example loader uses it. ``a1``
    (:data:`A1_READINGS`): ``'drop'`` sets the linear term to 0 as C3VD's renderer does, ``'keep'`` keeps it.
    Errors name ``source`` and say what came.
    """
    if a1 not in A1_READINGS:
        raise CameraError(f"a1: expected one of {A1_READINGS}, got {a1!r}")
    words = text.split()
    if len(words) not in (11, 12):
        raise CameraError(f"{source}: expected 11 numbers (width height cx cy a0 a2 a3 a4 c d e) or 12 (with a1 "
                          f"after a0), got {len(words)}")
    try:
        values = [float(w) for w in words]
    except ValueError:
        bad = next(w for w in words if not _is_number(w))
        raise CameraError(f"{source}: {bad[:40]!r} is not a number") from None
    if len(values) == 11:
        values.insert(5, 0.0)
    w, h, cx, cy, a0, a1_value, a2, a3, a4, c, d, e = values
    if w != int(w) or h != int(h) or w < 1 or h < 1:
        raise CameraError(f"{source}: width, height: expected positive integers, got {words[0]} {words[1]}")
    poly = (a0, a1_value if a1 == "keep" else 0.0, a2, a3, a4)
    try:
        return OmniCamera(int(w), int(h), cx - 1.0, cy - 1.0, poly, (c, d, e), math.radians(max_half_angle_deg),
                          affine_convention)
    except CameraError as err:
        raise CameraError(f"{source}: {err}") from None


def _is_number(word: str) -> bool:
    try:
        float(word)
        return True
    except ValueError:
        return False


def camera_from_meta(intr, source: str = "meta.json") -> Camera:
    """The camera of a ``meta.json`` ``intrinsics`` entry (:meth:`Camera.to_meta`); errors name ``source`` and the field.

    pinhole: ``{"model": "pinhole", "width", "height", "K"}``; omni: ``{"model": "omni", "width",
    "height", "center": [cx, cy], "poly": [a0, ...], "affine": [c, d, e], "affine_convention",
    "max_half_angle_deg"}`` (a ``formula`` entry is for people and not read). An omni entry without
    ``affine_convention`` was written before the field existed, by simlab's python-loader reading,
    and reads as :data:`LEGACY_AFFINE_CONVENTION` (``'c3vd-python-loader'``), so old sequences keep
    the rays they were rendered with.
    """
    if not isinstance(intr, dict):
        raise CameraError(f"{source}: intrinsics: expected an object, got {type(intr).__name__}")
    model = intr.get("model")
    cls = CAMERA_CLASSES.get(model) if isinstance(model, str) else None
    if cls is None:
        names = [repr(m) for m in CAMERA_CLASSES]
        raise CameraError(f"{source}: unknown camera model {model!r} (expected {', '.join(names[:-1])} or {names[-1]})")
    missing = [k for k in cls.META_KEYS if k not in intr]
    if missing:
        raise CameraError(f"{source}: intrinsics of a {model} camera lack {', '.join(missing)}")
    _check_size(intr["width"], intr["height"], f"{source}: intrinsics")
    try:
        return cls.from_meta(intr)
    except CameraError as e:
        raise CameraError(f"{source}: {e}") from None
    except (TypeError, ValueError) as e:
        raise CameraError(f"{source}: intrinsics of a {model} camera: {e}") from None


def camera_to_meta(camera: Camera) -> dict:
    """Inverse of :func:`camera_from_meta`."""
    return camera.to_meta()
