"""simlab's seed schemes: scheme 1 reproduces the draws of the formulas before the seed registry, scheme 2 (the
registry, colonorm.layout.seeds) gives every part its own stream; the scheme is recorded and read back.

Oracles: values computed with simlab before the registry existed (hard-coded below; seed 7, default configs);
the fact that the trajectory's two streams of scheme 1 are the colon's first two (numpy's own SeedSequence);
the dict form of configs and specs written before the field (their keys).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from colonorm.layout.seeds import seed_int
from simlab.colon import ColonConfig, build_colon
from simlab.config import BubblesConfig, MaterialConfig, MucusConfig, SceneConfig, load_preset, scene_from_dict, to_dict
from simlab.trajectory import TrajectoryConfig, make_trajectory

# simlab before the registry: build_colon(ColonConfig(), 7) and make_trajectory(TrajectoryConfig(kind, n_frames=4), ., 7)
OLD_VERTEX_30000 = [15.971634397497734, -25.552989930730163, 96.65910569204357]
OLD_VERTEX_MEAN = [25.38321905121328, -44.82331237590936, 74.65482570059211]
OLD_CAMERA_0_3 = {"barrel": [[0.5291631532107883, -0.9835043270666571, 29.96661897978704],
                             [0.7212561613535344, -1.6307115792046318, 32.90799839724843]],
                  "enface": [[9.71841683397467, -3.5843745770711166, 44.966555747394466],
                             [9.397825213654277, -1.9398643174332522, 42.600294237541476]]}
OLD_TEXTURE = [[0.7965449094772339, 0.4285883605480194, 0.36738672852516174],  # vessel texture at (0, 0), (10, 20)
               [0.8479917645454407, 0.45660877227783203, 0.39137911796569824]]
OLD_FILM = [0.9305609464645386, 0.5]  # film_variation 0.5, scale 3 mm: at (0, 0), (5, 7)
OLD_BUBBLE = ((11.793257846534903, -20.300062478875535, 6.291419052136628), 1.9610749802512752)  # 5 bubbles: the first


@pytest.fixture(scope="module")
def colons():
    return {scheme: build_colon(ColonConfig(), 7, scheme) for scheme in (1, 2)}


def test_scheme_1_builds_the_colon_and_paths_of_before(colons):
    old = colons[1]
    assert np.allclose(old.vertices[30000], OLD_VERTEX_30000, rtol=0, atol=1e-9)
    assert np.allclose(old.vertices.mean(0), OLD_VERTEX_MEAN, rtol=0, atol=1e-9)
    for kind, want in OLD_CAMERA_0_3.items():
        t = make_trajectory(TrajectoryConfig(kind=kind, n_frames=4), old, 7, 1)
        assert np.allclose(t.world_T_cam[[0, 3], :3, 3], want, rtol=0, atol=1e-9), kind
    new = colons[2]
    assert not np.allclose(new.vertices.mean(0), OLD_VERTEX_MEAN, atol=1e-3)  # scheme 2: another colon of the same kind
    assert np.array_equal(build_colon(ColonConfig(), 7).vertices, new.vertices)  # the default is scheme 2


def test_scheme_1_draws_the_textures_and_bubbles_of_before(colons):
    from simlab.objects import bubble_shapes
    from simlab.scene import film_texture, vessel_texture

    c = colons[1]
    tex = vessel_texture(MaterialConfig(), c.uv_scale_mm, 7, 1)
    assert np.allclose(tex[[0, 10], [0, 20]], OLD_TEXTURE, rtol=0, atol=1e-7)
    film = film_texture(MucusConfig(film_variation=0.5, scale_mm=3.0), c.uv_scale_mm, 7, 1)
    assert np.allclose(film[[0, 5], [0, 7], 0], OLD_FILM, rtol=0, atol=1e-7)
    poses = make_trajectory(TrajectoryConfig(kind="barrel", n_frames=4), c, 7, 1).world_T_cam
    first = bubble_shapes(BubblesConfig(count=5, radius_mm=(0.5, 2.0)), c, ColonConfig().n_around, poses, 7, 1)[0].geometry
    assert np.allclose(first.center_mm, OLD_BUBBLE[0], rtol=0, atol=1e-9) and np.isclose(first.radius_mm, OLD_BUBBLE[1])
    assert not np.allclose(vessel_texture(MaterialConfig(), c.uv_scale_mm, 7, 2)[[0, 10], [0, 20]], OLD_TEXTURE, atol=1e-4)


def test_frame_seeds_at_both_schemes():
    """Oracle: seed * 100003 + i (and frame * k + j for sub-frames) before the registry; the registry's ints at scheme 2."""
    from simlab.calibrate import CalibrationConfig, render_seed
    from simlab.sequence import frame_seed, noise_seed, subframe_seed

    assert frame_seed(7, 3, 1) == 700024 and noise_seed(7, 3, 1) == 700024
    assert subframe_seed(7, 3, 1, 4, 1) == 2800097
    assert render_seed(CalibrationConfig(seed=5, seed_scheme=1), 2, 1, 3) == 12
    assert frame_seed(7, 3) == seed_int(7, "frame", 3) and noise_seed(7, 3) == seed_int(7, "sensor.noise", 3)
    assert subframe_seed(7, 3, 1, 4) == seed_int(7, "subframe", 3, 1)
    assert render_seed(CalibrationConfig(seed=5), 2, 1, 3) == seed_int(5, "calibration", 2, 1)
    assert len({frame_seed(7, 3), noise_seed(7, 3), subframe_seed(7, 3, 0, 4)}) == 3  # scheme 1: the first two were one


def test_scheme_2_decorrelates_the_camera_path_from_the_colon(colons, monkeypatch):
    """Oracle: at scheme 1 the trajectory's two streams are the colon's centreline and radius streams (the same
    first draws); at scheme 2 every stream build_colon and make_trajectory draw from starts differently."""
    for seed in (0, 7, 100):
        colon = [np.random.default_rng(c).random(3).tolist() for c in np.random.SeedSequence(seed).spawn(6)]
        path = [np.random.default_rng(c).random(3).tolist() for c in np.random.SeedSequence(seed).spawn(2)]
        assert path == colon[:2]
    import simlab.colon
    import simlab.trajectory

    firsts = []

    def recording(module):
        real = module.stream

        def stream(seed, component, *index):
            firsts.append((component, real(seed, component, *index).random()))
            return real(seed, component, *index)
        monkeypatch.setattr(module, "stream", stream)

    recording(simlab.colon)
    recording(simlab.trajectory)
    c = build_colon(ColonConfig(), 7, 2)
    make_trajectory(TrajectoryConfig(kind="barrel", n_frames=4), c, 7, 2)
    assert [n for n, _ in firsts] == ["colon.centreline", "colon.radius", "colon.taeniae", "colon.folds", "colon.sessile_polyps",
                                      "colon.pedunculated_polyps", "trajectory.barrel", "trajectory.enface"]
    assert len({v for _, v in firsts}) == 8
    firsts.clear()
    make_trajectory(TrajectoryConfig(kind="barrel", n_frames=4), colons[1], 7, 1)
    assert firsts == []  # scheme 1 does not use the registry


def test_the_scheme_is_recorded_and_a_config_without_it_is_scheme_1():
    from simlab.sequence import same_config

    preset = load_preset("barrel")
    assert preset.seed_scheme == 2 and SceneConfig().seed_scheme == 2
    assert to_dict(preset)["seed_scheme"] == 2 and scene_from_dict(json.loads(json.dumps(to_dict(preset)))) == preset
    old = dataclasses.replace(preset, seed_scheme=1)
    d = to_dict(old)
    assert "seed_scheme" not in d and list(d) == [f.name for f in dataclasses.fields(SceneConfig) if f.name != "seed_scheme"]
    assert scene_from_dict(d) == old  # a meta.json config from before the field
    assert same_config(d, old) and not same_config(d, preset)
    with pytest.raises(ValueError, match="seed_scheme: expected one of 1, 2, got 3"):
        scene_from_dict({**d, "seed_scheme": 3})


def test_a_dataset_resumes_with_the_scheme_its_root_was_rendered_with(tmp_path):
    """Oracle: the keys of dataset.json's spec before the field; a root whose dataset.json has none is scheme 1."""
    from simlab.dataset import parse_spec, sequence_config, with_root_scheme

    spec = parse_spec({"presets": ["barrel"], "seeds": {"first": 100, "count": 2, "test": 1}, "frames": 2})
    assert spec.seed_scheme is None
    new = with_root_scheme(spec, tmp_path / "new")
    assert new.seed_scheme == 2 and new.to_dict()["seed_scheme"] == 2 and sequence_config(new, 0, 100).seed_scheme == 2
    old_root = tmp_path / "old"
    old_root.mkdir()
    before = ["name", "presets", "seeds", "frames", "resolution", "spp", "override", "sweep"]
    (old_root / "dataset.json").write_text(json.dumps({"spec": {k: None for k in before}}))
    old = with_root_scheme(spec, old_root)
    assert old.seed_scheme == 1 and list(old.to_dict()) == before and sequence_config(old, 0, 100).seed_scheme == 1
    pinned = parse_spec({"presets": ["barrel"], "seeds": {"first": 100, "count": 2, "test": 1}, "seed_scheme": 2})
    assert with_root_scheme(pinned, old_root).seed_scheme == 2  # the spec's own scheme wins
    with pytest.raises(ValueError, match="seed_scheme: expected one of 1, 2, got 0"):
        parse_spec({"presets": ["barrel"], "seeds": {"first": 100, "count": 2, "test": 1}, "seed_scheme": 0})
