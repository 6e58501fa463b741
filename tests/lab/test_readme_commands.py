"""Every ``simlab`` and ``colonorm`` command line in the README parses as the tools would parse it.

Oracle: the tools' own parsers in parse-only mode (:func:`colonorm.clitools.parse_only`; ``train-nd``'s
:func:`colonorm.train.config_from_cli`), which refuse a misspelled flag as the tools do (checked too).
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from colonorm.clitools import parse_only

ROOT = Path(__file__).resolve().parents[2]
TOOLS = ("simlab", "colonorm")


def readme_commands() -> list[list[str]]:
    """The command lines of the README's code blocks that run ``.venv/bin/simlab`` or ``.venv/bin/colonorm``
    (continuation lines joined, comments dropped), each as argv with the tool first."""
    text = (ROOT / "README.md").read_text()
    out = []
    for block in re.findall(r"^```[^\n]*\n(.*?)^```", text, flags=re.S | re.M):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].strip()
            for tool in TOOLS:
                if line.startswith(f".venv/bin/{tool} "):
                    out.append([tool, *shlex.split(line[len(f".venv/bin/{tool} "):])])
    return out


def parse(argv: list[str]):
    tool, args = argv[0], argv[1:]
    if tool == "colonorm":
        if args[:1] == ["train-nd"]:
            from colonorm.train import config_from_cli

            return config_from_cli(args[1:], "colonorm train-nd")
        from colonorm.cli import commands

        return parse_only(commands(), "colonorm", args)
    from simlab.cli import _bare_ray_flag, commands

    args = _bare_ray_flag(args)
    return parse_only(commands(args), "simlab", args)  # render's flags start from the preset that args name


COMMANDS = readme_commands()


def test_the_readme_has_its_commands():
    """The extraction finds a README command of every subcommand of both tools (the parse test below is not vacuous)."""
    assert {c[1] for c in COMMANDS if c[0] == "colonorm"} >= {"inspect", "folds", "train-nd", "train-nr", "predict", "evaluate", "view"}
    assert {c[1] for c in COMMANDS if c[0] == "simlab"} >= {"render", "calibrate", "dataset"}


@pytest.mark.parametrize("argv", COMMANDS, ids=[" ".join(c)[:60] for c in COMMANDS])
def test_readme_command_parses(argv):
    try:
        parse(argv)
    except SystemExit as e:  # --help exits 0; a command the tool refuses exits 2
        assert e.code == 0, f"{' '.join(argv)}: refused by the tool's parser"


@pytest.mark.parametrize("argv", [["colonorm", "folds", "DATA", "--kk", "5"], ["simlab", "render", "scenes/barrel.toml", "--frame", "3"],
                                  ["colonorm", "train-nd", "--preset", "normdepth", "--stepz", "3"]])
def test_a_misspelled_flag_is_refused(argv, capsys):
    with pytest.raises(SystemExit) as e:
        parse(argv)
    assert e.value.code == 2
