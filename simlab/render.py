"""Rendering a sequence: one scene, a camera and light that move, ground truth and RGB per frame.

The scene is built once (:func:`simlab.scene.scene_dict`). Each frame only changes the camera pose
(opaque drjit variables in :class:`SimlabSensor`) and the light's ``to_world`` (through
``mi.traverse``), so drjit reuses its compiled kernels from the second frame on.

The scene holds a list of :class:`simlab.scene.Shape` (the colon first; fluid and bubbles may follow).
Ground truth comes from one ray per pixel *centre* (exact, no jitter), for the first surface the ray
hits, whichever shape it is: z-depth, camera-frame
normals facing the camera (``render.normals``: the interpolated shading normal ``si.sh_frame.n``, or
the flat face normal ``si.n`` that C3VD's renderer writes), the object id of the shape hit, face ids
of the colon (the first shape), occlusion (the ray continued
behind the surface meets another surface within ``occlusion_range_mm`` of depth), and the direct
specular radiance of the mucus layer (the BSDF's glossy component evaluated towards the light, with a
shadow ray), which thresholded gives the specular mask. RGB is path traced with the same camera model through the Python sensor;
with ``render.denoise = 'oidn'`` the path-traced image is denoised by Intel Open Image Denoise,
guided by albedo and normal AOVs rendered with the same samples (:meth:`Renderer.aux`). Only the RGB
image is denoised, never the ground truth.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from simlab.backend import mitsuba
from simlab.camera_config import Camera
from simlab.config import DENOISE_QUALITIES, DENOISERS, ConfigError, LightConfig, MaterialConfig, RenderConfig
from simlab.scene import Shape, Surface, light_profile, scene_dict, tissue_shape

SENSOR_PLUGIN = "simlab_camera"


def _define_sensor(mi):
    """The ``simlab_camera`` Mitsuba sensor: rays from a :class:`simlab.camera_config.Camera`.

    Its pose is the OpenCV ``world_T_cam`` itself (no axis flip: the camera model already works in
    OpenCV axes); rays outside the camera's field of view get weight 0 (black, as C3VD's corners).
    """
    import drjit as dr

    class SimlabSensor(mi.Sensor):
        def __init__(self, props):
            super().__init__(props)
            self.camera = None
            self.set_pose(np.eye(4))

        def set_pose(self, world_T_cam: np.ndarray) -> None:
            m = np.asarray(world_T_cam, dtype=np.float64)
            self.rot = mi.Matrix3f(m[:3, :3].astype(np.float32))
            self.origin = mi.Point3f(*[float(x) for x in m[:3, 3]])
            dr.make_opaque(self.rot, self.origin)

        # Argument names are Mitsuba's own (sample1 = wavelength, sample2 = film position, sample3 =
        # aperture): its differentiable integrators (prb, used by simlab.diffrender) pass them by name.
        def sample_ray(self, time, sample1, sample2, sample3, active=True):
            size = self.film().size()
            u = sample2.x * size.x - 0.5
            v = sample2.y * size.y - 0.5
            x, y, z = self.camera.rays(u, v, xp=dr)
            d_cam = mi.Vector3f(x, y, z)
            ray = mi.Ray3f(self.origin, self.rot @ d_cam, time, [])
            inside = self.camera.in_fov(z)
            return ray, dr.select(inside, mi.Color3f(1.0), mi.Color3f(0.0))

        def sample_ray_differential(self, time, sample1, sample2, sample3, active=True):
            ray, weight = self.sample_ray(time, sample1, sample2, sample3, active)
            return mi.RayDifferential3f(ray), weight

        def to_string(self):
            return f"SimlabSensor[{self.camera}]"

    mi.register_sensor(SENSOR_PLUGIN, lambda props: SimlabSensor(props))


@dataclass
class GroundTruth:
    """Per-pixel ground truth of one frame (camera frame, mm)."""

    depth_mm: np.ndarray
    """(H, W) float32 z-depth; 0 where the ray hits nothing or lies outside the field of view."""
    normals_cam: np.ndarray
    """(H, W, 3) float32 unit normals in the OpenCV camera frame, facing the camera; 0 where no hit
    (shading or face normals, as ``render.normals`` says)."""
    face_id: np.ndarray
    """(H, W) int32 index of the face hit, -1 where none."""
    occlusion: np.ndarray
    """(H, W) bool: the surface seen here hides another surface within the occlusion range."""
    specular: np.ndarray
    """(H, W) float32 direct specular radiance of the mucus layer (image units, grey)."""
    valid: np.ndarray
    """(H, W) bool: inside the field of view and hitting a surface."""
    object_id: np.ndarray | None = None
    """(H, W) uint8 object id of the shape hit (:attr:`simlab.scene.Shape.object_id`), 0 where none."""
    tissue: np.ndarray | None = None
    """(H, W) bool: the shape hit is tissue."""


def sampler_seed(seed: int) -> int:
    """A seed for Mitsuba's sampler (an unsigned 32-bit integer) from any int >= 0: ``seed mod 2^32``,
    so every seed below 2^32 renders as it always did and larger ones wrap instead of overflowing."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    return int(seed) % 2**32


class Renderer:
    """Renders frames of a scene of shapes under a co-located spot light, for any sequence of poses.

    ``shapes``: a list of :class:`simlab.scene.Shape` whose first is a tissue mesh (the colon: face ids
    and coverage are its faces), or a single :class:`simlab.scene.Surface`, which becomes that tissue
    shape with ``material`` (textured from ``seed``). ``material`` also says whether the specular ground
    truth is computed (the 'mucus' model). Other parameters mirror the config sections; ``camera``
    comes from :func:`simlab.camera_config.make_camera`.
    """

    def __init__(self, shapes: Surface | list[Shape], camera: Camera, material: MaterialConfig, light: LightConfig,
                 render: RenderConfig, seed: int = 0):
        shapes = [tissue_shape(shapes, material, seed)] if isinstance(shapes, Surface) else list(shapes)
        if not shapes or not shapes[0].tissue or not isinstance(shapes[0].geometry, Surface):
            raise ValueError("shapes: expected a list whose first shape is a tissue mesh (the colon)")
        self.mi = mi = mitsuba()
        _define_sensor(mi)
        self.camera, self.material, self.light, self.render_cfg = camera, material, light, render
        self.shapes = tuple(shapes)
        self.scene = mi.load_dict(scene_dict(mi, shapes, light, render, camera.width, camera.height))
        self.sensor = self.scene.sensors()[0]
        self.sensor.camera = camera
        self.params = mi.traverse(self.scene)
        self.n_faces = len(shapes[0].geometry.faces)
        self._object_tables = self._shape_tables(shapes)
        dirs, inside = camera.pixel_rays()
        self._dirs_cam = dirs.reshape(-1, 3)
        self._inside = inside.reshape(-1)
        self._light_offset = np.asarray(light.offset_mm, dtype=np.float64)
        self._pose = np.eye(4)
        self._aov_integrator = None
        if render.denoise == "oidn":
            require_oidn()

    # -- pose ---------------------------------------------------------------------------------

    def set_pose(self, world_T_cam: np.ndarray) -> None:
        """Move camera and light (light at ``offset_mm`` in the camera frame, along its +z)."""
        m = np.asarray(world_T_cam, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise ValueError(f"world_T_cam: expected a finite 4x4 matrix, got shape {m.shape}")
        self._pose = m
        self.sensor.set_pose(m)
        light = m.copy()
        light[:3, 3] = m[:3, 3] + m[:3, :3] @ self._light_offset
        self.params["light.to_world"] = self.mi.Transform4f(light.astype(np.float32))
        self.params.update()

    def light_position_world(self) -> np.ndarray:
        return self._pose[:3, 3] + self._pose[:3, :3] @ self._light_offset

    # -- ground truth -------------------------------------------------------------------------

    def ground_truth(self, extras: bool = True) -> GroundTruth:
        """Exact per-pixel-centre ground truth at the current pose.

        ``extras=False`` skips the two extra ray casts of occlusion and the specular shadow test
        (``occlusion`` is then all False and ``specular`` all 0): depth, normals and face ids only.
        """
        import drjit as dr

        mi = self.mi
        H, W = self.camera.height, self.camera.width
        R, t = self._pose[:3, :3], self._pose[:3, 3]
        d_world = (self._dirs_cam @ R.T).astype(np.float32)
        ray = mi.Ray3f(mi.Point3f(*[float(c) for c in t]), mi.Vector3f(*[mi.Float(np.ascontiguousarray(d_world[:, k])) for k in range(3)]))
        dr.make_opaque(ray.o)
        pi = self.scene.ray_intersect_preliminary(ray, coherent=True)
        hit = pi.is_valid()
        si = pi.compute_surface_interaction(ray, mi.RayFlags.Minimal | mi.RayFlags.ShadingFrame, hit)

        # z-depth: distance along the ray times the ray's z component in the camera frame.
        axis = mi.Vector3f(*[float(c) for c in R[:, 2]])
        dr.make_opaque(axis)
        cos_axis = dr.dot(ray.d, axis)
        z = dr.select(hit, pi.t * cos_axis, 0.0)

        # normal facing the camera (expressed in the camera frame below, in numpy): the shading normal
        # (interpolated vertex normals) or the face's geometric normal, normalize(cross(p1 - p0, p2 - p0)),
        # as C3VD's renderer (DurrLab/C3VD render/Render.cu: N = normalize(cross(B-A,C-A)), face-forwarded
        # with "if (dot(dir,Nw) > 0.0) Nw = -Nw", then rotated into the camera frame).
        nw = si.n if self.render_cfg.normals == "face" else si.sh_frame.n
        nw = dr.select(dr.dot(nw, ray.d) > 0, -nw, nw)

        # occlusion: the ray continued behind the surface meets another one before the depth range ends.
        if extras:
            behind = si.spawn_ray(ray.d)
            behind.maxt = dr.maximum((self.render_cfg.occlusion_range_mm - z) / cos_axis, 0.0)
            occl = hit & (z < self.render_cfg.occlusion_range_mm) & self.scene.ray_test(behind, hit)
            spec = self._direct_specular(si, hit)
        else:
            occl = dr.zeros(mi.Bool, dr.width(z))
            spec = dr.zeros(mi.Float, dr.width(z))
        oid, tissue, colon = self._object_ids(pi.shape, hit)
        face = dr.select(colon, mi.Int32(pi.prim_index), -1)
        dr.eval(z, nw, occl, spec, face, oid, tissue)

        zn = np.array(z)
        valid = (zn > 0) & self._inside
        normals_world = np.stack([np.array(nw.x), np.array(nw.y), np.array(nw.z)], axis=-1)
        normals_cam = (normals_world @ R) * valid[:, None]
        return GroundTruth(
            depth_mm=np.where(valid, zn, 0.0).astype(np.float32).reshape(H, W),
            normals_cam=normals_cam.astype(np.float32).reshape(H, W, 3),
            face_id=np.where(valid, np.array(face), -1).astype(np.int32).reshape(H, W),
            occlusion=(np.array(occl) & valid).reshape(H, W),
            specular=np.where(valid, np.array(spec), 0.0).astype(np.float32).reshape(H, W),
            valid=valid.reshape(H, W),
            object_id=np.where(valid, np.array(oid), 0).astype(np.uint8).reshape(H, W),
            tissue=(np.array(tissue) & valid).reshape(H, W),
        )

    def _shape_tables(self, shapes):
        """Lookup tables indexed by drjit's registry index of a Mitsuba shape: its object id, whether it is
        tissue (1) and whether it is the colon (1); 0 for every other index. None with the colon alone."""
        import drjit as dr

        mi = self.mi
        if len(shapes) == 1:
            return None
        by_name = {s.id(): s for s in self.scene.shapes()}
        index = [int(np.array(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(by_name[s.name])))[0]) for s in shapes]
        tables = np.zeros((3, max(index) + 1), dtype=np.uint32)
        for k, (i, s) in enumerate(zip(index, shapes)):
            tables[:, i] = (s.object_id, s.tissue, k == 0)
        return tuple(mi.UInt32(t) for t in tables)

    def _object_ids(self, shape, hit):
        """Per ray: the object id of the shape hit (0 where none), whether it is tissue, whether it is the colon."""
        import drjit as dr

        mi = self.mi
        if self._object_tables is None:
            return dr.select(hit, mi.UInt32(self.shapes[0].object_id), mi.UInt32(0)), mi.Bool(hit), mi.Bool(hit)
        index = dr.select(hit, dr.reinterpret_array(mi.UInt32, shape), 0)
        oid, tissue, colon = (dr.gather(mi.UInt32, t, index, hit) for t in self._object_tables)
        return oid, hit & (tissue > 0), hit & (colon > 0)

    def _direct_specular(self, si, hit):
        """Radiance that reaches the camera directly from the light through the glossy lobe."""
        import drjit as dr

        mi = self.mi
        if self.material.model != "mucus":
            return dr.zeros(mi.Float, dr.width(si.t))
        p_light = mi.Point3f(*[float(c) for c in self.light_position_world()])
        light_axis = mi.Vector3f(*[float(c) for c in self._pose[:3, 2]])
        dr.make_opaque(p_light, light_axis)
        to_light = p_light - si.p
        dist2 = dr.squared_norm(to_light)
        wo = to_light * dr.rsqrt(dist2)
        ctx = mi.BSDFContext(mi.TransportMode.Radiance, mi.BSDFFlags.All, 0)  # component 0: glossy lobe
        f = si.bsdf().eval(ctx, si, si.to_local(wo), hit)
        cos_l = -dr.dot(wo, light_axis)
        cutoff = math.cos(math.radians(self.light.cutoff_deg))
        prof = dr.select(cos_l > cutoff, light_profile(cos_l, self.light.profile, self.light.mu, xp=dr), 0.0)
        radiance = self.light.intensity * prof / dist2 * (f.x + f.y + f.z) / 3.0
        lit = hit & (radiance > 1e-4 * self.render_cfg.specular_threshold)
        visible = lit & ~self.scene.ray_test(si.spawn_ray_to(p_light), lit)
        return dr.select(visible, radiance, 0.0)

    # -- RGB ------------------------------------------------------------------------------------

    def rgb(self, seed: int = 0, spp: int | None = None, denoise: str | None = None) -> np.ndarray:
        """Path-traced linear radiance ``(H, W, 3)`` float32 at the current pose (not clipped).

        ``seed``: any int >= 0; Mitsuba's sampler takes 32 bits, so it gets :func:`sampler_seed`.
        ``spp``: samples per pixel (default ``render.spp``). ``denoise``: 'off' or 'oidn' (default
        ``render.denoise``); with 'oidn' the image is rendered at ``spp``, then denoised by
        :func:`denoise_oidn` with the albedo and normals of :meth:`aux` (same seed and spp)."""
        mode = self.render_cfg.denoise if denoise is None else denoise
        if mode not in DENOISERS:
            raise ValueError(f"denoise: expected one of {DENOISERS}, got {mode!r}")
        spp = spp or self.render_cfg.spp
        img = self.mi.render(self.scene, sensor=self.sensor, seed=sampler_seed(seed), spp=spp)
        color = np.array(img, dtype=np.float32)[..., :3]
        if mode == "off":
            return color
        albedo, normals_cam = self.aux(seed, spp)
        out = denoise_oidn(color, albedo, normals_cam, self.render_cfg.denoise_quality)
        out[~self._inside.reshape(out.shape[:2])] = 0.0  # black outside the field of view, as rendered
        return out

    def aux(self, seed: int = 0, spp: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The denoiser's guides at the current pose: albedo ``(H, W, 3)`` in [0, 1] and shading
        normals ``(H, W, 3)`` in the OpenCV camera frame, facing the camera, both float32.

        Mitsuba's ``aov`` integrator (``albedo`` = the BSDF's diffuse reflectance, ``sh_normal``) with
        the same seed and spp as the RGB image, so both average the same film positions (pixel
        averages: normals at edges are shorter than 1). 0 where nothing is hit or outside the field
        of view. These are guides for the denoiser, not ground truth (see :meth:`ground_truth`)."""
        mi = self.mi
        if self._aov_integrator is None:
            self._aov_integrator = mi.load_dict({"type": "aov", "aovs": "albedo:albedo,nn:sh_normal"})
        img = mi.render(self.scene, sensor=self.sensor, integrator=self._aov_integrator, seed=sampler_seed(seed),
                        spp=spp or self.render_cfg.spp)
        a = np.array(img, dtype=np.float32)
        if a.shape[-1] != 6:
            raise RuntimeError(f"aov integrator: expected 6 channels (albedo, sh_normal), got {a.shape[-1]}")
        inside = self._inside.reshape(a.shape[:2])
        albedo = np.where(inside[..., None], np.clip(a[..., :3], 0.0, 1.0), 0.0).astype(np.float32)
        R = self._pose[:3, :3]
        n_cam = a[..., 3:] @ R.astype(np.float32)  # world -> camera: n_cam = R^T n_world
        facing = np.sum(n_cam * self._dirs_cam.reshape(n_cam.shape).astype(np.float32), axis=-1, keepdims=True) > 0
        n_cam = np.where(facing, -n_cam, n_cam) * inside[..., None]
        return albedo, np.clip(n_cam, -1.0, 1.0).astype(np.float32)


def require_oidn():
    """The ``pyoidn`` module, or :class:`simlab.config.ConfigError` naming ``render.denoise``."""
    try:
        import pyoidn
    except (ImportError, OSError) as e:
        raise ConfigError(f"render.denoise: 'oidn' needs the pyoidn package (pip install pyoidn), which cannot be "
                          f"imported here ({e}); set render.denoise = 'off' or install it") from None
    return pyoidn


class _OidnDevice:
    """The OIDN CPU device and RT filter of this process (made on first use, remade when the thread count changes)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.threads: int | None = None
        self.device = None
        self.filter = None

    def set_threads(self, threads: int | None) -> int | None:
        with self.lock:
            old, self.threads = self.threads, threads
            if threads != old:
                self._release()
            return old

    def _release(self) -> None:
        if self.filter is not None:
            self.filter.release()
        if self.device is not None:
            self.device.release()
        self.device = self.filter = None

    def _check(self, what: str) -> None:
        err = self.device.get_error()
        if err is not None:
            raise RuntimeError(f"OIDN {what} failed: {err}")

    def _open(self, pyoidn) -> None:
        if self.device is not None:
            return
        self.device = pyoidn.Device()
        if self.threads is not None:
            self.device.set_int("numThreads", int(self.threads))
            self.device.set_bool("setAffinity", False)  # pinned threads of several processes would share the same cores
        self.device.commit()
        self._check("device creation")
        self.filter = pyoidn.Filter(self.device, pyoidn.OIDN_FILTER_TYPE_RT)
        self._check("filter creation")

    def run(self, images: dict, quality: str) -> np.ndarray:
        pyoidn = require_oidn()
        qualities = {"high": pyoidn.OIDN_QUALITY_HIGH, "balanced": pyoidn.OIDN_QUALITY_BALANCED,
                     "fast": pyoidn.OIDN_QUALITY_FAST}
        out = np.empty_like(images["color"])
        with self.lock:
            self._open(pyoidn)
            bound = {**{k: v for k, v in images.items() if v is not None}, "output": out}
            try:
                for name, x in bound.items():
                    self.filter.set_image(name, x, pyoidn.OIDN_FORMAT_FLOAT3)
                self.filter.set_bool("hdr", True)
                self.filter.set_bool("cleanAux", False)
                self.filter.set_int("quality", qualities[quality])
                self.filter.commit()
                self._check("filter commit")
                self.filter.execute()
                self._check("filter execution")
            except BaseException:
                self._release()
                raise
            for name in bound:  # nothing stays bound to arrays this call owns
                self.filter.unset_image(name)
        return out

    def device_threads(self) -> int:
        pyoidn = require_oidn()
        with self.lock:
            self._open(pyoidn)
            return int(self.device.get_int("numThreads"))


_OIDN = _OidnDevice()


def set_oidn_threads(threads: int | None) -> int | None:
    """Threads of the OIDN device that :func:`denoise_oidn` uses in this process (None: OIDN's defaults, a
    thread per core, pinned to cores where OIDN finds it faster; a number also turns OIDN's pinning off
    (``setAffinity``), so that the worker processes of a pool, one such device each, do not pin their threads
    to the same cores); returns the previous setting. Like drjit's thread count, a setting of the process, not
    of the render: it is not part of any config, and OIDN's output does not depend on it (checked in
    tests/simlab/test_dataset.py)."""
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads: expected an integer >= 1 or None, got {threads!r}")
    return _OIDN.set_threads(threads)


def oidn_device_threads() -> int:
    """The threads of the OIDN device :func:`denoise_oidn` uses here, as OIDN reports them (making the device)."""
    return _OIDN.device_threads()


def denoise_oidn(color: np.ndarray, albedo: np.ndarray | None = None, normals: np.ndarray | None = None,
                 quality: str = "high") -> np.ndarray:
    """Intel Open Image Denoise (RT filter) on linear radiance ``color`` ``(H, W, 3)``: ``hdr=True``
    (values may exceed 1), guided by ``albedo`` in [0, 1] and ``normals`` in [-1, 1] (world or
    camera frame; OIDN takes either, unit length not needed), both ``(H, W, 3)`` or None; the guides
    may be noisy (``cleanAux`` off). Runs on this process's OIDN CPU device (:func:`set_oidn_threads`).
    Returns a new float32 ``(H, W, 3)`` image, >= 0."""
    require_oidn()
    if quality not in DENOISE_QUALITIES:
        raise ValueError(f"denoise_quality: expected one of {DENOISE_QUALITIES}, got {quality!r}")
    images = {"color": color, "albedo": albedo, "normals": normals}
    prepared = {}
    for name, x in images.items():
        if x is None:
            prepared[name] = None
            continue
        x = np.ascontiguousarray(x, dtype=np.float32)
        if x.ndim != 3 or x.shape[2] != 3 or x.shape != np.shape(color) or min(x.shape[:2]) == 0:
            raise ValueError(f"{name}: expected shape (H, W, 3) like color {np.shape(color)}, got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name}: expected finite values, got NaN or inf")
        prepared[name] = x
    if normals is not None and albedo is None:
        raise ValueError("normals: OIDN uses normals only together with albedo; pass albedo too")
    out = _OIDN.run({"color": prepared["color"], "albedo": prepared["albedo"], "normal": prepared["normals"]}, quality)
    return np.maximum(out, 0.0)
