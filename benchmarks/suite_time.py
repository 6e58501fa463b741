"""The default test suite's wall time, this tree against a base revision, side by side in one run.

Each round runs ``pytest -q`` (the README's ``make test``) once on a clean export of ``--base`` and once
on a clean export of HEAD (``git archive``: committed files only), alternating which goes first, with
this checkout's virtual environment; medians over rounds and their ratio are reported. Both must pass
for their time to count. Writes OUT/suite_time.{json,md}.

    python benchmarks/suite_time.py --base 31f2614 --out benchmarks/results [--rounds 1]
"""

from __future__ import annotations

import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import tyro

from colonorm.files import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]


def export(rev: str, dest: Path) -> str:
    """The tree of ``rev`` written to ``dest``; its full commit hash."""
    full = subprocess.run(["git", "-C", str(ROOT), "rev-parse", rev], capture_output=True, text=True, check=True).stdout.strip()
    dest.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", full], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return full


def run_suite(tree: Path) -> dict:
    """``pytest -q`` in ``tree`` (its own sources first on the path): wall seconds and the summary line."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"], cwd=tree, env=env,
                          capture_output=True, text=True)
    seconds = time.perf_counter() - t
    lines = [x for x in proc.stdout.splitlines() if re.search(r"\d+ (passed|failed|error)", x)]
    failed = [x for x in proc.stdout.splitlines() if x.startswith(("FAILED ", "ERROR "))]
    return {"seconds": round(seconds, 1), "returncode": proc.returncode, "summary": lines[-1] if lines else proc.stdout[-300:],
            "failed": failed, "output_tail": proc.stdout[-6000:] if proc.returncode else ""}


def main(base: str, out: Path = Path("benchmarks/results"), rounds: int = 1, head: str = "HEAD") -> None:
    """Time the default suite of ``head`` against ``base``.

    Args:
        base: The revision to compare against.
        out: Output folder of suite_time.json and suite_time.md.
        rounds: Rounds (each runs both suites, alternating the order).
        head: The revision timed against base.
    """
    runs: dict[str, list[dict]] = {"base": [], "head": []}
    with tempfile.TemporaryDirectory() as tmp:
        revs = {"base": export(base, Path(tmp) / "base"), "head": export(head, Path(tmp) / "head")}
        for r in range(rounds):
            for name in (("base", "head") if r % 2 == 0 else ("head", "base")):
                res = run_suite(Path(tmp) / name)
                print(f"round {r + 1} {name}: {res['seconds']} s, {res['summary']}", *res["failed"], sep="\n  ", file=sys.stderr)
                runs[name].append(res)
    ok = all(x["returncode"] == 0 for v in runs.values() for x in v)
    med = {k: statistics.median(x["seconds"] for x in v) for k, v in runs.items()}
    report = {"revisions": revs, "rounds": rounds, "runs": runs, "median_s": med, "ratio_head_over_base": med["head"] / med["base"],
              "all_passed": ok, "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()}}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "suite_time.json", json.dumps(report, indent=2) + "\n")
    md = ["# Default test suite, wall time", "",
          f"`python benchmarks/suite_time.py --base {base} --rounds {rounds}` on {platform.platform()}, {os.cpu_count()} CPUs.", "",
          "| tree | revision | median s | result |", "|---|---|---|---|"]
    md += [f"| {k} | {revs[k][:10]} | {med[k]:.0f} | {runs[k][-1]['summary']} |" for k in ("base", "head")]
    md += ["", f"head / base: {report['ratio_head_over_base']:.2f}" + ("" if ok else " (a suite failed: the times do not count)")]
    atomic_write_text(out / "suite_time.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    tyro.cli(main)
