"""The pictures README.md and BENCHMARKS.md show exist, and the metric numbers of their captions are the
results' own.

A caption is the picture's alt text and the paragraph just above it. Every "Abs Rel X", "RMSE X" or
"Chamfer X" in a caption must be listed in ``CAPTIONS`` with the results JSON the picture was made from and
the value there; a number that is not listed fails the test (so a new caption is checked too).

Oracles: the committed results JSON files (``benchmarks/results/*.json``), read independently of the
benchmark scripts that wrote the pictures.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
DOCS = ("README.md", "BENCHMARKS.md")
IMAGE = re.compile(r"!\[([^\]]*)\]\(([^)\s]+\.png)\)")
METRIC = re.compile(r"(Abs Rel|RMSE|Chamfer)\s+(\d+\.\d+)")


def _enface(seed_index=None, std=False):
    def value(doc):
        v = np.asarray(doc["table"]["NormDepth"]["abs_rel_enface"], dtype=np.float64)
        if std:
            return float(np.std(v, ddof=1))
        return float(v[seed_index]) if seed_index is not None else float(v.mean())
    return value


CAPTIONS = {
    # picture -> [(the caption's text, results JSON, the value there, decimals shown)]
    "benchmarks/results/enface_vs_barrel_NormDepth_enface_s104_0000_depth.png": [
        ("Abs Rel 0.179", "benchmarks/results/enface_vs_barrel.json", _enface(0), 3),  # the picture is seed 0's
        ("0.178 +- 0.063", "benchmarks/results/enface_vs_barrel.json", _enface(), 3),
        ("0.178 +- 0.063", "benchmarks/results/enface_vs_barrel.json", _enface(std=True), 3),
        ("500 training steps", "benchmarks/results/enface_vs_barrel.json", lambda d: d["size"]["nd_steps"], 0),
    ],
}


def captions() -> list[tuple[str, str, str]]:
    """(document, picture path, caption text) of every picture the documents link."""
    found = []
    for doc in DOCS:
        text = (ROOT / doc).read_text()
        for m in IMAGE.finditer(text):
            above = text[:m.start()].rstrip().rsplit("\n\n", 1)[-1]
            found.append((doc, m.group(2), m.group(1) + "\n" + above))
    return found


def test_every_linked_picture_exists():
    links = captions()
    assert len(links) >= 10  # the documents' pictures are found at all
    missing = [f"{doc}: {path}" for doc, path, _ in links if not (ROOT / path).is_file()]
    assert not missing, missing


def test_caption_numbers_are_the_results_numbers():
    for picture, rows in CAPTIONS.items():
        caption = "\n".join(c for _, p, c in captions() if p == picture)
        assert caption, f"{picture}: no document shows it"
        for phrase, json_path, value, decimals in rows:
            flat = " ".join(caption.split())
            assert phrase in flat, f"{picture}: the caption does not say {phrase!r}"
            want = value(json.loads((ROOT / json_path).read_text()))
            numbers = [float(x) for x in re.findall(r"\d+\.\d+|\d+", phrase)]
            assert any(round(want, decimals) == n for n in numbers), f"{picture}: {phrase!r} but {json_path} says {want}"


def test_every_metric_in_a_caption_is_checked():
    listed = {(p, phrase) for p, rows in CAPTIONS.items() for phrase, *_ in rows}
    unchecked = []
    for doc, picture, caption in captions():
        for m in METRIC.finditer(" ".join(caption.split())):
            if not any(p == picture and m.group(0) in phrase for p, phrase in listed):
                unchecked.append(f"{doc}: {picture}: {m.group(0)!r}")
    assert not unchecked, unchecked
