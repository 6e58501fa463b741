"""The atlas of assumptions (benchmarks/assumptions.py): its rows are valid simlab overrides, its light-field
check is exact where the model is, and its paired statistics and verdicts are the hand-computed ones.

Oracles: simlab's own config validation (every level of every row builds on every preset); the light-field
model, exact for a diffuse wall in direct light (error at the quantisation's level) and far off at mu 8
against the assumed mu 2 (the mu sweep measured ~57 % after a brightness refit); the ground-truth depth as
a prediction (Abs Rel 0 under median scaling); hand-made score tables for the paired differences, the
bootstrap interval and the "holds up to" sentence.
"""

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import sys
from pathlib import Path

import numpy as np
import pytest

from simlab.config import load_preset, override, preset_names

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import assumptions as A  # noqa: E402


def test_every_level_of_every_row_is_a_valid_override_of_every_preset():
    for name in preset_names():
        base = load_preset(name)
        for nu in A.NUISANCES:
            keys = [A.config_key(A.apply_level(base, lv)) + A.reading_key(lv) for lv in nu.levels]
            assert len(set(keys)) == len(keys), f"{nu.name}: two levels render the same scene on {name}"
            assert 0 <= nu.trained < len(nu.levels) and len(nu.levels) >= 3


def test_a_misspelt_override_is_refused_by_simlab():
    with pytest.raises(Exception, match="mu_typo|unknown|unexpected"):
        A.apply_level(load_preset("barrel"), A.level("bad", light={"mu_typo": 1.0}))


@pytest.fixture(scope="module")
def model_renders(tmp_path_factory):
    """Part (a)'s world (diffuse wall, direct light) at the ideal level and at mu 8, three small frames each."""
    cfg = load_preset("barrel")
    cfg = override(cfg, "camera", width=64, height=48)
    cfg = override(cfg, "trajectory", n_frames=3)
    base = A.model_base(cfg, spp=64)
    root = tmp_path_factory.mktemp("atlas")
    mu = next(nu for nu in A.NUISANCES if nu.name == "mu mismatch")
    return {lv.label: (A.render_level(A.apply_level(base, lv), root, "barrel"), A.apply_level(base, lv))
            for lv in (mu.levels[0], mu.levels[-1])}


def test_the_light_field_check_is_exact_at_the_ideal_level_and_far_off_at_mu_8(model_renders):
    folder, cfg = model_renders["mu 2"]
    ideal = A.lightfield_error(folder, cfg.light.intensity)
    assert ideal["frames"] == 3 and ideal["median_rel_error"] < 0.03, ideal
    folder, cfg = model_renders["mu 8"]
    off = A.lightfield_error(folder, cfg.light.intensity)
    assert off["median_rel_error_refit"] > 0.2, off


def test_scoring_the_ground_truth_gives_zero_abs_rel(model_renders):
    from colonorm.data import open_sequence

    folder, _ = model_renders["mu 2"]
    seq = open_sequence(folder)
    frames = iter(range(len(seq)))

    def truth_times_three(rgb, K, mask):
        assert rgb.shape[0] == K.shape[0] <= 2  # batches of at most 2 frames
        return {"truth": np.stack([3.0 * seq.read_frame(next(frames), gt=True).depth_mm for _ in range(rgb.shape[0])])}

    scores = A.score_folder(folder, truth_times_three, frame_step=1, batch=2)
    assert sorted(scores["truth"]) == [0, 1, 2]
    assert max(scores["truth"].values()) < 1e-6


def test_scores_of_frames_in_batches_are_those_of_frames_one_at_a_time(tmp_path):
    """Oracle: the same networks called one frame at a time. The atlas's own predictor (:func:`A.predictor_of`) of a
    Monodepth2, a NormDepth and an NR of the Table 1 architectures (NR with its neural integrator), randomly
    initialised and in eval mode, gives every frame the same Abs Rel in batches of 3 and of 1, up to float rounding."""
    import torch

    from colonorm.configs import preset_config
    from colonorm.models.normdepth import NormDepth
    from colonorm.models.refine import NormalDepthRefiner, RefineConfig

    torch.manual_seed(0)
    md2 = NormDepth(preset_config("monodepth2").model).eval()
    nd = NormDepth(preset_config("normdepth").model).eval()
    nr = NormalDepthRefiner(RefineConfig()).eval()
    assert nr.cfg.integrator == "neural"
    predict = A.predictor_of(md2, nd, nr)

    scene = override(override(load_preset("barrel"), "camera", width=64, height=64), "trajectory", n_frames=3)
    folder = A.render_level(A.model_base(scene, spp=4), tmp_path, "barrel")
    one = A.score_folder(folder, predict, frame_step=1, batch=1)
    three = A.score_folder(folder, predict, frame_step=1, batch=3)
    assert list(one) == list(three) == list(A.METHODS)
    for m in one:
        assert list(one[m]) == list(three[m]) == [0, 1, 2]
        assert np.allclose(list(one[m].values()), list(three[m].values()), rtol=1e-5, atol=1e-7), (m, one[m], three[m])
        assert max(one[m].values()) > 0.01  # random networks: not the truth, so the comparison is not of zeros


def _scores(values: dict) -> dict:
    """One seed's ``{sequence: {method: {frame: value}}}`` from ``{(sequence, method): [values per frame]}``."""
    out = {}
    for (q, m), v in values.items():
        out.setdefault(q, {})[m] = {str(i): x for i, x in enumerate(v)}
    return out


def test_paired_differences_and_the_verdicts_are_the_hand_computed_ones():
    lvl0 = [_scores({("s1", "NormDepth"): [0.20, 0.22], ("s1", "ND init + 1xNR"): [0.15, 0.17],
                     ("s2", "NormDepth"): [0.30, 0.30], ("s2", "ND init + 1xNR"): [0.26, 0.24]})]
    same = A.compare(lvl0, lvl0, "NormDepth", "NormDepth", 200)
    assert same["mean_diff"] == 0 and same["ci95"] == [0.0, 0.0] and same["verdict"] == "not resolved at this budget"
    gain = A.compare(lvl0, lvl0, "ND init + 1xNR", "NormDepth", 500)
    assert gain["mean_diff"] == pytest.approx(np.mean([-0.05, -0.05, -0.04, -0.06]))
    assert gain["verdict"] == "holds" and gain["sequences"] == 2 and gain["frames"] == 4
    # a level where NR is worse than NormDepth on every frame ends the run of levels where the gain holds
    lvl2 = [_scores({("s1", "NormDepth"): [0.20, 0.22], ("s1", "ND init + 1xNR"): [0.25, 0.27],
                     ("s2", "NormDepth"): [0.30, 0.30], ("s2", "ND init + 1xNR"): [0.31, 0.33]})]
    gains = [A.compare(s, s, "ND init + 1xNR", "NormDepth", 500) for s in (lvl0, lvl0, lvl2, lvl0)]
    assert A.holds_up_to(gains, ["none", "low", "high", "higher"]) == "holds up to low; holds again at 'higher'"
    assert A.holds_up_to(gains[:2], ["none", "low"]) == "holds at every level"
    assert A.holds_up_to(gains[2:], ["high", "higher"]) == "does not hold at the first level; holds at 'higher'"
    assert A.holds_up_to(gains[1:3], ["low", "high"]) == "holds up to low"
    assert A.holds_up_to(gains[2:3], ["high"]) == "does not hold at the first level"


def test_the_change_against_the_trained_level_is_paired_per_frame():
    nu = A.Nuisance("toy", "nothing", (A.level("a"), A.level("b"), A.level("c")), trained=1)
    base = {("s1", m): [0.2, 0.3] for m in A.METHODS}
    worse = {("s1", m): [0.25, 0.4] for m in A.METHODS}
    table = A.nuisance_table(nu, [[_scores(base)], [_scores(base)], [_scores(worse)]], 100)
    change = table["levels"][2]["change"]["NormDepth"]
    assert change["mean_diff"] == pytest.approx(0.075) and table["levels"][1]["change"]["NormDepth"]["mean_diff"] == 0
    assert table["trained"] == "b"


def test_the_machine_line_names_the_cpu_and_its_vector_units():
    import machine

    info = machine.cpu_info("processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t\t: fpu avx2 avx512f amx_bf16\n")
    assert info == {"model": "Test CPU 9000", "units": ["AVX2", "AVX-512", "AMX"]}


def test_part_d_retrains_on_the_two_nuisances_that_raised_nr_most():
    def table(name, changes):
        return {"name": name, "levels": [{"change": {"ND init + 1xNR": None if c is None else {"mean_diff": c}}} for c in changes]}

    tables = [table("small", [0.0, 0.01]), table("large", [0.0, 0.08, 0.02]), table("none", [None, None]), table("mid", [0.0, 0.05])]
    assert A.worst_nuisances(tables) == ["large", "mid"]


def test_committed_frame_scores_are_reused_and_name_what_they_mean(tmp_path):
    path = tmp_path / "assumptions_frames.json"
    nu = A.NUISANCES[0]
    store = A.FrameScores(path)
    key = store.key("c", nu, nu.levels[1], "seed0", "barrel_s103", 2)
    assert store.get(key, "cfg", lambda: {"NormDepth": {0: 0.125}}) == {"NormDepth": {"0": 0.125}}

    def must_not_run():
        raise AssertionError("a committed score was computed again")

    again = A.FrameScores(path)  # as a new machine reads the committed file
    assert again.get(key, "cfg", must_not_run) == {"NormDepth": {"0": 0.125}}
    assert again.entries[key]["config"] == "cfg" and len(again.revisions()) == 1
    # rendered from another scene config: scored again, and the new score replaces the old
    assert again.get(key, "cfg2", lambda: {"NormDepth": {0: 0.5}}) == {"NormDepth": {"0": 0.5}} and again.rescored == 1
    # a level redefined under the same label is a new entry, and so are another seed and another size
    moved = A.Level(nu.levels[1].label, nu.levels[3].overrides, nu.levels[1].reading)
    assert store.key("c", nu, moved, "seed0", "barrel_s103", 2) != key
    assert store.key("c", nu, nu.levels[1], "seed1", "barrel_s103", 2) != key
    bigger = A.dataclasses.replace(A.SMALL, nd_steps=1000)
    assert A.FrameScores(tmp_path / "other.json", bigger).key("c", nu, nu.levels[1], "seed0", "barrel_s103", 2) != key
    path.write_text('{"format": "something else", "entries": {}}')
    with pytest.raises(ValueError, match="expected format"):
        A.FrameScores(path)


def test_part_c_from_committed_scores_alone_needs_no_network_and_no_render(tmp_path, monkeypatch):
    nu = next(n for n in A.NUISANCES if n.name == "mu mismatch")
    tests = ["barrel_s103", "enface_s103"]
    monkeypatch.setattr(A, "_test_split", lambda data, which="test": tests)
    monkeypatch.setattr(A, "_configs", lambda data, names: {n: load_preset(n.split("_")[0]) for n in names})
    store = A.FrameScores(tmp_path / "frames.json")
    for k, lv in enumerate(nu.levels):
        for q in tests:
            value = {m: {"0": 0.1 + 0.01 * k, "2": 0.2 + 0.01 * k} for m in A.METHODS}
            cfg = A.config_key(A.apply_level(load_preset(q.split("_")[0]), lv))
            store.entries[store.key("c", nu, lv, "seed0", q, 2)] = {"scores": value, "config": cfg, "git": "abc"}

    def no_network(seed):
        raise AssertionError("a network was loaded although every score was committed")

    monkeypatch.setattr(A, "render_level", lambda *a, **k: (_ for _ in ()).throw(AssertionError("rendered")))
    (table,) = A.run_test_part([nu], tmp_path, tmp_path / "atlas", no_network, 1, 2, 200, store)
    assert [r["abs_rel"]["NormDepth"] for r in table["levels"]] == pytest.approx([0.15, 0.16, 0.17, 0.18])
    assert table["levels"][3]["change"]["NormDepth"]["mean_diff"] == pytest.approx(0.03)


def test_a_run_of_some_parts_keeps_the_earlier_parts_with_their_origin(tmp_path):
    path = tmp_path / "assumptions.json"
    earlier = {"model": {"mu": []}, "command": "python benchmarks/assumptions.py --parts lightfield", "git": "old1",
               "machine": {"model": "CPU X", "units": ["AVX2"]}}
    path.write_text(__import__("json").dumps(earlier))
    result = {"test": [{"name": "t"}], "test_info": {}, "command": "new", "git": "new2"}
    A.keep_earlier_parts(result, path)
    assert result["model"] == {"mu": []} and result["earlier"]["model"]["git"] == "old1"
    assert "test" not in result["earlier"]  # computed by this run
    earlier["train"] = [{"nuisance": "chosen by an older (c)"}]
    path.write_text(__import__("json").dumps(earlier))
    result = {"test": [{"name": "t"}], "test_info": {}, "command": "new", "git": "new2"}
    A.keep_earlier_parts(result, path)
    assert "train" not in result and "model" in result


def test_config_keys_of_the_presets_are_the_ones_the_committed_scores_were_made_with():
    """Oracle: the keys computed before the camera section was nested ([camera.omni]), at the seed scheme the
    committed scores were rendered with (1); the committed scores and renders are found under them."""
    import dataclasses

    before = {"barrel": "90c59ea18562", "c3vd_like": "66c4a394ad41", "clinical_like": "81fce3a5198b",
              "enface": "d0de26d36042", "transition": "28d8a9363a19"}
    keys = {name: A.config_key(dataclasses.replace(load_preset(name), seed_scheme=1)) for name in before}
    assert keys == before


@pytest.mark.parametrize("preset, seed", [("barrel", 103), ("transition", 104)])
def test_the_committed_scores_keep_their_config_and_size_keys_at_seed_scheme_1(preset, seed, tmp_path):
    """Oracle: the "config" value and the size suffix of every committed (c) entry of a held-out colon
    (benchmarks/results/assumptions_frames.json), made before the seed registry. The colon's meta.json config is
    built as the Table 1 set builds it (benchmarks/simset.py at enface_vs_barrel's size, seed scheme 1), read back
    by the atlas (``_configs``), each level applied and hashed (``config_key``): the same hashes as then."""
    import dataclasses
    import json

    from enface_vs_barrel import SMALL

    from simlab.config import apply_overrides, to_dict

    sim = SMALL.sim
    assert sim.seed_scheme == 1
    scene = load_preset(preset)  # simset.build reads scenes/<preset>.toml
    if preset == "transition":  # as simset.build does
        scene = override(scene, "trajectory", n_frames=sim.frames, transition_frames=max(1, sim.frames // 3))
    scene = apply_overrides(scene, frames=sim.frames, resolution=(sim.width, sim.height), spp=sim.spp, seed=seed, mu=sim.mu)
    scene = dataclasses.replace(scene, seed_scheme=sim.seed_scheme)
    name = f"{preset}_s{seed}"
    (tmp_path / name).mkdir()
    (tmp_path / name / "meta.json").write_text(json.dumps({"config": to_dict(scene)}))  # what render_sequence records
    cfg = A._configs(tmp_path, [name])[name]
    entries = json.loads((Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "assumptions_frames.json").read_text())["entries"]
    levels = {(nu.name, lv.label): lv for nu in A.NUISANCES for lv in nu.levels}
    mine = [(k.split("|"), e["config"]) for k, e in entries.items() if k.startswith("c|") and k.split("|")[5] == name]
    assert len(mine) >= 40
    for (_, nu, label, _, _, _, _, size), committed in mine:
        assert A.config_key(A.apply_level(cfg, levels[(nu, label)])) == committed, (nu, label)
        assert size == f"size{A.size_key(SMALL)}"
    assert A.config_key(dataclasses.replace(cfg, seed_scheme=2)) != A.config_key(cfg)  # scheme 2 is another scene


def test_recovered_share_is_the_part_of_a_resolved_loss_that_training_takes_back():
    loss = {"mean_diff": 0.02, "ci95": [0.01, 0.03]}
    assert A.recovered_share(loss, {"mean_diff": -0.015, "ci95": [-0.02, -0.01]}) == pytest.approx(0.75)
    assert A.recovered_share(loss, {"mean_diff": 0.01, "ci95": [0.0, 0.02]}) == pytest.approx(-0.5)  # worse than trained ideal
    assert A.recovered_share({"mean_diff": 0.02, "ci95": [-0.01, 0.05]}, {"mean_diff": -0.01, "ci95": [-0.02, 0.0]}) is None
    assert A.recovered_share(None, loss) is None


def test_part_d_from_committed_scores_takes_the_loss_from_its_own_ideal_networks_and_trains_nothing(tmp_path, monkeypatch):
    """Hand-made scores: the ideal networks 0.10 at the trained level and 0.14 at the strongest, trained with it 0.11
    there: a loss of 0.04 of which 0.03 comes back (75 %). All three arms are read from the store, so nothing is
    rendered or trained."""
    nu = next(n for n in A.NUISANCES if n.name == "mu mismatch")
    lv = [lv for lv in nu.levels if not lv.reading][-1]
    base = nu.levels[nu.trained]
    tests = ["barrel_s103", "enface_s103"]
    monkeypatch.setattr(A, "_test_split", lambda data, which="test": tests if which == "test" else ["barrel_s100"])
    monkeypatch.setattr(A, "_configs", lambda data, names: {n: load_preset(n.split("_")[0]) for n in names})
    monkeypatch.setattr(A, "train_all", lambda *a, **k: (_ for _ in ()).throw(AssertionError("trained")))
    monkeypatch.setattr(A, "render_sequence", lambda *a, **k: (_ for _ in ()).throw(AssertionError("rendered")))
    monkeypatch.setattr(A, "render_level", lambda *a, **k: (_ for _ in ()).throw(AssertionError("rendered")))
    store = A.FrameScores(tmp_path / "frames.json")
    for who, at, x in (("ideal", lv, 0.14), ("with it", lv, 0.11), ("ideal", base, 0.10)):
        for q in tests:  # a score at the strongest level is kept under the training colons' config, at the trained level under its own
            config = A.config_key(A.apply_level(load_preset("barrel"), lv)) if at is lv else A.config_key(A.apply_level(load_preset(q.split("_")[0]), at))
            store.entries[store.key("d", nu, at, who, q, 2)] = {"scores": {m: {"0": x, "2": x} for m in A.METHODS},
                                                                "config": config, "git": "abc"}
    (row,) = A.run_train_part([nu.name], tmp_path, tmp_path / "atlas", A.SMALL, 1, lambda: None, 200, 2, store)
    for m in A.METHODS:
        assert row["abs_rel"][f"{m}, trained ideal, tested ideal"] == pytest.approx(0.10)
        assert row["loss"][m]["mean_diff"] == pytest.approx(0.04) and row["recovered"][m]["mean_diff"] == pytest.approx(-0.03)
        assert row["recovered_share"][m] == pytest.approx(0.75)
    assert store.rescored == 0
    md = A.report({"train": [row], "command": "python benchmarks/assumptions.py", "elapsed_s": 60.0, "git": "abc",
                   "machine": {"model": "CPU", "units": ["AVX2"], "cpu_count": 2, "platform": "test"}})
    assert f"| mu mismatch | {lv.label} | NormDepth | 0.1000 | 0.1400 | 0.1100 | +0.0400 [+0.0400, +0.0400] | -0.0300 [-0.0300, -0.0300] | 75% |" in md
