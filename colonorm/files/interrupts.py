"""Command-line endings: Ctrl-C at clean boundaries (:class:`Interruptible`), bad input and interrupts as
one line (:func:`one_line_errors`), and a closed stdout ending a command quietly.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading


class Interrupted(Exception):
    """Ctrl-C stopped a long command at a clean boundary (its outputs are consistent; a rerun resumes)."""


class Interruptible:
    """``with Interruptible() as stop:`` a first Ctrl-C (SIGINT) or SIGTERM (what ``torchrun`` sends its
    workers) sets ``stop.requested`` for the loop to check at its next clean boundary; a second one
    interrupts at once. Outside the main thread it does nothing (Python delivers signals only there)."""

    def __init__(self):
        self.requested = False
        self._old = None
        self._pid = os.getpid()

    def _handler(self, signum, frame):
        if os.getpid() != self._pid:
            return  # a forked child (a DataLoader worker before its worker_init_fn): the parent stops the run
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\ninterrupt: stopping at the next clean boundary (Ctrl-C again to stop at once)", file=sys.stderr)

    def __enter__(self) -> "Interruptible":
        self._pid = os.getpid()
        if threading.current_thread() is threading.main_thread():
            self._old = {sig: signal.signal(sig, self._handler) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            for sig, old in self._old.items():
                signal.signal(sig, old)
            self._old = None


CLOSED_STDOUT_STATUS = 141
"""Exit status of a command whose reader closed stdout (``colonorm --help | head``): 128 + SIGPIPE, what
a shell reports for a tool the closed pipe ended."""


def _flush_stdout() -> None:
    """Flush stdout; a reader that closed it ends the command quietly with :data:`CLOSED_STDOUT_STATUS`."""
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        _end_on_closed_stdout()


def _end_on_closed_stdout() -> None:
    try:  # what is still buffered must not fail again when the interpreter exits
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # stdout is not a file (a test's capture)
        pass
    raise SystemExit(CLOSED_STDOUT_STATUS) from None


@contextlib.contextmanager
def one_line_errors(prog: str):
    """Around a command line: bad input (ValueError, OSError, including this module's errors) prints
    ``PROG: error: MESSAGE`` and exits with status 2; Ctrl-C (:class:`Interrupted` at a clean boundary,
    or a second Ctrl-C) prints ``PROG: interrupted: ...`` and exits with 130. No traceback either way.
    A closed stdout (a pipe into ``head``) ends the command quietly with :data:`CLOSED_STDOUT_STATUS`."""
    try:
        yield
        _flush_stdout()
    except SystemExit:  # --help and refusals print, then exit: their output is flushed here
        _flush_stdout()
        raise
    except BrokenPipeError:
        _end_on_closed_stdout()
    except (ValueError, OSError) as e:
        plain = isinstance(e, OSError) and e.errno is not None and e.strerror and e.filename is None
        print(f"{prog}: error: {e.strerror if plain else e}", file=sys.stderr)  # no '[Errno N]' prefix
        raise SystemExit(2) from None
    except Interrupted as e:
        print(f"{prog}: interrupted: {e}", file=sys.stderr)
        raise SystemExit(130) from None
    except KeyboardInterrupt:
        print(f"{prog}: interrupted (every file written so far is complete; running the command again resumes)", file=sys.stderr)
        raise SystemExit(130) from None


def ignore_interrupts(*_) -> None:
    """``worker_init_fn`` of DataLoader workers: Ctrl-C (sent to the whole process group) is the main
    process's to handle, at its next clean boundary. (Until this runs, the :class:`Interruptible` handler a
    forked worker inherits does nothing in it; SIGTERM stays torch's worker handler, which ends the worker
    quietly when the DataLoader itself sends it.)"""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
