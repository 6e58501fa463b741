"""Flag names colonorm's commands used before they shared one vocabulary, read for one more release.

Every setting has one name in every command that has it (see the README's vocabulary paragraph): the
frame offset of the tuples is ``--frame-offset`` (train-nr: ``--tuples.frame-offset``), the network
input size ``--resolution W H`` (train-nr: ``--tuples.view.resolution``), a video's pinhole
``--video-intrinsics FX FY CX CY``. :func:`translate` rewrites a command line that uses an old name
into the new one and prints one line on stderr for each; an old name that cannot be rewritten alone
(``--width`` without ``--height``) is refused with a line naming the new flag. Standard library only.
"""

from __future__ import annotations

import sys

RENAMED = {
    "train-nd": {"--k": "--frame-offset"},
    "train-nr": {"--tuples.k": "--tuples.frame-offset"},
}
"""command -> {old flag: new flag} of the flags that kept their values and only changed their name."""

MERGED = {
    "train-nd": (("--width", "--height"), "--resolution"),
    "predict": (("--fx", "--fy", "--cx", "--cy"), "--video-intrinsics"),
}
"""command -> ((old flags, one value each), the new flag taking their values in that order)."""


def _notice(prog: str, old: str, new: str) -> None:
    print(f"{prog}: warning: {old} is deprecated and goes in the next release; use {new}", file=sys.stderr)


def _split(arg: str) -> tuple[str, str | None]:
    return tuple(arg.split("=", 1)) if arg.startswith("--") and "=" in arg else (arg, None)


def _take_merged(command: str, argv: list[str], prog: str) -> list[str]:
    """``argv`` with the old flags of ``MERGED[command]`` replaced by the new flag (all of them or none)."""
    olds, new = MERGED[command]
    values: dict[str, str] = {}
    rest, i = [], 0
    while i < len(argv):
        flag, value = _split(argv[i])
        if flag in olds:
            if value is None:
                if i + 1 >= len(argv):
                    raise ValueError(f"{flag}: expected a value (the flag is now {new} {' '.join(o[2:].upper() for o in olds)})")
                value, i = argv[i + 1], i + 1
            values[flag] = value
        else:
            rest.append(argv[i])
        i += 1
    if not values:
        return argv
    missing = [o for o in olds if o not in values]
    if missing:
        raise ValueError(f"{', '.join(values)}: renamed; use {new} {' '.join(o[2:].upper() for o in olds)} (all {len(olds)} values)")
    _notice(prog, "/".join(olds), f"{new} {' '.join(o[2:].upper() for o in olds)}")
    return rest + [new, *(values[o] for o in olds)]


def translate(command: str, argv: list[str], prog: str = "colonorm") -> list[str]:
    """``argv`` (the arguments after ``command``) with every deprecated flag name replaced by its new one."""
    renamed = RENAMED.get(command, {})
    out = []
    for arg in argv:
        flag, value = _split(arg)
        if flag in renamed:
            _notice(prog, flag, renamed[flag])
            arg = renamed[flag] if value is None else f"{renamed[flag]}={value}"
        out.append(arg)
    return _take_merged(command, out, prog) if command in MERGED else out
