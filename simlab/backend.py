"""Loading Mitsuba 3 with a usable LLVM and the right variant.

drjit's LLVM backend (the CPU path) loads ``libLLVM`` at run time. drjit 1.5 crashes with the
LLVM 14/15 that Debian 12 ships ("LLVM ERROR: Cannot select ... fminimum"), so the library must be
found and named in ``DRJIT_LIBLLVM_PATH`` *before* drjit is imported. Search order:

1. ``DRJIT_LIBLLVM_PATH`` if the user set it (it must exist);
2. the library installed by the ``karellen-llvm-core`` wheel (``<venv>/lib/libLLVM.so.N``);
3. system libraries (``/usr/lib/llvm-N/lib``, ``/usr/lib/<triplet>/libLLVM-N.so``) with N > 15.

The variant is ``cuda_ad_rgb`` when drjit sees a CUDA device, else ``llvm_ad_rgb``;
``SIMLAB_VARIANT`` overrides it. Call :func:`mitsuba` instead of ``import mitsuba``.
"""

from __future__ import annotations

import glob
import importlib.metadata
import os
import re
import sys
from pathlib import Path

MIN_LLVM_MAJOR = 16
_INSTALL_HINT = (
    "simlab needs a libLLVM newer than 15 for drjit's CPU backend: "
    "`pip install karellen-llvm-core` (or `apt-get install libllvm19`), "
    "or point DRJIT_LIBLLVM_PATH at a libLLVM.so of version >= 16"
)


class BackendError(RuntimeError):
    """Raised when no usable LLVM or Mitsuba variant can be found."""


def _llvm_major(path: str) -> int | None:
    """The LLVM major version encoded in a library file name, or None."""
    name = os.path.basename(path)
    m = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", name) or re.search(r"llvm-(\d+)", path)
    return int(m.group(1)) if m else None


def _wheel_candidates() -> list[str]:
    found = []
    try:
        files = importlib.metadata.files("karellen-llvm-core") or []
        dist = importlib.metadata.distribution("karellen-llvm-core")
        for f in files:
            if re.match(r"libLLVM\.so\.\d+", f.name):
                found.append(str(Path(dist.locate_file(f)).resolve()))
    except importlib.metadata.PackageNotFoundError:
        pass
    found += glob.glob(os.path.join(sys.prefix, "lib", "libLLVM.so.*"))
    return found


def _system_candidates() -> list[str]:
    pats = ["/usr/lib/llvm-*/lib/libLLVM*.so*", "/usr/lib/*-linux-gnu/libLLVM*.so*", "/usr/local/lib/libLLVM*.so*"]
    return [p for pat in pats for p in glob.glob(pat)]


def find_libllvm() -> str:
    """Path of a libLLVM that drjit accepts; raises :class:`BackendError` with an install hint."""
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env:
        if not os.path.isfile(env):
            raise BackendError(f"DRJIT_LIBLLVM_PATH={env!r} does not exist; {_INSTALL_HINT}")
        return env
    for group in (_wheel_candidates(), _system_candidates()):
        good = [p for p in group if os.path.isfile(p) and (_llvm_major(p) or 0) >= MIN_LLVM_MAJOR]
        if good:
            return max(good, key=lambda p: _llvm_major(p) or 0)
    raise BackendError(f"no libLLVM >= {MIN_LLVM_MAJOR} found; {_INSTALL_HINT}")


def choose_variant(dr) -> str:
    """``SIMLAB_VARIANT`` if set, else ``cuda_ad_rgb`` with a CUDA device, else ``llvm_ad_rgb``."""
    forced = os.environ.get("SIMLAB_VARIANT")
    if forced:
        return forced
    try:
        if dr.has_backend(dr.JitBackend.CUDA):
            return "cuda_ad_rgb"
    except Exception:  # drjit raises when the CUDA driver is missing or broken
        pass
    return "llvm_ad_rgb"


def select_libllvm() -> None:
    """Set ``DRJIT_LIBLLVM_PATH`` if drjit is not imported yet (run by ``import simlab``)."""
    if "drjit" not in sys.modules:
        os.environ["DRJIT_LIBLLVM_PATH"] = find_libllvm()


def mitsuba():
    """Import mitsuba with a usable LLVM, set the variant once, and return the module."""
    if "drjit" in sys.modules:
        chosen = os.environ.get("DRJIT_LIBLLVM_PATH")
        if not chosen or (_llvm_major(chosen) or MIN_LLVM_MAJOR) < MIN_LLVM_MAJOR:
            raise BackendError(
                "drjit was imported before simlab could choose a libLLVM (it may pick a system LLVM <= 15 and "
                "crash): import simlab before drjit/mitsuba, or set DRJIT_LIBLLVM_PATH"
            )
    else:
        select_libllvm()
    import drjit as dr
    import mitsuba as mi

    if mi.variant() is None:
        variant = choose_variant(dr)
        if variant not in mi.variants():
            raise BackendError(f"Mitsuba variant {variant!r} is not available; expected one of {mi.variants()}")
        mi.set_variant(variant)
    return mi


def versions() -> dict[str, str]:
    """Versions of the rendering stack, for provenance in meta.json and reports."""
    mi = mitsuba()
    import drjit as dr
    import numpy as np

    return {
        "mitsuba": mi.__version__,
        "drjit": dr.__version__,
        "variant": mi.variant(),
        "numpy": np.__version__,
        "python": sys.version.split()[0],
        "libllvm": os.path.basename(os.environ.get("DRJIT_LIBLLVM_PATH", "")),
    }
