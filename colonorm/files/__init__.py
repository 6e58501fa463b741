"""Safe writing shared by every command that writes files (simlab and colonorm alike).

* **Atomic writes.** Every file goes to a temporary name beside its target, is flushed to disk, and
  is renamed into place, so a killed run leaves either the old file or the new one (the project's
  style rule: writes are atomic). The file gets the permissions a plain ``open()`` would give (``0666 & ~umask``).
* **Owned folders** (:class:`OwnedFolder`). A command that writes into a folder locks it for its
  lifetime (an advisory ``flock`` on ``.colonorm.lock``; the kernel drops it when the process dies, so
  a stale lock never blocks) and records every file it writes, before writing it, in the folder's
  ``manifest.jsonl`` (path, size, SHA-256). Only files listed there are ever replaced or removed; a
  folder holding anything else is refused.
* **Interrupts** (:class:`Interruptible`): Ctrl-C asks a long loop to stop at its next clean
  boundary (a checkpoint, a frame) instead of raising in the middle of a write.

Torch-free and Mitsuba-free: simlab imports this module as well (``torch`` only inside
:func:`atomic_torch_save` and :func:`load_torch_file`).

The modules, one per job (this package re-exports their names): :mod:`~colonorm.files.atomic` (atomic
writes), :mod:`~colonorm.files.torchfiles` (torch files, saved and loaded), :mod:`~colonorm.files.owned`
(:class:`OwnedFolder`, its manifest and lock), :mod:`~colonorm.files.interrupts` (Ctrl-C, one-line errors,
a closed stdout) and :mod:`~colonorm.files.provenance` (git revision, versions).
"""

from colonorm.layout.codecs import tiff_bytes  # noqa: F401  (re-exported: the TIFF codec is the format layer's)
from colonorm.files.atomic import TEMP_TOKEN, atomic_write_bytes, atomic_write_text, atomic_write_tiff, file_mode
from colonorm.files.torchfiles import CheckpointError, atomic_torch_save, load_torch_file, torch_bytes
from colonorm.files.owned import (
    LOCK,
    MANIFEST,
    MANIFEST_FORMAT,
    MANIFEST_VERSION,
    FolderError,
    OwnedFolder,
    file_sha256,
    sha256,
)
from colonorm.files.interrupts import (
    CLOSED_STDOUT_STATUS,
    Interrupted,
    Interruptible,
    ignore_interrupts,
    one_line_errors,
)
from colonorm.files.provenance import git_revision, versions

__all__ = [
    "CLOSED_STDOUT_STATUS",
    "CheckpointError",
    "FolderError",
    "Interrupted",
    "Interruptible",
    "LOCK",
    "MANIFEST",
    "MANIFEST_FORMAT",
    "MANIFEST_VERSION",
    "OwnedFolder",
    "TEMP_TOKEN",
    "atomic_torch_save",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_tiff",
    "file_mode",
    "file_sha256",
    "git_revision",
    "ignore_interrupts",
    "load_torch_file",
    "one_line_errors",
    "sha256",
    "tiff_bytes",
    "torch_bytes",
    "versions",
]
