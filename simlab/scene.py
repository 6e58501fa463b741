"""The one place where a configuration becomes a Mitsuba scene.

Everything before this module is plain numpy data (meshes, textures, profiles, :class:`Shape` lists);
everything after it (:mod:`simlab.render`) only moves the camera and light of the scene built here.

A scene is a list of :class:`Shape`: the colon wall first (object id 1, tissue), then whatever else
lies in the lumen (fluid, bubbles: :mod:`simlab.objects`). Each shape has its geometry (a triangle
:class:`Surface` or an exact :class:`Sphere`), its BSDF as a plain Mitsuba dict, an object id (the
value of the ``NNNN_objects.png`` mask) and whether it is tissue.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from colonorm.layout.seeds import LEGACY_SEED_SCHEME, SEED_SCHEME, stream
from simlab.config import LightConfig, MaterialConfig, MucusConfig, RenderConfig


@dataclass(frozen=True)
class Surface:
    """A triangle mesh to render: the colon, or a test object (plane, cylinder, sphere)."""

    vertices: np.ndarray
    """(V, 3) float64 vertex positions in mm (world frame)."""
    faces: np.ndarray
    """(F, 3) integer vertex indices; face i is face id i in the ground truth."""
    uv: np.ndarray | None = None
    """(V, 2) texture coordinates in [0, 1] (u may be periodic across a seam), or None."""
    uv_scale_mm: tuple[float, float] = (100.0, 100.0)
    """Physical size of the unit uv square in mm, so textures have isotropic texels."""
    normals: np.ndarray | None = None
    """(V, 3) unit vertex normals for smooth shading, or None to compute area-weighted ones."""

    @staticmethod
    def from_mesh(mesh) -> "Surface":
        """Any object with vertices, faces, uv, uv_scale_mm and optionally vertex_normals
        (e.g. :class:`simlab.colon.ColonMesh`)."""
        normals = getattr(mesh, "vertex_normals", None)
        return Surface(np.asarray(mesh.vertices), np.asarray(mesh.faces), getattr(mesh, "uv", None),
                       tuple(getattr(mesh, "uv_scale_mm", (100.0, 100.0))), None if normals is None else np.asarray(normals))


@dataclass(frozen=True)
class Sphere:
    """An exact sphere (Mitsuba's ``sphere`` shape, not a mesh): a bubble, or a test object."""

    center_mm: tuple[float, float, float]
    """Centre in the world frame (mm)."""
    radius_mm: float
    """Radius (mm, > 0)."""


@dataclass(frozen=True)
class Shape:
    """One surface of a scene: its geometry, its BSDF, its object id and its role.

    ``bsdf`` is a Mitsuba BSDF dict of plain data: any numpy array in it (a texture) becomes a
    ``mi.Bitmap`` when the scene is built. ``emitter`` likewise (an area emitter dict, or None).
    """

    name: str
    """Key of the shape in the scene dict (unique in a scene)."""
    geometry: Surface | Sphere
    """A triangle mesh, or an exact sphere."""
    bsdf: dict
    """Mitsuba BSDF dict (numpy arrays for bitmaps)."""
    object_id: int
    """Value of the object-id mask where this shape is seen first (1..255; 0 = no hit)."""
    tissue: bool
    """True for the colon wall (and polyps): depth, normals and coverage of tissue are scored on these."""
    emitter: dict | None = None
    """An area emitter on the shape (the 'emissive' material), or None."""

    def __post_init__(self):
        if not (isinstance(self.object_id, int) and 1 <= self.object_id <= 255):
            raise ValueError(f"object_id: expected an integer in [1, 255], got {self.object_id!r}")
        if not isinstance(self.geometry, (Surface, Sphere)):
            raise ValueError(f"geometry: expected a Surface or a Sphere, got {type(self.geometry).__name__}")


COLON_ID = 1
"""Object id of the colon wall (with its polyps) in the object-id mask."""


# ----------------------------------------------------------------------------------------------
# Light profile
# ----------------------------------------------------------------------------------------------


def light_profile(cos_theta, profile: str, mu: float, xp=np):
    """Relative radiant intensity of the spot light at angle theta from its axis (1 on the axis).

    ``'cos'``: ``cos(theta)^mu`` (the paper's model); ``'exp'``: ``exp(-mu (1 - cos theta))``
    (the EndoMapper calibration form). ``xp`` is numpy or drjit; negative cosines give 0. ``mu`` is a
    number or a drjit Float (which may carry a derivative, :mod:`simlab.diffrender`).
    """
    c = xp.maximum(cos_theta, 0.0)
    if profile == "cos":
        if isinstance(mu, (int, float)) and mu == 0:
            return c * 0.0 + 1.0  # 0^0 = 1 where the cosine is 0
        return c**mu
    if profile == "exp":
        return xp.exp(-mu * (1.0 - c))
    raise ValueError(f"profile: expected 'cos' or 'exp', got {profile!r}")


def texel_cos_theta(light: LightConfig) -> np.ndarray:
    """``cos(theta)`` at the texel centres of the spot light's profile texture, ``(N, N)`` float64.

    Mitsuba looks the texture up at ``uv = 0.5 + 0.5 (x/z, y/z) / tan(cutoff)`` of the local light
    direction, so texel ``(i, j)`` holds the profile at ``tan(theta) = |(2 uv - 1)| tan(cutoff)``.
    """
    n = light.texture_size
    t = (np.arange(n) + 0.5) / n * 2.0 - 1.0  # texel centres in [-1, 1]
    tx, ty = np.meshgrid(t, t)
    tan_theta = np.hypot(tx, ty) * math.tan(math.radians(light.cutoff_deg))
    return 1.0 / np.sqrt(1.0 + tan_theta**2)


def profile_texture(light: LightConfig) -> np.ndarray:
    """The spot light's angular profile as Mitsuba's ``spot`` texture, ``(N, N, 1)`` float32
    (the profile at :func:`texel_cos_theta`)."""
    return light_profile(texel_cos_theta(light), light.profile, light.mu)[..., None].astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Tissue texture
# ----------------------------------------------------------------------------------------------


def _band_noise(rng: np.random.Generator, shape: tuple[int, int], wavelength_px: float) -> np.ndarray:
    """Periodic Gaussian random field with unit variance and features of about ``wavelength_px``."""
    white = rng.standard_normal(shape)
    ky = np.fft.fftfreq(shape[0])[:, None]
    kx = np.fft.rfftfreq(shape[1])[None, :]
    k = np.hypot(kx, ky) * wavelength_px
    spectrum = np.exp(-0.5 * ((k - 1.0) / 0.35) ** 2)  # a ring around 1 / wavelength
    field = np.fft.irfft2(np.fft.rfft2(white) * spectrum, s=shape)
    return field / (field.std() + 1e-12)


def vessel_texture(material: MaterialConfig, uv_scale_mm: tuple[float, float], seed: int,
                   seed_scheme: int = SEED_SCHEME) -> np.ndarray:
    """Linear RGB albedo texture ``(H, W, 3)`` float32: tissue with a two-scale vessel network.

    Vessels are the thin zero-level sets of band-limited random fields (they branch and meander
    like submucosal vessels); the texture is periodic, so a tube's uv seam is invisible.
    """
    base = np.asarray(material.albedo, dtype=np.float64)
    if material.vessel_density <= 0:
        return np.broadcast_to(base.astype(np.float32), (4, 4, 3)).copy()
    w = int(np.clip(round(uv_scale_mm[0] / material.texel_mm), 16, 2048))
    h = int(np.clip(round(uv_scale_mm[1] / material.texel_mm), 16, 2048))
    px_mm = 0.5 * (uv_scale_mm[0] / w + uv_scale_mm[1] / h)
    rng = np.random.default_rng([seed, 0x7E55E1]) if seed_scheme == LEGACY_SEED_SCHEME else stream(seed, "scene.vessel_texture")
    strength = np.zeros((h, w))
    for scale_mm, width_mm, weight in ((14.0, material.vessel_width_mm, 1.0), (5.0, 0.5 * material.vessel_width_mm, 0.5)):
        f = _band_noise(rng, (h, w), scale_mm / px_mm)
        grad = np.hypot(*np.gradient(f)) / px_mm + 1e-6  # distance to the zero set ~ |f| / |grad f|
        presence = np.clip(_band_noise(rng, (h, w), 3.0 * scale_mm / px_mm) + 0.2, 0.0, 1.0)  # vessels come and go
        strength = np.maximum(strength, weight * presence * np.exp(-0.5 * (f / grad / width_mm) ** 2))
    strength = np.clip(strength * material.vessel_density, 0.0, 1.0)
    mottle = 1.0 + 0.06 * _band_noise(rng, (h, w), 8.0 / px_mm)
    vessel = np.asarray(material.vessel_albedo, dtype=np.float64)
    albedo = (base * (1 - strength[..., None]) + vessel * strength[..., None]) * mottle[..., None]
    return np.clip(albedo, 0.0, 1.0).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Mesh preparation
# ----------------------------------------------------------------------------------------------


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (unit, oriented like the face winding)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 x area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def split_uv_seam(vertices, faces, uv, normals):
    """Duplicate vertices of faces that straddle a periodic-u seam, so uv interpolates correctly.

    A face whose u values span more than 0.5 wraps around; its vertices with u < 0.5 are replaced
    by copies with u + 1 (same position and normal). Face order, hence face ids, is unchanged.
    """
    faces = np.array(faces, dtype=np.int64)
    u = uv[faces, 0]
    wraps = (u.max(axis=1) - u.min(axis=1)) > 0.5
    low = wraps[:, None] & (u < 0.5)
    if not low.any():
        return vertices, faces, uv, normals
    old = np.unique(faces[low])
    new_index = np.full(len(vertices), -1, dtype=np.int64)
    new_index[old] = len(vertices) + np.arange(len(old))
    faces[low] = new_index[faces[low]]
    uv_new = uv[old].copy()
    uv_new[:, 0] += 1.0
    return (np.concatenate([vertices, vertices[old]]), faces, np.concatenate([uv, uv_new]), np.concatenate([normals, normals[old]]))


def mitsuba_mesh(mi, surface: Surface, bsdf, name: str = "surface", emitter=None):
    """A ``mi.Mesh`` with smooth vertex normals and (seam-split) uvs, using ``bsdf`` (and an area
    ``emitter`` if given)."""
    import drjit as dr

    v = np.asarray(surface.vertices, dtype=np.float64)
    f = np.asarray(surface.faces, dtype=np.int64)
    n = vertex_normals(v, f) if surface.normals is None else np.asarray(surface.normals, dtype=np.float64)
    uv = surface.uv
    if uv is not None:
        v, f, uv, n = split_uv_seam(v, f, np.asarray(uv, dtype=np.float64), n)
    props = mi.Properties()
    props["bsdf"] = bsdf
    if emitter is not None:
        props["emitter"] = emitter
    mesh = mi.Mesh(name, len(v), len(f), props=props, has_vertex_normals=True, has_vertex_texcoords=uv is not None)
    params = mi.traverse(mesh)
    params["vertex_positions"] = dr.ravel(mi.Point3f(v.T.astype(np.float32)))
    params["vertex_normals"] = dr.ravel(mi.Normal3f(n.T.astype(np.float32)))
    params["faces"] = dr.ravel(mi.Vector3u(f.T.astype(np.uint32)))
    if uv is not None:
        params["vertex_texcoords"] = dr.ravel(mi.Point2f(uv.T.astype(np.float32)))
    params.update()
    return mesh


# ----------------------------------------------------------------------------------------------
# Scene dictionary
# ----------------------------------------------------------------------------------------------


def texture_dict(mi, albedo_texture: np.ndarray) -> dict:
    """A constant ``rgb`` for a uniform texture, else a repeating linear ``bitmap`` (a ``mi.Bitmap``)."""
    return _mitsuba_values(mi, _texture(albedo_texture))


def _texture(albedo_texture: np.ndarray) -> dict:
    """:func:`texture_dict` as plain data (the bitmap as its numpy array)."""
    if albedo_texture.shape[:2] == (4, 4) and np.ptp(albedo_texture) == 0:
        return {"type": "rgb", "value": [float(c) for c in albedo_texture[0, 0]]}
    return {"type": "bitmap", "bitmap": albedo_texture, "raw": True, "wrap_mode": "repeat"}


def bsdf_dict(mi, material: MaterialConfig, albedo_texture: np.ndarray) -> dict:
    """Mitsuba BSDF of the wall: ``roughplastic`` (mucus over tissue), ``diffuse``, or black for
    the ``emissive`` model (whose radiance comes from its area emitter)."""
    return _mitsuba_values(mi, tissue_bsdf(material, albedo_texture))


def tissue_bsdf(material: MaterialConfig, albedo_texture: np.ndarray, film: np.ndarray | None = None) -> dict:
    """:func:`bsdf_dict` as plain data; ``film`` (a texture of the mucus layer's specular weight,
    :func:`film_texture`) goes into the ``mucus`` model's ``specular_reflectance``."""
    reflectance = _texture(albedo_texture)
    if material.model == "emissive":
        return {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
    if material.model == "diffuse":
        return {"type": "diffuse", "reflectance": reflectance}
    out = {
        "type": "roughplastic",
        "distribution": "ggx",
        "alpha": material.roughness,
        "int_ior": material.ior,
        "ext_ior": 1.0,
        "nonlinear": False,
        "diffuse_reflectance": reflectance,
    }
    if film is not None:
        out["specular_reflectance"] = {"type": "bitmap", "bitmap": film, "raw": True, "wrap_mode": "repeat"}
    return out


def film_texture(mucus: MucusConfig, uv_scale_mm: tuple[float, float], seed: int,
                 seed_scheme: int = SEED_SCHEME) -> np.ndarray | None:
    """The mucus film's specular weight over the wall's uv square, ``(H, W, 3)`` float32 in [0, 1], or
    None when ``mucus.film_variation`` is 0 (a uniform film: the BSDF is then exactly as without it).

    ``1 - film_variation * s`` with ``s`` in [0, 1] a smooth periodic random field with patches of
    about ``mucus.scale_mm`` (drawn from its own stream of ``seed``)."""
    if mucus.film_variation <= 0:
        return None
    px_mm = max(mucus.scale_mm / 8.0, 0.25)
    w = int(np.clip(round(uv_scale_mm[0] / px_mm), 16, 1024))
    h = int(np.clip(round(uv_scale_mm[1] / px_mm), 16, 1024))
    px = 0.5 * (uv_scale_mm[0] / w + uv_scale_mm[1] / h)
    rng = np.random.default_rng([seed, 0x3C0C05]) if seed_scheme == LEGACY_SEED_SCHEME else stream(seed, "scene.mucus_film")
    s = np.clip(0.5 + 0.3 * _band_noise(rng, (h, w), mucus.scale_mm / px), 0.0, 1.0)
    weight = 1.0 - mucus.film_variation * s
    return np.repeat(weight[..., None], 3, axis=-1).astype(np.float32)


def tissue_shape(surface: Surface, material: MaterialConfig, seed: int, mucus: MucusConfig | None = None,
                 name: str = "surface", object_id: int = COLON_ID, seed_scheme: int = SEED_SCHEME) -> Shape:
    """The colon wall (or a test surface) as a tissue :class:`Shape` with the material's BSDF: the vessel
    texture when it has uvs, the mucus film of ``mucus`` (None: uniform), an emitter for 'emissive'."""
    albedo = vessel_texture(material, surface.uv_scale_mm, seed, seed_scheme) if surface.uv is not None else np.broadcast_to(
        np.asarray(material.albedo, dtype=np.float32), (4, 4, 3)).copy()
    film = film_texture(mucus, surface.uv_scale_mm, seed, seed_scheme) if (mucus is not None and surface.uv is not None
                                                              and material.model == "mucus") else None
    emitter = {"type": "area", "radiance": _texture(albedo)} if material.model == "emissive" else None
    return Shape(name, surface, tissue_bsdf(material, albedo, film), object_id, True, emitter)


def _mitsuba_values(mi, d):
    """A copy of the plain dict ``d`` with numpy arrays as ``mi.Bitmap``."""
    if isinstance(d, dict):
        return {k: _mitsuba_values(mi, v) for k, v in d.items()}
    if isinstance(d, np.ndarray):
        return mi.Bitmap(d)
    return d


def shape_object(mi, shape: Shape, bsdf=None):
    """The Mitsuba object (a ``mi.Mesh``) or dict (a ``sphere``) of ``shape``, with its BSDF (``bsdf``: an already
    loaded one, shared by shapes of the same BSDF dict) and emitter."""
    bsdf = mi.load_dict(_mitsuba_values(mi, shape.bsdf)) if bsdf is None else bsdf
    emitter = None if shape.emitter is None else mi.load_dict(_mitsuba_values(mi, shape.emitter))
    g = shape.geometry
    if isinstance(g, Sphere):
        out = {"type": "sphere", "center": [float(c) for c in g.center_mm], "radius": float(g.radius_mm), "bsdf": bsdf}
        if emitter is not None:
            out["emitter"] = emitter
        return out
    return mitsuba_mesh(mi, g, bsdf, name=shape.name, emitter=emitter)


def scene_dict(mi, shapes: list[Shape], light: LightConfig, render: RenderConfig, width: int, height: int) -> dict:
    """The Mitsuba scene: the shapes (each with its BSDF), spot light with the cos^mu / exp profile, simlab camera.

    The first shape is the colon (a tissue mesh; its key is ``surface``), the others follow under their
    names. The camera and light start at the origin looking along +z; :class:`simlab.render.Renderer`
    moves both every frame without rebuilding anything. Mitsuba's ``spot`` ramp is disabled
    (``beam_width = cutoff_angle``) so the texture alone sets the angular profile.
    """
    names = [s.name for s in shapes]
    if len(set(names)) != len(names) or {"type", "integrator", "sensor", "light"} & set(names):
        raise ValueError(f"shapes: expected distinct names other than type, integrator, sensor and light, got {names}")
    emissive = any(s.emitter is not None for s in shapes)
    out = {
        "type": "scene",
        # emitters stay hidden from camera rays unless the wall itself is the emitter
        "integrator": {"type": "path", "max_depth": render.max_depth, "hide_emitters": not emissive},
        "sensor": {
            "type": "simlab_camera",
            "film": {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": render.spp},
        },
        "light": {
            "type": "spot",
            "cutoff_angle": light.cutoff_deg,
            "beam_width": light.cutoff_deg,
            "intensity": {"type": "rgb", "value": light.intensity},
            "texture": {"type": "bitmap", "bitmap": mi.Bitmap(profile_texture(light)), "raw": True,
                        "wrap_mode": "clamp", "filter_type": "bilinear"},
        },
    }
    loaded = {}  # one Mitsuba BSDF per BSDF dict (a hundred bubbles share one)
    for shape in shapes:
        key = id(shape.bsdf)
        if key not in loaded:
            loaded[key] = mi.load_dict(_mitsuba_values(mi, shape.bsdf))
        out[shape.name] = shape_object(mi, shape, loaded[key])
    return out
