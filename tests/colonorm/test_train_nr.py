"""NR training phases (colonorm.train_nr) on a closed-form scene.

The scene is the inside of a sphere (a smooth bowl) seen by a pinhole camera and lit by the
co-located spot light, shaded with colonorm.lightfield's Lambertian model; the source frame is the
same bowl from a translated camera, so depth, normals and poses are exact. Oracles: phase freezing
(frozen parameters bit-identical after a step, every trained parameter with a non-zero gradient),
L_norm zero for a frame paired with itself and positive for a real pair, resumable runs writing
their config, log and checkpoints.
"""

import json
import re

import numpy as np
import pytest
import torch

from colonorm.geometry import rays
from colonorm.lightfield import lambertian_shading, light_field
from colonorm.models.refine import NormalDepthRefiner, RefineConfig
from colonorm.train_nr import (
    NRLossWeights,
    TrainNRConfig,
    fit_nr,
    load_refiner,
    make_init,
    phase_losses,
    set_phase,
    train_step,
)

H, W = 48, 56
SMALL = RefineConfig(width=8, resblocks=1, integrator_width=4, coarsest=24)
CENTER, RADIUS = np.array([4.0, -3.0, 40.0]), 55.0


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def K():
    return torch.tensor([[30.0, 0.0, (W - 1) / 2], [0.0, 30.0, (H - 1) / 2], [0.0, 0.0, 1.0]])


def bowl(cam_pos):
    """Depth (1, H, W), inward normals (3, H, W) and shading (3, H, W) of the sphere's inside from a camera at cam_pos."""
    c = torch.tensor(CENTER - cam_pos, dtype=torch.float32).view(1, 3, 1, 1)
    r = rays(K()[None], H, W)
    rn = r / r.norm(dim=1, keepdim=True)
    b = (rn * c).sum(1, keepdim=True)
    t = b + (b**2 - (c * c).sum(1, keepdim=True) + RADIUS**2).sqrt()
    X = t * rn
    n = (c - X) / RADIUS
    depth = X[:, 2:3]
    Fdir, A = light_field(depth, K()[None], 2.0)
    albedo = torch.tensor([0.8, 0.45, 0.4]).view(1, 3, 1, 1)
    # faint texture so the networks see something besides shading
    tex = 1.0 + 0.1 * torch.sin(X[:, 0:1] * 0.7) * torch.cos(X[:, 1:2] * 0.5)
    rgb = (lambertian_shading(n, Fdir, A, albedo * tex, intensity=2000.0)).clamp(0, 1)
    return depth[0], n[0], rgb[0]


def item(src_offset=(2.0, 1.0, 3.0), frame=5):
    d, n, rgb = bowl(np.zeros(3))
    t = np.asarray(src_offset, dtype=np.float64)
    _, _, rgb_s = bowl(t)
    world_T_src = torch.eye(4)
    world_T_src[:3, 3] = torch.tensor(t, dtype=torch.float32)
    src_T_tgt = torch.linalg.inv(world_T_src)
    ones = torch.ones(1, H, W, dtype=torch.bool)
    return {
        "rgb": rgb, "rgb_aug": rgb, "src_rgb": torch.stack([rgb_s, rgb_s]), "K": K(), "fov_mask": ones,
        "depth_mm": d, "depth_valid": ones, "normals_cam": n, "normals_valid": ones,
        "world_T_cam": torch.eye(4), "src_world_T_cam": torch.stack([world_T_src] * 2), "src_T_tgt": torch.stack([src_T_tgt] * 2),
        "has_pose": torch.tensor(True), "has_gt": torch.tensor(True), "sequence": "bowl", "frame": torch.tensor(frame),
        "src_frames": torch.tensor([frame - 1, frame + 1]),
    }


def batch_of(*items):
    from torch.utils.data import default_collate

    return default_collate(list(items))


def snapshot(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


FLAT = make_init("flat")


def test_bowl_scene_is_consistent():
    """The oracle scene itself: the source's depth seen through the pose matches the target's."""
    b = batch_of(item())
    from colonorm.geometry import reproject, sample

    pix, computed = reproject(b["depth_mm"], b["K"], b["src_T_tgt"][:, 0])
    d_src, _, _ = bowl(np.array([2.0, 1.0, 3.0]))
    sampled, inside = sample(d_src[None], pix)
    m = inside > 0
    assert m.float().mean() > 0.5
    assert float(((sampled - computed).abs() / computed)[m].max()) < 0.01


def test_phase_two_freezes_the_normal_net_and_trains_the_integrator():
    torch.manual_seed(0)
    model = NormalDepthRefiner(SMALL)
    params = set_phase(model, 2)
    opt = torch.optim.Adam(params, lr=1e-3)
    before_n, before_i = snapshot(model.normal_net), snapshot(model.integrator)
    losses = train_step(model, opt, batch_of(item()), 2, NRLossWeights(), FLAT)
    assert losses["dfn"] > 0 and losses["gt"] == 0.0
    after_n, after_i = snapshot(model.normal_net), snapshot(model.integrator)
    assert all(torch.equal(before_n[k], after_n[k]) for k in before_n)
    for name, p in model.integrator.named_parameters():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name
        assert not torch.equal(before_i[name], after_i[name]), name
    assert all(p.grad is None for p in model.normal_net.parameters())


@pytest.mark.parametrize("phase", [1, 3])
def test_phases_one_and_three_train_what_they_should(phase):
    torch.manual_seed(0)
    model = NormalDepthRefiner(SMALL)
    params = set_phase(model, phase)
    opt = torch.optim.Adam(params, lr=1e-3)
    before_i = snapshot(model.integrator)
    losses = train_step(model, opt, batch_of(item()), phase, NRLossWeights(normal=0.1), FLAT)
    assert losses["gt"] > 0 and losses["norm"] > 0
    assert (losses["dfn"] > 0) == (phase == 3)
    trained = [model.normal_net] + ([model.integrator] if phase == 3 else [])
    for mod in trained:
        for name, p in mod.named_parameters():
            assert p.grad is not None and float(p.grad.abs().sum()) > 0, name
    if phase == 1:  # the analytic integrator stands in: the neural one is untouched
        assert all(torch.equal(v, snapshot(model.integrator)[k]) for k, v in before_i.items())


def test_l_norm_is_zero_for_a_frame_paired_with_itself():
    torch.manual_seed(0)
    model = NormalDepthRefiner(SMALL)
    same = item(src_offset=(0.0, 0.0, 0.0))
    with torch.no_grad():
        zero = phase_losses(model, batch_of(same), 1, NRLossWeights(normal=1.0), FLAT)
        real = phase_losses(model, batch_of(item()), 1, NRLossWeights(normal=1.0), FLAT)
        skipped = phase_losses(model, batch_of(item()), 1, NRLossWeights(normal=0.0), FLAT)
    assert float(zero["norm"]) < 1e-5
    assert float(real["norm"]) > 1e-3
    assert float(skipped["norm"]) == 0.0
    # without a pose L_norm is skipped too
    nopose = item()
    nopose["has_pose"] = torch.tensor(False)
    with torch.no_grad():
        assert float(phase_losses(model, batch_of(nopose), 1, NRLossWeights(normal=1.0), FLAT)["norm"]) == 0.0


def test_relative_depth_unit_is_scale_free():
    torch.manual_seed(0)
    model = NormalDepthRefiner(SMALL)
    a, b = item(), item()
    b["depth_mm"] = b["depth_mm"] * 3.0
    with torch.no_grad():
        la = phase_losses(model, batch_of(a), 1, NRLossWeights(normal=0.0), FLAT)["gt"]
        lb = phase_losses(model, batch_of(b), 1, NRLossWeights(normal=0.0), FLAT)["gt"]
        mm = phase_losses(model, batch_of(b), 1, NRLossWeights(normal=0.0, depth_unit="mm"), FLAT)["gt"]
    assert float(la) == pytest.approx(float(lb), rel=1e-4)
    assert float(mm) > 2 * float(lb)


def test_precomputed_init_is_read_and_missing_files_are_named(tmp_path):
    d, n, _ = bowl(np.zeros(3))
    (tmp_path / "bowl").mkdir()
    np.savez(tmp_path / "bowl" / "0005.npz", depth_mm=d[0].numpy() * 2, normals_cam=n.permute(1, 2, 0).numpy())
    init = make_init(f"precomputed:{tmp_path}")
    depth, normals = init(batch_of(item()), False)
    assert torch.allclose(depth, 2 * d[None]) and torch.allclose(normals, n[None])
    with pytest.raises(ValueError, match=re.escape("0004.npz' is missing")):
        init(batch_of(item()), True)
    with pytest.raises(ValueError, match="does not exist"):
        make_init(f"precomputed:{tmp_path / 'nope'}")
    with pytest.raises(FileNotFoundError, match="some.ckpt does not exist"):
        make_init("normdepth:some.ckpt")


def test_normdepth_init_runs_the_checkpoint_on_each_frame(tmp_path):
    """ND init: the depth and normals are exactly the NormDepth network's for the target and the source."""
    import json as _json

    from colonorm.models import ModelConfig, NormDepth
    from colonorm.files import atomic_torch_save
    from colonorm.train import TrainConfig, config_to_dict

    torch.manual_seed(0)
    cfg = TrainConfig(width=64, height=64, model=ModelConfig())
    model = NormDepth(cfg.model).eval()
    atomic_torch_save({"model": model.state_dict(), "config": _json.dumps(config_to_dict(cfg)), "step": 0}, tmp_path / "checkpoint.pt")
    init = make_init(f"normdepth:{tmp_path / 'checkpoint.pt'}")
    K64 = torch.tensor([[50.0, 0.0, 31.5], [0.0, 50.0, 31.5], [0.0, 0.0, 1.0]])
    batch = {"rgb": torch.rand(2, 3, 64, 64), "src_rgb": torch.rand(2, 2, 3, 64, 64), "K": K64.expand(2, 3, 3)}
    for source in (False, True):
        depth, normals = init(batch, source)
        rgb = batch["src_rgb"][:, 0] if source else batch["rgb"]
        with torch.no_grad():
            want_d, want_n = model.predict_depth(rgb, batch["K"])
        assert depth.shape == (2, 1, 64, 64) and normals.shape == (2, 3, 64, 64)
        assert torch.equal(depth, want_d[0]) and torch.equal(normals, want_n[0])


def test_run_writes_config_log_checkpoint_and_resumes(tmp_path):
    data = [item(frame=5), item(src_offset=(-1.0, 2.0, 2.0), frame=6)]
    cfg = TrainNRConfig(out=tmp_path / "run", model=SMALL, steps=(2, 1, 1), batch_size=2, log_every=1, checkpoint_every=1,
                        progress=False, weights=NRLossWeights(normal=0.1), resume=True)
    s = fit_nr(cfg, dataset=data)
    assert s["global_step"] == 4
    conf = json.loads((tmp_path / "run" / "config.json").read_text())
    assert conf["tool"] == "colonorm train-nr" and conf["world_size"] == 1 and conf["train_tuples"] == 2
    assert conf["config"]["steps"] == [2, 1, 1] and conf["config"]["model"]["width"] == 8
    assert conf["provenance"]["versions"]["torch"] and "git_revision" in conf["provenance"]
    lines = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [(x["phase"], x["step"]) for x in lines] == [(1, 1), (1, 2), (2, 1), (3, 1)]
    assert all(np.isfinite(x["total"]) for x in lines)
    # resume with one more phase-3 step: only that step runs
    cfg2 = TrainNRConfig(**{**cfg.__dict__, "steps": (2, 1, 2)})
    s2 = fit_nr(cfg2, dataset=data)
    assert s2["global_step"] == 5
    lines = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [(x["phase"], x["step"]) for x in lines[4:]] == [(3, 2)]
    model = load_refiner(tmp_path / "run" / "model.pt")
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ckpt["global_step"] == 5
    assert all(torch.equal(v, ckpt["model"][k]) for k, v in model.state_dict().items())
    # TensorBoard: one event file per invocation; the resumed one marks its first step as a restart
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = sorted((tmp_path / "run" / "tensorboard" / "run").glob("events.out.tfevents.*"))
    assert len(files) == 2
    seen = {}
    for f in files:
        ea = EventAccumulator(str(f), size_guidance={"scalars": 0, "images": 0})
        ea.Reload()
        for tag in ea.Tags()["scalars"]:
            seen.setdefault(tag, []).extend((e.step, e.value) for e in ea.Scalars(tag))
        seen.setdefault("images", []).extend(e.step for e in ea.Images("val/target"))
        for tag in ea.Tags()["images"]:
            seen.setdefault("image tags", set()).add(tag)
    assert [st for st, _ in seen["phase1/total"]] == [1, 2] and [st for st, _ in seen["phase3/total"]] == [4, 5]
    assert np.isclose(seen["phase3/total"][-1][1], lines[-1]["total"], rtol=1e-6)  # the log.jsonl record
    assert seen["images"] == [2, 3, 4, 5]  # each phase end (the resumed run's phase 3 ends at 5)
    # every refinement step's depth (a pyramid from SMALL.coarsest = 24 up to H = 48: two scales), as the error
    levels = {t for t in seen["image tags"] if t.startswith("val/depth_scale")}
    assert {"val/target", "val/depth_gt", "val/normals", "val/error"} | levels == seen["image tags"]
    assert len(levels) >= 2 and all("_step" in t for t in levels)
    assert not any(t.endswith("n_images") for t in seen)  # a count, kept in log.jsonl, not a curve
    # a different model in the same folder is refused
    cfg3 = TrainNRConfig(**{**cfg.__dict__, "model": RefineConfig(width=4, resblocks=1, integrator_width=4)})
    with pytest.raises(ValueError, match="different model config"):
        fit_nr(cfg3, dataset=data)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(steps=(1, 2)), "steps: expected three step counts"),
        (dict(lr=0.0), "lr: expected a positive learning rate"),
        (dict(init="nd"), "init: expected 'flat', 'precomputed:DIR' or 'normdepth:CKPT'"),
        (dict(batch_size=0), "batch_size: expected an integer >= 1"),
    ],
)
def test_bad_config_is_rejected_with_a_message(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        TrainNRConfig(**kwargs)


def test_missing_data_is_reported(tmp_path):
    with pytest.raises(ValueError, match="data: expected at least one sequence folder"):
        fit_nr(TrainNRConfig(out=tmp_path, progress=False))
    with pytest.raises(ValueError, match="depth_unit: expected one of"):
        NRLossWeights(depth_unit="cm")


def test_killed_run_resumes_bit_for_bit(tmp_path):
    """Oracle: a run killed mid-phase and resumed ends with exactly the weights of an uninterrupted run
    (data order, optimiser and RNG restored), and writes its loss curves and validation records."""
    data = [item(frame=5), item(src_offset=(-1.0, 2.0, 2.0), frame=6), item(src_offset=(1.5, -1.0, 1.0), frame=7)]
    base = dict(model=SMALL, steps=(3, 2, 3), batch_size=1, log_every=1, checkpoint_every=1, progress=False,
                weights=NRLossWeights(normal=0.1), resume=True)
    whole = fit_nr(TrainNRConfig(out=tmp_path / "whole", **base), dataset=data, val_dataset=data[:2])

    class Counting(torch.utils.data.Dataset):
        """The training data, counting the items served and failing on item ``fail_at`` (phase 3's second step
        for 7: L_norm sees each item's own source, so the data order matters)."""

        def __init__(self, fail_at=None):
            self.n, self.fail_at = 0, fail_at

        def __len__(self):
            return len(data)

        def __getitem__(self, i):
            self.n += 1
            if self.n == self.fail_at:
                raise KeyboardInterrupt
            return data[i]

    with pytest.raises(KeyboardInterrupt):
        fit_nr(TrainNRConfig(out=tmp_path / "killed", **base), dataset=Counting(fail_at=7), val_dataset=data[:2])
    assert torch.load(tmp_path / "killed" / "checkpoint.pt", weights_only=True)["global_step"] == 6
    rest = Counting()
    resumed = fit_nr(TrainNRConfig(out=tmp_path / "killed", **base), dataset=rest, val_dataset=data[:2])
    assert rest.n == 2  # only the two missing steps ran
    assert resumed["global_step"] == whole["global_step"] == 8
    a = load_refiner(tmp_path / "whole" / "model.pt").state_dict()
    b = load_refiner(tmp_path / "killed" / "model.pt").state_dict()
    assert all(torch.equal(v, b[k]) for k, v in a.items())
    assert resumed["val"]["abs_rel"] == whole["val"]["abs_rel"] and resumed["val"]["n_images"] == 2
    log = [json.loads(x) for x in (tmp_path / "killed" / "log.jsonl").read_text().splitlines()]
    steps = [(r["phase"], r["step"]) for r in log if "val" not in r]
    assert steps == [(1, 1), (1, 2), (1, 3), (2, 1), (2, 2), (3, 1), (3, 2), (3, 3)]  # no step logged twice
    vals = [json.loads(x) for x in (tmp_path / "whole" / "log.jsonl").read_text().splitlines() if '"val"' in x]
    assert [v["phase"] for v in vals] == [1, 2, 3] and all(0 < v["val"]["normal_deg"] < 90 for v in vals)
    png = (tmp_path / "whole" / "loss_curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    # a resume with another experiment's settings is refused
    with pytest.raises(ValueError, match="trained with another config .*batch_size: 1 -> 2"):
        fit_nr(TrainNRConfig(out=tmp_path / "killed", **{**base, "batch_size": 2}), dataset=data)


def test_integration_spikes_are_counted_per_log_interval(tmp_path, monkeypatch):
    """Oracle: with every refinement forward made to report one spike, each log line's integration_spikes
    is the number of forwards since the previous line (one per step here: no source forward with
    weights.normal = 0), in log.jsonl and in TensorBoard."""
    from colonorm.models.refine import Refinement

    monkeypatch.setattr(Refinement, "spikes", lambda self, factor=10.0: 1)
    data = [item(frame=5), item(src_offset=(-1.0, 2.0, 2.0), frame=6)]
    cfg = TrainNRConfig(out=tmp_path / "run", model=SMALL, steps=(3, 2, 1), batch_size=2, log_every=2, checkpoint_every=10,
                        progress=False, weights=NRLossWeights(normal=0.0), image_every=0)
    fit_nr(cfg, dataset=data)
    lines = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines() if '"total"' in x]
    assert [(x["phase"], x["step"], x["integration_spikes"]) for x in lines] == [(1, 2, 2), (1, 3, 1), (2, 2, 2), (3, 1, 1)]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (f,) = (tmp_path / "run" / "tensorboard" / "run").glob("events.out.tfevents.*")
    ea = EventAccumulator(str(f), size_guidance={"scalars": 0})
    ea.Reload()
    assert [(e.step, e.value) for e in ea.Scalars("phase1/integration_spikes")] == [(2, 2.0), (3, 1.0)]
