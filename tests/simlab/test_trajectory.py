"""Tests of the camera trajectories (simlab.trajectory).

Oracles: a brute-force Moller-Trumbore ray caster over every triangle (optical-axis hits, inside /
outside parity), a densely sampled surface for clearances, hand-computed poses in a straight tube,
and the validation messages.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from simlab.colon import ColonConfig, ColonMesh, build_colon
from simlab.trajectory import Trajectory, TrajectoryConfig, make_trajectory


# -- reference implementations -------------------------------------------------------------------


def ray_cast(origin: np.ndarray, direction: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All hits of one ray with every triangle (brute force): distances (sorted) and face ids."""
    e1, e2 = triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    pvec = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, pvec)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = origin - triangles[:, 0]
    u = np.einsum("ij,ij->i", tvec, pvec) * inv
    qvec = np.cross(tvec, e1)
    v = (qvec @ direction) * inv
    t = np.einsum("ij,ij->i", e2, qvec) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
    ids = np.nonzero(hit)[0]
    order = np.argsort(t[ids])
    return t[ids][order], ids[order]


def wall_hit(colon: ColonMesh, origin: np.ndarray, direction: np.ndarray, triangles: np.ndarray) -> tuple[float, int]:
    """First hit of the ray with the wall, looking through pedunculated polyps (closed, so hit in pairs)."""
    t, face = ray_cast(origin, direction, triangles)
    wall = colon.face_part[face] != 2
    assert np.any(wall), "ray escapes the colon"
    assert np.sum(~wall[: int(np.argmax(wall))]) % 2 == 0, "camera inside a polyp"
    k = int(np.argmax(wall))
    return float(t[k]), int(face[k])


def dense_surface(colon: ColonMesh, levels: int = 6) -> cKDTree:
    """k-d tree over points spread on every triangle (barycentric grid): distances from it are >= exact."""
    i, j = np.meshgrid(np.arange(levels + 1), np.arange(levels + 1), indexing="ij")
    keep = i + j <= levels
    bary = np.stack([i[keep], j[keep], levels - i[keep] - j[keep]], axis=-1) / levels
    tri = colon.vertices[colon.faces]
    return cKDTree(np.einsum("bk,fkd->fbd", bary, tri).reshape(-1, 3))


def face_normals(colon: ColonMesh) -> np.ndarray:
    tri = colon.vertices[colon.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def relative_motion(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame rotation angle (deg) and translation (mm) between consecutive frames."""
    r = traj.world_T_cam[:, :3, :3]
    rel = np.einsum("nji,njk->nik", r[:-1], r[1:])
    angle = np.degrees(Rotation.from_matrix(rel).magnitude())
    step = np.linalg.norm(np.diff(traj.world_T_cam[:, :3, 3], axis=0), axis=1)
    return angle, step


# -- fixtures ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def colon() -> ColonMesh:
    return build_colon(ColonConfig(n_sessile_polyps=3, n_pedunculated_polyps=2), seed=3)


@pytest.fixture(scope="module")
def narrow_colon() -> ColonMesh:
    return build_colon(ColonConfig(segment="descending", n_sessile_polyps=2), seed=8)


@pytest.fixture(scope="module")
def surfaces(colon: ColonMesh, narrow_colon: ColonMesh) -> dict[int, cKDTree]:
    return {id(colon): dense_surface(colon), id(narrow_colon): dense_surface(narrow_colon)}


# -- properties shared by all kinds --------------------------------------------------------------


def assert_valid_poses(traj: Trajectory, n: int) -> None:
    pose = traj.world_T_cam
    assert pose.shape == (n, 4, 4) and pose.dtype == np.float64
    assert np.allclose(pose[:, 3], [0, 0, 0, 1])
    r = pose[:, :3, :3]
    assert np.allclose(np.einsum("nji,njk->nik", r, r), np.eye(3), atol=1e-10)
    assert np.allclose(np.linalg.det(r), 1.0, atol=1e-10)
    assert len(traj.view_type) == n


def assert_inside_with_clearance(traj: Trajectory, colon: ColonMesh, tree: cKDTree, clearance: float) -> None:
    position = traj.world_T_cam[:, :3, 3]
    s, phi, rho = colon.tube_coords(position)
    assert np.all(rho < colon.surface_radius(s, phi)), "camera behind the wall"
    dist, _ = tree.query(position)
    assert dist.min() >= clearance - 1e-6, f"camera {dist.min():.3f} mm from the surface"
    # Outside every pedunculated polyp: a ray crosses a closed surface an even number of times.
    polyp = colon.vertices[colon.faces[colon.face_part == 2]]
    if polyp.size:
        for p in position:
            hits, _ = ray_cast(p, np.array([0.577, 0.577, 0.577]), polyp)
            assert hits.size % 2 == 0


KINDS_AND_COLONS = [("barrel", "colon"), ("barrel", "narrow_colon"), ("enface", "colon"),
                    ("enface", "narrow_colon"), ("transition", "colon"), ("transition", "narrow_colon")]


@pytest.mark.parametrize(("kind", "which"), KINDS_AND_COLONS)
def test_poses_valid_inside_and_clear(kind: str, which: str, request: pytest.FixtureRequest, surfaces: dict) -> None:
    colon = request.getfixturevalue(which)
    cfg = TrajectoryConfig(kind=kind, n_frames=50, start_mm=40.0)
    traj = make_trajectory(cfg, colon, seed=1)
    assert_valid_poses(traj, 50)
    assert_inside_with_clearance(traj, colon, surfaces[id(colon)], cfg.clearance_mm)


@pytest.mark.parametrize("kind", ["barrel", "enface", "transition"])
def test_deterministic(kind: str, colon: ColonMesh) -> None:
    cfg = TrajectoryConfig(kind=kind, n_frames=40)
    a, b, c = (make_trajectory(cfg, colon, seed) for seed in (5, 5, 6))
    assert np.array_equal(a.world_T_cam, b.world_T_cam) and a.view_type == b.view_type
    assert not np.allclose(a.world_T_cam, c.world_T_cam)


# -- barrel --------------------------------------------------------------------------------------


def test_barrel_looks_down_the_lumen(colon: ColonMesh) -> None:
    cfg = TrajectoryConfig(kind="barrel", n_frames=80, start_mm=20.0, speed_mm_per_frame=1.5)
    traj = make_trajectory(cfg, colon, seed=2)
    assert traj.view_type == ("barrel",) * 80
    position, axis = traj.world_T_cam[:, :3, 3], traj.world_T_cam[:, :3, 2]
    s, _, rho = colon.tube_coords(position)
    tangent = colon.frame_at(s)[1]
    tilt = np.degrees(np.arccos(np.clip(np.sum(axis * tangent, axis=1), -1, 1)))
    assert tilt.max() <= cfg.tilt_jitter_deg + 0.2
    assert tilt.max() > 0.2 * cfg.tilt_jitter_deg  # the jitter is really there
    assert rho.max() <= cfg.lateral_jitter_mm + 1e-9
    assert np.allclose(np.diff(s), 1.5, atol=0.1)  # advancing along the centreline
    angle, step = relative_motion(traj)
    assert angle.max() < 3.0 and step.max() < 1.5 + 0.5
    # Smooth, not per-frame noise: the acceleration is tiny compared with the jitter amplitude.
    accel = np.linalg.norm(np.diff(traj.world_T_cam[:, :3, 3], n=2, axis=0), axis=1)
    assert accel.max() < 0.1 * cfg.lateral_jitter_mm


def test_barrel_in_straight_tube_is_hand_computable() -> None:
    colon = build_colon(ColonConfig(n_bends=0, fold_height_mm=0.0, taenia_depth=0.0, radius_variation=0.0), 0)
    cfg = TrajectoryConfig(kind="barrel", n_frames=30, start_mm=70.0, speed_mm_per_frame=-2.0, lateral_jitter_mm=0.0,
                           tilt_jitter_deg=0.0, roll_deg_per_frame=3.0)
    traj = make_trajectory(cfg, colon, seed=4)
    pose = traj.world_T_cam
    # The straight centreline starts at the origin along +z; the camera sits on it, looking along +z.
    assert np.allclose(pose[:, :3, 3], np.outer(70.0 - 2.0 * np.arange(30), [0, 0, 1]), atol=1e-9)
    assert np.allclose(pose[:, :3, 2], [0, 0, 1], atol=1e-12)
    # Consecutive frames differ by a pure roll of 3 degrees about the optical axis.
    rel = np.einsum("nji,njk->nik", pose[:-1, :3, :3], pose[1:, :3, :3])
    c, s = math.cos(math.radians(3.0)), math.sin(math.radians(3.0))
    assert np.allclose(rel, [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-9)


def test_barrel_pulls_camera_in_where_the_folds_are_tight() -> None:
    colon = build_colon(ColonConfig(fold_height_mm=17.0, fold_height_jitter=0.1, radius_variation=0.05), 1)
    cfg = TrajectoryConfig(kind="barrel", n_frames=150, start_mm=20.0, lateral_jitter_mm=12.0)
    traj = make_trajectory(cfg, colon, seed=0)
    tree = dense_surface(colon)
    dist, _ = tree.query(traj.world_T_cam[:, :3, 3])
    assert dist.min() >= cfg.clearance_mm - 1e-6
    assert dist.min() < cfg.clearance_mm + 0.5  # the clamp was needed and binds
    _, step = relative_motion(traj)
    assert step.max() < 2.5


def test_barrel_clearance_impossible_raises(narrow_colon: ColonMesh) -> None:
    with pytest.raises(ValueError, match=r"^clearance_mm: expected"):
        make_trajectory(TrajectoryConfig(kind="barrel", clearance_mm=8.0, enface_distance_mm=(9.0, 25.0)), narrow_colon, 0)


# -- en face -------------------------------------------------------------------------------------


@pytest.mark.parametrize(("which", "seed"), [("colon", 0), ("colon", 1), ("narrow_colon", 2)])
def test_enface_faces_the_wall(which: str, seed: int, request: pytest.FixtureRequest) -> None:
    colon = request.getfixturevalue(which)
    cfg = TrajectoryConfig(kind="enface", n_frames=40, start_mm=70.0)
    traj = make_trajectory(cfg, colon, seed)
    assert traj.view_type == ("enface",) * 40
    triangles = colon.vertices[colon.faces]
    normals = face_normals(colon)
    lo, hi = cfg.enface_distance_mm
    hit_s, checked = [], 0
    for pose in traj.world_T_cam:
        origin, axis = pose[:3, 3], pose[:3, 2]
        t, face = wall_hit(colon, origin, axis, triangles)
        assert lo - 0.05 <= t <= hi + 0.05
        if colon.face_part[face] == 0:  # the axis follows the wall; a sessile polyp's own slope does not count
            tilt = np.degrees(np.arccos(np.clip(-normals[face] @ axis, -1, 1)))
            assert tilt <= cfg.enface_tilt_deg + 5.0
            checked += 1
        # The axis points outward, from the centreline towards the wall.
        s, _, _ = colon.tube_coords(origin + t * axis)
        c = colon.frame_at(s)[0]
        assert np.dot(origin + t * axis - c, axis) > 0
        hit_s.append(float(s))
    # The aim stays in one haustrum: between two folds, clear of both.
    folds = colon.fold_positions_mm
    k = np.searchsorted(folds, hit_s[0])
    assert 0 < k < folds.size
    assert np.all(np.asarray(hit_s) > folds[k - 1] + colon.wall.fold_width_mm)
    assert np.all(np.asarray(hit_s) < folds[k] - colon.wall.fold_width_mm)
    assert checked > 30
    # The aim sweeps along s no faster than speed_mm_per_frame, and does move.
    assert np.abs(np.diff(hit_s)).max() <= cfg.speed_mm_per_frame + 0.3
    assert np.ptp(hit_s) > 1.0
    angle, step = relative_motion(traj)
    assert angle.max() < 4.0 and step.max() < 2.0


def test_enface_distance_clamped_in_narrow_lumen(narrow_colon: ColonMesh, surfaces: dict) -> None:
    # The far end of the range lies beyond the opposite wall of a 14.5 mm radius lumen; seed 3 of seed scheme 1
    # (the draws the seed was chosen with) is a path on which the clamp binds.
    cfg = TrajectoryConfig(kind="enface", n_frames=30, start_mm=100.0, enface_distance_mm=(14.0, 40.0))
    traj = make_trajectory(cfg, narrow_colon, seed=3, seed_scheme=1)
    assert_inside_with_clearance(traj, narrow_colon, surfaces[id(narrow_colon)], cfg.clearance_mm)
    triangles = narrow_colon.vertices[narrow_colon.faces]
    far = [wall_hit(narrow_colon, p[:3, 3], p[:3, 2], triangles)[0] for p in traj.world_T_cam]
    assert min(far) >= 14.0 - 0.05 and max(far) < 2 * 14.5
    dist, _ = surfaces[id(narrow_colon)].query(traj.world_T_cam[:, :3, 3])
    assert dist.min() < cfg.clearance_mm + 0.3  # the clamp binds on the opposite wall
    with pytest.raises(ValueError, match=r"^enface_distance_mm: expected"):
        make_trajectory(TrajectoryConfig(kind="enface", enface_distance_mm=(30.0, 40.0)), narrow_colon, 0)


# -- transition ----------------------------------------------------------------------------------


def test_transition_labels_and_turn(colon: ColonMesh) -> None:
    cfg = TrajectoryConfig(kind="transition", n_frames=64, transition_frames=20, start_mm=30.0)
    traj = make_trajectory(cfg, colon, seed=4)
    assert traj.view_type == ("barrel",) * 22 + ("transition",) * 20 + ("enface",) * 22
    pose = traj.world_T_cam
    # Barrel frames look down the lumen ...
    s, _, _ = colon.tube_coords(pose[:22, :3, 3])
    tangent = colon.frame_at(s)[1]
    assert np.all(np.sum(pose[:22, :3, 2] * tangent, axis=1) > math.cos(math.radians(cfg.tilt_jitter_deg + 0.2)))
    # ... en face frames look at the wall within the distance range.
    triangles = colon.vertices[colon.faces]
    for p in pose[42:]:
        t, _ = wall_hit(colon, p[:3, 3], p[:3, 2], triangles)
        assert cfg.enface_distance_mm[0] - 0.05 <= t <= cfg.enface_distance_mm[1] + 0.05
    # The turn in between is large, yet spread smoothly over the transition frames.
    turn = Rotation.from_matrix(pose[21, :3, :3].T @ pose[42, :3, :3]).magnitude()
    assert math.degrees(turn) > 45.0
    angle, step = relative_motion(traj)
    assert angle.max() < 10.0 and step.max() < 3.0
    assert angle[21:42].max() > 2 * angle[:21].max()  # the turning happens in the transition


# -- validation ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("kind", "zoom"),
        ("n_frames", 0),
        ("n_frames", 2.0),
        ("start_mm", float("inf")),
        ("speed_mm_per_frame", 50.0),
        ("lateral_jitter_mm", -1.0),
        ("tilt_jitter_deg", 90.0),
        ("roll_deg_per_frame", float("nan")),
        ("enface_distance_mm", (10.0, 5.0)),
        ("enface_distance_mm", (2.0, 25.0)),
        ("enface_tilt_deg", 90.0),
        ("enface_phi_deg_per_frame", 45.0),
        ("enface_sweep_mm", -1.0),
        ("enface_between_folds", 1),
        ("transition_frames", 0),
        ("clearance_mm", 0.1),
        ("end_margin_mm", -5.0),
        ("jitter_period_frames", (0.5, 10.0)),
    ],
)
def test_bad_config_message_starts_with_field(field: str, value: object) -> None:
    with pytest.raises(ValueError) as err:
        TrajectoryConfig(**{field: value})
    assert str(err.value).startswith(f"{field}: expected ")
    assert "\n" not in str(err.value)


def test_transition_needs_frames() -> None:
    with pytest.raises(ValueError, match=r"^n_frames: expected"):
        TrajectoryConfig(kind="transition", n_frames=21, transition_frames=20)
    TrajectoryConfig(kind="transition", n_frames=22, transition_frames=20)


@pytest.mark.parametrize(
    ("cfg", "field"),
    [
        (TrajectoryConfig(start_mm=2.0), "start_mm"),
        (TrajectoryConfig(start_mm=250.0), "start_mm"),
        (TrajectoryConfig(start_mm=30.0, n_frames=200), "n_frames"),
        (TrajectoryConfig(start_mm=30.0, n_frames=40, speed_mm_per_frame=-1.0), "n_frames"),
        (TrajectoryConfig(kind="enface", start_mm=198.0, enface_between_folds=False), "start_mm"),
        (TrajectoryConfig(kind="transition", start_mm=150.0, n_frames=80), "n_frames"),
    ],
)
def test_leaving_the_colon_raises(cfg: TrajectoryConfig, field: str, colon: ColonMesh) -> None:
    with pytest.raises(ValueError) as err:
        make_trajectory(cfg, colon, seed=0)
    assert str(err.value).startswith(f"{field}: expected ")


def test_last_frame_at_the_margin_is_fine(colon: ColonMesh) -> None:
    # 30 + 165 * 1 = 195 = length - end_margin_mm: allowed, one more frame is not.
    make_trajectory(TrajectoryConfig(start_mm=30.0, n_frames=166), colon, seed=0)
    with pytest.raises(ValueError, match=r"^n_frames: "):
        make_trajectory(TrajectoryConfig(start_mm=30.0, n_frames=167), colon, seed=0)


def test_bad_seed(colon: ColonMesh) -> None:
    with pytest.raises(ValueError, match=r"^seed: expected"):
        make_trajectory(TrajectoryConfig(), colon, seed=-3)
