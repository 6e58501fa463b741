"""Tests of the procedural colon mesh (simlab.colon).

Oracles: geometry measured back from the mesh (per-ring radius profiles, finite-difference curvature,
face normals against the centreline), hand-computed cylinders, connected components, and the
validation messages.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import find_peaks
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from simlab.colon import SEGMENTS, ColonConfig, ColonMesh, build_colon


@pytest.fixture(scope="module")
def polyp_colon() -> ColonMesh:
    return build_colon(ColonConfig(n_sessile_polyps=3, n_pedunculated_polyps=2), seed=7)


def _wall_faces(colon: ColonMesh) -> np.ndarray:
    return np.nonzero(colon.face_part != 2)[0]


def _wall_vertex_radius(colon: ColonMesh) -> tuple[np.ndarray, np.ndarray]:
    """For every wall vertex: index of its nearest centreline sample and its distance to it."""
    vid = np.unique(colon.faces[_wall_faces(colon)])
    dist, ring = cKDTree(colon.centreline).query(colon.vertices[vid])
    return ring, dist


def _ring_mean_radius(colon: ColonMesh) -> np.ndarray:
    ring, dist = _wall_vertex_radius(colon)
    return np.bincount(ring, dist, minlength=colon.arclength.size) / np.bincount(ring, minlength=colon.arclength.size)


def _components(faces: np.ndarray, vertices: np.ndarray) -> int:
    """Connected components of a face set, vertices welded by position (the uv seam is duplicated)."""
    _, weld = np.unique(np.round(vertices, 6), axis=0, return_inverse=True)
    f = weld.ravel()[faces]
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    n = int(weld.max()) + 1
    graph = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    count, label = connected_components(graph, directed=False)
    return np.unique(label[np.unique(f)]).size


# -- determinism ---------------------------------------------------------------------------------


def _arrays(colon: ColonMesh) -> dict[str, np.ndarray]:
    return {
        name: getattr(colon, name)
        for name in (
            "vertices", "faces", "uv", "face_part", "centreline", "arclength", "tangent", "normal",
            "binormal", "fold_positions_mm", "vertex_normals",
        )
    }


def test_same_seed_bit_identical_different_seed_differs() -> None:
    cfg = ColonConfig(n_sessile_polyps=2, n_pedunculated_polyps=1)
    a, b, c = build_colon(cfg, 3), build_colon(cfg, 3), build_colon(cfg, 4)
    for name, value in _arrays(a).items():
        assert np.array_equal(value, _arrays(b)[name]), name
        assert value.dtype == _arrays(b)[name].dtype
    assert a.vertices.shape == c.vertices.shape
    assert not np.array_equal(a.vertices, c.vertices)
    assert not np.array_equal(a.centreline, c.centreline)
    assert not np.array_equal(a.fold_positions_mm, c.fold_positions_mm)


def test_independent_parts_use_independent_streams() -> None:
    base = build_colon(ColonConfig(), 11)
    more_polyps = build_colon(ColonConfig(n_sessile_polyps=2, n_pedunculated_polyps=2), 11)
    more_bends = build_colon(ColonConfig(n_bends=4), 11)
    assert np.array_equal(base.fold_positions_mm, more_polyps.fold_positions_mm)
    assert np.array_equal(base.centreline, more_polyps.centreline)
    assert np.array_equal(base.fold_positions_mm, more_bends.fold_positions_mm)
    assert not np.array_equal(base.centreline, more_bends.centreline)
    # Outside the sessile polyps the wall is unchanged.
    n_wall = base.vertices.shape[0]
    untouched = np.ones(n_wall, dtype=bool)
    untouched[np.unique(more_polyps.faces[more_polyps.face_part == 1])] = False
    assert np.array_equal(base.vertices[untouched], more_polyps.vertices[:n_wall][untouched])


# -- dtypes, shapes, uv --------------------------------------------------------------------------


def test_array_contract(polyp_colon: ColonMesh) -> None:
    c = polyp_colon
    v, f = c.vertices.shape[0], c.faces.shape[0]
    assert c.vertices.dtype == np.float64 and c.vertices.shape == (v, 3)
    assert c.faces.dtype == np.int64 and c.faces.shape == (f, 3)
    assert c.faces.min() == 0 and c.faces.max() == v - 1
    assert c.uv.dtype == np.float64 and c.uv.shape == (v, 2)
    assert c.uv.min() >= 0 and c.uv.max() <= 1
    assert c.face_part.dtype == np.int8 and c.face_part.shape == (f,)
    assert np.all(np.isfinite(c.vertices))
    s = c.arclength.size
    for name in ("centreline", "tangent", "normal", "binormal"):
        assert getattr(c, name).shape == (s, 3)
    assert c.uv_scale_mm == pytest.approx((2 * math.pi * 23.0, 200.0))
    assert c.mean_radius_mm == 23.0
    # uv = (phi / 2 pi, s / length) for the wall vertices.
    n_wall = s * 161
    ss, phi, _ = c.tube_coords(c.vertices[:n_wall])
    assert np.allclose(c.uv[:n_wall, 1] * c.length_mm, ss, atol=1e-6)
    u = c.uv[:n_wall, 0]
    assert np.allclose(np.mod(u * 2 * np.pi - phi + np.pi, 2 * np.pi) - np.pi, 0.0, atol=1e-6)


def test_frames_orthonormal_rotation_minimising(polyp_colon: ColonMesh) -> None:
    c = polyp_colon
    t, n, b = c.tangent, c.normal, c.binormal
    for x in (t, n, b):
        assert np.allclose(np.linalg.norm(x, axis=1), 1.0)
    assert np.allclose(np.sum(t * n, axis=1), 0.0, atol=1e-12)
    assert np.allclose(np.cross(t, n), b, atol=1e-12)
    # Rotation minimising: the normal does not twist about the tangent, (dn/ds) . b = 0.
    twist = np.sum(np.diff(n, axis=0) * 0.5 * (b[1:] + b[:-1]), axis=1)
    assert np.abs(twist).max() < 1e-6
    # The tangent is the derivative of the centreline, and the samples are arclength-spaced.
    step = np.diff(c.centreline, axis=0)
    h = np.diff(c.arclength)
    assert np.allclose(np.linalg.norm(step, axis=1), h, rtol=1e-5)
    assert np.allclose(step / h[:, None], 0.5 * (t[1:] + t[:-1]), atol=1e-4)


def test_frame_at_interpolates(polyp_colon: ColonMesh) -> None:
    c = polyp_colon
    p, t, n, b = c.frame_at(c.arclength[10:13])
    assert np.allclose(p, c.centreline[10:13], atol=1e-12) and np.allclose(n, c.normal[10:13], atol=1e-12)
    s = np.linspace(0.1, c.length_mm - 0.1, 777).reshape(7, 111)
    p, t, n, b = c.frame_at(s)
    assert p.shape == t.shape == n.shape == b.shape == (7, 111, 3)
    assert np.allclose(np.linalg.norm(t, axis=-1), 1.0) and np.allclose(np.sum(t * n, axis=-1), 0.0, atol=1e-12)
    assert np.allclose(np.cross(t, n), b)
    # Interpolated points lie on the curve: between the neighbouring samples, at the right arclength.
    i = np.searchsorted(c.arclength, s.ravel()) - 1
    before = np.linalg.norm(p.reshape(-1, 3) - c.centreline[i], axis=1)
    assert np.allclose(before, s.ravel() - c.arclength[i], atol=1e-4)
    p0, t0, _, _ = c.frame_at(5.0)
    assert p0.shape == (3,) and t0.shape == (3,)
    # Beyond the ends the centreline continues straight.
    p_end, t_end, _, _ = c.frame_at(c.length_mm + 3.0)
    assert np.allclose(p_end, c.centreline[-1] + 3.0 * c.tangent[-1])


# -- anatomy -------------------------------------------------------------------------------------


@pytest.mark.parametrize("segment", SEGMENTS)
def test_fold_count_from_geometry(segment: str) -> None:
    cfg = ColonConfig(segment=segment, length_mm=400.0, fold_spacing_mm=25.0, radius_variation=0.15)
    colon = build_colon(cfg, seed=5)
    profile = _ring_mean_radius(colon)
    minima, _ = find_peaks(-profile, prominence=0.25 * cfg.resolved_fold_height_mm)
    found = colon.arclength[minima]
    assert found.size == colon.fold_positions_mm.size
    assert np.abs(found - colon.fold_positions_mm).max() < 1.5
    assert abs(found.size - cfg.length_mm / cfg.fold_spacing_mm) <= 2
    # Spacing statistics follow the config.
    gaps = np.diff(found)
    assert gaps.min() >= 25.0 * (1 - 0.2) - 1.5 and gaps.max() <= 25.0 * (1 + 0.2) + 1.5


def test_folds_are_semilunar_between_taeniae() -> None:
    cfg = ColonConfig(fold_stagger_mm=0.0, radius_variation=0.0, taenia_depth=0.0)
    colon = build_colon(cfg, seed=2)
    wall = colon.wall
    s_f = colon.fold_positions_mm[2]
    taeniae = wall.taenia_phase + 2 * np.pi * np.arange(3) / 3
    mid = taeniae + np.pi / 3
    r0 = cfg.mean_radius_mm
    # At the taeniae the fold fades to nothing; midway between two taeniae it is at full height.
    assert np.allclose(colon.wall_radius(s_f, taeniae), r0, atol=1e-9)
    depth_mid = r0 - colon.wall_radius(s_f, mid)
    assert np.all(depth_mid > 0.75 * 14.6) and np.all(depth_mid < 1.25 * 14.6)
    # Away from the folds the wall is the plain cylinder.
    gap = 0.5 * (colon.fold_positions_mm[2] + colon.fold_positions_mm[3])
    assert np.allclose(colon.wall_radius(gap, mid), r0, atol=1e-3)


def test_taeniae_pull_wall_inward() -> None:
    cfg = ColonConfig(fold_height_mm=0.0, radius_variation=0.0, segment="transverse")
    colon = build_colon(cfg, seed=2)
    phi = np.linspace(0, 2 * np.pi, 3600, endpoint=False)
    r = colon.wall_radius(100.0, phi)
    minima, _ = find_peaks(-np.concatenate([r, r[:10]]))
    assert np.unique(minima % phi.size).size == 3
    assert r.min() == pytest.approx(19.0 * (1 - 0.12), rel=1e-6)
    assert r.max() == pytest.approx(19.0, rel=1e-3)
    # Full width at half pull is taenia_width_mm (arc length at the mean radius).
    half = r < 19.0 * (1 - 0.06)
    width = half.sum() / 3 * (2 * np.pi / phi.size) * 19.0
    assert width == pytest.approx(10.0, rel=0.02)


@pytest.mark.parametrize("variation", [0.0, 0.1])
def test_mean_radius_without_folds_and_taeniae(variation: float) -> None:
    cfg = ColonConfig(radius_mm=20.0, radius_variation=variation, fold_height_mm=0.0, taenia_depth=0.0)
    colon = build_colon(cfg, seed=9)
    _, dist = _wall_vertex_radius(colon)
    if variation == 0:
        assert np.allclose(dist, 20.0, atol=1e-9)  # the cylinder
    assert dist.mean() == pytest.approx(20.0, rel=0.02)
    assert dist.max() <= 20.0 * (1 + variation) + 1e-9 and dist.min() >= 20.0 * (1 - variation) - 1e-9
    if variation:
        assert dist.max() - dist.min() > 20.0 * variation  # the slow change is really there


def test_wall_radius_is_the_function_the_vertices_came_from(polyp_colon: ColonMesh) -> None:
    c = polyp_colon
    n_wall = c.arclength.size * 161
    s = c.uv[:n_wall, 1] * c.length_mm
    phi = c.uv[:n_wall, 0] * 2 * np.pi
    centre, _, n, b = c.frame_at(s)
    v = c.vertices[:n_wall] - centre
    rho = np.hypot(np.sum(v * n, axis=1), np.sum(v * b, axis=1))
    assert np.allclose(rho, c.surface_radius(s, phi), atol=1e-9)
    outside = c.wall.sessile_depth(s, phi) == 0
    assert outside.sum() < n_wall
    assert np.allclose(rho[outside], c.wall_radius(s[outside], phi[outside]), atol=1e-9)
    assert c.wall_radius(np.zeros((4, 1)), np.zeros((1, 5))).shape == (4, 5)


# -- geometric validity --------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_centreline_bend_radius(seed: int) -> None:
    cfg = ColonConfig(n_bends=3, max_bend_angle_deg=120.0, bend_radius_mm=1.5 * 23.0 * 1.1)
    colon = build_colon(cfg, seed)
    a, b, c = colon.centreline[:-2], colon.centreline[1:-1], colon.centreline[2:]
    area2 = np.linalg.norm(np.cross(a - b, c - b), axis=1)
    kappa = 2 * area2 / (np.linalg.norm(a - b, axis=1) * np.linalg.norm(c - b, axis=1) * np.linalg.norm(a - c, axis=1))
    assert 1 / kappa.max() >= 1.5 * cfg.max_radius_mm * (1 - 1e-3)
    assert 1 / kappa.max() <= 1.5 * cfg.max_radius_mm * 1.05  # the bends do reach the limit here


def _self_clear(colon: ColonMesh, r_max: float) -> bool:
    reach = 2 * r_max
    pairs = cKDTree(colon.centreline).query_pairs(reach, output_type="ndarray")
    if pairs.size == 0:
        return True
    ds = np.abs(colon.arclength[pairs[:, 0]] - colon.arclength[pairs[:, 1]])
    return bool(np.all(ds <= np.pi * max(60.0, reach)))


def test_no_self_intersection(polyp_colon: ColonMesh) -> None:
    cfg = ColonConfig(n_sessile_polyps=3, n_pedunculated_polyps=2)  # the fixture's config
    assert _self_clear(polyp_colon, cfg.max_radius_mm * 1.1)
    # Every wall vertex is nearest to its own ring: no other part of the tube reaches it.
    per_ring = cfg.n_around + 1  # the seam column is duplicated for uv
    n_wall = polyp_colon.arclength.size * per_ring
    v = polyp_colon.vertices[:n_wall]
    _, ring = cKDTree(polyp_colon.centreline).query(v)
    assert np.array_equal(ring, np.repeat(np.arange(polyp_colon.arclength.size), per_ring))


def test_self_intersection_checked_or_rejected() -> None:
    cfg = ColonConfig(length_mm=900.0, n_bends=12, max_bend_angle_deg=180.0, segment="descending", bend_radius_mm=30.0,
                      ring_spacing_mm=2.0, n_around=32)
    built = rejected = 0
    for seed in range(4):
        try:
            colon = build_colon(cfg, seed)
        except ValueError as err:
            assert str(err).startswith("n_bends:")
            rejected += 1
            continue
        built += 1
        assert _self_clear(colon, cfg.max_radius_mm)
    assert built >= 1, "every seed was rejected: the self-clearance check of a built colon never ran"
    # the rejection branch is real too: a tube far too long for its bends cannot stay clear of itself
    crowded = dataclasses.replace(cfg, length_mm=4000.0, n_bends=40)
    with pytest.raises(ValueError, match="^n_bends:"):
        build_colon(crowded, 0)


def test_face_normals_point_into_lumen(polyp_colon: ColonMesh) -> None:
    c = polyp_colon
    tri = c.vertices[c.faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centroid = tri.mean(axis=1)
    wall = c.face_part != 2
    _, ring = cKDTree(c.centreline).query(centroid[wall])
    towards_axis = c.centreline[ring] - centroid[wall]
    assert np.mean(np.sum(normal[wall] * towards_axis, axis=1) > 0) > 0.99
    # Vertex normals agree with the faces around them.
    vn = c.vertex_normals[c.faces]
    assert np.all(np.sum(vn * normal[:, None, :], axis=-1)[wall] > 0)
    # Pedunculated polyps are closed and wound outward (positive volume): into the lumen as well.
    mesh = c.to_trimesh()
    for part in mesh.submesh([np.nonzero(c.face_part == 2)[0]], append=True).split(only_watertight=False):
        assert part.is_watertight
        assert part.volume > 0


# -- polyps --------------------------------------------------------------------------------------


def test_polyp_counts_and_placement(polyp_colon: ColonMesh) -> None:
    c = polyp_colon
    assert _components(c.faces[c.face_part == 1], c.vertices) == 3
    assert _components(c.faces[c.face_part == 2], c.vertices) == 2
    assert [p.kind for p in c.polyps] == ["sessile"] * 3 + ["pedunculated"] * 2
    for p in c.polyps:
        assert 2.0 - 1e-9 <= p.radius_mm <= 6.0 + 1e-9
        s, phi, rho = c.tube_coords(p.tip)
        assert rho < c.wall_radius(s, phi) - 0.3 * p.radius_mm  # the polyp stands out of the wall
        if p.kind == "sessile":
            assert rho == pytest.approx(float(c.wall_radius(p.s_mm, p.phi)) - p.height_mm, abs=1e-6)
    # Sessile polyp faces stay inside their footprints.
    tri = c.vertices[c.faces[c.face_part == 1]].mean(axis=1)
    s, phi, _ = c.tube_coords(tri)
    near = np.zeros(s.size, dtype=bool)
    for p in c.polyps[:3]:
        r = float(c.wall_radius(p.s_mm, p.phi))
        d = np.hypot(s - p.s_mm, r * (np.mod(phi - p.phi + np.pi, 2 * np.pi) - np.pi))
        near |= d < p.radius_mm + 1.5
    assert np.all(near)
    # Pedunculated polyp vertices are inside the lumen, apart from a buried stalk foot.
    v = c.vertices[np.unique(c.faces[c.face_part == 2])]
    s, phi, rho = c.tube_coords(v)
    behind = rho - c.wall_radius(s, phi)
    assert behind.max() < 2.5  # bury depth 1.5 mm, plus the foot rim of a leaning stalk
    assert np.mean(behind < 0) > 0.8


def test_no_polyps_means_no_polyp_faces() -> None:
    colon = build_colon(ColonConfig(), 0)
    assert np.all(colon.face_part == 0) and colon.polyps == ()


# -- trimesh -------------------------------------------------------------------------------------


def test_to_trimesh_preserves_ids(polyp_colon: ColonMesh) -> None:
    mesh = polyp_colon.to_trimesh()
    assert np.array_equal(mesh.faces, polyp_colon.faces)
    assert np.array_equal(mesh.vertices, polyp_colon.vertices)
    assert np.allclose(mesh.visual.uv, polyp_colon.uv)


# -- tube coordinates ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bent_colon() -> ColonMesh:
    return build_colon(ColonConfig(n_bends=3, bend_radius_mm=40.0, max_bend_angle_deg=120.0), seed=1)


@settings(max_examples=40, deadline=None)
@given(
    s=st.floats(1.0, 199.0),
    phi=st.floats(0.0, 2 * np.pi - 1e-6),
    frac=st.floats(0.0, 0.95),
)
def test_tube_coords_round_trip(bent_colon: ColonMesh, s: float, phi: float, frac: float) -> None:
    c, _, n, b = bent_colon.frame_at(s)
    rho = frac * 25.0
    point = c + rho * (np.cos(phi) * n + np.sin(phi) * b)
    s2, phi2, rho2 = bent_colon.tube_coords(point)
    assert s2 == pytest.approx(s, abs=1e-6)
    assert rho2 == pytest.approx(rho, abs=1e-6)
    if rho > 1e-3:
        assert abs(np.mod(phi2 - phi + np.pi, 2 * np.pi) - np.pi) < 1e-6


# -- validation ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("length_mm", -1.0),
        ("length_mm", float("nan")),
        ("segment", "sigmoid"),
        ("radius_mm", 0.0),
        ("radius_variation", 0.6),
        ("bend_radius_mm", 30.0),
        ("n_bends", -1),
        ("n_bends", 1.5),
        ("max_bend_angle_deg", 200.0),
        ("fold_spacing_mm", -3.0),
        ("fold_spacing_mm", 3.0),
        ("fold_spacing_jitter", 1.0),
        ("fold_height_mm", 30.0),
        ("fold_height_mm", -1.0),
        ("fold_width_mm", 0.0),
        ("fold_sharpness", 0.5),
        ("fold_stagger_mm", 10.0),
        ("n_taeniae", -1),
        ("n_taeniae", True),
        ("taenia_width_mm", 0.0),
        ("taenia_depth", 0.7),
        ("n_sessile_polyps", -2),
        ("n_pedunculated_polyps", 0.5),
        ("polyp_radius_mm", (5.0, 2.0)),
        ("polyp_radius_mm", (1.0, 15.0)),
        ("ring_spacing_mm", 0.0),
        ("n_around", 4),
    ],
)
def test_bad_config_message_starts_with_field(field: str, value: object) -> None:
    with pytest.raises(ValueError) as err:
        ColonConfig(**{field: value})
    message = str(err.value)
    assert message.startswith(f"{field}: expected ")
    assert "\n" not in message


def test_bend_radius_message_names_the_limit() -> None:
    with pytest.raises(ValueError, match=r"^bend_radius_mm: expected >= 1.5 x the largest lumen radius \(37.95 mm\), got 30.0$"):
        ColonConfig(bend_radius_mm=30.0)
    ColonConfig(bend_radius_mm=37.95)  # exactly the limit is fine


@pytest.mark.parametrize("seed", [-1, 1.5, "3"])
def test_bad_seed(seed: object) -> None:
    with pytest.raises(ValueError, match=r"^seed: expected"):
        build_colon(ColonConfig(), seed)  # type: ignore[arg-type]


def test_segment_defaults_resolved() -> None:
    for segment, radius, height in [("ascending", 23.0, 14.6), ("transverse", 19.0, 9.5), ("descending", 14.5, 6.5)]:
        cfg = ColonConfig(segment=segment).resolved()
        assert (cfg.radius_mm, cfg.fold_height_mm) == (radius, height)
        assert build_colon(ColonConfig(segment=segment, n_sessile_polyps=1, n_pedunculated_polyps=1), 0).mean_radius_mm == radius
    assert ColonConfig(segment="transverse").resolved_taenia_depth > ColonConfig(segment="ascending").resolved_taenia_depth
