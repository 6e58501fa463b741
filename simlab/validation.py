"""Checks of configuration values shared by simlab's configs: one-line ``ValueError`` messages
``"<field>: expected <what>, got <value>"``."""

from __future__ import annotations

import math

import numpy as np


def is_int(value: object) -> bool:
    """An integer (Python or numpy), not a bool."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_real(value: object) -> bool:
    """A finite real number (Python or numpy), not a bool."""
    return (
        isinstance(value, (int, float, np.integer, np.floating))
        and not isinstance(value, (bool, np.bool_))
        and math.isfinite(float(value))
    )


def is_range(value: object, lo: float = 0.0) -> bool:
    """A ``(low, high)`` pair of finite reals with ``lo < low <= high``."""
    return isinstance(value, (tuple, list)) and len(value) == 2 and all(is_real(v) for v in value) and lo < value[0] <= value[1]


def fail(name: str, expected: str, got: object) -> None:
    """Raise the one-line ``ValueError`` of a field ``name`` that is not ``expected``."""
    raise ValueError(f"{name}: expected {expected}, got {got!r}")


# -- what a render needs: memory and disk, estimated from the config before anything is written -------

RENDER_BYTES_PER_PIXEL = 64
"""Memory per pixel while a frame renders: the float32 film and its AOVs (colour, albedo, normals, depth,
positions, masks) and the decoded outputs; a lower bound of what Mitsuba and the encoders hold at once."""
TRAJECTORY_BYTES_PER_FRAME = 256
"""Memory per frame of the planned trajectory: its pose (4 x 4 float64), view type and sampled path."""
DISK_BYTES_PER_PIXEL = 8
"""Disk per pixel of a frame: the uncompressed uint16 depth (2 bytes) and normals (6 bytes) TIFFs; the PNGs come on top."""


def render_estimate(width: int, height: int, frames: int) -> tuple[int, int]:
    """``(memory, disk)`` in bytes that one sequence of ``frames`` frames at ``width`` x ``height`` needs at
    least: memory while it renders, disk when it is written."""
    pixels = int(width) * int(height)
    return pixels * RENDER_BYTES_PER_PIXEL + int(frames) * TRAJECTORY_BYTES_PER_FRAME, int(frames) * pixels * DISK_BYTES_PER_PIXEL


def machine_memory() -> int | None:
    """Physical memory of this machine in bytes (None: unknown)."""
    import os

    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def free_disk(path) -> int | None:
    """Free bytes on the file system that holds ``path`` (or its nearest existing parent; None: unknown)."""
    import shutil
    from pathlib import Path

    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return None


def _bytes_in(path) -> int:
    """Bytes of the files under ``path`` (0: none there)."""
    import os

    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


def _gib(n: int) -> str:
    return f"{n / 2**30:.1f} GiB"


def check_fits(sequences: list[tuple[int, int, int]], out, keys: tuple[str, str] = ("frames", "resolution"),
               memory: int | None = None, disk: int | None = None) -> None:
    """One-line ``ValueError`` when the sequences ``(width, height, frames)`` cannot be rendered on this machine
    into ``out``: one needs more memory than the machine has, or all together more disk than is free there.
    ``keys``: the names of the frame-count and resolution settings the message points at. ``memory`` and
    ``disk`` stand in for this machine's (tests)."""
    if not sequences:
        return
    memory = machine_memory() if memory is None else memory
    disk = free_disk(out) if disk is None else disk
    if disk is not None:
        disk += _bytes_in(out)  # what a rerun replaces or keeps is already on the disk
    frames_key, resolution_key = keys
    w, h, n = max(sequences, key=lambda s: render_estimate(*s)[0])
    need = render_estimate(w, h, n)[0]
    if memory is not None and need > memory:
        key = resolution_key if w * h * RENDER_BYTES_PER_PIXEL >= n * TRAJECTORY_BYTES_PER_FRAME else frames_key
        raise ValueError(f"{key}: a sequence of {n} frames at {w}x{h} needs at least {_gib(need)} of memory to render, "
                         f"this machine has {_gib(memory)}; lower {frames_key} or {resolution_key}")
    total = sum(render_estimate(*s)[1] for s in sequences)
    if disk is not None and total > disk:
        raise ValueError(f"{frames_key}: {len(sequences)} sequence{'s' if len(sequences) > 1 else ''} of {n} frames at "
                         f"{w}x{h} need at least {_gib(total)} of disk, {out} has {_gib(disk)} free; lower {frames_key} or "
                         f"{resolution_key}")
