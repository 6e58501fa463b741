"""colonorm.recon: TSDF fusion of analytic depth (a plane, a sphere seen from inside by moving,
turning cameras) reproduces the surface; bad input gives clear errors; coverage PLY colours round-trip."""

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from colonorm.metrics import STATUS_COLORS, ChamferConfig, surface_distance
from colonorm.recon import FusionConfig, ReconError, TSDFVolume, coloured_coverage_mesh, fuse, ply_bytes, write_ply

H, W = 48, 64
K = np.array([[40.0, 0.0, (W - 1) / 2], [0.0, 40.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
CFG = FusionConfig(voxel_mm=1.0, trunc_mm=3.0, cpu_threads=1)


def pixel_rays():
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def sphere_depth(T, centre, radius):
    """z-depth (H, W) of a camera at pose T inside a sphere: ray-sphere intersection by hand."""
    d_cam = pixel_rays()
    w = d_cam @ T[:3, :3].T
    o = T[:3, 3] - centre
    b = w @ o
    t = -b + np.sqrt(b ** 2 - (o @ o - radius ** 2))
    return (t * d_cam[..., 2]).astype(np.float32)


def test_plane_is_reproduced_facing_the_cameras():
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 0, 3] = np.arange(5) * 2.0
    depths = np.full((5, H, W), 50.0, np.float32)
    r = fuse(depths, poses, K, CFG, progress=False)
    v = r.mesh.vertices
    assert len(v) > 1000
    # every vertex on the plane, also at the frustum's edges: no surface between observed and never-observed voxels
    assert np.abs(v[:, 2] - 50.0).max() < 0.05 * CFG.voxel_mm
    assert (r.mesh.face_normals[:, 2] < -0.9).mean() > 0.95  # normals point back towards the cameras
    assert r.frames == 5 and len(r.integrate_s) == 5


def test_sphere_from_moving_turning_cameras():
    centre, radius = np.array([3.0, -2.0, 40.0]), 30.0
    poses = []
    for i in range(8):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", [0.3 * math.sin(i), 0.25 * i - 0.9, 0.1 * i]).as_matrix()
        T[:3, 3] = centre + np.array([4 * math.cos(i), 3 * math.sin(i), -6 + i])
        poses.append(T)
    poses = np.array(poses)
    depths = [sphere_depth(T, centre, radius) for T in poses]
    r = fuse(depths, poses, K, CFG, progress=False)
    rad = np.linalg.norm(r.mesh.vertices - centre, axis=1)
    assert np.median(np.abs(rad - radius)) < 0.05 and np.quantile(np.abs(rad - radius), 0.99) < 0.5
    # the fused surface covers the ground-truth cap the cameras saw: compare against a sampled sphere cap
    gt = trimesh.creation.icosphere(5, radius)
    gt.apply_translation(centre)
    seen = np.zeros(len(gt.faces), bool)
    for T in poses:
        p = (gt.triangles_center - T[:3, 3]) @ T[:3, :3]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]
        seen |= (z > 0) & (u > 2) & (u < W - 3) & (v > 2) & (v < H - 3)
    cap = gt.submesh([np.flatnonzero(seen)], append=True)
    d = surface_distance(cap, r.mesh, ChamferConfig(gt_points=20_000))
    assert d.chamfer_mm < 0.5 * CFG.voxel_mm


def test_bounds_and_volume_limits():
    poses = np.tile(np.eye(4), (2, 1, 1))
    depths = np.full((2, H, W), 50.0, np.float32)
    with pytest.raises(ReconError, match=r"exceeds max_voxels = 1,000 at voxel_mm = 1.0: raise voxel_mm or max_voxels"):
        fuse(depths, poses, K, FusionConfig(max_voxels=1000), progress=False)
    # explicit bounds that miss the surface: nothing to extract
    with pytest.raises(ReconError, match="no surface in the volume"):
        fuse(depths, poses, K, CFG, bounds=([0, 0, 0], [10, 10, 10]), progress=False)


def test_bad_input_gives_clear_errors():
    poses = np.tile(np.eye(4), (3, 1, 1))
    depths = np.full((3, H, W), 50.0, np.float32)
    with pytest.raises(ReconError, match="mismatched frame counts: 3 depth maps but 2 poses"):
        fuse(depths, poses[:2], K, CFG, progress=False)
    nan = depths.copy()
    nan[1, 4, 5] = np.nan
    with pytest.raises(ReconError, match=r"depth frame 1: expected finite depth \(0 = no depth\), got 1 NaN/inf of 3072 pixels"):
        fuse(nan, poses, K, CFG, progress=False)
    with pytest.raises(ReconError, match=r"depths: no valid depth \(in \(0, 100\) mm\) in any of the 3 frames"):
        fuse(np.zeros_like(depths), poses, K, CFG, progress=False)
    with pytest.raises(ReconError, match=r"principal point \(100.0, 23.5\) lies outside the 64x48 depth map"):
        K2 = K.copy()
        K2[0, 2] = 100.0
        fuse(depths, poses, K2, CFG, progress=False)
    skew = poses.copy()
    skew[0, :3, :3] *= 2
    with pytest.raises(ReconError, match=r"world_T_cam\[0\]: expected a rigid transform"):
        fuse(depths, skew, K, CFG, progress=False)
    with pytest.raises(ReconError, match=r"depth frame 0: expected an \(H, W\) depth map in mm, got shape \(48, 64, 1\)"):
        fuse(depths[..., None], poses, K, CFG, progress=False)
    with pytest.raises(ReconError, match="trunc_mm: expected >= voxel_mm"):
        FusionConfig(voxel_mm=2.0, trunc_mm=1.0)
    with pytest.raises(ReconError, match="voxel_mm: expected a finite value > 0"):
        FusionConfig(voxel_mm=float("nan"))


def test_cpu_threads_are_restored():
    before = torch.get_num_threads()
    fuse(np.full((2, H, W), 50.0, np.float32), np.tile(np.eye(4), (2, 1, 1)), K, FusionConfig(cpu_threads=1), progress=False)
    assert torch.get_num_threads() == before


def test_integrate_outside_the_view_updates_nothing():
    vol = TSDFVolume.from_bounds([-10, -10, 40], [10, 10, 60], CFG)
    T = np.eye(4)
    T[:3, 3] = [0, 0, 200.0]  # the surface it sees lies outside the volume
    assert vol.integrate(np.full((H, W), 50.0, np.float32), K, T) == 0
    assert float(vol.weight.sum()) == 0.0


def test_coverage_ply_carries_face_and_vertex_colours(tmp_path):
    mesh = trimesh.creation.icosphere(2)
    status = np.arange(len(mesh.faces)) % 5
    coloured = coloured_coverage_mesh(mesh, status)
    write_ply(tmp_path / "c.ply", coloured, colours=True)
    data = (tmp_path / "c.ply").read_bytes()
    header = data[:data.index(b"end_header")].decode()
    assert "element vertex" in header and header.count("property uchar red") == 2  # vertex and face colours
    back = trimesh.load(tmp_path / "c.ply", process=False)
    assert len(back.faces) == len(mesh.faces)
    assert np.allclose(back.vertices[back.faces], mesh.vertices[mesh.faces], atol=1e-6)
    import pyvista as pv

    pv_mesh = pv.read(tmp_path / "c.ply")
    assert np.array_equal(np.asarray(pv_mesh.cell_data["RGBA"]), STATUS_COLORS[status])
    assert np.array_equal(np.asarray(pv_mesh.point_data["RGBA"]).reshape(-1, 3, 4)[:, 0], STATUS_COLORS[status])
    with pytest.raises(ReconError, match=r"status: expected one code per face \(320\), got shape \(3,\)"):
        coloured_coverage_mesh(mesh, np.zeros(3))
    assert ply_bytes(coloured).startswith(b"ply\n")
