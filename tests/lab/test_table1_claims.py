"""The paired bootstrap and verdicts of ``benchmarks/enface_vs_barrel.py`` (Table 1's claims).

Oracles: constant differences (the interval is that constant), an enumerable two-sequence case (the
sequence-level replicates take three values whose 2.5 / 97.5 percentiles are the two sequences' means),
and hand-made evaluation results whose per-frame differences are known.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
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
