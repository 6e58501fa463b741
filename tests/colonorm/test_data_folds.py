"""Cross-validation folds: disjoint test sets, seeded, any number of sequences, and they say what they did."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from colonorm.data import DataError, find_sequences, load_folds, make_folds, write_folds

C3VD_NAMES = [f"{seg}_{tex}_{vid}" for seg, tex, vid in [
    ("cecum", "t1", "a"), ("cecum", "t1", "b"), ("cecum", "t2", "a"), ("cecum", "t2", "b"), ("cecum", "t2", "c"),
    ("cecum", "t3", "a"), ("cecum", "t4", "a"), ("cecum", "t4", "b"), ("desc", "t4", "a"), ("sigmoid", "t1", "a"),
    ("sigmoid", "t2", "a"), ("sigmoid", "t3", "a"), ("sigmoid", "t3", "b"), ("trans", "t1", "a"), ("trans", "t1", "b"),
    ("trans", "t2", "a"), ("trans", "t2", "b"), ("trans", "t2", "c"), ("trans", "t3", "a"), ("trans", "t3", "b"),
    ("trans", "t4", "a"), ("trans", "t4", "b"), ("desc", "t4", "b")]]


def check_partition(f, names):
    assert f.sequences == tuple(sorted(names))
    tested = [s for t in f.test for s in t]
    assert len(tested) == len(set(tested))  # disjoint across folds
    for train, test in zip(f.train, f.test):
        assert set(train) | set(test) == set(names) and not set(train) & set(test)
        assert len(test) == f.test_per_fold and len(train) >= 1


def test_the_papers_protocol():
    f = make_folds(C3VD_NAMES, k=5, test=3, seed=0)
    assert len(C3VD_NAMES) == 23 and f.k == 5 and f.test_per_fold == 3
    check_partition(f, C3VD_NAMES)
    assert all(len(tr) == 20 for tr in f.train)
    assert len(f.never_tested) == 8 and "8 sequences are never in a test set" in f.notes[0]


def test_seeded():
    a, b = make_folds(C3VD_NAMES, seed=7), make_folds(list(reversed(C3VD_NAMES)), seed=7)
    assert a == b  # the input order does not matter, the seed does
    others = {make_folds(C3VD_NAMES, seed=s).test for s in range(5)}
    assert len(others) == 5


@settings(max_examples=50, deadline=None)
@given(st.integers(2, 40), st.integers(1, 8), st.integers(1, 5), st.integers(0, 1000))
def test_any_number_of_sequences(n, k, test, seed):
    names = [f"seq{i:02d}" for i in range(n)]
    f = make_folds(names, k=k, test=test, seed=seed)
    check_partition(f, names)
    assert 1 <= f.k <= k
    if n > test and n >= k * test:
        assert (f.k, f.test_per_fold) == (k, test) and not any("made" in s for s in f.notes)
    else:
        assert any("made" in s for s in f.notes)  # it says what it did instead
    if f.never_tested:
        assert any(f"{len(f.never_tested)} sequence" in s for s in f.notes)


def test_small_counts_say_what_they_did():
    f = make_folds(["a", "b", "c", "d", "e", "f", "g"], k=5, test=3)
    assert f.k == 2 and "only 7 sequences: made 2 folds" in f.notes[0]
    f = make_folds(["a", "b"], k=5, test=3)
    assert (f.k, f.test_per_fold) == (2, 1) and "made 2 folds of 1 test sequence each" in f.notes[0]
    assert "2 folds of 1 test / 1 train sequences" in f.summary()
    with pytest.raises(DataError, match="1 sequence: cross-validation needs at least 2"):
        make_folds(["a"])
    with pytest.raises(DataError, match=r"expected unique names, got duplicates \['a'\]"):
        make_folds(["a", "a", "b"])
    with pytest.raises(DataError, match="test: expected an integer >= 1, got 0"):
        make_folds(["a", "b"], test=0)


def test_json_round_trip(tmp_path):
    f = make_folds(C3VD_NAMES, seed=3)
    write_folds(tmp_path / "folds.json", f, data_root="/data/c3vd")
    assert load_folds(tmp_path / "folds.json") == f
    assert f.split(4, "test") == f.test[4]
    with pytest.raises(IndexError, match="fold: expected 0..4, got 5"):
        f.split(5, "train")
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    with pytest.raises(DataError, match="bad.json: not a colonorm folds file"):
        load_folds(tmp_path / "bad.json")


def make_root(root: Path, names) -> Path:
    for name in names:
        (root / name).mkdir(parents=True)
        (root / name / "0000_color.png").write_bytes(b"")
    return root


def test_find_sequences_at_any_depth_and_through_links(tmp_path):
    root = make_root(tmp_path / "root", ["cecum_t1_a", "sim/barrel_0", "sim/enface_0"])
    (root / "notes").mkdir()
    make_root(tmp_path / "elsewhere", ["trans_t2_b"])
    os.symlink(tmp_path / "elsewhere" / "trans_t2_b", root / "trans_t2_b")
    os.symlink(root, root / "sim" / "loop")  # a link back up the tree is not followed twice
    assert find_sequences(root) == ["cecum_t1_a", "sim/barrel_0", "sim/enface_0", "trans_t2_b"]
    with pytest.raises(DataError, match="is itself a sequence folder"):
        find_sequences(root / "cecum_t1_a")
