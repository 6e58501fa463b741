"""colonorm evaluate's report.html: the page holds table1.md's tables (per-sequence rows among them) and the
paired comparisons, and a real headless browser (Debian's chromium) loads it without an error and draws it.

Oracles: table1.md itself (each of its table cells is a cell of the page); hand-computed paired differences
(every frame of A better by 0.05 -> mean -0.05, verdict "A better"); the browser's DOM after the scripts ran
(no error recorded by the page's error hook, the tables present) and its screenshot (not a blank page).
"""

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import tifffile

from colonorm.data import encode_depth
from colonorm.html_report import markdown_to_html, pairwise, report_html

from tests.colonorm.test_evaluate import SETTINGS, H, N, W, Z, write_sequence


def test_markdown_tables_headings_and_bold_become_html():
    out = markdown_to_html(["# Table 1", "", "| Method | Abs Rel |", "|---|---|", "| a | **0.1** |", "", "some `code` text"])
    assert "<h2>Table 1</h2>" in out
    assert "<th>Method</th><th>Abs Rel</th>" in out and "<td>a</td><td><strong>0.1</strong></td>" in out
    assert "<p>some <code>code</code> text</p>" in out and "---" not in out


def _results(values: dict) -> dict:
    """A results.json with ``{method: {sequence: [Abs Rel per frame]}}``."""
    return {"methods": {m: {"sequences": {q: {"frames": [{"frame": i, "depth": {"abs_rel": x, "rmse_mm": 1.0}} for i, x in enumerate(v)]}
                                          for q, v in seqs.items()}} for m, seqs in values.items()}}


def test_pairwise_differences_are_the_hand_computed_ones():
    res = _results({"A": {"s1": [0.10, 0.20], "s2": [0.30]}, "B": {"s1": [0.15, 0.25], "s2": [0.35]},
                    "C": {"s1": [0.10, 0.30], "s2": [0.20]}})
    rows = {(r["a"], r["b"]): r for r in pairwise(res, n_boot=500)}
    ab = rows[("A", "B")]
    assert ab["mean_diff"] == pytest.approx(-0.05) and ab["ci95"] == pytest.approx([-0.05, -0.05]) and ab["verdict"] == "A better"
    assert ab["frames"] == 3 and ab["sequences"] == 2
    ac = rows[("A", "C")]  # differences 0, -0.1, +0.1: resampling the two sequences gives intervals on both sides of 0
    assert ac["mean_diff"] == pytest.approx(0.0) and ac["verdict"] == "not resolved"


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    from colonorm.evaluate import evaluate

    root = tmp_path_factory.mktemp("html")
    write_sequence(root / "data" / "plane")
    for name, scale in (("good", 1 / 3), ("noisy", 1.0)):
        pred = root / name / "plane"
        pred.mkdir(parents=True)
        rng = np.random.default_rng(0)
        for i in range(N):
            d = np.full((H, W), Z * scale, np.float32) * (1 + (0.05 * rng.standard_normal((H, W)) if name == "noisy" else 0))
            tifffile.imwrite(pred / f"{i:04d}_depth.tiff", encode_depth(d.astype(np.float32)))
    folds = {"format": "colonorm-folds", "seed": 0, "test_per_fold": 1, "sequences": ["plane"],
             "folds": [{"fold": 0, "train": [], "test": ["plane"]}]}
    (root / "folds.json").write_text(json.dumps(folds))
    evaluate(root / "data", root / "folds.json", (root / "good", root / "noisy"), root / "out", settings=SETTINGS, progress=False,
             figures=True, figure_frames=1)
    return root / "out"


def test_evaluate_writes_the_page_with_every_cell_of_table1(evaluation):
    text = (evaluation / "report.html").read_text()
    assert text == report_html(evaluation)  # the page is a function of the folder
    table = (evaluation / "table1.md").read_text()
    cells = {c.strip() for line in table.splitlines() if line.startswith("|") and "---" not in line for c in line.strip("|").split("|")}
    page_cells = {re.sub(r"<[^>]+>", "", c).strip() for c in re.findall(r"<t[dh]>(.*?)</t[dh]>", text)}
    missing = {re.sub(r"\*\*|`", "", c) for c in cells} - page_cells
    assert not missing, missing
    assert "<h3>Per sequence</h3>" in text and "good better" in text and "id='view'" in text


def test_the_console_check_sees_a_console_error(tmp_path):
    """Oracle: a page that writes console.error, loaded the way the test below loads the report: the check fails on it."""
    exe = _chromium()
    page = tmp_path / "noisy.html"
    page.write_text("<html><body><script>console.error('boom')</script></body></html>")
    r = subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp_path / 'profile'}",
                        "--enable-logging=stderr", "--v=0", "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
    assert any(":CONSOLE" in line and "boom" in line for line in r.stderr.splitlines()), r.stderr[-2000:]


def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    assert exe, "Debian's chromium is needed for the browser test (make test installs it: apt-get install chromium)"
    return exe


def test_a_headless_browser_loads_the_page_without_errors_and_draws_it(evaluation, tmp_path):
    exe = _chromium()
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--allow-file-access-from-files", "--window-size=1200,1600", "--virtual-time-budget=3000",
             f"--user-data-dir={tmp_path / 'profile'}"]
    url = (evaluation / "report.html").resolve().as_uri()
    # --enable-logging=stderr: chromium writes every console message of the page (error, warning or log) as a
    # ":CONSOLE" line; the page must write none, and must record no script error or failed load (data-errors)
    dom = subprocess.run([exe, *flags, "--enable-logging=stderr", "--v=0", "--dump-dom", url], capture_output=True, text=True,
                         timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    # except the GL driver's performance notes of the software rasteriser (SwiftShader reads the canvas back to
    # composite it headless: "GPU stall due to ReadPixels"); they are not the page's (it never reads pixels)
    console = [line for line in dom.stderr.splitlines() if ":CONSOLE" in line and "GL Driver Message (OpenGL, Performance" not in line]
    assert not console, console
    head = dom.stdout[:dom.stdout.find(">") + 1]
    assert "data-errors" not in head, head
    assert "<table" in dom.stdout and "Per sequence" in dom.stdout
    shot = tmp_path / "page.png"
    r = subprocess.run([exe, *flags, f"--screenshot={shot}", url], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and shot.is_file(), r.stderr[-2000:]
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[0] > 100
    dark = (img.mean(axis=2) < 128).mean()
    assert 0.005 < dark < 0.6, f"the screenshot looks blank or broken ({dark:.3f} of its pixels are dark)"
