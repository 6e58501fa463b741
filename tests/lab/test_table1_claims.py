"""The paired bootstrap and verdicts of ``benchmarks/enface_vs_barrel.py`` (Table 1's claims).

Oracles: constant differences (the interval is that constant), an enumerable two-sequence case (the
sequence-level replicates take three values whose 2.5 / 97.5 percentiles are the two sequences' means),
and hand-made evaluation results whose per-frame differences are known; the report rebuilt from the
per-frame file against hand-computed means, intervals and verdicts, and against the report of the run.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import enface_vs_barrel as evb  # noqa: E402
from enface_vs_barrel import judge_claims, paired_bootstrap, verdict  # noqa: E402


def test_constant_differences_give_that_constant_and_its_verdict():
    rng = np.random.default_rng(0)
    clusters = np.array(["a"] * 4 + ["b"] * 4)
    for value, want in ((-0.1, "holds"), (0.2, "reversed")):
        by_frames, by_seqs = paired_bootstrap(np.full((3, 8), value), clusters, 200, rng)
        assert by_frames == pytest.approx((value, value)) and by_seqs == pytest.approx((value, value))
        assert verdict(by_frames) == want
    assert verdict((-0.1, 0.05)) == "not resolved at this budget"


def test_two_sequences_bound_the_sequence_interval():
    """One seed, sequences of equal length with mean differences -1 and +0.2: a replicate draws both from
    one (P = 1/4 each) or one of each (the mean, -0.4), so the 95 % interval is exactly [-1, 0.2]."""
    diff = np.array([[-1.0, -1.0, 0.2, 0.2]])
    _, by_seqs = paired_bootstrap(diff, np.array(["a", "a", "b", "b"]), 4000, np.random.default_rng(1))
    assert by_seqs == pytest.approx((-1.0, 0.2))


def _result(scores: dict[str, dict[tuple[str, int], float]], view_type: dict[str, str]) -> dict:
    """An evaluation result holding ``scores[method][(sequence, frame)]`` Abs Rel (None: a failed frame)."""
    methods = {}
    for m, per in scores.items():
        seqs: dict = {}
        for (s, f), x in sorted(per.items()):
            frame = {"frame": f, "view_type": view_type[s], "depth": None if x is None else {"abs_rel": x}, "failed": x is None}
            seqs.setdefault(s, {"frames": []})["frames"].append(frame)
        methods[m] = {"sequences": seqs}
    return {"methods": methods}


def test_judge_claims_pairs_frames_and_leaves_failed_ones_out():
    frames = [("barrel_s1", i) for i in range(4)] + [("enface_s1", i) for i in range(4)]
    vt = {"barrel_s1": "barrel", "enface_s1": "enface"}
    results = []
    for seed in range(2):
        md2 = {k: 0.3 + 0.01 * k[1] + 0.1 * seed for k in frames}
        nd = {k: md2[k] - 0.05 for k in frames}
        nd[("enface_s1", 3)] = None  # failed in NormDepth: out of every pair of that frame
        rest = {m: {k: md2[k] + 0.02 * (j + 1) for k in frames}
                for j, m in enumerate(("NormDepth - L_norm", "ND init + 1xNR", "ND init + 4xNR", "flat init + 4xNR"))}
        results.append(_result({"NormDepth": nd, "Monodepth2": md2, **rest}, vt))
    claims = {(c["claim"], c["group"]): c for c in judge_claims(results, 300)}
    c = claims[("NormDepth < Monodepth2", "all")]
    assert c["frames"] == 7 and c["sequences"] == 2 and c["seeds"] == 2
    assert c["mean_diff"] == pytest.approx(-0.05) and c["verdict"] == "holds" and c["verdict_sequences"] == "holds"
    assert c["seeds_agreeing"] == 2
    assert claims[("NormDepth < Monodepth2", "enface")]["frames"] == 3
    # NormDepth - L_norm is Monodepth2 + 0.02: NormDepth is below it by 0.07 on the frames both scored
    assert claims[("NormDepth < NormDepth - L_norm", "all")]["mean_diff"] == pytest.approx(-0.07)
    assert ("NormDepth < Monodepth2", "transition") not in claims  # no transition sequence: no claim on it


FRAME_SEQS = {"barrel_s1": ["barrel"] * 4, "enface_s1": ["enface"] * 4, "transition_s1": ["barrel", "barrel", "enface", "enface"]}
# each method's Abs Rel is Monodepth2's plus a constant, so every paired difference is that constant
OFFSETS = {"Monodepth2": 0.0, "NormDepth - L_norm": -0.05, "NormDepth": -0.05, "ND init + 1xNR": -0.03,
           "ND init + 4xNR": -0.02, "flat init + 4xNR": -0.05, "ground truth": None}


def _run_results(seeds: int = 2) -> list[dict]:
    """Seed k's evaluation result as colonorm evaluate writes it (the parts the report reads, plus a depth-free
    frame that must be left out): Monodepth2 = 0.3 + 0.01 frame + 0.1 seed, others offset by OFFSETS; the ground
    truth fails its last barrel frame; RMSE 1 + seed + 0.1 j, Chamfer 2 + 0.5 seed + j for method j."""
    results = []
    for k in range(seeds):
        methods = {}
        for j, (m, off) in enumerate(OFFSETS.items()):
            seqs = {}
            for s, vts in FRAME_SEQS.items():
                frames = []
                for i, vt in enumerate(vts):
                    x = 0.0 if off is None else 0.3 + 0.01 * i + 0.1 * k + off
                    failed = off is None and s == "barrel_s1" and i == 3
                    frames.append({"frame": i, "view_type": vt, "depth": None if failed else {"abs_rel": x, "rmse_mm": 9.9}, "failed": failed})
                frames.append({"frame": len(vts), "view_type": vts[-1], "depth": None, "failed": False})  # no usable ground truth
                seqs[s] = {"fold": 0, "frames": frames, "chamfer_mm": 2.0 + 0.5 * k + j + 0.1 * len(s), "notes": []}
            methods[m] = {"sequences": seqs, "overall": {"depth": {"rmse_mm": {"mean": 1.0 + k + 0.1 * j}},
                                                         "chamfer_mm": {"mean": 2.0 + 0.5 * k + j}}}
        results.append({"methods": methods})
    return results


def _info(seeds: int, bootstrap: int) -> dict:
    return {"size": {"sim": {"frames": 4, "width": 32, "height": 24, "spp": 1}, "nd_steps": 500, "nr_steps": [1, 1, 1],
                     "batch_size": 2, "lr": 1e-4},
            "full": False, "seeds": seeds, "threads": 1, "bootstrap": bootstrap, "simset": {"train": ["a"], "test": list(FRAME_SEQS)},
            "times": {"train_s": {"0": {"nr": 60.0}}, "evaluate_s": {}, "render_s": 6.0, "total_s": 120.0},
            "machine": {"cpu_count": 2, "platform": "test", "cuda": False}, "pictures": {}, "out": "benchmarks/results"}


def test_report_from_the_per_frame_file_is_the_hand_computed_one_and_the_runs(tmp_path):
    names = tuple(OFFSETS)
    results = _run_results()
    md_run = evb.finish(tmp_path / "run", results, names, 500, _info(2, 100), "# seed 0 table\n")
    frames_file = tmp_path / "run" / "enface_vs_barrel_frames.json"
    evb.main(out=tmp_path / "again", report_from=frames_file)
    # the report rebuilt from the file alone is the run's, byte for byte
    for name in ("enface_vs_barrel.md", "enface_vs_barrel.json"):
        assert (tmp_path / "again" / name).read_text() == (tmp_path / "run" / name).read_text()
    assert (tmp_path / "run" / "enface_vs_barrel.md").read_text() == md_run + "\n"
    # and the file loses nothing the claims read: the same claims as from the full evaluation results
    data = json.loads((tmp_path / "again" / "enface_vs_barrel.json").read_text())
    assert data["claims"] == judge_claims(results, 100)
    claims = {(c["claim"], c["group"]): c for c in data["claims"]}
    # hand computation: every difference is a constant, so the mean and both intervals are it
    for (name, a, b), want in zip(evb.CLAIMS, ("holds", "not resolved at this budget", "reversed", "holds", "reversed")):
        diff = OFFSETS[a] - OFFSETS[b]
        for group, n in (("all", 12), ("barrel", 6), ("enface", 6), ("transition", 4)):
            c = claims[(name, group)]
            assert c["frames"] == n and c["seeds"] == 2 and c["mean_diff"] == pytest.approx(diff, abs=1e-12)
            assert c["ci95_frames"] == pytest.approx([diff, diff], abs=1e-12) and c["ci95_sequences"] == pytest.approx([diff, diff], abs=1e-12)
            assert c["verdict"] == c["verdict_sequences"] == want
    # the table: per seed the mean over frames (0.3 + 0.015 + 0.1 k + offset), then mean and std over seeds
    md2 = data["table"]["Monodepth2"]
    assert md2["abs_rel_all"] == pytest.approx([0.315, 0.415]) and md2["abs_rel_barrel"] == pytest.approx([0.3 + 0.01 * 7 / 6, 0.4 + 0.01 * 7 / 6])  # frames 0-3 and 0-1
    assert md2["abs_rel_transition"] == pytest.approx([0.315, 0.415]) and md2["chamfer_mm"] == [2.0, 2.5]
    assert data["table"]["ground truth"]["failed_frames"] == [1, 1]
    md = (tmp_path / "again" / "enface_vs_barrel.md").read_text()
    assert "| Monodepth2 | 0.365 +- 0.071 |" in md and "| 2.25 +- 0.35 | 0 |" in md and md.rstrip().endswith("# seed 0 table")
    # a file of another kind is refused with one line naming it and the field
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match=r"bad.json: format: expected 'enface-vs-barrel-frames' version 1"):
        evb.main(out=tmp_path / "nowhere", report_from=bad)
    assert not (tmp_path / "nowhere").exists()


def test_a_file_of_several_budgets_reports_one_budget_at_a_time(tmp_path):
    names = tuple(OFFSETS)
    rec = evb.frame_records(_run_results(), names, 250, _info(2, 100), "")
    later = evb.frame_records(_run_results(), names, 1000, _info(2, 100), "")
    for key in ("frames", "sequences", "overall"):
        rec[key] += [[r[0]] + r[1:] for r in later[key]]
    assert evb.budgets(rec) == [250, 1000]
    with pytest.raises(ValueError, match=r"budget: the file holds budgets \[250, 1000\]; name one"):
        evb.results_from_records(rec)
    one = evb.results_from_records(rec, 1000)
    assert len(one) == 2 and len(one[0]["methods"]["NormDepth"]["sequences"]["barrel_s1"]["frames"]) == 4


def _seed_info(info: dict, k: int, model: str) -> dict:
    """``info`` as the run of seed k alone records it, on a machine named ``model``."""
    return {**info, "times": {"train_s": {str(k): {"nr": 60.0 + k}}, "evaluate_s": {str(k): 10.0 * (k + 1)}, "render_s": 6.0, "total_s": 1.0},
            "runs": {str(k): {"machine": {"model": model, "units": ["AVX2"], "cpu_count": 2, "platform": "test", "cuda": False},
                              "threads": 1, "precision": {"normdepth": "float32"}, "git": "abc"}},
            "checkpoints": {str(k): {"nr": f"seed{k}/nr"}}}


def test_seeds_scored_apart_make_the_report_of_one_run(tmp_path):
    """Seed 1 scored first on one machine, seed 0 later on another (the file committed between): the claims and the
    table are those of one run of both seeds, the report names both machines, and scoring a seed again replaces its
    rows instead of adding them."""
    names, results = tuple(OFFSETS), _run_results()
    info = _info(2, 100)
    out = tmp_path / "apart"
    assert evb.finish(out, [results[1]], names, 500, _seed_info(info, 1, "CPU B"), "", seeds=[1]) is None
    assert not (out / "enface_vs_barrel.md").exists()  # seed 0 is missing: no report yet
    with pytest.raises(ValueError, match=r"the file holds seeds \[1\]; a report needs seeds 0..1: run the missing ones with --only-seeds 0"):
        evb.main(out=tmp_path / "nowhere", report_from=out / evb.FRAMES_FILE)
    md = evb.finish(out, [results[0]], names, 500, _seed_info(info, 0, "CPU A"), "# seed 0 table\n", seeds=[0])
    assert md is not None and "seed 0: CPU A (AVX2), 2 CPUs" in md and "seed 1: CPU B (AVX2), 2 CPUs" in md
    data = json.loads((out / "enface_vs_barrel.json").read_text())
    assert data["claims"] == judge_claims(results, 100)
    assert data["table"]["Monodepth2"]["abs_rel_all"] == pytest.approx([0.315, 0.415])
    assert md.rstrip().endswith("# seed 0 table") and data["times"]["evaluate_s"] == {"0": 10.0, "1": 20.0}
    rows = len(json.loads((out / evb.FRAMES_FILE).read_text())["frames"])
    evb.finish(out, [results[1]], names, 500, _seed_info(info, 1, "CPU B"), "", seeds=[1])  # seed 1 again
    again = json.loads((out / evb.FRAMES_FILE).read_text())
    assert len(again["frames"]) == rows and again["seeds"] == 2 and again["table1_seed0"] == "# seed 0 table\n"
    # the same rows from one run of both seeds: the same claims and table
    one = tmp_path / "one"
    evb.finish(one, results, names, 500, info, "# seed 0 table\n")
    both = json.loads((one / "enface_vs_barrel.json").read_text())
    assert both["claims"] == data["claims"] and both["table"] == data["table"]


def test_rows_of_another_experiment_are_refused_and_the_file_is_kept(tmp_path):
    names, results = tuple(OFFSETS), _run_results()
    evb.finish(tmp_path, [results[0]], names, 500, _info(2, 100), "", seeds=[0])
    before = (tmp_path / evb.FRAMES_FILE).read_bytes()
    other = _info(2, 100)
    other["size"] = {**other["size"], "nd_steps": 1000}
    with pytest.raises(ValueError, match=r"enface_vs_barrel_frames.json: info.size: the file holds another experiment"):
        evb.finish(tmp_path, [results[1]], names, 500, other, "", seeds=[1])
    assert (tmp_path / evb.FRAMES_FILE).read_bytes() == before


def test_a_run_whose_seeds_are_all_in_the_file_renders_and_trains_nothing(tmp_path, monkeypatch):
    names, results = tuple(OFFSETS), _run_results()
    info = {**_info(2, 100), "size": dataclasses.asdict(evb.SMALL), "full": False}
    evb.finish(tmp_path / "res", results, names, 500, info, "# seed 0 table\n")
    want = (tmp_path / "res" / "enface_vs_barrel.md").read_text()
    (tmp_path / "res" / "enface_vs_barrel.md").unlink()
    for name in ("build", "train_all", "predict_all", "evaluate"):
        monkeypatch.setattr(evb, name, lambda *a, _n=name, **k: (_ for _ in ()).throw(AssertionError(f"{_n} ran")))
    with pytest.raises(ValueError, match=r"info.bootstrap: the file holds another experiment"):
        evb.main(out=tmp_path / "res", work=tmp_path / "work", seeds=2)  # 5000 replicates against the file's 100
    with pytest.raises(ValueError, match=r"holds seeds \[0, 1\], more than --seeds 1"):
        evb.main(out=tmp_path / "res", work=tmp_path / "work", seeds=1, bootstrap=100)
    evb.main(out=tmp_path / "res", work=tmp_path / "work", seeds=2, bootstrap=100)
    assert (tmp_path / "res" / "enface_vs_barrel.md").read_text() == want
    assert not (tmp_path / "work").exists()
