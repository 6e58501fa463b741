"""colonorm.metrics: depth metrics by hand, median-scaling invariance, Umeyama vs trimesh, ATE/RPE,
Chamfer on offset planes, Procrustes + 1-D scale recovering a known similarity, hole recall/precision."""

import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from colonorm.metrics import (
    AlignConfig,
    ChamferConfig,
    CoverageConfig,
    DepthMetricConfig,
    MetricError,
    Similarity,
    aggregate,
    align_and_chamfer,
    coverage,
    depth_metrics,
    pose_metrics,
    surface_distance,
    umeyama,
)

# ---------------------------------------------------------------------------------------------
# fixtures: an irregular tube (no symmetry to fool an alignment) and a curved trajectory inside it
# ---------------------------------------------------------------------------------------------


def tube(n_rings=60, n_around=64, length=60.0, radius=15.0):
    """Open tube along z with a radius that varies with angle and length; returns (mesh, ring index per face)."""
    s = np.linspace(0, length, n_rings)
    th = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    S, TH = np.meshgrid(s, th, indexing="ij")
    R = radius + 2.0 * np.sin(3 * TH) + 1.5 * np.cos(S / 9.0) + 1.0 * np.sin(TH + S / 7.0)
    V = np.stack([R * np.cos(TH) + 0.02 * S ** 1.5, R * np.sin(TH), S], -1).reshape(-1, 3)
    faces, ring = [], []
    for i in range(n_rings - 1):
        for j in range(n_around):
            a, b = i * n_around + j, i * n_around + (j + 1) % n_around
            c, d = a + n_around, b + n_around
            faces += [[a, c, b], [b, c, d]]
            ring += [i, i]
    return trimesh.Trimesh(V, np.array(faces), process=False), np.array(ring)


def trajectory(n=25, length=60.0):
    """Camera poses along a gently curving path inside the tube, looking roughly down +z."""
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        u = i / (n - 1)
        T[i, :3, 3] = [3 * math.sin(2.1 * u) + 0.02 * (5 + 50 * u) ** 1.5, 2 * math.cos(1.7 * u) - 2, 5 + 50 * u]
        T[i, :3, :3] = Rotation.from_euler("xyz", [0.2 * math.sin(3 * u), 0.15 * u, 0.4 * u]).as_matrix()
    return T


def random_similarity(seed=0, scale=0.37):
    rng = np.random.default_rng(seed)
    return Similarity(scale, Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 40, 3))


def inverse(sim: Similarity) -> Similarity:
    Rt = sim.rotation.T
    return Similarity(1 / sim.scale, Rt, -Rt @ sim.translation / sim.scale)


FAST = ChamferConfig(gt_points=20_000, density_per_mm2=16.0)

# ---------------------------------------------------------------------------------------------
# depth
# ---------------------------------------------------------------------------------------------


def test_depth_metrics_by_hand():
    gt = np.array([[10.0, 20.0], [40.0, 0.0]])
    pred = np.array([[10.0, 25.0], [30.0, 5.0]])
    m = depth_metrics(pred, gt, DepthMetricConfig(median_scaling=False))
    assert m.n_valid == 3 and m.scale == 1.0 and m.n_pred_missing == 0
    assert m.abs_rel == pytest.approx((0 + 5 / 20 + 10 / 40) / 3)
    assert m.sq_rel == pytest.approx((0 + 25 / 20 + 100 / 40) / 3)
    assert m.rmse_mm == pytest.approx(math.sqrt((25 + 100) / 3))
    assert m.log_rmse == pytest.approx(math.sqrt((math.log(1.25) ** 2 + math.log(0.75) ** 2) / 3))
    assert m.delta1 == pytest.approx(1 / 3)  # ratios 1, 1.25 (not < 1.25), 1.333
    assert m.delta2 == 1.0 and m.delta3 == 1.0


def test_median_scaling_factor_and_valid_range():
    gt = np.array([[10.0, 20.0, 40.0], [100.0, 120.0, 30.0]])  # 100 and 120 are outside (0, 100)
    pred = np.array([[5.0, 10.0, 20.0], [7.0, 1.0, 0.0]])  # 0: no prediction where gt = 30
    m = depth_metrics(pred, gt)
    assert m.n_valid == 3 and m.n_pred_missing == 1
    assert m.scale == pytest.approx(2.0)
    assert m.abs_rel == pytest.approx(0.0, abs=1e-12) and m.delta1 == 1.0
    d = m.to_dict()
    assert set(d) >= {"abs_rel", "sq_rel", "rmse_mm", "log_rmse", "delta1", "delta2", "delta3", "scale"}


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), log_c=st.floats(-6.0, 6.0))
def test_median_scaling_makes_metrics_scale_invariant(seed, log_c):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(2.0, 99.0, (12, 15))
    gt[rng.random(gt.shape) < 0.1] = 0.0  # some pixels without ground truth
    pred = gt * rng.lognormal(0.0, 0.3, gt.shape) * 3.7
    a = depth_metrics(pred, gt).to_dict()
    b = depth_metrics(pred * math.exp(log_c), gt).to_dict()
    for k in ("abs_rel", "sq_rel", "rmse_mm", "log_rmse", "delta1", "delta2", "delta3"):
        assert b[k] == pytest.approx(a[k], rel=1e-9, abs=1e-12), k
    # and without median scaling the metrics do change with the scale (the property is not vacuous)
    if abs(log_c) > 0.1:
        off = DepthMetricConfig(median_scaling=False, max_mm=1e9)
        assert depth_metrics(pred * math.exp(log_c), gt, off).abs_rel != pytest.approx(depth_metrics(pred, gt, off).abs_rel)


def test_depth_metrics_bad_input():
    gt = np.full((4, 5), 50.0)
    with pytest.raises(MetricError, match=r"pred_mm: expected finite values, got 1 NaN/inf of 20"):
        p = gt.copy()
        p[1, 2] = np.nan
        depth_metrics(p, gt)
    with pytest.raises(MetricError, match=r"gt_mm: expected finite values, got 2 NaN/inf"):
        g = gt.copy()
        g[0, :2] = np.inf
        depth_metrics(gt, g)
    with pytest.raises(MetricError, match=r"pred_mm: expected the ground truth's shape \(4, 5\), got \(5, 4\)"):
        depth_metrics(gt.T, gt)
    with pytest.raises(MetricError, match=r"pred_mm: expected shape \(H, W\), got \(1, 4, 5\)"):
        depth_metrics(gt[None], gt)
    with pytest.raises(MetricError, match=r"expected at least 1 valid pixel.*got 0 \(0 with valid ground truth\)"):
        depth_metrics(gt, np.full((4, 5), 100.0))


def test_aggregate_groups_by_tag():
    recs = [{"sequence": "a", "view_type": "barrel", "depth": {"abs_rel": 0.1}},
            {"sequence": "a", "view_type": "enface", "depth": {"abs_rel": 0.3}},
            {"sequence": "b", "view_type": "barrel", "depth": {"abs_rel": 0.2}}]
    by_view = aggregate(recs, by="view_type", names=("abs_rel",))
    assert by_view["barrel"]["abs_rel"].mean == pytest.approx(0.15) and by_view["barrel"]["abs_rel"].std == pytest.approx(0.05)
    assert by_view["enface"]["abs_rel"].n == 1
    assert aggregate(recs, names=("abs_rel",))["all"]["abs_rel"].mean == pytest.approx(0.2)
    with pytest.raises(MetricError, match="tag 'fold'"):
        aggregate(recs, by="fold", names=("abs_rel",))


# ---------------------------------------------------------------------------------------------
# similarity alignment and poses
# ---------------------------------------------------------------------------------------------


def test_umeyama_recovers_similarity_and_matches_trimesh():
    rng = np.random.default_rng(3)
    src = rng.normal(0, 10, (40, 3))
    sim = random_similarity(1, scale=2.5)
    dst = sim.apply(src)
    est = umeyama(src, dst)
    assert est.scale == pytest.approx(2.5, rel=1e-10)
    assert est.rotation_angle(sim.rotation) < 1e-8
    assert np.allclose(est.translation, sim.translation, atol=1e-8)
    # reference: trimesh's ordinary Procrustes on noisy correspondences finds the same rotation; its
    # scale is the ratio of RMS spreads, Umeyama's the least-squares one, so Umeyama's cost is lower
    noisy = dst + rng.normal(0, 0.5, dst.shape)
    M_ref, _, cost_ref = trimesh.registration.procrustes(src, noisy, reflection=False, translation=True, scale=True, return_cost=True)
    est = umeyama(src, noisy)
    R_ref = M_ref[:3, :3] / np.cbrt(np.linalg.det(M_ref[:3, :3]))
    assert est.rotation_angle(R_ref) < 1e-8
    cost = np.mean(np.sum((est.apply(src) - noisy) ** 2, axis=1))
    assert cost <= np.mean(np.sum((trimesh.transform_points(src, M_ref) - noisy) ** 2, axis=1)) + 1e-12


def test_umeyama_rejects_degenerate_points():
    line = np.stack([np.arange(5.0), np.zeros(5), np.zeros(5)], 1)
    with pytest.raises(MetricError, match="lie on one line"):
        umeyama(line, line * 2)
    with pytest.raises(MetricError, match="same number of points .* got 5 and 4"):
        umeyama(line, line[:4])


def test_pose_metrics_exact_similarity_is_zero_and_rpe_rotation_by_hand():
    gt = trajectory()
    sim = random_similarity(2, scale=0.2)
    pm = pose_metrics(inverse(sim).apply_poses(gt), gt)
    assert pm.ate_rmse_mm < 1e-9 and pm.rpe_trans_rmse_mm < 1e-9 and pm.rpe_rot_rmse_rad < 1e-7
    assert pm.scale == pytest.approx(0.2, rel=1e-9)  # the prediction is 5x the ground truth: its units -> mm
    # camera i rotated by i*a about its own z: relative rotations err by exactly a, centres untouched
    a = 0.01
    gt2 = gt.copy()
    gt2[:, :3, :3] = np.eye(3)
    pred = gt2.copy()
    for i in range(len(pred)):
        pred[i, :3, :3] = Rotation.from_rotvec([0, 0, i * a]).as_matrix()
    pm2 = pose_metrics(pred, gt2)
    assert pm2.ate_rmse_mm < 1e-9
    assert pm2.rpe_rot_rmse_rad == pytest.approx(a, rel=1e-6)
    steps = np.diff(gt2[:, :3, 3], axis=0)
    expect = [np.linalg.norm(Rotation.from_rotvec([0, 0, -i * a]).as_matrix() @ d - d) for i, d in enumerate(steps)]
    assert pm2.rpe_trans_rmse_mm == pytest.approx(math.sqrt(np.mean(np.square(expect))), rel=1e-6)


def test_pose_metrics_bad_input():
    gt = trajectory(10)
    with pytest.raises(MetricError, match=r"expected as many poses as the ground truth \(10\), got 9"):
        pose_metrics(gt[:9], gt)
    bad = gt.copy()
    bad[3, 0, 3] = np.nan
    with pytest.raises(MetricError, match="pred_world_T_cam: expected finite values, got 1 NaN/inf"):
        pose_metrics(bad, gt)
    skew = gt.copy()
    skew[2, :3, :3] *= 1.1
    with pytest.raises(MetricError, match="pose 2 is not rigid"):
        pose_metrics(skew, gt)


# ---------------------------------------------------------------------------------------------
# surfaces
# ---------------------------------------------------------------------------------------------


def plane(z, size=30.0, n=61):
    x = np.linspace(0, size, n)
    X, Y = np.meshgrid(x, x, indexing="ij")
    V = np.stack([X, Y, np.full_like(X, z)], -1).reshape(-1, 3)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            f += [[a, a + n, a + 1], [a + 1, a + n, a + n + 1]]
    return trimesh.Trimesh(V, np.array(f), process=False)


def test_chamfer_and_fscore_of_offset_planes():
    d = surface_distance(plane(0.0), plane(0.5), ChamferConfig(gt_points=20_000, density_per_mm2=100.0, thresholds_mm=(0.4, 1.0)))
    assert d.chamfer_mm == pytest.approx(0.5, abs=0.01) and d.recon_to_gt_mm == pytest.approx(0.5, abs=0.01)
    assert d.symmetric_mm == pytest.approx(0.5, abs=0.01)
    assert d.fscore["0.4"] == 0.0 and d.fscore["1"] == 1.0 and d.recall["1"] == 1.0
    # a reconstruction covering half the plane: completeness suffers, accuracy does not
    half = plane(0.0).submesh([np.flatnonzero(plane(0.0).triangles_center[:, 0] < 15)], append=True)
    h = surface_distance(plane(0.0), half, ChamferConfig(gt_points=20_000, density_per_mm2=100.0, thresholds_mm=(1.0,)))
    assert h.recon_to_gt_mm < 0.05 and h.chamfer_mm > 3.0
    assert h.recall["1"] == pytest.approx(0.5 + 1 / 30, abs=0.02) and h.precision["1"] == 1.0


def test_empty_mesh_gives_clear_error():
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    with pytest.raises(MetricError, match=r"recon_mesh: the mesh is empty \(0 vertices, 0 faces\)"):
        surface_distance(plane(0.0), empty)
    with pytest.raises(MetricError, match="gt_mesh: the mesh is empty"):
        align_and_chamfer(empty, plane(0.0), trajectory())
    with pytest.raises(MetricError, match="gt_mesh: expected a trimesh.Trimesh, got ndarray"):
        surface_distance(np.zeros((3, 3)), plane(0.0))


def test_procrustes_and_scale_recover_known_similarity():
    gt_mesh, _ = tube()
    gt_T = trajectory()
    sim = random_similarity(5, scale=0.37)  # ground-truth frame -> "prediction" frame
    recon = gt_mesh.copy()
    recon.vertices = sim.apply(gt_mesh.vertices)
    pred_T = sim.apply_poses(gt_T)
    r = align_and_chamfer(gt_mesh, recon, gt_T, pred_T, FAST)
    truth = inverse(sim)
    assert math.degrees(r.alignment.rotation_angle(truth.rotation)) < 0.1
    assert abs(r.alignment.scale / truth.scale - 1) < 1e-3
    assert r.distance.chamfer_mm < 0.15  # sample spacing ~0.25 mm, nothing else
    # the trajectory's scale is 3 % off the mesh's (pose scale drift): Procrustes alone is off,
    # the 1-D search on the Chamfer distance brings the scale back
    c = pred_T[:, :3, 3].mean(0)
    drift = pred_T.copy()
    drift[:, :3, 3] = c + 1.03 * (pred_T[:, :3, 3] - c)
    r2 = align_and_chamfer(gt_mesh, recon, gt_T, drift, FAST)
    assert abs(r2.procrustes.scale / truth.scale - 1) > 0.02
    assert abs(r2.alignment.scale / truth.scale - 1) < 1e-3
    assert math.degrees(r2.alignment.rotation_angle(truth.rotation)) < 0.1
    assert r2.procrustes_chamfer_mm > 3 * r2.distance.chamfer_mm
    no_search = align_and_chamfer(gt_mesh, recon, gt_T, drift, FAST, optimise_scale=False)
    assert no_search.scale_factor == 1.0 and no_search.distance.chamfer_mm == pytest.approx(r2.procrustes_chamfer_mm)


def test_orientation_points_fix_roll_of_a_straight_path():
    gt_mesh, _ = tube()
    gt_T = trajectory()
    gt_T[:, :3, 3] = np.stack([np.zeros(25), np.zeros(25), np.linspace(5, 55, 25)], 1)  # a straight path
    sim = random_similarity(7, scale=1.8)
    recon = gt_mesh.copy()
    recon.vertices = sim.apply(gt_mesh.vertices)
    with pytest.raises(MetricError, match="lie on one line"):
        align_and_chamfer(gt_mesh, recon, gt_T, sim.apply_poses(gt_T), FAST, AlignConfig(orientation_points=False))
    r = align_and_chamfer(gt_mesh, recon, gt_T, sim.apply_poses(gt_T), FAST)
    assert math.degrees(r.alignment.rotation_angle(inverse(sim).rotation)) < 0.1


# ---------------------------------------------------------------------------------------------
# coverage and holes
# ---------------------------------------------------------------------------------------------

EXACT = CoverageConfig(cover_tol_mm=0.4, roi_mm=None, density_per_mm2=100.0, seen_dilate_mm=0.0)


def band_setup():
    mesh, ring = tube(n_rings=31, n_around=48)  # rings 2 mm apart, ~2 mm around
    band = (ring >= 10) & (ring < 15)
    return mesh, ring, band


def test_hole_recall_is_one_when_a_band_is_removed():
    mesh, ring, band = band_setup()
    seen = np.where(band, 0, 3)  # the camera never saw the band
    recon = mesh.submesh([np.flatnonzero(~band)], append=True)  # ... and the reconstruction leaves it out
    cov = coverage(mesh, seen, recon, cfg=EXACT)
    assert cov.hole_recall == 1.0 and cov.hole_precision == 1.0 and cov.seen_covered_fraction == 1.0
    assert cov.hole_area_mm2 == pytest.approx(mesh.area_faces[band].sum())
    assert (cov.status[band] == 3).all() and (cov.status[~band] == 1).all()
    # a reconstruction that fills the band in detects no hole
    filled = coverage(mesh, seen, mesh, cfg=EXACT)
    assert filled.hole_recall == 0.0 and math.isnan(filled.hole_precision) and (filled.status[band] == 4).all()
    # removing a second band the camera did see: recall stays 1, precision = hole area / uncovered area
    band2 = (ring >= 20) & (ring < 23)
    recon2 = mesh.submesh([np.flatnonzero(~band & ~band2)], append=True)
    cov2 = coverage(mesh, seen, recon2, cfg=EXACT)
    a1, a2 = mesh.area_faces[band].sum(), mesh.area_faces[band2].sum()
    assert cov2.hole_recall == 1.0
    assert cov2.hole_precision == pytest.approx(a1 / (a1 + a2))
    assert cov2.seen_covered_fraction == pytest.approx(1 - a2 / mesh.area_faces[~band].sum())


def test_coverage_region_of_interest_and_bad_input():
    mesh, ring, band = band_setup()
    T = trajectory()[:3]  # cameras near the start of the tube only
    cfg = CoverageConfig(cover_tol_mm=0.4, roi_mm=20.0, density_per_mm2=100.0, seen_dilate_mm=0.0)
    cov = coverage(mesh, np.ones(len(mesh.faces)), mesh, T, cfg)
    far = np.linalg.norm(mesh.triangles_center[:, None] - T[None, :, :3, 3], axis=2).min(1) > 20.0
    assert far.any() and (~far).any()
    assert (cov.status[far] == 0).all() and (cov.status[~far] == 1).all()
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    nothing = coverage(mesh, np.ones(len(mesh.faces)), empty, cfg=EXACT)
    assert nothing.seen_covered_fraction == 0.0
    with pytest.raises(MetricError, match=rf"face_seen_count: expected one count per face of gt_mesh \({len(mesh.faces)}\), got shape \(5,\)"):
        coverage(mesh, np.ones(5), mesh, cfg=EXACT)
    with pytest.raises(MetricError, match="world_T_cam: needed to define the region of interest"):
        coverage(mesh, np.ones(len(mesh.faces)), mesh, None, cfg)


def test_seen_dilation_closes_pixel_sized_gaps_only():
    mesh, ring, band = band_setup()
    seen = np.where(band, 0, 1)
    seen[np.flatnonzero(ring == 25)[::2]] = 0  # isolated faces missed between pixel rays
    recon = mesh.submesh([np.flatnonzero(~band)], append=True)
    cfg = CoverageConfig(cover_tol_mm=0.4, roi_mm=None, density_per_mm2=100.0, seen_dilate_mm=1.5)
    cov = coverage(mesh, seen, recon, cfg=cfg)
    assert (cov.status[ring == 25] == 1).all()  # the speckle is closed ...
    inner = band & (ring > 10) & (ring < 14)
    assert (cov.status[inner] == 3).all()  # ... the real hole (away from its rim) stays a hole


def _align_and_chamfer_by_every_query(gt_mesh, recon_mesh, gt_T, cfg, optimise_scale=True):
    """The Chamfer protocol with the ground-truth poses, every distance queried afresh (the scale search's
    start value and the distances at factor 1 too): the oracle of the distances align_and_chamfer reuses."""
    from scipy.optimize import minimize_scalar
    from scipy.spatial import cKDTree

    from colonorm.metrics import sample_surface, target_points

    centre = gt_T[:, :3, 3].mean(0)
    g = sample_surface(gt_mesh, cfg.gt_points, cfg.seed) - centre
    rec_pts, _ = target_points(recon_mesh, cfg)
    tree = cKDTree(rec_pts - centre)
    rng = np.random.default_rng(cfg.seed + 11)
    g_search = g[rng.choice(len(g), cfg.search_points, replace=False)] if cfg.search_points < len(g) else g

    def chamfer_at(log_a):
        a = math.exp(log_a)
        return a * float(tree.query(g_search / a)[0].mean())

    c0, factor = float(tree.query(g)[0].mean()), 1.0
    if optimise_scale:
        lim = math.log(cfg.scale_range)
        res = minimize_scalar(chamfer_at, bounds=(-lim, lim), method="bounded", options={"xatol": cfg.scale_tol})
        if res.fun < chamfer_at(0.0):
            factor = math.exp(res.x)
    d_gt = factor * tree.query(g / factor)[0]
    r = centre + factor * (sample_surface(recon_mesh, cfg.gt_points, cfg.seed + 3) - centre)
    d_rec = cKDTree(target_points(gt_mesh, cfg, seed_offset=7)[0]).query(r)[0]
    return c0, factor, d_gt, d_rec


@pytest.mark.parametrize("scale, search_points, optimise", [(1.0, 20_000, True), (1.04, 500, True),
                                                           (1.04, 500, False)])
def test_align_and_chamfer_equals_every_distance_queried_afresh(scale, search_points, optimise):
    """Exact equality (not approximate) with :func:`_align_and_chamfer_by_every_query`, with and without a scale
    found by the search, with the search on all or on a subset of the ground-truth samples."""
    gt_mesh, _ = tube()
    gt_T = trajectory()
    recon = gt_mesh.copy()
    c = gt_T[:, :3, 3].mean(0)
    recon.vertices = c + scale * (gt_mesh.vertices - c) + 0.05 * np.sin(gt_mesh.vertices)
    cfg = ChamferConfig(gt_points=4000, density_per_mm2=4.0, search_points=search_points)
    got = align_and_chamfer(gt_mesh, recon, gt_T, None, cfg, optimise_scale=optimise)
    c0, factor, d_gt, d_rec = _align_and_chamfer_by_every_query(gt_mesh, recon, gt_T, cfg, optimise)
    assert got.scale_factor == 1.0 if not optimise else scale == 1.0 or got.scale_factor != 1.0
    assert got.procrustes_chamfer_mm == c0 and got.scale_factor == factor
    assert got.distance.chamfer_mm == float(d_gt.mean()) and got.distance.recon_to_gt_mm == float(d_rec.mean())
    assert got.distance.gt_to_recon_median_mm == float(np.median(d_gt))
    assert got.distance.recall == {f"{t:g}": float(np.mean(d_gt <= t)) for t in cfg.thresholds_mm}
