"""Every reference to a file of the repository, in its code, tests and documents, names a file that exists.

A reference is a path that starts at the repository's top level (``colonorm/``, ``simlab/``,
``scenes/``, ``benchmarks/``, ``tests/``, ``docs/``, ``.ci/``) or a top-level document or build file
(``README.md``, ``METHOD.md``, ``pyproject.toml``, ...), written anywhere in a ``.py``, ``.md`` or
``.toml`` file or the Makefile. Patterns (``*``, ``<name>``, ``{x}``) and paths that continue an absolute
path or a URL are not references. Oracle: the filesystem; and hand-made text with a good and a broken
reference, so the finder itself is checked.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TOP_FOLDERS = ("colonorm", "simlab", "scenes", "benchmarks", "tests", "docs", ".ci")
TOP_FILES = ("README.md", "BENCHMARKS.md", "METHOD.md", "DESIGN.md", "CHANGELOG.md", "pyproject.toml", "Makefile")
SKIP_DIRS = {".git", ".venv", "__pycache__", ".pytest_cache", ".hypothesis", "out", "runs"}
NOT_REFERENCES = {
    ("tests/lab/test_file_references.py", None): "this file: its examples and the names it looks for",
    ("tests/lab/test_import_map.py", "simlab/fake.py"): "the expected message about a module the test writes in a temporary tree",
    **{("tests/lab/test_import_map.py", f"colonorm/{name}.py"): "a module of the hand-made map that checks the map check"
       for name in ("newthing", "layouts", "other")},
}
"""(file, reference) pairs that name no file on purpose (None: every reference of that file), with the reason."""
REFERENCE = re.compile(
    r"(?<![A-Za-z0-9_./\-:~$])"  # not the continuation of another path, a URL or a variable
    rf"((?:{'|'.join(re.escape(f) for f in TOP_FOLDERS)})/[A-Za-z0-9_.\-/]*"
    rf"|(?:docs/)?(?:{'|'.join(re.escape(f) for f in TOP_FILES)}))"
)


def references(text: str) -> list[str]:
    """The repository paths ``text`` refers to (see the module docstring), in order, without a trailing slash or dot."""
    out = []
    for m in REFERENCE.finditer(text):
        end = m.end(1)
        if end < len(text) and (text[end] in "*<{" or text[end].isalnum()):  # a pattern, or part of a longer word
            continue
        ref = m.group(1).rstrip("./-")
        if ref:
            out.append(ref)
    return out


def scanned_files() -> list[Path]:
    files = []
    for p in ROOT.rglob("*"):
        if any(part in SKIP_DIRS or part.endswith(".egg-info") for part in p.relative_to(ROOT).parts):
            continue
        if p.is_file() and (p.suffix in (".py", ".md", ".toml") or p.name == "Makefile"):
            files.append(p)
    return sorted(files)


def test_the_finder_finds_references_and_skips_patterns():
    text = ("see docs/METHOD.md section 6 and `colonorm/data/c3vd.py`; README.md, scenes/c3vd_like.toml.\n"
            "not these: tests/*/test_x.py, benchmarks/results/<name>.json, /work/x/colonorm/a.py,\n"
            "https://github.com/a/b/blob/main/README.md, DurrLab/C3VD render/Render.cu, $OUT/tests/x.py")
    assert references(text) == ["docs/METHOD.md", "colonorm/data/c3vd.py", "README.md", "scenes/c3vd_like.toml"]
    assert [r for r in references("METHOD.md section 4, docs/NOPE.md") if not (ROOT / r).exists()] == ["METHOD.md", "docs/NOPE.md"]


def test_every_file_reference_exists():
    missing = []
    for path in scanned_files():
        text = path.read_text(encoding="utf-8", errors="replace")
        rel = str(path.relative_to(ROOT))
        for ref in references(text):
            if (rel, None) in NOT_REFERENCES or (rel, ref) in NOT_REFERENCES:
                continue
            if not (ROOT / ref).exists():
                missing.append(f"{path.relative_to(ROOT)}: {ref}")
    assert len(scanned_files()) > 100
    assert not missing, "references to files the repository does not have:\n" + "\n".join(sorted(set(missing)))


def test_every_method_note_section_cited_exists():
    """``docs/METHOD.md section N`` names one of its ``## N.`` headings."""
    headings = set(re.findall(r"^## (\d+)\. ", (ROOT / "docs" / "METHOD.md").read_text(), flags=re.M))
    assert {"1", "6"} <= headings
    cited = []
    for path in scanned_files():
        for n in re.findall(r"docs/METHOD\.md section (\d+)", path.read_text(encoding="utf-8", errors="replace")):
            cited.append((str(path.relative_to(ROOT)), n))
    assert len(cited) > 5
    assert [c for c in cited if c[1] not in headings] == []
