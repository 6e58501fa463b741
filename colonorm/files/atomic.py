"""Atomic writes: every file goes to a temporary name beside its target, is flushed to disk, and is
renamed into place, with the permissions a plain ``open()`` would give (``0666 & ~umask``).
"""

from __future__ import annotations

import errno
import os
import re
import secrets
import tempfile
from pathlib import Path

from colonorm.layout.codecs import tiff_bytes


TEMP_TOKEN = secrets.token_hex(8)
"""This process's mark on the temporaries of its atomic writes (``.NAME.<token>XXXXXXXX.tmp``). An owned folder
records it in its manifest before the first file is written, so a later run removes only temporaries that a
recorded run made, never a user's file that merely looks like one."""
_TMP = re.compile(r"^\.(?P<target>.+)\.(?P<token>[0-9a-f]{16})[a-z0-9_]{8}\.tmp$")


def file_mode() -> int:
    """The permission bits a plain ``open(path, 'w')`` gives a new file: ``0o666 & ~umask``."""
    try:  # Linux: read the umask without changing it (os.umask would race with other threads)
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def _mount_point(path: Path) -> Path:
    """The mount point of the file system that holds ``path`` (or its nearest existing parent)."""
    p = Path(os.path.abspath(path))
    while not os.path.lexists(p) and p != p.parent:
        p = p.parent
    try:
        dev = os.lstat(p).st_dev
        while p != p.parent and os.lstat(p.parent).st_dev == dev:
            p = p.parent
    except OSError:
        pass
    return p


def _os_error(path: Path, e: OSError) -> OSError:
    """``e`` with a message that names ``path`` (disk full, read-only folder, ...)."""
    if e.errno == errno.ENOSPC:
        message = f"no space left on {_mount_point(path)} writing {path}"
    else:
        message = f"{path}: cannot write ({e.strerror or e})"
    return type(e)(e.errno, message) if e.errno is not None else OSError(message)


def atomic_write_bytes(path: str | Path, data: bytes, exclusive: bool = False) -> None:
    """Write ``data`` to a temporary file beside ``path``, flush it to disk, then rename it into place.

    ``exclusive``: take the name only if nothing holds it at that instant (a hard link of the flushed temporary,
    which fails on an existing name; where the file system has no hard links, the name is claimed with
    ``O_EXCL`` first), so a file that appeared after the caller's check is never replaced: FileExistsError.
    Raises OSError naming ``path`` (a folder in its place, disk full, no permission)."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, f"{path}: is a folder, expected a file name")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{TEMP_TOKEN}", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise _os_error(path, e) from None
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), file_mode())
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if exclusive:
            _link_exclusive(tmp, path)
            if os.path.lexists(tmp):  # the hard link's other name
                os.unlink(tmp)
        else:
            os.replace(tmp, path)
    except BaseException as e:
        if os.path.lexists(tmp):
            os.unlink(tmp)
        if isinstance(e, FileExistsError):
            raise FileExistsError(errno.EEXIST, f"{path}: exists") from None
        if isinstance(e, OSError):
            raise _os_error(path, e) from None
        raise


def _link_exclusive(tmp: str, path: Path) -> None:
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise
    except OSError as e:
        if e.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK, errno.ENOSYS, errno.EXDEV):
            raise
        # no hard links on this file system: claim the name exclusively, then move the temporary onto it
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, file_mode()))
        try:
            os.replace(tmp, path)
        except OSError:
            os.unlink(path)  # the empty file this call just claimed
            raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """:func:`atomic_write_bytes` of UTF-8 text."""
    atomic_write_bytes(path, text.encode())


def atomic_write_tiff(path: str | Path, array) -> None:
    """:func:`colonorm.layout.tiff_bytes`, then :func:`atomic_write_bytes`."""
    atomic_write_bytes(path, tiff_bytes(array))
