"""Every name a benchmark script imports from simlab or colonorm exists (the benchmarks are not run by
the suite, so a renamed or moved function would otherwise break them silently).

Oracle: the modules themselves (importlib), for each ``from simlab... / colonorm... import name`` that
``ast`` finds in benchmarks/*.py; the finder is checked to see a known import.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def package_imports(source: str) -> list[tuple[int, str, str]]:
    """(line, module, name) of every ``from simlab.../colonorm... import name`` in ``source``."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and node.module.split(".")[0] in ("simlab", "colonorm"):
            out += [(node.lineno, node.module, a.name) for a in node.names]
    return out


def test_the_finder_sees_a_known_import():
    assert package_imports("import os\nfrom colonorm.train import a, b\nfrom torch import nn\n") == [
        (2, "colonorm.train", "a"), (2, "colonorm.train", "b")]


def test_every_imported_name_exists():
    files = sorted((ROOT / "benchmarks").glob("*.py"))
    found = [(p, *imp) for p in files for imp in package_imports(p.read_text())]
    assert len(files) > 10 and len(found) > 50
    missing = []
    for path, line, module, name in found:
        mod = importlib.import_module(module)
        if not hasattr(mod, name):
            try:
                importlib.import_module(f"{module}.{name}")
            except ImportError:
                missing.append(f"{path.name}:{line}: {module} has no {name}")
    assert not missing, "\n".join(missing)
