"""What lies in the lumen besides the wall: fluid pools and bubbles, as :class:`simlab.scene.Shape` lists.

Plain numpy (no Mitsuba): each builder takes its config section, the colon (and its ``n_around``), the
camera poses of the trajectory and the scene seed, and returns shapes with their BSDFs as plain Mitsuba
dicts.
:func:`scene_shapes` puts the colon first (object id 1, tissue), then the shapes of every builder of
:data:`BUILDERS` in order. Object ids are per class: 1 colon, 2 fluid, 3 bubbles (:data:`OBJECT_IDS`).

Gravity points along the first camera's +y axis (the image's "down" at frame 0): the patient lies so
that the liquid collects at the bottom of the first view.

Adding a class of shape is one builder here (a function ``(section, colon, n_around, world_T_cam, seed,
seed_scheme) -> list[Shape]``, added to :data:`BUILDERS` with its id in :data:`OBJECT_IDS`) and its config section
(a frozen dataclass in :mod:`simlab.config` with an ``enabled`` property, a field of ``SceneConfig``,
off by default; listed in ``simlab.sequence._LEGACY_SECTIONS`` and ``simlab.dataset.SECTIONS``).
Random draws use their own stream of the seed (a component of :mod:`colonorm.layout.seeds`, e.g.
``objects.bubbles``; seed scheme 1: ``default_rng([seed, <class constant>])``), so adding a class changes
no other shape.
"""

from __future__ import annotations

import numpy as np

from colonorm.layout.seeds import LEGACY_SEED_SCHEME, SEED_SCHEME, stream
from simlab.config import BubblesConfig, FluidConfig, SceneConfig
from simlab.scene import COLON_ID, Shape, Sphere, Surface, tissue_shape

OBJECT_IDS = {"colon": COLON_ID, "fluid": 2, "bubbles": 3}
"""Object id of each class of shape in ``NNNN_objects.png`` (0 = no hit)."""
TISSUE_CLASSES = ("colon",)
"""The classes whose pixels are tissue."""


def gravity(world_T_cam: np.ndarray) -> np.ndarray:
    """The unit "down" direction of a sequence, (3,): the first camera's +y axis in the world frame."""
    down = np.asarray(world_T_cam, dtype=np.float64)[0, :3, 1]
    return down / np.linalg.norm(down)


def _glossy(albedo, roughness: float, ior: float) -> dict:
    return {"type": "roughplastic", "distribution": "ggx", "alpha": float(roughness), "int_ior": float(ior), "ext_ior": 1.0,
            "nonlinear": False, "diffuse_reflectance": {"type": "rgb", "value": [float(c) for c in albedo]}}


def _ring_chord(ring: np.ndarray, height: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Where the closed polygon ``ring`` (n, 3) crosses the level ``height == level``: its two crossing
    points (entering the liquid, then leaving it, in ring order), or None unless it crosses exactly twice."""
    below = height > level  # under the liquid's surface
    nxt = np.roll(np.arange(len(ring)), -1)
    cross = np.flatnonzero(below != below[nxt])
    if len(cross) != 2:
        return None
    pts = []
    for j in cross:
        k = nxt[j]
        t = (level - height[j]) / (height[k] - height[j])
        pts.append(ring[j] + t * (ring[k] - ring[j]))
    a, b = cross
    return (pts[0], pts[1]) if below[nxt[a]] else (pts[1], pts[0])


def _pool(colon, n_around: int, r0: int, r1: int, down: np.ndarray, fill_mm: float, cams: np.ndarray, where: str):
    """Vertices and faces of one pool over rings ``r0..r1`` of the wall, or None when no ring crosses its level."""
    cols = n_around + 1  # the seam column is duplicated
    rings = colon.vertices[: len(colon.arclength) * cols].reshape(len(colon.arclength), cols, 3)[r0:r1 + 1, :n_around]
    heights = rings @ down
    level = float(heights.max()) - fill_mm
    s_cam = colon.tube_coords(cams)[0] if len(cams) else np.zeros(0)
    inside = (s_cam >= colon.arclength[r0]) & (s_cam <= colon.arclength[r1])
    if np.any(cams[inside] @ down >= level - 0.5):
        raise ValueError(f"fluid.fill_mm: {fill_mm:g} mm of liquid in the stretch {where} reaches the camera's path; "
                         "lower it or choose other fluid.segments")
    chords = [_ring_chord(r, h, level) for r, h in zip(rings, heights)]
    verts, faces = [], []
    for c0, c1 in zip(chords, chords[1:]):
        if c0 is None or c1 is None:
            continue
        i = len(verts)
        verts += [c0[0], c0[1], c1[0], c1[1]]
        faces += [[i, i + 1, i + 3], [i, i + 3, i + 2]]
    if not faces:
        return None
    v, f = np.asarray(verts), np.asarray(faces, dtype=np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    flip = n @ down > 0  # faces point up, towards the lumen above the liquid
    f[flip] = f[flip][:, ::-1]
    return v, f


def fluid_shapes(cfg: FluidConfig, colon, n_around: int, world_T_cam: np.ndarray, seed: int,
                 seed_scheme: int = SEED_SCHEME) -> list[Shape]:
    """The pools of ``cfg``: one flat mesh (every vertex at the pool's level along :func:`gravity`) per stretch of
    ``cfg.segments``, whose level lies ``fill_mm`` above the stretch's lowest wall point; each ring of the
    wall it crosses twice gives a chord from wall to wall, consecutive chords a strip of two triangles.
    ``ValueError`` naming ``fluid.fill_mm`` when a pool would reach a camera position."""
    if not cfg.enabled:
        return []
    cams, down = np.asarray(world_T_cam, dtype=np.float64)[:, :3, 3], gravity(world_T_cam)
    s = colon.arclength
    blocks = []
    for a, b in zip(cfg.segments[::2], cfg.segments[1::2]):
        r0, r1 = int(np.searchsorted(s, a * s[-1])), int(np.searchsorted(s, b * s[-1], side="right")) - 1
        if r1 - r0 < 1:
            continue
        pool = _pool(colon, n_around, r0, r1, down, cfg.fill_mm, cams, f"({a:g}, {b:g})")
        if pool is not None:
            blocks.append(pool)
    if not blocks:
        return []
    offsets = np.cumsum([0] + [len(v) for v, _ in blocks[:-1]])
    v = np.concatenate([b[0] for b in blocks])
    f = np.concatenate([b[1] + o for b, o in zip(blocks, offsets)])
    normals = np.broadcast_to(-down, v.shape).copy()
    bsdf = _glossy(cfg.albedo, cfg.roughness, cfg.ior) if cfg.model == "glossy" else {
        "type": "dielectric", "int_ior": float(cfg.ior), "ext_ior": 1.0}
    return [Shape("fluid", Surface(v, f, None, (100.0, 100.0), normals), bsdf, OBJECT_IDS["fluid"], False)]


def bubble_shapes(cfg: BubblesConfig, colon, n_around: int, world_T_cam: np.ndarray, seed: int,
                  seed_scheme: int = SEED_SCHEME) -> list[Shape]:
    """``cfg.count`` bubbles drawn uniformly by area over the wall (polyps excluded), each a sphere centred
    on the wall (so half of it stands in the lumen) with a radius uniform in ``cfg.radius_mm``; a bubble
    within its radius + 1 mm of a camera position is left out. Drawn from their own stream of ``seed``."""
    if not cfg.enabled:
        return []
    cams = np.asarray(world_T_cam, dtype=np.float64)[:, :3, 3]
    rng = np.random.default_rng([seed, 0xB0B1E5]) if seed_scheme == LEGACY_SEED_SCHEME else stream(seed, "objects.bubbles")
    n_wall = 2 * (len(colon.arclength) - 1) * n_around
    tri = colon.vertices[colon.faces[:n_wall]]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(n_wall, size=cfg.count, p=area / area.sum())
    uv = rng.random((cfg.count, 2))
    uv = np.where(uv.sum(axis=1, keepdims=True) > 1, 1 - uv, uv)
    t = tri[face]
    centres = t[:, 0] + uv[:, :1] * (t[:, 1] - t[:, 0]) + uv[:, 1:] * (t[:, 2] - t[:, 0])
    radii = rng.uniform(cfg.radius_mm[0], cfg.radius_mm[1], cfg.count)
    if cfg.model == "glossy":
        bsdf = _glossy(cfg.albedo, cfg.roughness, cfg.ior)
    else:
        bsdf = {"type": "thindielectric", "int_ior": float(cfg.ior), "ext_ior": 1.0}
    out = []
    for k, (c, r) in enumerate(zip(centres, radii)):
        if len(cams) and np.min(np.linalg.norm(cams - c, axis=1)) < r + 1.0:
            continue
        out.append(Shape(f"bubble_{k:04d}", Sphere(tuple(float(x) for x in c), float(r)), bsdf, OBJECT_IDS["bubbles"], False))
    return out


BUILDERS = {"fluid": fluid_shapes, "bubbles": bubble_shapes}
"""Config section name -> its builder ``(section, colon, n_around, world_T_cam, seed, seed_scheme) -> list[Shape]``, in scene order."""


def has_extras(cfg: SceneConfig) -> bool:
    """True when ``cfg`` asks for shapes besides the colon (then sequences get an object-id mask per frame)."""
    return any(getattr(cfg, name).enabled for name in BUILDERS)


def scene_shapes(cfg: SceneConfig, colon, world_T_cam: np.ndarray) -> list[Shape]:
    """The shapes of ``cfg``'s scene: the colon (tissue, with the material and mucus film), then each of :data:`BUILDERS`."""
    shapes = [tissue_shape(Surface.from_mesh(colon), cfg.material, cfg.seed, cfg.mucus, seed_scheme=cfg.seed_scheme)]
    for name, build in BUILDERS.items():
        shapes += build(getattr(cfg, name), colon, cfg.colon.n_around, world_T_cam, cfg.seed, cfg.seed_scheme)
    return shapes


def object_table(cfg: SceneConfig) -> dict:
    """meta.json's ``objects`` entry: id -> class name and role, for the classes ``cfg`` has."""
    present = ["colon"] + [name for name in BUILDERS if getattr(cfg, name).enabled]
    return {str(OBJECT_IDS[k]): {"name": k, "tissue": k in TISSUE_CLASSES} for k in present}
