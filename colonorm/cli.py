"""``colonorm`` command line: ``colonorm folds DATA_ROOT``, ``colonorm inspect DIR``, ...

Each subcommand is a plain function listed by :func:`commands` (tyro builds its options from the
signature and docstring); later stages add theirs there. Bad input prints one line,
``colonorm: error: ...``, and exits with status 2; ``inspect`` exits with 1 when it found problems;
Ctrl-C stops at the next clean boundary (a checkpoint) and exits with 130.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import tyro

from colonorm.clitools import run_subcommands
from colonorm.configs import OrNone
from colonorm.files import one_line_errors


def _refuse_existing(path: Path, overwrite: bool) -> None:
    """A file the user may have written is replaced only when they say so."""
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, expected a file name")
    if path.exists() and not overwrite:
        raise ValueError(f"{path}: exists; pass --overwrite to replace it")


def folds(data_root: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="DATA_ROOT")], k: int = 5, test: int = 3, seed: int = 0, out: OrNone[Path] = None,
          overwrite: bool = False) -> None:
    """Write cross-validation folds over the sequences of DATA_ROOT as JSON (the paper: 5 folds x 3 test).

    Sorted sequence names are shuffled with the seed; fold i tests on the i-th block of TEST
    sequences (disjoint across folds) and trains on all others. With fewer than K x TEST sequences,
    fewer folds are made, and the output says so.

    Args:
        data_root: Folder with one sub-folder per sequence (found at any depth by their NNNN_color.png).
        k: Number of folds.
        test: Test sequences per fold.
        seed: Seed of the shuffle.
        out: Output JSON (default: DATA_ROOT/folds.json; a relative path is relative to the current folder).
        overwrite: Replace an existing OUT.
    """
    from colonorm.data.folds import find_sequences, make_folds, write_folds

    names = find_sequences(data_root)
    if not names:
        raise ValueError(f"{data_root}: no sequence folders found (folders holding NNNN_color.png frames)")
    result = make_folds(names, k=k, test=test, seed=seed)
    out = out if out is not None else data_root / "folds.json"
    _refuse_existing(out, overwrite)
    write_folds(out, result, data_root=str(data_root))
    print(result.summary())
    print(f"wrote {out}")


def inspect(directory: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SEQUENCE")], decode: bool = True, json_out: OrNone[Path] = None, progress: bool = True,
            overwrite: bool = False) -> None:
    """Validate a sequence folder (C3VD layout) and print a summary and every problem found.

    Args:
        directory: The sequence folder.
        decode: Decode every image (finds truncated files and wrong bit depths); --no-decode checks names, poses and meta only.
        json_out: Also write the report as JSON here.
        progress: Show a progress bar while decoding.
        overwrite: Replace an existing JSON_OUT.
    """
    from colonorm.data.folds import find_sequences, is_sequence_folder
    from colonorm.data.inspection import inspect_sequence, write_report

    if not directory.is_dir():
        raise ValueError(f"{directory}: no such folder" if not directory.exists() else f"{directory}: not a folder")
    if json_out is not None:
        _refuse_existing(json_out, overwrite)
    if not is_sequence_folder(directory):
        try:
            inner = find_sequences(directory)
        except ValueError:
            inner = []
        if inner:
            raise ValueError(f"{directory}: holds no frames but {len(inner)} sequence folders ({', '.join(inner[:3])}"
                             f"{', ...' if len(inner) > 3 else ''}); inspect one of them")
    report = inspect_sequence(directory, decode=decode, progress=progress and sys.stderr.isatty())
    print(report.format())
    if json_out is not None:
        write_report(json_out, report)
        print(f"wrote {json_out}")
    if not report.ok:
        raise SystemExit(1)


def commands() -> dict:
    """Every subcommand: the data tools here, and the training, prediction and evaluation entry points
    (:mod:`colonorm.commands`: none of them imports torch before it runs)."""
    from colonorm.commands import evaluate, predict, predict_nr, train_nd, train_nr, view

    return {"folds": folds, "inspect": inspect, "train-nd": train_nd, "train-nr": train_nr, "predict": predict,
            "predict-nr": predict_nr, "evaluate": evaluate, "view": view}


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    with one_line_errors("colonorm"):  # json.JSONDecodeError is a ValueError
        if argv[:1]:  # deprecated flag names read as their new ones, one line on stderr each
            from colonorm.vocabulary import translate

            argv = argv[:1] + translate(argv[0], argv[1:])
        if argv[:1] == ["train-nd"]:  # the --preset gives the defaults of every other flag
            from colonorm.commands import train_nd
            from colonorm.config_io import config_from_cli

            train_nd(config_from_cli(argv[1:], "colonorm train-nd"))
            return
        if argv[:1] == ["train-nr"]:
            from colonorm.config_io import defaults_in, nr_config_from_cli

            if defaults_in(argv[1:], "colonorm train-nr").config is not None:  # its record: the defaults
                from colonorm.commands import train_nr

                train_nr(nr_config_from_cli(argv[1:], "colonorm train-nr"))
                return
        run_subcommands(commands(), "colonorm", "Surface-normal based colonoscopy reconstruction.", argv)


if __name__ == "__main__":
    main()
