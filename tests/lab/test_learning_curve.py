"""``benchmarks/learning_curve.py``: the trajectory of budgets, NR's steps per budget, the time said up front and the
report rebuilt from the per-frame file.

Oracles: a straight Table 1-sized run (the curve's snapshot at that budget is it, bit for bit); the learning rate of
the schedule a run began with (``lr`` before ``lr_decay_at`` of the first budget's steps, ``lr * lr_gamma`` after it,
and no second decay when the run is extended); hand-counted steps; hand-made evaluation results whose paired
differences are constants (each interval is that constant, so each verdict is known).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import enface_vs_barrel as evb  # noqa: E402
import learning_curve as lc  # noqa: E402

from colonorm.run import read_log  # noqa: E402
from colonorm.train import train_nd  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_nr_steps_scale_with_the_budget():
    assert lc.nr_steps_at(500, evb.SMALL) == evb.SMALL.nr_steps == (150, 75, 75)
    assert lc.nr_steps_at(250, evb.SMALL) == (75, 38, 38) and lc.nr_steps_at(1000, evb.SMALL) == (300, 150, 150)
    assert lc.nr_steps_at(1, evb.SMALL) == (1, 1, 1)  # every phase Table 1 trains keeps a step


def test_the_time_up_front_counts_every_step_still_to_train(tmp_path):
    go = lc.training_to_go(tmp_path, evb.SMALL, range(3), lc.BUDGETS)
    # nothing trained: each seed's two trajectories to 1000 steps, NR at each budget, 3 evaluations per seed
    assert go == {"monodepth2": 3000, "normdepth": 3000, "nr": 3 * (151 + 300 + 600), "evaluations": 9}
    assert lc.expected_minutes(go) == pytest.approx((3000 * 1.0 + 3000 * 2.6 + 3153 * 2.6 + 9 * 180) / 60)
    # a snapshot at 500 counts the trajectory as at 500; a finished NR and evaluation at 250 are not counted again
    here = tmp_path / "seed0" / "curve" / lc.budget_name(250)
    (here / "nr").mkdir(parents=True)
    (here / "nr" / "model.pt").write_bytes(b"")
    (here / "eval").mkdir()
    (here / "eval" / "results.json").write_text("{}")
    (tmp_path / "seed0" / "curve" / lc.budget_name(500)).mkdir()
    (tmp_path / "seed0" / "curve" / lc.budget_name(500) / "normdepth.pt").write_bytes(b"")
    go = lc.training_to_go(tmp_path, evb.SMALL, range(1), lc.BUDGETS)
    assert go == {"monodepth2": 1000, "normdepth": 500, "nr": 900, "evaluations": 2}


def test_budgets_are_snapshots_of_one_run_that_keeps_its_schedule(tmp_path):
    from tests.colonorm.test_train import config, write_plane_sequence

    plane = write_plane_sequence(tmp_path / "plane")
    kw = dict(preset="monodepth2", steps=3, lr_decay_at=0.67, checkpoint_every=100, tensorboard=False)
    cfg = config(plane, tmp_path / "curve", **kw)
    snaps = {b: lc.advance(cfg, b, tmp_path / "snaps" / f"{b}.pt") for b in (1, 3, 6)}
    straight = config(plane, tmp_path / "straight", **kw)
    train_nd(straight)
    # the snapshot at Table 1's budget is the straight run's network, bit for bit (stopping at 1 and resuming loses nothing)
    assert lc.same_weights(snaps[3], straight.out / "checkpoint.pt")
    assert not lc.same_weights(snaps[3], snaps[6]) and not lc.same_weights(snaps[1], snaps[3])
    assert [lc.checkpoint_step(snaps[b]) for b in (1, 3, 6)] == [1, 3, 6]
    # the rate: lr until 2 steps (int(0.67 x 3)) are done, lr * gamma after, also in the extension (a schedule
    # rebuilt for 6 steps would decay a second time after int(0.67 x 6) = 4)
    lr = {r["step"]: r["lr"] for r in read_log(cfg.out / "log.jsonl") if "lr" in r}
    assert sorted(lr) == list(range(1, 7))
    assert lr[1] == cfg.lr and all(lr[s] == pytest.approx(cfg.lr * cfg.lr_gamma, rel=1e-12) for s in range(2, 7))
    # a first budget above Table 1's trains Table 1's run first: the same trajectory as through 1 and 3, bit for bit
    direct = lc.advance(config(plane, tmp_path / "direct", **kw), 6, tmp_path / "direct_6.pt")
    assert lc.same_weights(direct, snaps[6])
    assert [r["lr"] for r in read_log(tmp_path / "direct" / "log.jsonl") if "lr" in r] == [lr[s] for s in range(1, 7)]
    # a kept snapshot is returned as it is; a budget the run is past, without its snapshot, is refused
    mtime = snaps[1].stat().st_mtime_ns
    assert lc.advance(cfg, 1, snaps[1]) == snaps[1] and snaps[1].stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match=r"the run is at step 6, past the budget 4 whose snapshot .* is missing"):
        lc.advance(cfg, 4, tmp_path / "snaps" / "4.pt")


SEQS = {"barrel_s1": ["barrel"] * 3, "enface_s1": ["enface"] * 3}
# per budget, each method's Abs Rel is Monodepth2's plus a constant
OFFSETS = {250: {"Monodepth2": 0.0, "NormDepth": -0.05, "ND init + 1xNR": -0.07},
           1000: {"Monodepth2": 0.0, "NormDepth": 0.04, "ND init + 1xNR": 0.02}}


def _results(budget: int, seeds: int = 2) -> list[dict]:
    """Seed k's evaluation at ``budget``: Monodepth2 = 0.2 + 0.01 frame + 0.1 k - 0.05 (budget == 1000)."""
    out = []
    for k in range(seeds):
        methods = {}
        for m, off in OFFSETS[budget].items():
            seqs = {s: {"fold": 0, "chamfer_mm": None, "frames": [
                {"frame": i, "view_type": vt, "depth": {"abs_rel": 0.2 + 0.01 * i + 0.1 * k - 0.05 * (budget == 1000) + off}, "failed": False}
                for i, vt in enumerate(vts)]} for s, vts in SEQS.items()}
            methods[m] = {"sequences": seqs, "overall": {"depth": {"rmse_mm": {"mean": 1.0}}, "chamfer_mm": {"mean": None}}}
        out.append({"methods": methods})
    return out


def _info() -> dict:
    return {"table1_steps": 500, "lr_decay_at": 0.75, "lr_gamma": 0.1, "nr_steps": {"250": [75, 38, 38], "1000": [300, 150, 150]},
            "threads": 1, "bootstrap": 100, "out": "benchmarks/results", "same_as_table1": {},
            "machine": {"model": "test CPU", "units": ["AVX2"], "cpu_count": 2, "platform": "test", "cuda": False}}


def test_the_report_judges_each_budget_and_says_which_verdicts_change(tmp_path):
    records = evb.write_frame_records(tmp_path / "run" / lc.FRAMES_FILE, lc.curve_records([[r250, r1000] for r250, r1000 in zip(_results(250), _results(1000))],
                                                                   (250, 1000), _info()))
    md_run = lc.write_report(tmp_path / "run", records)
    lc.main(out=tmp_path / "again", report_from=tmp_path / "run" / "learning_curve_frames.json")
    for name in ("learning_curve.md", "learning_curve.json"):  # rebuilt from the file alone, byte for byte
        assert (tmp_path / "again" / name).read_text() == (tmp_path / "run" / name).read_text()
    assert (tmp_path / "again" / "learning_curve.png").stat().st_size > 10_000 and md_run.startswith("# Learning curve")
    data = json.loads((tmp_path / "again" / "learning_curve.json").read_text())
    assert data["budgets"] == [250, 1000]
    for b in (250, 1000):
        claims = {(c["claim"], c["group"]): c for c in data["claims"][str(b)]}
        for name, a, ref in lc.CLAIMS:
            diff = OFFSETS[b][a] - OFFSETS[b][ref]
            for group, n in (("all", 6), ("barrel", 3), ("enface", 3)):
                c = claims[(name, group)]
                assert c["frames"] == n and c["mean_diff"] == pytest.approx(diff, abs=1e-12)
                assert c["ci95_frames"] == pytest.approx([diff, diff], abs=1e-12)
                assert c["verdict"] == ("holds" if diff < 0 else "reversed")
        # mean over frames per seed: 0.2 + 0.01 + 0.1 k (- 0.05 at 1000) + offset
        md2 = data["tables"][str(b)]["Monodepth2"]["abs_rel_all"]
        assert md2 == pytest.approx([0.21 - 0.05 * (b == 1000), 0.31 - 0.05 * (b == 1000)])
    # NormDepth < Monodepth2 flips between the budgets in every group with frames (no transition sequence: no claim
    # on it, and no row); ND + 1xNR < NormDepth holds at both
    assert data["verdict_changes"] == [f"NormDepth < Monodepth2 ({g}): holds at 250, then reversed at 1000"
                                       for g in ("all", "barrel", "enface")]
    md = (tmp_path / "again" / "learning_curve.md").read_text()
    assert "The verdict changes with the budget for NormDepth < Monodepth2 (all): holds at 250, then reversed at 1000;" in md
    assert "| NormDepth | all | 0.210 +- 0.071 | 0.250 +- 0.071 |" in md and "transition" not in md


def test_the_table1_check_is_worded_from_its_result():
    info = {"table1_steps": 500, "same_as_table1": {}}
    assert lc.table1_check(info).startswith("Whether the 500-step networks are Table 1's was not checked")
    info["same_as_table1"] = {"0": {"monodepth2": True, "normdepth": True}, "1": {"monodepth2": True, "normdepth": False}}
    assert lc.table1_check(info).startswith("The 500-step networks differ from Table 1's for seed 1 normdepth (")
    info["same_as_table1"]["1"]["normdepth"] = True
    assert lc.table1_check(info) == "The 500-step networks are Table 1's, bit for bit (checked for seeds 0, 1)."


def test_a_curve_that_agrees_everywhere_says_so():
    same = {b: [{"claim": "NormDepth < Monodepth2", "group": "all", "verdict": "not resolved at this budget"}] for b in (250, 500)}
    assert lc.verdict_changes(same) == []
    assert lc.plain_reading(same).startswith("No verdict changes with the budget: from 250 to 500 steps")


def test_bad_budgets_are_refused_before_anything_runs(tmp_path):
    for budgets, match in (((), r"budgets: expected distinct step counts >= 1, got \[\]"),
                           ((250, 0), r"got \[250, 0\]"), ((250, 250), r"got \[250, 250\]")):
        with pytest.raises(ValueError, match=match):
            lc.main(out=tmp_path / "o", work=tmp_path / "w", budgets=budgets)
    with pytest.raises(ValueError, match=r"only_seeds: expected seeds in 0..2, got \[3\]"):
        lc.main(out=tmp_path / "o", work=tmp_path / "w", only_seeds=(3,))
    assert not (tmp_path / "o").exists() and not (tmp_path / "w").exists()


def test_predict_all_refuses_a_row_it_does_not_know(tmp_path):
    with pytest.raises(ValueError, match=r"rows: expected rows of .*, got \['NormDepth \+ 9xNR'\]"):
        evb.predict_all(tmp_path, tmp_path, {}, rows=("NormDepth", "NormDepth + 9xNR"))


@pytest.mark.slow
def test_a_tiny_curve_runs_end_to_end_and_resumes(tmp_path, monkeypatch):
    """Render, train, predict, score and report at a tiny size; a second run finds everything done and trains nothing."""
    from simset import SimSetConfig

    size = evb.Size(sim=SimSetConfig(train_seeds=1, test_seeds=1, frames=8, width=64, height=64, spp=1, seed_scheme=1),
                    nd_steps=2, nr_steps=(1, 1, 1), batch_size=2)
    args = dict(out=tmp_path / "out", work=tmp_path / "work", budgets=(1, 2, 3), seeds=1, threads=1, bootstrap=50, size=size)
    lc.main(**args)
    data = json.loads((tmp_path / "out" / "learning_curve.json").read_text())
    assert data["budgets"] == [1, 2, 3] and set(data["tables"]["3"]) == set(lc.ROWS)
    snaps = sorted(p.name for p in (tmp_path / "work" / "seed0" / "curve").glob("budget*/*.pt"))
    assert snaps == ["monodepth2.pt"] * 3 + ["normdepth.pt"] * 3
    assert lc.training_to_go(tmp_path / "work", size, range(1), (1, 2, 3)) == {"monodepth2": 0, "normdepth": 0, "nr": 0, "evaluations": 0}
    before = json.loads((tmp_path / "out" / "learning_curve_frames.json").read_text())
    for name in ("train_nd", "fit_nr"):  # a second run finds everything done: it must train nothing
        monkeypatch.setattr(lc, name, lambda *a, **k: (_ for _ in ()).throw(AssertionError("trained again")))
    lc.main(**args)
    again = json.loads((tmp_path / "out" / "learning_curve_frames.json").read_text())
    assert again["frames"] == before["frames"] and len(before["frames"]) == 3 * 3 * 3 * 8
    # without the file (another --out), the work folder is found done: scored again, trained not
    lc.main(**{**args, "out": tmp_path / "out2"})
    assert json.loads((tmp_path / "out2" / "learning_curve_frames.json").read_text())["frames"] == before["frames"]


def test_seeds_in_the_file_at_every_budget_are_not_run_again(tmp_path):
    size = evb.SMALL
    info = {**_info(), "size": dataclasses.asdict(size), "full": False}
    res = [[r250, r1000] for r250, r1000 in zip(_results(250), _results(1000))]
    path = tmp_path / lc.FRAMES_FILE
    evb.merge_frame_records(path, lc.curve_records(res[:1], (250, 1000), info, seeds=[0]))
    assert lc.seeds_done(path, size, False, (250, 1000)) == [0]
    assert lc.seeds_done(path, size, False, (250, 500, 1000)) == []  # a budget more: seed 0 is run again, whole
    assert lc.seeds_done(tmp_path / "absent.json", size, False, (250,)) == []
    # a request that leaves out budgets the file holds would mix budgets between seeds or lose rows: refused, naming
    # the budgets to ask for
    with pytest.raises(ValueError, match=r"holds budgets \[250, 1000\] for seed 0; ask for them too \(--budgets 250 500 1000\)"):
        lc.seeds_done(path, size, False, (250, 500))
    with pytest.raises(ValueError, match=r"holds budgets \[250, 1000\] for seed 0; ask for them too \(--budgets 250 1000\)"):
        lc.seeds_done(path, size, False, (250,))
    with pytest.raises(ValueError, match=r"info.size: the file holds another experiment"):
        lc.seeds_done(path, dataclasses.replace(size, nd_steps=1000), False, (250,))
