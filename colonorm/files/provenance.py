"""What a run records of where it came from: the git revision and the versions of the libraries."""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path


def git_revision() -> str | None:
    """Short revision of the checkout colonorm runs from (``+dirty`` with uncommitted changes under
    colonorm/), or None outside a git checkout."""
    here = Path(__file__).parents[1]  # colonorm/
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
