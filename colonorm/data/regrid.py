"""Re-gridding frames to another camera of the same centre and axes: undistortion, resizing, cropping.

Undistortion maps the omnidirectional (Scaramuzza) image to a pinhole image of chosen field of view
and size; resizing and cropping are the same operation between two pinhole cameras. The two cameras
share the camera frame (OpenCV: +x right, +y down, +z forward), so only the pixel grid changes:
for every output pixel, the output camera's ray is projected into the source camera
(:meth:`OmniCamera.project` inverts the polynomial numerically) and the frame is sampled there.

* colour: bilinear (``cv2.remap``); when the output samples the source more coarsely than 1.25
  source pixels per output pixel (median over the image), the source is first shrunk with
  ``cv2.INTER_AREA`` so the result is not aliased;
* depth: the **nearest** source pixel (never a blend across a depth edge). Its 3-D point
  ``X = z_src * r_src / r_src.z`` lies on the neighbour's ray, not on the output ray, so in
  ``'tangent'`` mode (the default) ``X`` is moved along the surface's tangent plane (the ground-truth
  normal ``n`` there) onto the output ray: ``z_new = (n . X) / (n . r_dst) * r_dst.z``. This is exact
  for planar patches. Where the plane is within ~84 degrees of grazing (``|n . r_dst| < 0.1``), the
  normal is unknown, or the correction would exceed 10 %, the neighbour's own z-depth is kept
  (``'nearest'`` mode keeps it everywhere: z-depth is measured along the shared optical axis, so the
  neighbour's point keeps its z);
* normals: camera frame, so unchanged by re-gridding; bilinear, then renormalised (valid where the
  nearest source normal is valid);
* masks (occlusion, specular, tissue, field of view, validity) and object ids: nearest.

Output pixels whose ray leaves the source image or field of view get ``fov_mask = False``, colour 0,
and invalid depth and normals.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from colonorm.layout.cameras import CAMERA_MODELS, Camera, PinholeCamera
from colonorm.data.c3vd import DataError, Frame
from colonorm.configs import DEPTH_MODES, ViewConfig  # noqa: F401  (defined there, torch-free)


class Regrid:
    """Precomputed maps from camera ``src`` to camera ``dst`` (same centre and axes); :meth:`apply` re-grids frames.

    Shapes: ``src`` images ``(H, W, ...)``, outputs ``(H', W', ...)`` with ``dst``'s size.
    """

    def __init__(self, src: Camera, dst: Camera, depth_mode: str = "tangent"):
        if depth_mode not in DEPTH_MODES:
            raise ValueError(f"depth_mode: expected one of {DEPTH_MODES}, got {depth_mode!r}")
        self.src, self.dst, self.depth_mode = src, dst, depth_mode
        W, H = src.width, src.height
        d_dst, fov_dst = dst.pixel_rays()
        u, v, ok = src.project(d_dst)
        inside = ok & fov_dst & np.isfinite(u) & np.isfinite(v) & (u > -0.5) & (u < W - 0.5) & (v > -0.5) & (v < H - 0.5)
        u = np.where(inside, u, -10.0)
        v = np.where(inside, v, -10.0)
        self.iu = np.clip(np.floor(u + 0.5), 0, W - 1).astype(np.intp)
        self.iv = np.clip(np.floor(v + 0.5), 0, H - 1).astype(np.intp)
        r_src = np.stack(src.rays(self.iu, self.iv), axis=-1)
        self.inside = inside & src.valid(r_src)
        self.coverage = float(self.inside.mean())
        """Fraction of output pixels that see into the source's field of view."""
        self._q_src = r_src / r_src[..., 2:3]  # X = z * q_src: the 3-D point of a z-depth on the neighbour's ray
        self._d_dst = d_dst
        self.map_x, self.map_y = u.astype(np.float32), v.astype(np.float32)
        # colour: shrink the source first when the output samples it coarsely
        ju = np.gradient(u, axis=1), np.gradient(u, axis=0)
        jv = np.gradient(v, axis=1), np.gradient(v, axis=0)
        det = np.abs(ju[0] * jv[1] - ju[1] * jv[0])
        core = self.inside.copy()
        core[[0, -1], :] = False
        core[:, [0, -1]] = False
        footprint = float(np.sqrt(np.median(det[core]))) if core.any() else 1.0
        self.prefilter = None
        self._cmap_x, self._cmap_y = self.map_x, self.map_y
        if footprint > 1.25:
            pw, ph = max(2, int(round(W / footprint))), max(2, int(round(H / footprint)))
            self.prefilter = (pw, ph)
            self._cmap_x = np.where(inside, (pw / W) * (u + 0.5) - 0.5, -10.0).astype(np.float32)
            self._cmap_y = np.where(inside, (ph / H) * (v + 0.5) - 0.5, -10.0).astype(np.float32)

    def _gather(self, img: np.ndarray) -> np.ndarray:
        return img[self.iv, self.iu]

    def color(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W, 3) float32 -> (H', W', 3) float32, 0 outside the source."""
        src = rgb
        if self.prefilter is not None:
            src = cv2.resize(rgb, self.prefilter, interpolation=cv2.INTER_AREA)
        out = cv2.remap(src, self._cmap_x, self._cmap_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return out * self.inside[..., None].astype(out.dtype)

    def depth(self, depth_mm: np.ndarray, valid: np.ndarray, normals: np.ndarray | None = None,
              normals_valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) z-depth and valid mask (+ optional normals) -> (H', W') float32 z-depth and valid mask (module docstring)."""
        z = self._gather(depth_mm).astype(np.float64)
        ok = self._gather(valid) & self.inside
        if self.depth_mode == "tangent" and normals is not None:
            n = self._gather(normals).astype(np.float64)
            X = z[..., None] * self._q_src
            denom = np.sum(n * self._d_dst, axis=-1)
            facing = denom < -0.1
            if normals_valid is not None:
                facing &= self._gather(normals_valid)
            with np.errstate(divide="ignore", invalid="ignore"):
                z_new = np.sum(n * X, axis=-1) / np.where(facing, denom, -1.0) * self._d_dst[..., 2]
            use = facing & ok & np.isfinite(z_new) & (np.abs(z_new - z) <= 0.1 * z)
            z = np.where(use, z_new, z)
        return np.where(ok, z, 0.0).astype(np.float32), ok

    def normals(self, normals: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) unit normals + valid mask -> (H', W', 3) bilinear, renormalised; and the valid mask."""
        n_in = np.ascontiguousarray(normals, dtype=np.float32)
        ok_src = valid.all() or not n_in[~valid].any()  # the decoders already store 0 where invalid
        lin = cv2.remap(n_in if ok_src else n_in * valid[..., None], self.map_x, self.map_y,
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        nearest = self._gather(normals)
        norm = np.linalg.norm(lin, axis=-1, keepdims=True)
        n = np.where(norm > 1e-3, lin / np.maximum(norm, 1e-12), nearest)
        ok = self._gather(valid) & self.inside
        return np.where(ok[..., None], n, 0.0).astype(np.float32), ok

    def mask(self, mask: np.ndarray) -> np.ndarray:
        """(H, W) bool -> (H', W') bool, nearest; False outside the source."""
        return self._gather(mask) & self.inside

    def apply(self, frame: Frame) -> Frame:
        """The frame as the ``dst`` camera would have seen it (module docstring for each field)."""
        changes = {"rgb": self.color(frame.rgb), "fov_mask": self.mask(frame.fov_mask)}
        if frame.depth_mm is not None:
            changes["depth_mm"], changes["depth_valid"] = self.depth(frame.depth_mm, frame.depth_valid, frame.normals_cam,
                                                                     frame.normals_valid)
        if frame.normals_cam is not None:
            changes["normals_cam"], changes["normals_valid"] = self.normals(frame.normals_cam, frame.normals_valid)
        for name in ("occlusion", "specular", "tissue"):
            if getattr(frame, name) is not None:
                changes[name] = self.mask(getattr(frame, name))
        if frame.objects is not None:
            changes["objects"] = np.where(self.inside, self._gather(frame.objects), 0).astype(np.uint8)
        return dataclasses.replace(frame, **changes)


def crop_frame(frame: Frame, x0: int, y0: int, width: int, height: int) -> Frame:
    """The crop ``[x0, x0 + width) x [y0, y0 + height)`` of every image of a frame."""
    sl = (slice(y0, y0 + height), slice(x0, x0 + width))
    changes = {}
    for f in dataclasses.fields(frame):
        value = getattr(frame, f.name)
        if isinstance(value, np.ndarray) and value.ndim >= 2 and f.name != "world_T_cam":
            changes[f.name] = np.ascontiguousarray(value[sl])
    return dataclasses.replace(frame, **changes)


class View:
    """A camera's frames as the networks see them: optional crop, then undistortion or resizing to a pinhole.

    ``camera`` is the output :class:`PinholeCamera`; :meth:`apply` maps a native frame to it.
    """

    def __init__(self, camera: Camera, cfg: ViewConfig = ViewConfig()):
        self.cfg = cfg
        self.native = camera
        src = camera
        if cfg.crop is not None:
            x0, y0, w, h = cfg.crop
            if x0 + w > camera.width or y0 + h > camera.height:
                raise DataError(f"crop: ({x0}, {y0}, {w}, {h}) does not fit in the {camera.width}x{camera.height} image")
            src = camera.cropped(x0, y0, w, h)
        size = tuple(cfg.resolution) if cfg.resolution is not None else (src.width, src.height)
        if not isinstance(src, Camera):
            raise DataError(f"camera: expected a camera model ({', '.join(CAMERA_MODELS)}), got {type(src).__name__}")
        self.camera = src.network_view(size[0], size[1], cfg.fov_deg)
        self.regrid = None if self.camera == src else Regrid(src, self.camera, cfg.depth_mode)
        if self.regrid is not None and self.regrid.coverage < 0.5:
            raise DataError(f"fov_deg: only {100 * self.regrid.coverage:.0f} % of the {size[0]}x{size[1]} pinhole view "
                            f"(horizontal field of view {cfg.fov_deg} degrees) lies inside the {src.model} camera's "
                            "field of view; choose a smaller fov_deg")

    def apply(self, frame: Frame) -> Frame:
        if self.cfg.crop is not None:
            frame = crop_frame(frame, *self.cfg.crop)
        return frame if self.regrid is None else self.regrid.apply(frame)


def undistort(frame: Frame, camera: Camera, fov_deg: float = 100.0, resolution: tuple[int, int] | None = None,
              depth_mode: str = "tangent") -> tuple[Frame, PinholeCamera]:
    """One frame of ``camera`` re-gridded to a pinhole of horizontal field of view ``fov_deg`` (same size by default)."""
    view = View(camera, ViewConfig(resolution=resolution, fov_deg=fov_deg, depth_mode=depth_mode))
    return view.apply(frame), view.camera
