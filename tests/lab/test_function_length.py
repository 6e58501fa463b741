"""No function of ``simlab`` or ``colonorm`` is longer than :data:`MAX_LINES` lines (``def`` to its last
line, docstring included) unless its docstring says why, in a sentence starting with "Long:".

Oracle: the functions ``ast`` finds in the packages' sources; the measure is checked on a source
written by hand first.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAX_LINES = 80


def long_functions(source: str, name: str) -> list[str]:
    """``'file:line name (n lines)'`` of every function longer than MAX_LINES without a "Long:" reason."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            n = node.end_lineno - node.lineno + 1
            if n > MAX_LINES and "Long:" not in (ast.get_docstring(node) or ""):
                out.append(f"{name}:{node.lineno} {node.name} ({n} lines)")
    return out


def test_the_measure_on_a_hand_written_source():
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_LINES))
    short = "def f():\n" + "\n".join(f"    x{i} = {i}" for i in range(MAX_LINES - 1))
    assert long_functions(short, "s.py") == []
    assert long_functions("def f():\n" + body, "s.py") == [f"s.py:1 f ({MAX_LINES + 1} lines)"]
    assert long_functions('def f():\n    """Long: one recipe."""\n' + body, "s.py") == []
    assert long_functions("class C:\n    def m(self):\n" + body.replace("\n", "\n    ").replace("    x0", "        x0", 1), "s.py")


def test_no_function_is_too_long_without_a_reason():
    files = sorted(p for pkg in ("simlab", "colonorm") for p in (ROOT / pkg).rglob("*.py"))
    assert len(files) > 40
    found = [f for p in files for f in long_functions(p.read_text(), str(p.relative_to(ROOT)))]
    assert not found, "\n".join(found)
