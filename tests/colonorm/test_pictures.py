"""The figures of colonorm.pictures: the depth / error figure and the two-view mesh picture.

Oracles: a prediction with a known horizontal error ramp draws a non-blank figure wider than high; a
box mesh is visible in both views; mismatched shapes give one line naming the file.
"""

import cv2
import numpy as np
import pytest
import trimesh

from colonorm.pictures import PictureError, depth_error_figure, mesh_pair_picture

H, W = 24, 32


def test_depth_error_figure_and_mesh_picture_draw_something(tmp_path):
    gt = np.full((H, W), 30.0)
    pred = gt * (1 + 0.1 * np.arange(W) / W)
    p = depth_error_figure(tmp_path / "d.png", gt, pred, title="t")
    img = cv2.imread(str(p))
    assert img is not None and img.shape[1] > 2 * img.shape[0] and img.std() > 10
    with pytest.raises(PictureError, match=r"d2.png: could not draw the depth/error figure \(ValueError: gt_mm and pred_mm"):
        depth_error_figure(tmp_path / "d2.png", gt, pred.T)
    box = trimesh.creation.box((10, 20, 30))
    q = mesh_pair_picture(tmp_path / "m.png", box, box, size=(400, 200))
    img = cv2.imread(str(q))
    assert img.shape == (200, 400, 3)
    left, right = img[:, :200].astype(float), img[:, 200:].astype(float)
    assert left.std() > 5 and right.std() > 5  # both views show the mesh, not a blank canvas


def test_mesh_pair_picture_shows_both_meshes_from_one_camera(tmp_path):
    """Oracle: the same mesh on both sides has the same silhouette in both halves (one camera, nothing clipped:
    the silhouette keeps off the image border)."""
    import cv2
    import trimesh

    tube = trimesh.creation.cylinder(radius=10, height=80, sections=32)
    tube.apply_translation([5.0, -3.0, 40.0])
    img = cv2.imread(str(mesh_pair_picture(tmp_path / "m.png", tube, tube, size=(800, 400))))
    text_rows = 40  # the titles differ
    left, right = (img[text_rows:, :400] < 235).any(-1), (img[text_rows:, 400:] < 235).any(-1)
    right[:, :3] = False  # the divider between the views
    left[:, -3:] = False
    assert left.sum() > 1000 and np.mean(left != right) < 0.01
    assert not left[:, :2].any() and not left[-2:].any() and not left[:, -6:-3].any()
    # a reconstruction reaching far beyond the ground truth is drawn whole, on the ground truth's scale
    long = trimesh.Trimesh(tube.vertices * [1.0, 1.0, 4.0], tube.faces)
    img = cv2.imread(str(mesh_pair_picture(tmp_path / "p.png", long, tube, size=(800, 400))))
    left, right = (img[text_rows:, :397] < 235).any(-1), (img[text_rows:, 403:] < 235).any(-1)
    assert left.sum() > 1000 and not left[:, :2].any() and not left[:, -2:].any() and not left[-2:].any()
    cols = lambda m: np.flatnonzero(m.any(0))  # noqa: E731
    assert 3.0 < np.ptp(cols(left)) / np.ptp(cols(right)) < 5.0  # 320 mm beside 80 mm, seen from one camera


def test_normals_key_and_depth_colours_follow_the_encoding():
    """Oracles: the (n + 1) / 2 encoding at the key's centre and edges (a hemisphere facing the camera, x right,
    y down); near = the colour map's bright end, no depth black; a label's box darkens a white image."""
    from matplotlib import colormaps

    from colonorm.layout import drawing as pic

    key = pic.normals_key(101).astype(int)
    assert np.abs(key[50, 50] - [128, 128, 0]).max() <= 3  # facing the camera: (0, 0, -1)
    assert key[50, 99, 0] > 240 and key[50, 1, 0] < 15  # right edge +x, left edge -x
    assert key[99, 50, 1] > 240 and key[1, 50, 1] < 15  # bottom edge +y (image rows go down)
    assert (key[0, 0] == 0).all()  # outside the disc
    table = pic.lut(colormaps[pic.DEPTH_CMAP])
    depth = np.array([[0.0, 5.0, 10.0, 20.0]])
    rgb = pic.coloured(pic.depth_unit(depth, 10.0), table, depth > 0)
    assert (rgb[0, 0] == 0).all() and (rgb[0, 2] == table[0]).all() and (rgb[0, 3] == table[0]).all()
    assert (rgb[0, 1] == table[128]).all() and table[255].sum() > table[0].sum() + 400  # near is bright
    white = np.full((60, 200, 3), 255, np.uint8)
    out = pic.label(white, "depth")
    assert out[2:10, 2:20].mean() < 128 and (out[-10:] == 255).all() and (white == 255).all()
