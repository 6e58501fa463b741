"""NormDepth learns on a rendered colon: overfitting two frame tuples of a simlab sequence.

Oracles: (1) L_init (Eq. 6) of the two tuples falls to at most half its initial value within a
bounded number of Adam steps (ResNet-18 from scratch, 96x64); (2) the learned depth and poses
explain the sources better than a static camera: the photometric error without auto-masking is
below that of the identity pose, which is beatable since the scope moves ~1.5 mm per frame (the
ground-truth depth and poses get below it too, checked first).
"""

from pathlib import Path

import simlab  # noqa: F401  (chooses libLLVM before drjit is imported)


import pytest
import torch
from torch.utils.data import default_collate

from colonorm.data.dataset import FrameTupleDataset, TupleConfig
from colonorm.data.regrid import ViewConfig
from colonorm.losses import InitLossWeights, init_loss
from colonorm.models import ModelConfig, NormDepth
from colonorm.losses import upsample_depth
from colonorm.train import batch_loss
from simlab.config import apply_overrides, load_scene
from simlab.sequence import render_sequence

ROOT = Path(__file__).resolve().parents[2]
W, H = 96, 64
MAX_STEPS = 80


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    cfg = apply_overrides(load_scene(ROOT / "scenes" / "barrel.toml"), frames=4, resolution=(W, H), spp=32)
    out = tmp_path_factory.mktemp("overfit") / "barrel"
    render_sequence(cfg, out, progress=False)
    ds = FrameTupleDataset([out], TupleConfig(view=ViewConfig(resolution=(W, H)), ground_truth=True))
    assert len(ds) == 2
    return default_collate([ds[0], ds[1]])


def static_vs_motion_photo(b, depth, src_T_tgt):
    """Photometric error (no auto-mask, no specular mask) with the given depth/poses and with the identity pose,
    each averaged over its validly projected pixels (a mean over all pixels would favour poses that send pixels
    out of view, which then count as 0)."""
    w = InitLossWeights(normal=0, depth=0, orthogonality=0, smoothness=0, automask=False, specular=False, photo_mean="masked")
    src = [b["src_rgb"][:, i] for i in range(2)]
    moving = init_loss(b["rgb"], src, [depth], src_T_tgt, b["K"], weights=w).photo
    eye = torch.eye(4).repeat(b["rgb"].shape[0], 1, 1)
    static = init_loss(b["rgb"], src, [depth], [eye, eye], b["K"], weights=w).photo
    return float(moving), float(static)


def test_ground_truth_beats_static_camera(batch):
    b = batch
    gt = b["depth_mm"].clamp(min=1.0)
    moving, static = static_vs_motion_photo(b, gt, [b["src_T_tgt"][:, 0], b["src_T_tgt"][:, 1]])
    assert moving < 0.8 * static


def test_overfit_two_tuples_halves_l_init(batch):
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # shared machine: oversubscribed threads are many times slower
    try:
        torch.manual_seed(0)
        model = NormDepth(ModelConfig())
        opt = torch.optim.Adam(model.parameters(), lr=5e-4, fused=True)
        weights = InitLossWeights()
        b = dict(batch, rgb_aug=batch["rgb"], src_rgb_aug=batch["src_rgb"])
        losses = []
        for step in range(MAX_STEPS):
            terms, _ = batch_loss(model, b, weights, (-1, 1))
            losses.append(float(terms.total.detach()))
            if losses[-1] <= 0.5 * losses[0]:
                break
            opt.zero_grad(set_to_none=True)
            terms.total.backward()
            opt.step()
        assert losses[-1] <= 0.5 * losses[0], f"L_init {losses[0]:.4f} -> {losses[-1]:.4f} in {len(losses) - 1} steps: {losses[::10]}"
        with torch.no_grad():
            out = model(b["rgb"], b["K"], b["src_rgb"], (-1, 1))
        moving, static = static_vs_motion_photo(b, upsample_depth(out.depth_mm[0], (H, W)), out.src_T_tgt)
        print(f"L_init {losses[0]:.4f} -> {losses[-1]:.4f} in {len(losses) - 1} steps; photometric {moving:.4f} (learned) vs {static:.4f} (static)")
        assert moving < static, f"photometric error {moving:.4f} with the learned depth and poses, {static:.4f} with a static camera"
    finally:
        torch.set_num_threads(n_threads)
