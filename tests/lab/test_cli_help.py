"""The help of every ``simlab`` and ``colonorm`` subcommand is short plain text: each flag's help is at
most :data:`MAX_HELP` characters, without reST markup (the reasons behind a field are in the source and
the README, not in ``--help``), and the top-level help lists each subcommand with one line.

Oracle: the tools' own ``--help`` output (tyro's plain layout, as printed to a pipe), cut into one
entry per flag; the cutter is checked on a hand-written help text first.
"""

from __future__ import annotations

import contextlib
import io
import re

import pytest

from tests.lab.test_readme_commands import parse

MAX_HELP = 160
MARKUP = re.compile(r"``|:func:|:class:|:data:|:mod:|:meth:|\*\*")
SUBCOMMANDS = [("colonorm", s) for s in ("train-nd", "train-nr", "evaluate", "predict", "predict-nr", "folds", "inspect", "view")] + \
              [("simlab", s) for s in ("render", "calibrate", "dataset")]
HELP_ONLY = [("simlab", "render", "barrel"), ("colonorm", "evaluate", "pinhole-view")]
"""Command lines whose help shows more flags (a preset's scene, evaluate's view) than the bare subcommand's."""


def flag_helps(text: str) -> dict[str, str]:
    """Flag -> help text (without "(default: ...)" / "(required)") of a tyro help printed to a pipe."""
    entries, cur = [], None
    for line in text.splitlines():
        if re.match(r"^  -", line):
            cur = [line.strip()]
            entries.append(cur)
        elif cur is not None and re.match(r"^\s{4,}\S", line):
            cur.append(line.strip())
        else:
            cur = None
    out = {}
    for e in entries:
        first = re.split(r"\s{2,}", e[0], maxsplit=1)
        text = " ".join(first[1:] + e[1:])
        out[first[0]] = re.sub(r"\((default: [^)]*|required)\)\s*$", "", text).strip()
    return out


def help_of(argv: list[str], monkeypatch) -> str:
    monkeypatch.setenv("COLUMNS", "80")  # one column: tyro lays wide help out side by side
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.raises(SystemExit) as e:
        parse([*argv, "--help"])
    assert e.value.code == 0
    return buf.getvalue()


def test_the_cutter_on_a_hand_written_help():
    """Oracle: a help text written by hand, cut as expected (so the checks below see every flag)."""
    text = ("usage: x [-h]\n\n options\n ------\n  -h, --help  show this help message and exit\n"
            "  --k INT     Number of folds. (default: 5)\n  --out {None}|PATH\n              Output JSON\n"
            "              (default: None)\n\n other\n  --a, --no-a  A flag, over\n              two lines. (default: True)\n")
    assert flag_helps(text) == {"-h, --help": "show this help message and exit", "--k INT": "Number of folds.",
                                "--out {None}|PATH": "Output JSON", "--a, --no-a": "A flag, over two lines."}


@pytest.mark.parametrize("argv", SUBCOMMANDS, ids=[" ".join(a) for a in SUBCOMMANDS])
def test_flag_help_is_short_plain_text(argv, monkeypatch):
    """Oracle: every flag of the subcommand, cut from its --help, is short and unmarked."""
    helps = flag_helps(help_of(list(argv), monkeypatch))
    assert len(helps) >= 4, "the help was not cut into flags"
    long = {f: len(t) for f, t in helps.items() if len(t) > MAX_HELP}
    marked = [f for f, t in helps.items() if MARKUP.search(t)]
    assert not long and not marked, f"too long: {long}; reST markup: {marked}"


@pytest.mark.parametrize("tool", ["colonorm", "simlab"])
def test_subcommands_are_listed_with_one_short_line(tool):
    """Oracle: the line the top-level help lists for each subcommand (clitools.summary, the first paragraph
    of its docstring) is one sentence of at most 160 characters, without markup or a "Returns" clause."""
    from colonorm.clitools import summary

    if tool == "colonorm":
        from colonorm.cli import commands
    else:
        from simlab.cli import commands
    lines = {name: summary(fn) for name, fn in commands().items()}
    assert set(lines) == {s for t, s in SUBCOMMANDS if t == tool}
    bad = {n: t for n, t in lines.items() if len(t) > MAX_HELP or MARKUP.search(t) or "Returns" in t or t.count(". ") > 0}
    assert not bad, bad


HEAVY = ("torch", "kornia", "mitsuba", "drjit", "scipy")
REFUSED = [("colonorm", "--no-such-flag"), ("colonorm", "predict", "--no-such-flag"), ("colonorm", "train-nd", "--steps", "many"),
           ("colonorm", "train-nr", "--lr", "fast"), ("colonorm", "evaluate", "d", "--folds", "f", "--figure-frames", "x"),
           ("colonorm", "view", "s", "--every", "x"), ("simlab", "render", "barrel", "--spp", "x"), ("simlab", "calibrate", "--nope"),
           ("simlab", "dataset", "s.toml", "--workers", "x"), ("simlab", "--nope")]
HELPS = [(t,) for t in ("colonorm", "simlab")] + [tuple(a) for a in SUBCOMMANDS] + [("simlab", "render", "barrel"),
                                                                                    ("colonorm", "train-nd", "--preset", "monodepth2")]
LOADED = """
import contextlib, io, json, sys
out = {}
for tool, *argv in json.loads(sys.argv[1]):
    main = __import__(f"{tool}.cli", fromlist=["main"]).main
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()) as err:
        try:
            main(argv)
            code = 0
        except SystemExit as e:
            code = e.code
    out[" ".join([tool, *argv])] = [code, sorted(m for m in %r if m in sys.modules)]
print(json.dumps(out))
""" % (HEAVY,)


def loaded_after(cases) -> dict:
    """``"tool argv..."`` -> (exit status, the heavy modules loaded so far) of each case run in one fresh interpreter, in order."""
    import json
    import subprocess
    import sys

    from tests.lab.test_readme_commands import ROOT

    res = subprocess.run([sys.executable, "-c", LOADED, json.dumps(cases)], capture_output=True, text=True, cwd=ROOT,
                         env={**__import__("os").environ, "PYTHONPATH": str(ROOT), "COLUMNS": "80"}, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.splitlines()[-1])


def test_help_and_refusals_load_neither_torch_nor_mitsuba():
    """Oracle: ``sys.modules`` of a fresh interpreter after each ``--help`` (exit 0) and each refused command
    line (exit 2): no torch, kornia, mitsuba, drjit or scipy (they load only in the code that computes)."""
    cases = [[*h, "--help"] for h in HELPS] + [list(r) for r in REFUSED]
    got = loaded_after(cases)
    codes = {k: v[0] for k, v in got.items()}
    assert all(codes[" ".join(c)] == (0 if c[-1] == "--help" else 2) for c in cases), codes
    heavy = {k: v[1] for k, v in got.items() if v[1]}
    assert not heavy, heavy


def test_every_flag_listed_before_is_still_listed(monkeypatch):
    """Oracle: the flags each subcommand's --help listed when the commands lived in the torch modules
    (tests/lab/cli_flags.json, cut from that help with :func:`flag_helps`): the same flags, the same help."""
    import json
    from pathlib import Path

    before = json.loads((Path(__file__).with_name("cli_flags.json")).read_text())
    assert set(before) == {" ".join(a) for a in SUBCOMMANDS}
    for argv in SUBCOMMANDS:
        now = flag_helps(help_of(list(argv), monkeypatch))
        assert now == before[" ".join(argv)], argv


@pytest.mark.parametrize("argv", SUBCOMMANDS, ids=[" ".join(a) for a in SUBCOMMANDS])
def test_out_says_relative_to_the_current_folder_and_unset_flags_show_their_type(argv, monkeypatch):
    """Oracle: the subcommand's --help cut into flags: every --out help says how a relative path is read,
    and a flag that is off unless given (default None) shows its plain type (``--threads INT``)."""
    helps = flag_helps(help_of(list(argv), monkeypatch))
    outs = {f: t for f, t in helps.items() if f.split()[0] == "--out"}
    assert bool(outs) == (argv[1] not in ("inspect", "view")), outs  # every command that writes a folder or file
    assert all("relative to the current folder" in t for t in outs.values()), outs


@pytest.mark.parametrize("argv", SUBCOMMANDS + HELP_ONLY, ids=[" ".join(a) for a in SUBCOMMANDS + HELP_ONLY])
def test_a_flag_off_unless_given_shows_its_plain_type(argv, monkeypatch):
    """Oracle: the help cut into flags and their defaults. A flag whose default is None is off unless given and shows
    its plain type (``--threads INT``, not ``--threads {None}|INT``); a flag whose default is a value and for which
    None is a choice of its own (``--settings.coverage.roi-mm``: no region) keeps tyro's ``{None}|FLOAT``."""
    defaults = flag_defaults(help_of(list(argv), monkeypatch))
    assert defaults, argv  # the cutter found the flags
    unset = [f for f, default in defaults.items() if default == "None"]
    assert not [f for f in unset if "{None}" in f], unset


def flag_defaults(text: str) -> dict[str, str]:
    """Flag (as shown, with its type) -> the value of its "(default: ...)" ("" when none) in a tyro help printed to a pipe."""
    entries, cur = {}, None
    for line in text.splitlines():
        if re.match(r"^  -", line):
            cur, _, rest = line.strip().partition("  ")
            entries[cur] = rest.strip()
        elif cur is not None and re.match(r"^\s{4,}\S", line):
            entries[cur] += " " + line.strip()
        else:
            cur = None
    return {f: (m.group(1) if (m := re.search(r"\(default: (.*?)\)$", h.strip())) else "") for f, h in entries.items()}


def test_the_default_cutter_on_a_hand_written_help():
    text = ("  --a INT   Off unless given. (default: None)\n  --b {None}|FLOAT\n"
            "            None: no region. (default: 50.0)\n  --c        A flag with none.\n")
    assert flag_defaults(text) == {"--a INT": "None", "--b {None}|FLOAT": "50.0", "--c": ""}


SHARED = {"--resolution": {"colonorm train-nd", "simlab render"}, "--tuples.view.resolution": {"colonorm train-nr"},
          "--settings.view.resolution": {"colonorm evaluate"}, "--frame-offset": {"colonorm train-nd"},
          "--tuples.frame-offset": {"colonorm train-nr"}, "--num-workers": {"colonorm train-nd", "colonorm train-nr"},
          "--video-intrinsics": {"colonorm train-nd", "colonorm predict"}}
"""Each shared setting's flag and the commands that have it (the README's vocabulary paragraph)."""
OLD_NAMES = ("--width", "--height", "--k", "--tuples.k", "--fx", "--fy", "--cx", "--cy")


@pytest.mark.parametrize("argv", SUBCOMMANDS, ids=[" ".join(a) for a in SUBCOMMANDS])
def test_shared_settings_have_one_name(argv, monkeypatch):
    """Oracle: the flags cut from the subcommand's --help (evaluate's view flags from its pinhole-view help)
    against :data:`SHARED`: a command has a shared flag exactly when the table says so, never an old name
    (folds keeps --k: its number of folds is another setting)."""
    command = " ".join(argv)
    text = help_of(list(argv) + (["pinhole-view"] if argv[1] == "evaluate" else []), monkeypatch)
    if argv == ("simlab", "render"):
        text = help_of(["simlab", "render", "barrel"], monkeypatch)
    flags = {f.split()[0].rstrip(",") for f in flag_helps(text)}
    assert {f for f in SHARED if f in flags} == {f for f, where in SHARED.items() if command in where}, flags
    assert not flags & set(OLD_NAMES) - ({"--k"} if command == "colonorm folds" else set()), flags
    defaults = {re.search(r"--num-workers INT.*?\(default: (\d+)\)", help_of(list(a), monkeypatch), re.S).group(1)
                for a in SUBCOMMANDS if " ".join(a) in SHARED["--num-workers"]} if "--num-workers" in flags else {"0"}
    assert defaults == {"0"}
