"""Rendering a list of sequences in a pool of processes (benchmarks/render_pool.py) gives the bytes of rendering
them here, and the atlas's part (c) renders only what a missing score needs (benchmarks/assumptions.py).

Oracles: the same configs rendered in this process, one after the other (every file's SHA-256, the manifest and
meta.json's timings aside); for the atlas, a score file holding every score but one, so that exactly that one
score's render is asked for.
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import hashlib
import sys
from pathlib import Path

import pytest

from simlab.config import apply_overrides, load_preset
from simlab.sequence import render_sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import assumptions as A  # noqa: E402
import render_pool  # noqa: E402

VARYING = {"meta.json", "manifest.jsonl", ".colonorm.lock"}  # timings, write times and the process that wrote


def _tiny(seed: int):
    return apply_overrides(load_preset("barrel"), frames=2, resolution=(64, 48), spp=4, seed=seed)


def _hashes(folder: Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name not in VARYING}


def test_a_pool_renders_the_bytes_of_this_process(tmp_path):
    cfgs = [_tiny(1), _tiny(2)]
    for i, cfg in enumerate(cfgs):
        render_sequence(cfg, tmp_path / "here" / str(i), progress=False)
    render_pool.render_many([(cfg, tmp_path / "pool" / str(i)) for i, cfg in enumerate(cfgs)], workers=2)
    for i in range(2):
        here, pool = _hashes(tmp_path / "here" / str(i)), _hashes(tmp_path / "pool" / str(i))
        assert len(here) > 5 and here == pool
    assert _hashes(tmp_path / "here" / "0") != _hashes(tmp_path / "here" / "1")  # two colons, not one twice


def test_bad_workers_are_refused():
    with pytest.raises(ValueError, match="workers"):
        render_pool.render_many([(_tiny(1), Path("unused"))], workers=0)


def test_part_c_renders_only_what_a_missing_score_needs(tmp_path, monkeypatch):
    """Oracle: a score file holding every score but one, each score a distinct number, and the tables that
    ``nuisance_table`` makes of those numbers nested by hand (level, seed, sequence)."""
    nu = A.Nuisance("toy", "nothing", (A.level("none"), A.level("mu 4", light={"mu": 4.0}), A.level("mu 8", light={"mu": 8.0})))
    names = ["barrel_s1", "enface_s1"]
    configs = {"barrel_s1": load_preset("barrel"), "enface_s1": load_preset("enface")}
    monkeypatch.setattr(A, "_test_split", lambda data, which="test": names)
    monkeypatch.setattr(A, "_configs", lambda data, ns: configs)
    asked, scored = [], []
    monkeypatch.setattr(A, "render_many", lambda jobs, workers, desc="": asked.extend(jobs))
    monkeypatch.setattr(A, "render_level", lambda cfg, renders, name: renders / A.config_key(cfg) / name)

    def value(j, seed, q, m):
        return 0.1 + 0.01 * j + 0.001 * seed + 0.0001 * names.index(q) + 0.00001 * A.METHODS.index(m)

    def scores(j, seed, q):
        return {m: {"0": value(j, seed, q, m), "2": value(j, seed, q, m) / 2} for m in A.METHODS}

    missing = (2, 1, "enface_s1")

    def fake_score(folder, predict, frame_step, reading=None):
        scored.append(folder)
        return scores(*missing)

    monkeypatch.setattr(A, "score_folder", fake_score)
    store = A.FrameScores(tmp_path / "frames.json")
    for j, lv in enumerate(nu.levels):
        for seed in range(2):
            for q in names:
                if (j, seed, q) != missing:
                    cfg = A.apply_level(configs[q], lv)
                    store.entries[store.key("c", nu, lv, f"seed{seed}", q, 2)] = {
                        "scores": scores(j, seed, q), "config": A.config_key(cfg), "git": "x"}
    tables = A.run_test_part([nu], tmp_path / "data", tmp_path / "atlas", lambda seed: None, 2, 2, 50, store, workers=2)
    want = tmp_path / "atlas" / "renders" / A.config_key(A.apply_level(configs["enface_s1"], nu.levels[2])) / "enface_s1"
    assert [folder for _, folder in asked] == [want] and scored == [want]
    by_hand = [[{q: scores(j, seed, q) for q in names} for seed in range(2)] for j in range(3)]
    assert tables == [A.nuisance_table(nu, by_hand, 50)]


def test_a_failed_render_is_raised_with_its_folder_and_touches_no_file_it_did_not_write(tmp_path):
    """A folder path that is the user's file cannot be rendered into: the error names it, the file is kept as it was,
    and the other job of the list is kept too (finished or resumable)."""
    theirs = tmp_path / "notes.txt"
    theirs.write_text("the user's own file\n")
    with pytest.raises(RuntimeError, match="notes.txt: rendering failed"):
        render_pool.render_many([(_tiny(1), tmp_path / "ok"), (_tiny(2), theirs)], workers=2)
    assert theirs.read_text() == "the user's own file\n"
    assert (tmp_path / "ok").is_dir()
