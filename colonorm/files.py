"""Atomic writes and provenance shared by colonorm's writers (checkpoints, reports, predictions).

Every write goes to a temporary file beside its target, is flushed to disk, and is renamed into place,
so a killed run leaves either the old file or the new one (DESIGN.md, style rule 8).
"""

from __future__ import annotations

import os
import platform
import subprocess
import tempfile
from pathlib import Path


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to a temporary file beside ``path``, then rename it into place."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """:func:`atomic_write_bytes` of UTF-8 text."""
    atomic_write_bytes(path, text.encode())


def atomic_torch_save(obj, path: str | Path) -> None:
    """``torch.save`` to memory, then :func:`atomic_write_bytes`."""
    import io

    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def atomic_write_tiff(path: str | Path, array) -> None:
    """A TIFF (``tifffile``, any dtype tifffile writes) encoded in memory, then :func:`atomic_write_bytes`."""
    import io

    import tifffile

    buf = io.BytesIO()
    tifffile.imwrite(buf, array)
    atomic_write_bytes(path, buf.getvalue())


def git_revision() -> str | None:
    """Short revision of the checkout colonorm runs from (``+dirty`` with uncommitted changes under
    colonorm/), or None outside a git checkout."""
    here = Path(__file__).parent
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "."], cwd=here, capture_output=True, text=True, timeout=5).stdout.strip()
        return (rev + ("+dirty" if dirty else "")) or None
    except (OSError, subprocess.SubprocessError):
        return None


def versions() -> dict:
    """Versions of Python, colonorm and the libraries its numbers depend on (None: not installed)."""
    import importlib.metadata as md

    from colonorm import __version__

    out = {"colonorm": __version__, "python": platform.python_version()}
    for pkg in ("numpy", "scipy", "torch", "kornia", "trimesh", "scikit-image", "tifffile", "matplotlib", "pyvista"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out
