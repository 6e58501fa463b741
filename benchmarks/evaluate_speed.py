"""How long ``colonorm evaluate`` takes, end to end and per stage, on a small fixed evaluation; old code beside new.

The evaluation is ``benchmarks/evaluation_page.py``'s: three rendered sequences (barrel, en face, transition;
8 frames at 160x128) and two "methods" made from their ground-truth depth with 5 % and 15 % seeded log-normal
noise, evaluated with the default settings (3 depth figures per sequence, mesh pictures, coverage). Each timed
run is a fresh process running ``colonorm evaluate`` into an empty folder; its stages (depth metrics, fusion,
Chamfer, coverage, figures, mesh files, report) are timed by wrapping the functions ``colonorm.evaluate``
calls. With ``--trees A B``, the runs alternate between the code of each source tree (``PYTHONPATH`` set to
it), and their results.json and table1.md are compared number for number.

    python benchmarks/evaluate_speed.py --out benchmarks/results [--work out/evaluate_speed] [--repeats 3] \\
        [--trees /path/to/old/tree .]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

STAGES = ("depth", "fusion", "chamfer", "coverage", "figures", "meshes", "report")
"""Stages of an evaluation, each the time spent in the functions :data:`STAGE_FUNCTIONS` names."""
STAGE_FUNCTIONS = {"depth": ("depth_metrics",), "fusion": ("fuse",), "chamfer": ("align_and_chamfer",),
                   "coverage": ("coverage",), "figures": ("_figure",), "meshes": ("write_ply", "_load_mesh"),
                   "report": ("_report", "markdown", "report_html")}
"""The names in ``colonorm.evaluate`` whose calls are timed, per stage."""
VOLATILE = ("time_s", "git_revision", "command", "integrate_s_total", "extract_s", "platform", "versions",
            "prediction_dir", "sequence_dir", "predictions", "data_root", "path")
"""Keys of results.json that are timings or paths, not scores (left out when two runs' numbers are compared)."""


def make_data(work: Path) -> tuple[Path, tuple[Path, Path]]:
    """The data root (with folds.json) and the two prediction folders (rendered once, then reused)."""
    from evaluation_page import make_data as render

    marker = work / "data.done"
    if marker.is_file():
        info = json.loads(marker.read_text())
        return Path(info["data"]), tuple(Path(p) for p in info["predictions"])
    data, preds = render(work)
    marker.write_text(json.dumps({"data": str(data), "predictions": [str(p) for p in preds]}))
    return data, preds


def child(out: Path, timings: Path, argv: list[str]) -> None:
    """In a fresh process: ``colonorm evaluate ARGV`` with its stages timed; the timings as JSON in ``timings``."""
    t_process = float(os.environ.get("EVALUATE_SPEED_T0", time.time()))
    t0 = time.perf_counter()
    import colonorm.evaluate as ev
    from colonorm.cli import main as cli

    spent = {s: 0.0 for s in STAGES}
    depth = [0]

    def timed(stage, fn):
        def wrapper(*a, **k):
            depth[0] += 1
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                depth[0] -= 1
                if depth[0] == 0:  # a stage called inside another is counted once, in the outer one
                    spent[stage] += time.perf_counter() - t
        return wrapper

    for stage, names in STAGE_FUNCTIONS.items():
        for name in names:
            setattr(ev, name, timed(stage, getattr(ev, name)))
    t_import = time.perf_counter() - t0
    t1 = time.perf_counter()
    cli(["evaluate", *argv])
    t_eval = time.perf_counter() - t1
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    timings.write_text(json.dumps({"process_s": time.time() - t_process, "import_s": t_import, "evaluate_s": t_eval,
                                   "cpu_s": ru.ru_utime + ru.ru_stime,
                                   "stages_s": spent, "other_s": t_eval - sum(spent.values())}))


def scores(path: Path):
    """results.json without :data:`VOLATILE` keys."""
    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in VOLATILE}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x

    return strip(json.loads(path.read_text()))


def table(path: Path) -> list[str]:
    """table1.md without its provenance line (the git revision of the code that wrote it)."""
    return [line for line in path.read_text().splitlines() if not line.startswith("- git revision")]


def pictures(folder: Path) -> dict:
    """Every PNG under ``folder``/figures, by name: its bytes."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted((folder / "figures").rglob("*.png"))}


def run_once(tree: Path, data: Path, preds, out: Path, timings: Path) -> dict:
    """One timed evaluation with the code of ``tree``, in a fresh process; its timings."""
    env = {**os.environ, "PYTHONPATH": str(tree), "EVALUATE_SPEED_T0": repr(time.time())}
    argv = [str(data), "--folds", str(data / "folds.json"), "--predictions", *map(str, preds), "--out", str(out),
            "--names", "5 % noise", "15 % noise", "--no-progress"]
    subprocess.run([sys.executable, __file__, "--child", str(out), str(timings), *argv], env=env, check=True)
    return json.loads(timings.read_text())


def touch_and_rerun(trees, names, data: Path, preds, work: Path) -> dict:
    """A rerun of the last tree's evaluation into its own folder after what a resumed render does to the ground truth:
    every file touched and meta.json rewritten with another git revision (its scored content unchanged). A cache
    keyed by content reads every result back; one keyed by times scores everything again. Seconds, by name."""
    i, n, tree = len(trees) - 1, names[-1], trees[-1]
    for q in data.iterdir():
        if q.is_dir():
            meta = json.loads((q / "meta.json").read_text())
            (q / "meta.json").write_text(json.dumps({**meta, "git_revision": f"rerun-{time.time_ns()}"}, indent=2))
            for f in q.iterdir():
                os.utime(f)
    t = run_once(tree, data, preds, work / f"eval_{i}", work / f"timings_rerun_{i}.json")["evaluate_s"]
    print(f"{n}: rerun on touched ground truth {t:.1f} s", file=sys.stderr)
    return {n: t}


def median(v):
    v = sorted(v)
    return v[len(v) // 2] if len(v) % 2 else 0.5 * (v[len(v) // 2 - 1] + v[len(v) // 2])


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def main(out: Path = Path("benchmarks/results"), work: Path = Path("out/evaluate_speed"), repeats: int = 3,
         trees: tuple[Path, ...] = (Path("."),), names: tuple[str, ...] = (), rerun_touched: bool = True) -> None:
    """Time ``colonorm evaluate`` on the fixed evaluation ``repeats`` times per source tree (alternating); write
    OUT/evaluate_speed.{json,md}.

    Args:
        out: Folder for the report.
        work: Folder for the data, predictions and evaluations (this script's own; the data is reused).
        repeats: Timed runs per tree (medians are reported).
        trees: Source trees to time (each one's colonorm is imported via PYTHONPATH); the first is the baseline.
        names: A label per tree (default: the paths).
        rerun_touched: Then rerun the last tree's evaluation on its cache after touching the ground truth (:func:`touch_and_rerun`).
    """
    import shutil

    from machine import describe, one_line

    trees = tuple(Path(t).resolve() for t in trees)
    names = tuple(names) if names else tuple(str(t) for t in trees)
    if len(names) != len(trees):
        raise SystemExit(f"names: expected one per tree ({len(trees)}), got {len(names)}")
    data, preds = make_data(work)
    runs = {n: [] for n in names}
    load_before = load()
    for r in range(repeats):
        for n, tree in zip(names, trees):
            ev = work / f"eval_{names.index(n)}"
            shutil.rmtree(ev, ignore_errors=True)  # the work folder is this script's own
            t = run_once(tree, data, preds, ev, work / f"timings_{names.index(n)}.json")
            t["load"] = load()
            runs[n].append(t)
            print(f"{n} run {r}: evaluate {t['evaluate_s']:.1f} s, process {t['process_s']:.1f} s, load {t['load']}",
                  file=sys.stderr)
    rerun = touch_and_rerun(trees, names, data, preds, work) if rerun_touched else {}
    same = {}
    base = work / "eval_0"
    for i, n in enumerate(names[1:], 1):
        other = work / f"eval_{i}"
        same[n] = {"results_json": scores(base / "results.json") == scores(other / "results.json"),
                   "table1_md": table(base / "table1.md") == table(other / "table1.md"),
                   "pictures": pictures(base) == pictures(other)}
    summary = {n: {"evaluate_s": median([t["evaluate_s"] for t in v]), "process_s": median([t["process_s"] for t in v]),
                   "cpu_s": median([t["cpu_s"] for t in v]),
                   "stages_s": {s: median([t["stages_s"][s] for t in v]) for s in STAGES},
                   "other_s": median([t["other_s"] for t in v])} for n, v in runs.items()}
    m = describe()
    report = {"machine": m, "machine_line": one_line(m), "load_before": load_before, "load_after": load(), "repeats": repeats,
              "trees": dict(zip(names, map(str, trees))), "runs": runs, "median": summary, "identical_scores": same,
              "rerun_touched_s": rerun,
              "evaluation": "3 sequences (barrel, en face, transition) x 8 frames at 160x128, 2 methods, default settings"}
    out.mkdir(parents=True, exist_ok=True)
    (out / "evaluate_speed.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "evaluate_speed.md").write_text(markdown(report) + "\n")
    print(markdown(report))


def markdown(report: dict) -> str:
    names = list(report["median"])
    head = "| stage | " + " | ".join(names) + (" | ratio |" if len(names) > 1 else " |")
    md = ["# colonorm evaluate: time end to end and per stage", "",
          f"{report['evaluation']}. Machine: {report['machine_line']}; load average {report['load_before']} before, "
          f"{report['load_after']} after. Medians of {report['repeats']} runs per tree, the trees alternating. Stages are "
          "wall time in the functions named in STAGE_FUNCTIONS (pictures drawn in the background show as the time to "
          "hand them off; the wait for the last ones is in 'other').", "",
          head, "|---" * (len(names) + 1 + (len(names) > 1)) + "|"]
    rows = [("process (import + evaluate + exit)", "process_s"), ("evaluate()", "evaluate_s"), ("CPU time of the process", "cpu_s")]
    rows += [(s, ("stages_s", s)) for s in STAGES] + [("other (reading, depth I/O, writing)", "other_s")]
    for label, key in rows:
        vals = [report["median"][n][key] if isinstance(key, str) else report["median"][n][key[0]][key[1]] for n in names]
        ratio = f" | {vals[0] / vals[-1]:.1f}x |" if len(names) > 1 and vals[-1] > 0 else (" | - |" if len(names) > 1 else "")
        md.append(f"| {label} | " + " | ".join(f"{v:.2f} s" for v in vals) + (ratio or " |"))
    if report.get("rerun_touched_s"):
        md += ["", "Rerun into the same folder after every ground-truth file was touched and meta.json rewritten with "
               "another git revision (what a resumed render does): " + ", ".join(
                   f"{n} {v:.1f} s" for n, v in report["rerun_touched_s"].items()) + "."]
    for n, s in report["identical_scores"].items():
        md += ["", f"Scores of {n} vs {names[0]}: results.json numbers identical: {s['results_json']}; "
               f"table1.md identical: {s['table1_md']}; pictures byte for byte identical: {s['pictures']}."]
    return "\n".join(md)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        child(Path(sys.argv[2]), Path(sys.argv[3]), sys.argv[4:])
    else:
        import tyro

        tyro.cli(main)
