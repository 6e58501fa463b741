"""No module of ``simlab`` or ``colonorm`` is longer than :data:`MAX_LINES` lines: a module that grows past it is
split by job (as ``simlab/dataset/`` and ``colonorm/files/`` are), unless :data:`EXEMPT` names it with the reason.

Oracle: the line counts of the packages' files; the measure is checked on hand-made files first (one over the
limit, one at it), and an exemption that is no longer needed fails too.
"""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAX_LINES = 800
EXEMPT: dict[str, str] = {}
"""Modules allowed over the limit for now (path -> why); each must still be over it."""


def line_count(path: Path) -> int:
    return len(path.read_text(encoding="utf-8").splitlines())


def long_modules(paths, root: Path, exempt=()) -> list[str]:
    """``'path (n lines)'`` of every file over MAX_LINES lines that ``exempt`` does not name."""
    out = []
    for p in paths:
        rel = p.relative_to(root).as_posix()
        n = line_count(p)
        if n > MAX_LINES and rel not in exempt:
            out.append(f"{rel} ({n} lines > {MAX_LINES}): split it by job into modules")
    return out


def test_the_measure_on_hand_made_files(tmp_path):
    (tmp_path / "pkg").mkdir()
    long, at_limit = tmp_path / "pkg" / "long.py", tmp_path / "pkg" / "fine.py"
    long.write_text("".join(f"x{i} = {i}\n" for i in range(MAX_LINES + 1)))
    at_limit.write_text("".join(f"x{i} = {i}\n" for i in range(MAX_LINES)))
    assert long_modules([long, at_limit], tmp_path) == [f"pkg/long.py ({MAX_LINES + 1} lines > {MAX_LINES}): split it by "
                                                       "job into modules"]
    assert long_modules([long, at_limit], tmp_path, exempt={"pkg/long.py"}) == []


def test_no_module_is_too_long():
    files = sorted(p for pkg in ("simlab", "colonorm") for p in (ROOT / pkg).rglob("*.py"))
    assert len(files) > 40
    found = long_modules(files, ROOT, EXEMPT)
    assert not found, "\n".join(found)


def test_every_exemption_is_still_needed():
    for rel, why in EXEMPT.items():
        path = ROOT / rel
        assert path.is_file() and line_count(path) > MAX_LINES, (
            f"{rel} is {line_count(path) if path.is_file() else 'no longer a file'}, within {MAX_LINES} lines: "
            f"remove it from EXEMPT ({why})")
