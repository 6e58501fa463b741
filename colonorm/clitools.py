"""What simlab's and colonorm's command lines share: subcommands made from plain functions, each
listed with the first paragraph of its docstring, and a parse-only mode that checks a command line
without running it (the README's commands are tested with it)."""

from __future__ import annotations

import functools
import inspect
import typing
from typing import Annotated, Any, Callable, Union

import tyro


def summary(fn: Callable) -> str:
    """The first paragraph of ``fn``'s docstring, as one line."""
    doc = inspect.getdoc(fn) or ""
    return " ".join(doc.split("\n\n")[0].split())


def _union(commands: dict[str, Callable]):
    # a Union needs two members: a suppressed None pads a single command
    return Union[tuple(Annotated[Any, tyro.conf.subcommand(name=name, constructor=fn, description=summary(fn))]
                       for name, fn in commands.items()) + (Annotated[None, tyro.conf.Suppress],)]


def run_subcommands(commands: dict[str, Callable], prog: str, description: str, argv: list[str]) -> Any:
    """Parse ``argv`` into one of ``commands`` (name -> function) and run it; its return value."""
    return tyro.cli(_union(commands), prog=prog, description=description, args=argv)


def _recording(name: str, fn: Callable) -> Callable:
    """A stand-in for ``fn`` with its signature, types and help that returns ``(name, arguments)``."""

    @functools.wraps(fn)
    def record(*args, **kwargs):
        return name, inspect.signature(fn).bind(*args, **kwargs).arguments

    record.__annotations__ = typing.get_type_hints(fn, include_extras=True)
    return record


def parse_only(commands: dict[str, Callable], prog: str, argv: list[str]) -> tuple[str, dict]:
    """``(command name, its arguments)`` of ``argv`` as :func:`run_subcommands` would parse it, running
    nothing; a command line the tool would refuse raises ``SystemExit`` as it does."""
    return tyro.cli(_union({k: _recording(k, fn) for k, fn in commands.items()}), prog=prog, args=argv)
