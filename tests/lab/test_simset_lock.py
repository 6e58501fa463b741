"""Processes of several seeds of one benchmark, started side by side, share one simulated set: the set's folder is
held while it is built, and a second builder waits for the first instead of failing on a sequence the first is
rendering (benchmarks/simset.py, ``building``).

Oracle: the lock's blocking. A second holder started while the first holds the folder has not entered after a
pause, says on stderr that it waits, and enters once the first lets go. Nothing is rendered.
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import simset  # noqa: E402


def test_second_builder_waits_for_the_first(tmp_path, capsys):
    root = tmp_path / "set"
    entered = threading.Event()

    def second():
        with simset.building(root):
            entered.set()

    with simset.building(root):
        t = threading.Thread(target=second)
        t.start()
        assert not entered.wait(0.5), "a second builder entered while the first held the folder"
    assert entered.wait(10), "the second builder did not enter after the first let go"
    t.join(10)
    assert "another process is building this set; waiting" in capsys.readouterr().err


def test_build_holds_the_folder(tmp_path, monkeypatch):
    """``build`` renders inside the lock: a builder started while it renders waits."""
    root = tmp_path / "set"
    seen = []

    def fake_build(r, cfg, progress):
        probe = threading.Event()

        def other():
            with simset.building(r):
                probe.set()

        t = threading.Thread(target=other, daemon=True)
        t.start()
        seen.append(probe.wait(0.5))
        return {"root": str(r)}

    monkeypatch.setattr(simset, "_build", fake_build)
    assert simset.build(root) == {"root": str(root)}
    assert seen == [False]
