"""Wall time of every ``--help`` of ``colonorm`` and ``simlab``, two trees side by side in one run.

Each command line runs as ``python -c "from TOOL.cli import main; main()" ARGS --help`` in a fresh
interpreter (a subprocess, output to a pipe) with ``PYTHONPATH`` pointing at one tree: ``--base`` (e.g.
another checkout) and this one; the rounds alternate which tree goes first, and each reports the median
of its runs. A refused command line (an unknown flag) is timed alike. Writes OUT/cli_speed.{json,md}.

    python benchmarks/cli_speed.py --base /work/main --out benchmarks/results [--runs 5]
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import tyro

from colonorm.files import atomic_write_text

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import describe, one_line  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = [("colonorm",), *(("colonorm", c) for c in ("folds", "inspect", "train-nd", "train-nr", "predict", "predict-nr",
                                                        "evaluate", "view")),
            ("simlab",), ("simlab", "render"), ("simlab", "render", "barrel"), ("simlab", "calibrate"), ("simlab", "dataset")]
REFUSED = [("colonorm", "predict", "--no-such-flag"), ("colonorm", "train-nd", "--steps", "many"), ("simlab", "render", "barrel", "--spp", "x")]


def wall(tree: Path, argv: tuple[str, ...]) -> float:
    """Seconds from start to exit of ``TOOL ARGS`` run from ``tree`` (its exit status must be 0 or 2)."""
    tool, *args = argv
    t = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", f"from {tool}.cli import main; main()", *args], cwd=tree, capture_output=True,
                         env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(tree), "COLUMNS": "80", "HOME": str(Path.home())})
    dt = time.perf_counter() - t
    if res.returncode not in (0, 2):
        raise RuntimeError(f"{tree}: {' '.join(argv)} exited {res.returncode}: {res.stderr.decode()[-500:]}")
    return dt


def write(out: Path, trees: dict, times: dict, rounds: int) -> dict:
    """Medians and ratios of ``times`` (tree -> command line -> seconds) into OUT/cli_speed.{json,md}; the report."""
    med = {k: {c: statistics.median(v) for c, v in times[k].items() if v} for k in trees}
    report = {"machine": describe(), "python": sys.version.split()[0], "runs": rounds, "trees": {k: str(v) for k, v in trees.items()},
              "median_s": med, "times_s": times, "worst_head_s": max(med["head"].values()),
              "ratio_base_over_head": {c: med["base"][c] / med["head"][c] for c in med["head"] if c in med["base"]}}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "cli_speed.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(out / "cli_speed.md", "\n".join(markdown(report)) + "\n")
    return report


def markdown(report: dict) -> list[str]:
    """The Markdown table of a report."""
    med, ratio = report["median_s"], report["ratio_base_over_head"]
    md = ["# Command-line help, wall time", "", f"Machine: {one_line(report['machine'])}; median of {report['runs']} runs each, "
          "a fresh interpreter per run, the two trees alternating.", "",
          "| command line | base (s) | this tree (s) | base / this |", "|---|---|---|---|"]
    for c in med["head"]:
        base, times = (f"{med['base'][c]:.2f}", f"{ratio[c]:.1f}x") if c in ratio else ("-", "-")
        md.append(f"| `{c}` | {base} | {med['head'][c]:.2f} | {times} |")
    return md + ["", f"Slowest here: {report['worst_head_s']:.2f} s."]


def main(base: Path, out: Path = ROOT / "benchmarks" / "results", runs: int = 5, base_cases: tuple[str, ...] = ()) -> dict:
    """Time each command line ``runs`` times in each tree (alternating); write the medians and ratios.

    Args:
        base: The tree to compare against (a checkout of another revision; its own code is imported).
        out: Output folder of cli_speed.json and cli_speed.md.
        runs: Runs per command line and tree (the median counts).
        base_cases: Time only these command lines (e.g. "colonorm --help") in the base tree too (default: all).
    """
    trees = {"base": Path(base).resolve(), "head": ROOT}
    cases = [(*c, "--help") for c in COMMANDS] + REFUSED
    times = {k: {" ".join(c): [] for c in cases} for k in trees}
    for r in range(runs):
        order = ("base", "head") if r % 2 == 0 else ("head", "base")
        for c in cases:
            for k in order:
                if k == "head" or not base_cases or " ".join(c) in base_cases:
                    times[k][" ".join(c)].append(wall(trees[k], c))
        report = write(out, trees, times, r + 1)  # after every round: a cut-short run keeps what it measured
    print("\n".join(markdown(report)))
    return report


if __name__ == "__main__":
    tyro.cli(main)
