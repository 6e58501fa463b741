"""Is 500 steps the answer? Table 1's main rows and claims at several training budgets (a learning curve).

For each seed, Monodepth2 and NormDepth follow one trajectory: Table 1's own training run (the config of
``enface_vs_barrel.nd_config``: its data, seed, seed scheme and schedule, whose rate drops by ``lr_gamma`` at
``lr_decay_at`` of Table 1's steps), with a copy of its checkpoint kept at every budget:
  - a budget up to Table 1's steps is that run stopped there (train-nd's ``stop_after``; resuming is bit for
    bit, so the Table 1-sized point is Table 1's network: the run compares it with WORK/seed<k>/train when
    that exists and records the answer);
  - a larger budget extends the run by resume, at the rate it ended with **(reading)**: a resumed run keeps
    the schedule it began with, so the 1000-step point is Table 1's 500-step run and 500 more steps at its
    decayed rate. Separate runs per budget, each with its own decay, would cost the sum of the budgets
    instead of the largest.
NR is trained afresh on each budget's NormDepth, with Table 1's phase steps scaled by budget / Table 1's
steps (:func:`nr_steps_at`: the NR of Table 1's budget is Table 1's NR). Each budget's Monodepth2, NormDepth
and ND init + 1xNR are predicted on the held-out test colons and scored with ``colonorm evaluate`` (depth
metrics with median scaling; no fusion), and the claims among them are judged as Table 1 judges them
(``enface_vs_barrel.judge_claims``: paired bootstrap over frames and seeds, and over sequences and seeds).

Writes OUT/learning_curve_frames.json (every test frame's Abs Rel per budget x method x seed: the report is
rebuilt from it alone with ``--report-from``), OUT/learning_curve.{json,md,png}. The data and the work
folders are Table 1's (``--work``, default out/enface_vs_barrel: the set is rendered if absent); the curve's
own runs live under WORK/seed<k>/curve/. The training still to do is printed up front with its expected time;
a run cut short continues where it stopped with the same command.

    python benchmarks/learning_curve.py --out benchmarks/results [--work out/enface_vs_barrel] [--budgets 250 500 1000] [--seeds 3]
    python benchmarks/learning_curve.py --full --budgets 5000 10000 20000 40000   # Table 1's GPU size
    python benchmarks/learning_curve.py --report-from benchmarks/results/learning_curve_frames.json [--out DIR]
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
import enface_vs_barrel as evb  # noqa: E402
import machine  # noqa: E402
from colonorm.files.provenance import git_revision  # noqa: E402
from simset import build  # noqa: E402

from colonorm.configs import EvalSettings  # noqa: E402
from colonorm.evaluate import evaluate  # noqa: E402
from colonorm.files import atomic_write_bytes, atomic_write_text  # noqa: E402
from colonorm.models.io import load_checkpoint  # noqa: E402
from colonorm.train import train_nd  # noqa: E402
from colonorm.train_nr import fit_nr  # noqa: E402

BUDGETS = (250, 500, 1000)
ROWS = ("Monodepth2", "NormDepth", "ND init + 1xNR")
PRESETS = ("monodepth2", "normdepth")
CLAIMS = tuple(c for c in evb.CLAIMS if c[1] in ROWS and c[2] in ROWS)
"""Table 1's claims among the curve's rows: NormDepth < Monodepth2 and ND + 1xNR < NormDepth."""
GROUPS = evb.GROUPS

SECONDS_PER_STEP = {"monodepth2": 1.0, "normdepth": 2.6, "nr": 2.6}
"""Training time per step at Table 1's size (160x128, batch 4, float32, 2 threads) on an AMD EPYC with AVX2 only, as
measured by the atlas's and Table 1's trainings (BENCHMARKS.md): the basis of the time said up front."""
SECONDS_PER_EVALUATION = 180.0
"""Predicting and scoring one seed's test colons at one budget, same machine."""


def nr_steps_at(budget: int, size: evb.Size) -> tuple[int, int, int]:
    """NR's three phase steps at ``budget``: Table 1's (``size.nr_steps`` at ``size.nd_steps``) scaled by
    budget / ``size.nd_steps``, rounded, a phase Table 1 trains getting at least one step."""
    return tuple(0 if s == 0 else max(1, round(s * budget / size.nd_steps)) for s in size.nr_steps)


def checkpoint_step(path: Path) -> int:
    """The step of a train-nd checkpoint; 0 when there is none."""
    return load_checkpoint(path)[2] if path.is_file() else 0


def advance(cfg, budget: int, snapshot: Path) -> Path:
    """Train the run of ``cfg`` (Table 1's config, whose ``steps`` are Table 1's budget) on to ``budget`` steps and
    keep a copy of its checkpoint there as ``snapshot``; returns ``snapshot`` (kept as it is when it exists).
    Budgets are reached in ascending order: a run already past ``budget`` without its snapshot is refused."""
    if snapshot.is_file():
        return snapshot
    ckpt = Path(cfg.out) / "checkpoint.pt"
    at = checkpoint_step(ckpt)
    if at > budget:
        raise ValueError(f"{cfg.out}: the run is at step {at}, past the budget {budget} whose snapshot {snapshot} is missing; "
                         f"budgets are reached in ascending order (remove {cfg.out} to train the curve afresh)")
    base = cfg.steps
    if at < base < budget:  # Table 1's run first, so that the extension keeps its schedule
        train_nd(dataclasses.replace(cfg, resume=ckpt.is_file()))
        at = base
    if at < budget:
        train_nd(dataclasses.replace(cfg, steps=max(base, budget), stop_after=budget - at if budget < base else None,
                                     resume=ckpt.is_file()))
    snapshot.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(snapshot, ckpt.read_bytes())
    return snapshot


def same_weights(a: Path, b: Path) -> bool:
    """Whether two train-nd checkpoints hold bit-identical network weights."""
    sa, sb = load_checkpoint(a)[0].state_dict(), load_checkpoint(b)[0].state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def training_to_go(work: Path, size: evb.Size, seeds: range, budgets: tuple[int, ...]) -> dict[str, int]:
    """Steps still to train per kind (monodepth2, normdepth, nr) and evaluations still to run."""
    go = {"monodepth2": 0, "normdepth": 0, "nr": 0, "evaluations": 0}
    top = max(budgets)
    for k in seeds:
        curve = work / f"seed{k}" / "curve"
        for preset in PRESETS:
            done = [b for b in budgets if (curve / budget_name(b) / f"{preset}.pt").is_file()]
            go[preset] += max(0, top - max(done + [checkpoint_step(curve / "train" / preset / "checkpoint.pt")]))
        for b in budgets:
            if not (curve / budget_name(b) / "nr" / "model.pt").is_file():
                go["nr"] += sum(nr_steps_at(b, size))
            if not (curve / budget_name(b) / "eval" / "results.json").is_file():
                go["evaluations"] += 1
    return go


def expected_minutes(go: dict[str, int]) -> float:
    return (sum(SECONDS_PER_STEP[k] * go[k] for k in SECONDS_PER_STEP) + SECONDS_PER_EVALUATION * go["evaluations"]) / 60


def budget_name(budget: int) -> str:
    return f"budget{budget:05d}"


def run_seed(work: Path, data: Path, size: evb.Size, budgets: tuple[int, ...], threads: int, seed: int) -> tuple[list[dict], dict]:
    """One seed's curve: per budget (ascending) the snapshots, NR, predictions and evaluation under
    WORK/seed<seed>/curve/; (the evaluation result of each budget, notes: whether the Table 1-sized networks are
    Table 1's, seconds per stage)."""
    curve = work / f"seed{seed}" / "curve"
    results, notes = [], {"same_as_table1": {}, "seconds": {}}
    for b in sorted(budgets):
        t = time.perf_counter()
        here = curve / budget_name(b)
        ckpts = {}
        for preset in PRESETS:
            cfg = evb.nd_config(preset, data, curve / "train" / preset, size, threads, seed)
            ckpts[preset] = advance(cfg, b, here / f"{preset}.pt")
            table1 = work / f"seed{seed}" / "train" / preset / "checkpoint.pt"
            if b == size.nd_steps and table1.is_file():
                notes["same_as_table1"][preset] = same_weights(ckpts[preset], table1)
        nr = evb.nr_config(data, here / "nr", size, ckpts["normdepth"], seed, steps=nr_steps_at(b, size))
        if not (here / "nr" / "model.pt").is_file():
            fit_nr(nr)
        ckpts["nr"] = here / "nr" / "model.pt"
        dirs = evb.predict_all(here, data, ckpts, rows=ROWS)
        res = evaluate(data, data / "folds.json", tuple(dirs[n] for n in ROWS), here / "eval", names=ROWS,
                       settings=EvalSettings(surfaces=False), poses="ground-truth", figures=False, progress=True)
        results.append(res)
        notes["seconds"][b] = time.perf_counter() - t
        print(f"seed {seed}, budget {b}: done in {notes['seconds'][b] / 60:.1f} min", file=sys.stderr)
    return results, notes


FRAMES_FILE = "learning_curve_frames.json"


def seeds_done(path: Path, size: evb.Size, full: bool, budgets: tuple[int, ...]) -> list[int]:
    """The seeds whose rows at every one of ``budgets`` the per-frame file ``path`` holds (perhaps from another
    machine: the file is committed), so they are not run again. A file of another experiment is refused, and so is a
    request that leaves out budgets the file holds for any seed (every seed of one report has the same budgets, and a
    seed's rows are replaced as a whole)."""
    if not path.is_file():
        return []
    rec = evb.read_frame_records(path)
    evb.same_experiment(path, rec, {"methods": list(ROWS), "info": {"size": dataclasses.asdict(size), "full": full}})
    have: dict[int, set[int]] = {}
    for r in rec["frames"]:
        have.setdefault(int(r[2]), set()).add(int(r[0]))
    for k, bs in sorted(have.items()):
        if bs - set(budgets):  # every seed of one report has the same budgets; a seed's rows are replaced whole
            raise ValueError(f"budgets: {path} holds budgets {sorted(bs)} for seed {k}; ask for them too "
                             f"(--budgets {' '.join(map(str, sorted(bs | set(budgets))))}) so its rows are not lost")
    return [k for k, bs in sorted(have.items()) if bs == set(budgets)]


def curve_records(per_seed: list[list[dict]], budgets: tuple[int, ...], info: dict, seeds: list[int] | None = None) -> dict:
    """The per-frame file of every budget (``per_seed[j][i]``: seed ``seeds[j]``'s evaluation at ``budgets[i]``; default
    seed j), in the format of ``enface_vs_barrel.frame_records`` (one row per test frame, each carrying its budget)."""
    merged = None
    for i, b in enumerate(sorted(budgets)):
        rec = evb.frame_records([r[i] for r in per_seed], ROWS, b, info, "", seeds)
        if merged is None:
            merged = rec
        else:
            for key in ("frames", "sequences", "overall"):
                merged[key] += rec[key]
    return merged


def judge_budgets(records: dict, n_boot: int) -> tuple[dict[int, dict], dict[int, list[dict]]]:
    """Per budget: the table (``enface_vs_barrel.summarise``) and the claims (``judge_claims`` with :data:`CLAIMS`)."""
    tables, claims = {}, {}
    for b in evb.budgets(records):
        results = evb.results_from_records(records, b)
        tables[b] = evb.summarise(results, tuple(records["methods"]))
        claims[b] = evb.judge_claims(results, n_boot, claims=CLAIMS)
    return tables, claims


def verdict_changes(claims: dict[int, list[dict]], key: str = "verdict") -> list[str]:
    """One sentence per claim and group whose verdict (``key``: over frames, or ``verdict_sequences``) is not the same at
    every budget, from the smallest budget to the largest."""
    by = {}
    for b in sorted(claims):
        for c in claims[b]:
            by.setdefault((c["claim"], c["group"]), []).append((b, c[key]))
    out = []
    for (claim, group), seen in by.items():
        if len({v for _, v in seen}) > 1:
            out.append(f"{claim} ({group}): " + ", then ".join(f"{v} at {b}" for b, v in seen))
    return out


def plain_reading(claims: dict[int, list[dict]]) -> str:
    """The sentence of the report on whether any verdict changes with the budget."""
    changed = verdict_changes(claims)
    b = sorted(claims)
    if not changed:
        return (f"No verdict changes with the budget: from {b[0]} to {b[-1]} steps every claim in every group keeps the verdict "
                "of its interval over frames and seeds.")
    return "The verdict changes with the budget for " + "; ".join(changed) + "."


def report(records: dict, n_boot: int) -> tuple[dict, str]:
    """(the JSON of OUT/learning_curve.json, the Markdown) from the per-frame file alone."""
    info = records["info"]
    tables, claims = judge_budgets(records, n_boot)
    bs = sorted(tables)
    head = " | ".join(str(b) for b in bs)
    nr_steps = ", ".join(f"{b}: {info['nr_steps'][str(b)]}" for b in bs)
    md = ["# Learning curve: Table 1's main rows over training budgets", "",
          f"Command: `python benchmarks/learning_curve.py --out {info.get('out', 'benchmarks/results')} --threads {info['threads']} --budgets "
          f"{' '.join(map(str, bs))} --seeds {records['seeds']}{' --full' if info.get('full') else ''}`. {evb.runs_line(info)}.", "",
          f"Budgets are the steps of Monodepth2 and NormDepth: Table 1's run ({info['table1_steps']} steps, rate x"
          f"{info['lr_gamma']} at {info['lr_decay_at']:g} of them) stopped at each budget up to {info['table1_steps']} and extended "
          "by resume beyond, at the rate it ended with. NR is trained on each budget's NormDepth with Table 1's phase steps "
          f"scaled by the budget ({nr_steps}). Held-out test colons, Abs Rel "
          f"after median scaling, no fusion. {table1_check(info)}", "",
          "## Abs Rel per method (mean +- standard deviation over seeds)", "",
          f"| method | frames | {head} |", "|---|---|" + "---|" * len(bs)]
    for m in records["methods"]:
        for g in GROUPS:
            if not any(tables[b][m][f"abs_rel_{g}"] for b in bs):
                continue
            md.append(f"| {m} | {g} | " + " | ".join(evb.fmt(tables[b][m][f'abs_rel_{g}']) for b in bs) + " |")
    md += ["", "## Claims: A - B in Abs Rel, [95 % interval over frames and seeds], verdict", "",
           f"Paired bootstrap of {n_boot} replicates as in Table 1's report; the second line of each cell resamples whole "
           "sequences instead of frames.", "", f"| claim | frames | {head} |", "|---|---|" + "---|" * len(bs)]
    cell = {(b, c["claim"], c["group"]): c for b in bs for c in claims[b]}
    for name, _, _ in CLAIMS:
        for g in GROUPS:
            cs = [cell.get((b, name, g)) for b in bs]
            if not any(cs):
                continue
            md.append(f"| {name} | {g} | " + " | ".join(
                "-" if c is None else f"{c['mean_diff']:+.4f} [{c['ci95_frames'][0]:+.4f}, {c['ci95_frames'][1]:+.4f}] "
                f"{c['verdict']}<br>over sequences [{c['ci95_sequences'][0]:+.4f}, {c['ci95_sequences'][1]:+.4f}] "
                f"{c['verdict_sequences']}" for c in cs) + " |")
    seq_changes = verdict_changes(claims, "verdict_sequences")
    md += ["", "## Reading", "", plain_reading(claims),
           "Over sequences: " + ("no verdict changes." if not seq_changes else "; ".join(seq_changes) + "."), "",
           "![Abs Rel and paired differences against the budget](learning_curve.png)"]
    data = {"info": info, "bootstrap": n_boot, "budgets": bs, "tables": {str(b): tables[b] for b in bs},
            "claims": {str(b): claims[b] for b in bs}, "verdict_changes": verdict_changes(claims),
            "verdict_changes_sequences": seq_changes}
    return data, "\n".join(md)


def table1_check(info: dict) -> str:
    """The report's sentence on whether the curve's networks at Table 1's budget are Table 1's own, bit for bit."""
    checks = info.get("same_as_table1") or {}
    if not checks:
        return (f"Whether the {info['table1_steps']}-step networks are Table 1's was not checked (no Table 1 run in the work "
                "folder, or Table 1's budget is not among the budgets).")
    pairs = [f"seed {k} {preset}" for k, per in sorted(checks.items()) for preset, same in sorted(per.items()) if not same]
    if not pairs:
        return f"The {info['table1_steps']}-step networks are Table 1's, bit for bit (checked for seeds {', '.join(sorted(checks))})."
    return (f"The {info['table1_steps']}-step networks differ from Table 1's for {', '.join(pairs)} (another thread count "
            "or library build rounds differently; the schedule and data are Table 1's).")


def plot(data: dict, path: Path) -> None:
    """Top: each method's mean Abs Rel against the budget per group (dots: seeds); bottom: each claim's paired
    difference with its interval over frames and seeds (filled) and over sequences (open)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bs = data["budgets"]
    fig, axes = plt.subplots(2, len(GROUPS), figsize=(4 * len(GROUPS), 7), sharex=True, squeeze=False)
    for j, g in enumerate(GROUPS):
        ax = axes[0, j]
        for m in data["tables"][str(bs[0])]:
            per = [data["tables"][str(b)][m][f"abs_rel_{g}"] for b in bs]
            ax.plot(bs, [np.mean(v) if v else np.nan for v in per], "o-", label=m)
            for b, v in zip(bs, per):
                ax.plot([b] * len(v), v, ".", color=ax.lines[-1].get_color(), alpha=0.4)
        ax.set_title({"all": "all frames", "barrel": "barrel frames", "enface": "en face frames", "transition": "transition sequences"}[g])
        ax.set_ylabel("Abs Rel")
        ax.grid(alpha=0.3)
        ax = axes[1, j]
        for i, (name, _, _) in enumerate(CLAIMS):
            cs = [next((c for c in data["claims"][str(b)] if c["claim"] == name and c["group"] == g), None) for b in bs]
            x = np.array(bs, float) * (1 + 0.03 * (i - (len(CLAIMS) - 1) / 2))
            for xi, c in zip(x, cs):
                if c is None:
                    continue
                colour = f"C{i + 3}"
                ax.errorbar([xi], [c["mean_diff"]], yerr=[[c["mean_diff"] - c["ci95_frames"][0]], [c["ci95_frames"][1] - c["mean_diff"]]],
                            fmt="o", color=colour, capsize=3, label=name if xi == x[0] else None)
                ax.errorbar([xi], [c["mean_diff"]], yerr=[[c["mean_diff"] - c["ci95_sequences"][0]],
                                                          [c["ci95_sequences"][1] - c["mean_diff"]]], fmt="none",
                            ecolor=colour, alpha=0.35, elinewidth=6)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xscale("log")
        ax.set_xticks(bs, [str(b) for b in bs])
        ax.set_xticks([], minor=True)  # a log axis labels its minor ticks (3x10^2, ...) over the budgets' own
        ax.set_xlabel("training steps (Monodepth2, NormDepth)")
        ax.set_ylabel("A - B, Abs Rel")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8, loc="best")
    axes[1, 0].legend(fontsize=8, loc="best")
    fig.suptitle("Learning curve: below 0 in the bottom row, A has the lower Abs Rel (bars: 95 % over frames and seeds; "
                 "wide pale bars: over sequences and seeds)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(out: Path, records: dict, bootstrap: int | None = None) -> str:
    """OUT/learning_curve.{json,md,png} from the per-frame records; the Markdown."""
    n_boot = records["info"]["bootstrap"] if bootstrap is None else bootstrap
    data, md = report(records, n_boot)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "learning_curve.json", json.dumps(data, indent=2, default=str))
    atomic_write_text(out / "learning_curve.md", md + "\n")
    plot(data, out / "learning_curve.png")
    return md


def main(out: Path = Path("benchmarks/results"), work: Path = Path("out/enface_vs_barrel"), budgets: tuple[int, ...] = BUDGETS,
         seeds: int = 3, threads: int = 2, bootstrap: int = 5000, only_seeds: tuple[int, ...] = (),
         report_from: Path | None = None, full: bool = False, size: evb.Size = evb.SMALL) -> None:
    """Train, predict and score Table 1's main rows at every budget and seed; write OUT/learning_curve_frames.json and
    OUT/learning_curve.{json,md,png}.

    Args:
        out: Folder for the report (relative to the current folder).
        work: Table 1's work folder (relative to the current folder): its data, and the curve's runs under seed<k>/curve/.
        budgets: Training steps of Monodepth2 and NormDepth at which the rows are scored.
        seeds: Training seeds (0, 1, ...).
        threads: torch CPU threads.
        bootstrap: Bootstrap replicates of each interval.
        only_seeds: Run only these seeds: each adds its scores to OUT/learning_curve_frames.json, so one process per
            seed runs seeds in parallel (each with --threads 1), or one machine after another with the file committed
            between (a seed whose rows at every budget the file holds is not run again); the run that completes the
            seeds writes the report.
        report_from: Rebuild the report from this per-frame file (OUT/learning_curve_frames.json of a run) alone, into OUT.
        full: Table 1's GPU size (its --full; replaces --size): give budgets around its 20000 steps.
        size: Table 1's size (its --size); the budgets replace only its steps.
    """
    if report_from is not None:
        print(write_report(out, evb.read_frame_records(report_from), bootstrap=None))
        return
    if seeds < 1:
        raise ValueError(f"seeds: expected >= 1, got {seeds}")
    if not budgets or any(isinstance(b, bool) or int(b) != b or b < 1 for b in budgets) or len(set(budgets)) != len(budgets):
        raise ValueError(f"budgets: expected distinct step counts >= 1, got {list(budgets)}")
    if any(k < 0 or k >= seeds for k in only_seeds):
        raise ValueError(f"only_seeds: expected seeds in 0..{seeds - 1}, got {list(only_seeds)}")
    budgets = tuple(sorted(budgets))
    size = evb.FULL if full else size
    done = seeds_done(out / FRAMES_FILE, size, full, budgets)
    torch.set_num_threads(threads)
    revision = git_revision()  # the code this process runs, read before it runs for hours
    t0 = time.perf_counter()
    data = work / "data"
    run = [k for k in (sorted(set(only_seeds)) or range(seeds))]
    sim_info = build(data, size.sim, progress=True) if any(k not in done for k in run) else None
    go = training_to_go(work, size, [k for k in run if k not in done], budgets)
    print(f"learning curve: to train {go['monodepth2']} Monodepth2, {go['normdepth']} NormDepth and {go['nr']} NR steps and to "
          f"run {go['evaluations']} evaluations: about {expected_minutes(go):.0f} min with 2 cores to itself (at "
          f"{SECONDS_PER_STEP['monodepth2']} / {SECONDS_PER_STEP['normdepth']} / {SECONDS_PER_STEP['nr']} s per step, an AMD EPYC "
          "with AVX2 only); a run cut short continues where it stopped with the same command", file=sys.stderr)
    frames_file = out / FRAMES_FILE
    for k in run:
        if k in done:
            print(f"seed {k}: its scores at budgets {list(budgets)} are in {frames_file} (kept)", file=sys.stderr)
            continue
        t1 = time.perf_counter()
        res, notes = run_seed(work, data, size, budgets, threads, k)
        table1 = evb.nd_config("normdepth", data, work / f"seed{k}" / "train" / "normdepth", size, threads, k)
        info = {"size": dataclasses.asdict(size), "full": full, "table1_steps": size.nd_steps, "lr_decay_at": table1.lr_decay_at,
                "lr_gamma": table1.lr_gamma, "nr_steps": {str(b): list(nr_steps_at(b, size)) for b in budgets}, "seeds": seeds,
                "threads": threads, "bootstrap": bootstrap, "simset": sim_info, "out": str(out),
                "same_as_table1": {str(k): notes["same_as_table1"]} if notes["same_as_table1"] else {},
                "seconds": {str(k): notes["seconds"]}, "total_s": time.perf_counter() - t0,
                "machine": {**machine.describe(), "cuda": torch.cuda.is_available()},
                "runs": {str(k): {"machine": {**machine.describe(), "cuda": torch.cuda.is_available()}, "threads": threads,
                                  "precision": evb.training_precision(work / f"seed{k}" / "curve"), "git": revision,
                                  "minutes": (time.perf_counter() - t1) / 60}}}
        rec = curve_records([res], budgets, json.loads(json.dumps(info, default=str)), seeds=[k])
        evb.merge_frame_records(frames_file, rec)
        print(f"seed {k}: scores added to {frames_file}", file=sys.stderr)
    if evb.missing_seeds(frames_file, seeds):
        return
    print(write_report(out, evb.read_frame_records(frames_file)))


if __name__ == "__main__":
    tyro.cli(main)
