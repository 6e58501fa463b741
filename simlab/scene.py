"""The one place where a configuration becomes a Mitsuba scene.

Everything before this module is plain numpy data (meshes, textures, profiles); everything after
it (:mod:`simlab.render`) only moves the camera and light of the scene built here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from simlab.config import LightConfig, MaterialConfig, RenderConfig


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


def vessel_texture(material: MaterialConfig, uv_scale_mm: tuple[float, float], seed: int) -> np.ndarray:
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
    rng = np.random.default_rng([seed, 0x7E55E1])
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
    """A constant ``rgb`` for a uniform texture, else a repeating linear ``bitmap``."""
    if albedo_texture.shape[:2] == (4, 4) and np.ptp(albedo_texture) == 0:
        return {"type": "rgb", "value": [float(c) for c in albedo_texture[0, 0]]}
    return {"type": "bitmap", "bitmap": mi.Bitmap(albedo_texture), "raw": True, "wrap_mode": "repeat"}


def bsdf_dict(mi, material: MaterialConfig, albedo_texture: np.ndarray) -> dict:
    """Mitsuba BSDF of the wall: ``roughplastic`` (mucus over tissue), ``diffuse``, or black for
    the ``emissive`` model (whose radiance comes from :func:`emitter_dict`)."""
    reflectance = texture_dict(mi, albedo_texture)
    if material.model == "emissive":
        return {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
    if material.model == "diffuse":
        return {"type": "diffuse", "reflectance": reflectance}
    return {
        "type": "roughplastic",
        "distribution": "ggx",
        "alpha": material.roughness,
        "int_ior": material.ior,
        "ext_ior": 1.0,
        "nonlinear": False,
        "diffuse_reflectance": reflectance,
    }


def scene_dict(mi, surface: Surface, material: MaterialConfig, light: LightConfig, render: RenderConfig,
               width: int, height: int, seed: int) -> dict:
    """The Mitsuba scene: mesh + BSDF, spot light with the cos^mu / exp profile, simlab camera.

    The camera and light start at the origin looking along +z; :class:`simlab.render.Renderer`
    moves both every frame without rebuilding anything. Mitsuba's ``spot`` ramp is disabled
    (``beam_width = cutoff_angle``) so the texture alone sets the angular profile.
    """
    albedo = vessel_texture(material, surface.uv_scale_mm, seed) if surface.uv is not None else np.broadcast_to(
        np.asarray(material.albedo, dtype=np.float32), (4, 4, 3)).copy()
    bsdf = mi.load_dict(bsdf_dict(mi, material, albedo))
    emitter = mi.load_dict({"type": "area", "radiance": texture_dict(mi, albedo)}) if material.model == "emissive" else None
    return {
        "type": "scene",
        # emitters stay hidden from camera rays unless the wall itself is the emitter
        "integrator": {"type": "path", "max_depth": render.max_depth, "hide_emitters": emitter is None},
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
        "surface": mitsuba_mesh(mi, surface, bsdf, emitter=emitter),
    }
