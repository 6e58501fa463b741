"""Ground truth as C3VD's renderer writes it: flat face normals and truncated uint16 encodings.

Oracles: the normal of each triangle computed here from the mesh (``normalize(cross(B - A, C - A))``,
face-forwarded and rotated into the camera frame, as DurrLab/C3VD ``render/Render.cu`` does), looked
up by the rendered face id; exact rational arithmetic for ``floor(65535 x)``; the default shading
normals, which differ from the face normals on a coarse sphere.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
import tifffile
import trimesh

from simlab import c3vd
from simlab.camera_config import CameraConfig, make_camera
from simlab.config import ConfigError, LightConfig, MaterialConfig, RenderConfig, override, scene_from_dict
from simlab.render import Renderer
from simlab.shapes import sphere

DIFFUSE = MaterialConfig(model="diffuse", albedo=(0.5, 0.5, 0.5), vessel_density=0.0)
CAMERA = make_camera(CameraConfig(model="pinhole", width=48, height=40, fov_deg=70.0))
COARSE = sphere((0.0, 0.0, 60.0), 25.0, n_theta=10, n_phi=14)  # large facets: face and shading normals differ
POSE = trimesh.transformations.rotation_matrix(0.2, [0.3, 1.0, 0.1])  # camera at the origin, tilted


@pytest.fixture(scope="module")
def renders():
    out = {}
    for kind in ("face", "shading"):
        r = Renderer(COARSE, CAMERA, DIFFUSE, LightConfig(), RenderConfig(spp=1, max_depth=2, normals=kind))
        r.set_pose(POSE)
        out[kind] = r.ground_truth(extras=False)
    return out


def mesh_face_normals_cam(surface, face_id, dirs_cam, world_T_cam):
    """Per-pixel face normal of the hit triangle, facing the camera, in the camera frame (float64)."""
    v, f = np.asarray(surface.vertices, dtype=np.float64), np.asarray(surface.faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n_cam = n[face_id] @ world_T_cam[:3, :3]  # R^T n, row by row
    flip = np.sum(n_cam * dirs_cam, axis=-1) > 0
    return np.where(flip[..., None], -n_cam, n_cam)


def test_face_normals_are_the_triangle_normals(renders):
    gt = renders["face"]
    assert gt.valid.mean() > 0.3
    dirs, _ = CAMERA.pixel_rays()
    want = mesh_face_normals_cam(COARSE, gt.face_id[gt.valid], dirs[gt.valid], POSE)
    assert np.max(np.abs(gt.normals_cam[gt.valid] - want)) < 1e-5  # float32 mesh
    assert np.all(np.sum(gt.normals_cam[gt.valid] * dirs[gt.valid], axis=-1) < 0)  # facing the camera


def test_face_normals_are_constant_per_triangle_and_shading_normals_are_not(renders):
    face, shading = renders["face"], renders["shading"]
    assert np.array_equal(face.face_id, shading.face_id) and np.array_equal(face.depth_mm, shading.depth_mm)
    ids = face.face_id[face.valid]
    big = [i for i in np.unique(ids) if np.sum(ids == i) >= 8]
    assert len(big) >= 5
    for i in big:
        sel = face.valid & (face.face_id == i)
        assert np.ptp(face.normals_cam[sel], axis=0).max() < 1e-6  # one normal per triangle
        assert np.ptp(shading.normals_cam[sel], axis=0).max() > 1e-2  # interpolated across it
    cos = np.clip(np.sum(face.normals_cam[face.valid] * shading.normals_cam[face.valid], axis=-1), -1, 1)
    assert np.degrees(np.arccos(cos)).max() > 5.0  # facets of ~25 degrees


def floor_65535(x: float) -> int:
    """``floor(65535 x)`` in exact rational arithmetic."""
    return (65535 * Fraction(x)).__floor__()


def test_truncated_depth_is_floor_of_65535_z_over_100():
    rng = np.random.default_rng(3)
    z = np.concatenate([rng.uniform(0.0, 100.0, 500), [0.0, 0.001, 0.0015, 50.0, 99.9999, 100.0, 150.0]]).reshape(1, -1)
    raw = c3vd.encode_depth(z, "truncate")
    want = [0 if zi == 0 else min(floor_65535(Fraction(float(zi)) / 100), 65535) for zi in z[0]]
    assert raw.dtype == np.uint16 and raw[0].tolist() == want
    rounded = c3vd.encode_depth(z, "round")
    frac = (65535 * z / 100) % 1
    assert np.array_equal(rounded != raw, (frac >= 0.5) & (z < 100))  # rounding goes up exactly where the fraction >= 1/2
    assert raw[0, -4] == 32767 and rounded[0, -4] == 32768  # 50 mm = 32767.5 steps


def test_truncated_normals_are_floor_of_65535_half_n_plus_one():
    rng = np.random.default_rng(4)
    n = rng.normal(size=(7, 5, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    raw = c3vd.encode_normals(n, "truncate")
    want = np.array([floor_65535((Fraction(float(x)) + 1) / 2) for x in n.ravel()]).reshape(n.shape)
    assert np.array_equal(raw, want)
    assert c3vd.encode_normals(np.array([[[-1.0, 0.0, 1.0]]]), "truncate").tolist() == [[[0, 32767, 65535]]]
    with pytest.raises(ValueError, match="quantize: expected one of .*got 'ceil'"):
        c3vd.encode_depth(np.ones((2, 2)), "ceil")


def test_written_frame_holds_the_truncated_values(tmp_path):
    z = np.array([[12.3456789, 50.0], [0.0, 99.99]])
    n = np.broadcast_to([0.6, 0.0, -0.8], (2, 2, 3))
    c3vd.write_frame(tmp_path, 0, np.zeros((2, 2, 3)), z, n, np.zeros((2, 2), bool), np.zeros((2, 2), bool), quantize="truncate")
    depth = tifffile.imread(tmp_path / "0000_depth.tiff")
    assert depth.tolist() == [[floor_65535(Fraction(12.3456789) / 100), 32767], [0, floor_65535(Fraction(99.99) / 100)]]
    normals = tifffile.imread(tmp_path / "0000_normals.tiff")
    assert normals[0, 0].tolist() == [floor_65535(Fraction(1.6) / 2), 32767, floor_65535(Fraction(0.2) / 2)]


def test_render_options_are_validated():
    with pytest.raises(ConfigError, match=r"render.normals: expected one of \('shading', 'face'\), got 'vertex'"):
        scene_from_dict({"render": {"normals": "vertex"}})
    with pytest.raises(ConfigError, match=r"render.quantize: expected one of \('round', 'truncate'\), got 'floor'"):
        override(scene_from_dict({}), "render", quantize="floor")
    cfg = scene_from_dict({})
    assert cfg.render.normals == "shading" and cfg.render.quantize == "round"
