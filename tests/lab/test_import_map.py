"""The README's map "Where things are, and what each part may import", checked over the tree.

Every ``import`` and ``from ... import`` of every ``.py`` file under ``simlab/`` and ``colonorm/`` is read
with :mod:`ast`, those inside functions (lazy imports) included, relative imports resolved, and each
rule of the table is checked against them; a failure names the file, the line and the import. Every
module of both packages is in a row of the map, and some rule of that row binds it (:data:`ROW_RULES`).

Oracles: hand-written sources that break (and keep) each kind of rule, which the checker must flag
(and pass); the number of modules read and of modules each rule applies to (a rule whose scope is
misspelled applies to none and would pass for nothing); a hand-made map and module list with a module no row
covers, a row no rule checks, and a rule that binds none of its row's modules.
"""

from __future__ import annotations

import ast
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("simlab", "colonorm")

SHARED = ("colonorm.layout", "colonorm.files", "colonorm.clitools")  # the rows simlab may import
LAYOUT = ("colonorm.layout",)  # the format layer
FILES = ("colonorm.files", "colonorm.clitools")
MATHS = ("colonorm.geometry", "colonorm.lightfield", "colonorm.losses", "colonorm.integrate", "colonorm.metrics",
         "colonorm.recon", "colonorm.precision")
DRAWING = ("colonorm.events", "colonorm.pictures")  # what the runs draw: TensorBoard events, evaluation figures
MODELS_DATA = ("colonorm.models", "colonorm.data")
RUN_LAYER = ("colonorm.run", "colonorm.train", "colonorm.train_nr", "colonorm.predict", "colonorm.evaluate",
             "colonorm.eval_summary", "colonorm.view", "colonorm.cli", "colonorm.commands")
TRAINING = ("colonorm.train", "colonorm.train_nr")
INFERENCE = ("colonorm.predict", "colonorm.evaluate", "colonorm.view")
TORCH_FREE = ("colonorm.configs", "colonorm.config_io", "colonorm.commands", "colonorm.cli")  # what --help of every command loads
MITSUBA = ("mitsuba", "drjit")
FILE_CODECS = ("cv2", "tifffile", "trimesh")  # what the layout's PNG, TIFF and mesh codecs load when called
STDLIB = frozenset(sys.stdlib_module_names) | {"__future__"}


def under(name: str, *prefixes: str) -> bool:
    """``name`` is one of the modules ``prefixes`` or inside one of them."""
    return any(name == p or name.startswith(p + ".") for p in prefixes)


@dataclass(frozen=True)
class Import:
    path: str
    """The importing file, relative to the repository."""
    line: int
    name: str
    """The imported module, absolute and dotted."""
    lazy: bool
    """Inside a function (runs when it is called, not when the module is imported)."""

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: imports {self.name}{' (inside a function)' if self.lazy else ''}"


def module_name(path: Path) -> str:
    """``colonorm/data/c3vd.py`` -> ``colonorm.data.c3vd``; a package's ``__init__.py`` is the package."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(source: str, module: str, path: str, is_package: bool = False, known: frozenset = frozenset()) -> list[Import]:
    """Every import in ``source`` (the module ``module``), in functions too. ``from a import b`` imports
    ``a.b`` where that is a module in ``known``, else ``a``; a relative import is resolved from ``module``."""
    tree = ast.parse(source, filename=path)
    lazy_nodes = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
                  for n in ast.walk(f)}
    found = []
    for node in ast.walk(tree):
        lazy = id(node) in lazy_nodes
        if isinstance(node, ast.Import):
            found += [Import(path, node.lineno, alias.name, lazy) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                package = module.split(".") if is_package else module.split(".")[:-1]
                package = package[:len(package) - (node.level - 1)]
                base = ".".join(package + ([node.module] if node.module else []))
            else:
                base = node.module
            subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in known]
            found += [Import(path, node.lineno, name, lazy) for name in (subs or [base])]
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str) and ast.unparse(node.func) in ("importlib.import_module", "__import__")):
            found.append(Import(path, node.lineno, node.args[0].value, lazy))
    return sorted(found, key=lambda imp: imp.line)


@dataclass(frozen=True)
class Rule:
    text: str
    """The rule, as the README's table states it."""
    applies: Callable[[str], bool]
    """Whether the rule binds the importing module."""
    forbidden: Callable[[str], bool]
    """Whether the rule forbids importing this module."""
    lazy_too: bool = True
    """False: only the imports that run when the module is imported."""

    def violations(self, found: list[Import], modules: dict[str, str]) -> list[str]:
        return [f"{imp}: {self.text}" for imp in found if self.applies(modules[imp.path]) and self.forbidden(imp.name)
                and (self.lazy_too or not imp.lazy)]


RULES = {
    "simlab-no-torch": Rule("simlab never imports torch or kornia",
                            lambda m: under(m, "simlab"), lambda n: under(n, "torch", "kornia")),
    "simlab-colonorm": Rule("simlab imports of colonorm are colonorm.layout, colonorm.files and colonorm.clitools only",
                            lambda m: under(m, "simlab"), lambda n: under(n, "colonorm") and n != "colonorm" and not under(n, *SHARED)),
    "colonorm-package": Rule("colonorm/__init__.py (run by every import of colonorm, simlab's too) imports the standard library only",
                             lambda m: m == "colonorm", lambda n: n.split(".")[0] not in STDLIB),
    "colonorm-no-mitsuba": Rule("colonorm never imports mitsuba, drjit or simlab",
                                lambda m: under(m, "colonorm"), lambda n: under(n, *MITSUBA, "simlab")),
    "layout-numpy-only": Rule("colonorm/layout/ imports numpy and the standard library, and in the functions that read and "
                              "write image and mesh files cv2, tifffile and trimesh, only",
                              lambda m: under(m, *LAYOUT),
                              lambda n: not (n.split(".")[0] in STDLIB or under(n, "numpy", "colonorm.layout", *FILE_CODECS))),
    "layout-numpy-only-on-import": Rule("colonorm/layout/ imports numpy and the standard library only (what importing it loads)",
                                        lambda m: under(m, *LAYOUT),
                                        lambda n: not (n.split(".")[0] in STDLIB or under(n, "numpy", "colonorm.layout")),
                                        lazy_too=False),
    "layout-no-torch": Rule("colonorm/layout/ never imports torch, kornia or another part of colonorm",
                            lambda m: under(m, *LAYOUT),
                            lambda n: under(n, "torch", "kornia") or (under(n, "colonorm") and n != "colonorm" and not under(n, "colonorm.layout"))),
    "files-no-mitsuba": Rule("colonorm/files/ and colonorm/clitools.py never import mitsuba/drjit or kornia (torch only "
                             "inside the torch-file helpers, see the rule below)",
                             lambda m: under(m, *FILES), lambda n: under(n, "kornia", *MITSUBA)),
    "files-no-torch-on-import": Rule("colonorm/files/ and colonorm/clitools.py import neither torch nor mitsuba/drjit "
                                     "(what importing them loads)",
                                     lambda m: under(m, *FILES), lambda n: under(n, "torch", "kornia", *MITSUBA),
                                     lazy_too=False),
    "files-colonorm": Rule("colonorm/files/ and colonorm/clitools.py import of colonorm only the rows simlab may import "
                           "(what they import, simlab imports)",
                           lambda m: under(m, *FILES),
                           lambda n: under(n, "colonorm") and n != "colonorm" and not under(n, *SHARED)),
    "maths-below-models": Rule("the maths modules (geometry, lightfield, losses, integrate, metrics, recon, precision) never import "
                               "colonorm.models, colonorm.data or the run layer",
                               lambda m: under(m, *MATHS), lambda n: under(n, *MODELS_DATA, *RUN_LAYER)),
    "drawing-colonorm": Rule("colonorm/events.py and pictures.py import of colonorm only colonorm.layout and colonorm.files",
                             lambda m: m in DRAWING,
                             lambda n: under(n, "colonorm") and n != "colonorm" and not under(n, "colonorm.layout", "colonorm.files")),
    "vocabulary-stdlib-only": Rule("colonorm/vocabulary.py imports the standard library only",
                                   lambda m: m == "colonorm.vocabulary", lambda n: n.split(".")[0] not in STDLIB),
    "inference-no-training": Rule("colonorm/predict.py, evaluate.py and view.py never import the training modules "
                                  "(train, train_nr): models are read through colonorm.models.io",
                                  lambda m: m in INFERENCE, lambda n: under(n, *TRAINING)),
    "configs-below-everything": Rule("colonorm/configs.py imports the standard library, tyro, colonorm.layout and "
                                     "colonorm.metrics only (what importing it loads; FusionConfig.torch_device loads torch)",
                                     lambda m: m == "colonorm.configs",
                                     lambda n: not (n.split(".")[0] in STDLIB or under(n, "tyro", "colonorm.layout", "colonorm.metrics")),
                                     lazy_too=False),
    "cli-torch-free-on-import": Rule("colonorm/configs.py, config_io.py, commands.py and cli.py import neither torch nor the modules "
                                     "that compute with it (what importing them loads: --help stays instant)",
                                     lambda m: m in TORCH_FREE,
                                     lambda n: under(n, "torch", "kornia", "scipy", *MITSUBA, *MODELS_DATA, *TRAINING, *INFERENCE,
                                                     "colonorm.run", "colonorm.recon", "colonorm.losses", "colonorm.lightfield",
                                                     "colonorm.geometry", "colonorm.integrate"),
                                     lazy_too=False),
    "models-data-below-run": Rule("colonorm/models/ and colonorm/data/ never import the run layer "
                                  "(run, train, train_nr, predict, evaluate, report, view, cli)",
                                  lambda m: under(m, *MODELS_DATA), lambda n: under(n, *RUN_LAYER)),
}

@pytest.fixture(scope="module")
def tree():
    """(every import of the tree, module name of each file)."""
    paths = sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))
    modules = {str(p.relative_to(ROOT)): module_name(p) for p in paths}
    known = frozenset(modules.values())
    found = [imp for p in paths for imp in imports_of(p.read_text(), module_name(p), str(p.relative_to(ROOT)),
                                                      p.name == "__init__.py", known)]
    return found, modules


def check(rule: Rule, source: str, module: str, is_package: bool = False, known=()) -> list[str]:
    """The violations of ``rule`` in a hand-written ``source`` standing for the module ``module``."""
    path = module.replace(".", "/") + ("/__init__.py" if is_package else ".py")
    return rule.violations(imports_of(source, module, path, is_package, frozenset(known)), {path: module})


def test_the_checker_flags_what_the_rules_forbid():
    lazy_torch = "import numpy as np\n\n\ndef f():\n    import torch.nn as nn\n    return nn\n"
    assert check(RULES["simlab-no-torch"], lazy_torch, "simlab.fake") == [
        "simlab/fake.py:5: imports torch.nn (inside a function): simlab never imports torch or kornia"]
    assert check(RULES["files-no-torch-on-import"], lazy_torch, "colonorm.files") == []  # only when called
    assert len(check(RULES["files-no-mitsuba"], "def f():\n    import drjit\n", "colonorm.files")) == 1
    # relative imports are resolved from the importing module, or package
    up = "from ..train import train_nd\nfrom . import normdepth\n"
    assert [v.split(": ")[1] for v in check(RULES["models-data-below-run"], up, "colonorm.models.fake")] == ["imports colonorm.train"]
    known = {"colonorm.train", "colonorm.data.train", "colonorm.models.train"}
    assert check(RULES["models-data-below-run"], "from . import train\n", "colonorm.data", is_package=True,
                 known=known) == []  # in colonorm/data/__init__.py `.` is colonorm.data
    assert check(RULES["models-data-below-run"], "from . import train\n", "colonorm.models.fake", known=known) == []
    assert len(check(RULES["maths-below-models"], "from . import train\n", "colonorm.losses", known=known)) == 1
    assert len(check(RULES["models-data-below-run"], "from ..cli import main\n", "colonorm.data.fake")) == 1
    # `from package import module` imports the module; `from module import name` the module
    assert len(check(RULES["maths-below-models"], "from colonorm import train_nr\n", "colonorm.losses",
                     known={"colonorm.train_nr", "colonorm.train"})) == 1
    assert check(RULES["maths-below-models"], "from colonorm import geometry\n", "colonorm.losses",
                 known={"colonorm.geometry"}) == []
    assert check(RULES["simlab-colonorm"], "from colonorm.layout import codecs\nimport colonorm.files\n", "simlab.fake") == []
    assert len(check(RULES["simlab-colonorm"], "from colonorm.data.c3vd import read_depth\n", "simlab.fake")) == 1
    assert len(check(RULES["colonorm-no-mitsuba"], "import importlib\nimportlib.import_module('drjit')\n", "colonorm.view")) == 1
    assert len(check(RULES["layout-numpy-only"], "import json, torch\n", "colonorm.layout.fake")) == 1
    assert len(check(RULES["layout-numpy-only-on-import"], "import json, tifffile\n", "colonorm.layout.fake")) == 1
    assert check(RULES["layout-numpy-only"], "def f():\n    import tifffile\n", "colonorm.layout.fake") == []
    assert check(RULES["layout-numpy-only"], "import json\nimport numpy.linalg\nfrom .codecs import DataError\n",
                 "colonorm.layout.fake") == []
    assert len(check(RULES["colonorm-package"], "import numpy\n", "colonorm", is_package=True)) == 1
    assert len(check(RULES["inference-no-training"], "def f():\n    from colonorm.train import load_checkpoint\n",
                     "colonorm.predict")) == 1
    assert check(RULES["inference-no-training"], "from colonorm.models.io import load_checkpoint\n", "colonorm.evaluate") == []
    assert len(check(RULES["cli-torch-free-on-import"], "from colonorm.data.folds import find_sequences\n", "colonorm.cli")) == 1
    assert check(RULES["cli-torch-free-on-import"], "def f():\n    import torch\n", "colonorm.commands") == []
    assert len(check(RULES["configs-below-everything"], "import numpy\n", "colonorm.configs")) == 1
    assert check(RULES["configs-below-everything"], "def f():\n    import torch\n", "colonorm.configs") == []
    assert check(RULES["simlab-no-torch"], "import torchvision_like_name\n", "simlab.fake") == []  # a prefix is not a package


def test_the_tree_is_read_whole(tree):
    found, modules = tree
    assert len(modules) >= 50 and len(found) > 500, (len(modules), len(found))
    for name in ("simlab.render", "simlab.sequence", "colonorm.layout.codecs", "colonorm.files", "colonorm.clitools",
                 "colonorm.configs", "colonorm.models.io",
                 "colonorm.data", "colonorm.models.normdepth", *MATHS, *RUN_LAYER):
        assert name in modules.values(), name
    assert any(imp.lazy for imp in found) and any(not imp.lazy for imp in found)
    for key, rule in RULES.items():
        bound = [m for m in modules.values() if rule.applies(m)]
        assert bound, f"{key}: applies to no module"
    counts = {key: sum(rule.applies(m) for m in modules.values()) for key, rule in RULES.items()}
    assert counts["maths-below-models"] == len(MATHS) and counts["files-colonorm"] == 7 and counts["colonorm-package"] == 1
    assert counts["drawing-colonorm"] == len(DRAWING) and counts["vocabulary-stdlib-only"] == 1
    assert counts["inference-no-training"] == len(INFERENCE) and counts["cli-torch-free-on-import"] == len(TORCH_FREE)
    assert counts["simlab-no-torch"] >= 15 and counts["models-data-below-run"] >= 8 and counts["layout-no-torch"] >= 5


@pytest.mark.parametrize("key", list(RULES))
def test_the_tree_keeps_the_import_map(tree, key):
    found, modules = tree
    bad = RULES[key].violations(found, modules)
    assert not bad, "\n".join(bad)


# -- every module in a row of the map ------------------------------------------------------------

MAP_HEADER = "| where | what | imports |"
ROW_RULES = {
    "colonorm/__init__.py": ("colonorm-package",),
    "colonorm/layout/": ("layout-numpy-only", "layout-numpy-only-on-import", "layout-no-torch"),
    "colonorm/files/": ("files-no-mitsuba", "files-no-torch-on-import", "files-colonorm"),
    "colonorm/configs.py": ("configs-below-everything", "cli-torch-free-on-import", "vocabulary-stdlib-only"),
    "colonorm/config_io.py": ("cli-torch-free-on-import",),
    "simlab/": ("simlab-no-torch", "simlab-colonorm"),
    "colonorm/geometry.py": ("maths-below-models",),
    "colonorm/events.py": ("drawing-colonorm",),
    "colonorm/models/": ("models-data-below-run",),
    "colonorm/run.py": ("colonorm-no-mitsuba", "inference-no-training", "cli-torch-free-on-import"),
}
"""Each row of the README's map, by the first path of its "where" cell: the rules that check its "imports" cell."""


def map_rows(text: str) -> list[tuple[str, ...]]:
    """The paths of each row's "where" cell in the README's map; a bare file name (`losses.py`) is beside the
    row's first path (`colonorm/geometry.py`, `losses.py`: colonorm/losses.py)."""
    lines = text.splitlines()
    rows = []
    for line in lines[lines.index(MAP_HEADER) + 2:]:
        if not line.startswith("|"):
            break
        paths = re.findall(r"`([^`]+)`", line.split("|")[1])
        first = paths[0].rstrip("/")
        base = first.rsplit("/", 1)[0] + "/" if "/" in first else ""
        rows.append(tuple(p if "/" in p else base + p for p in paths))
    return rows


def covers(path: str, file: str) -> bool:
    """A map path (a file, or a folder ending in /) covers ``file`` (relative to the repository)."""
    return file.startswith(path) if path.endswith("/") else file == path


def uncovered(files, rows: list[tuple[str, ...]]) -> list[str]:
    """The files that no row of the map names (itself or a folder above it)."""
    return [f"{f}: no row of the README's map covers it (add it to a row of 'Where things are')"
            for f in files if not any(covers(p, f) for row in rows for p in row)]


def unchecked(modules: dict[str, str], rows: list[tuple[str, ...]], row_rules: dict) -> list[str]:
    """A row that no rule checks, a module that no rule of its row binds, a rule of a row that binds none of its
    modules (``modules``: file -> module name)."""
    out = []
    for row in rows:
        keys = row_rules.get(row[0])
        if keys is None:
            out.append(f"README map row {', '.join(row)}: no rule checks it (add it to ROW_RULES)")
            continue
        in_row = {f: m for f, m in modules.items() if any(covers(p, f) for p in row)}
        out += [f"{f}: no rule of its README row ({', '.join(keys)}) binds {m}"
                for f, m in in_row.items() if not any(RULES[k].applies(m) for k in keys)]
        out += [f"rule {k}: binds no module of its README row {row[0]}"
                for k in keys if not any(RULES[k].applies(m) for m in in_row.values())]
    return out


def test_the_map_check_flags_a_module_no_row_covers():
    text = ("intro\n\n| where | what | imports |\n|---|---|---|\n| `colonorm/layout/`, `colonorm/files/` | a | b |\n"
            "| `colonorm/geometry.py`, `losses.py` | the `maths.py` of c | d |\n\nafter, `colonorm/other.py`\n")
    rows = map_rows(text)
    assert rows == [("colonorm/layout/", "colonorm/files/"), ("colonorm/geometry.py", "colonorm/losses.py")]
    modules = {"colonorm/layout/codecs.py": "colonorm.layout.codecs", "colonorm/files/atomic.py": "colonorm.files.atomic",
               "colonorm/geometry.py": "colonorm.geometry", "colonorm/losses.py": "colonorm.losses",
               "colonorm/newthing.py": "colonorm.newthing", "colonorm/layouts.py": "colonorm.layouts"}
    assert uncovered(modules, rows) == ["colonorm/newthing.py: no row of the README's map covers it (add it to a row of "
                                        "'Where things are')", "colonorm/layouts.py: no row of the README's map covers it "
                                        "(add it to a row of 'Where things are')"]
    rules = {"colonorm/layout/": ("layout-no-torch", "files-no-mitsuba"), "colonorm/geometry.py": ("maths-below-models",)}
    assert unchecked(modules, rows, rules) == []
    assert unchecked(modules, rows, {"colonorm/layout/": rules["colonorm/layout/"]}) == [
        "README map row colonorm/geometry.py, colonorm/losses.py: no rule checks it (add it to ROW_RULES)"]
    assert unchecked(modules, rows, {**rules, "colonorm/geometry.py": ("maths-below-models", "drawing-colonorm")}) == [
        "rule drawing-colonorm: binds no module of its README row colonorm/geometry.py"]
    assert unchecked(modules, [("colonorm/geometry.py", "colonorm/newthing.py")], rules) == [
        "colonorm/newthing.py: no rule of its README row (maths-below-models) binds colonorm.newthing"]


def test_every_module_is_in_a_row_of_the_readme_map_under_its_rules(tree):
    _, modules = tree
    rows = map_rows((ROOT / "README.md").read_text())
    assert len(rows) == len(ROW_RULES) and all(r[0] in ROW_RULES for r in rows), [r[0] for r in rows]
    problems = uncovered(sorted(modules), rows) + unchecked(modules, rows, ROW_RULES)
    assert not problems, "\n".join(problems)
