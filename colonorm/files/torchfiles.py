"""Torch files: saved atomically, and read with ``weights_only=True`` (plain tensors and data only).
``torch`` is imported inside these functions only, never when this module is imported.
"""

from __future__ import annotations

import re
from pathlib import Path

from colonorm.files.atomic import atomic_write_bytes


def torch_bytes(obj) -> bytes:
    """``torch.save`` of ``obj`` into memory."""
    import io

    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def atomic_torch_save(obj, path: str | Path) -> None:
    """``torch.save`` to memory, then :func:`atomic_write_bytes`."""
    atomic_write_bytes(path, torch_bytes(obj))


class CheckpointError(ValueError):
    """A checkpoint or model file cannot be read (missing, truncated, not a torch file, or carrying code)."""


def load_torch_file(path: str | Path, what: str = "checkpoint", map_location="cpu"):
    """``torch.load(path, weights_only=True)``: plain tensors, numbers, strings, lists and dicts only.

    A file that carries pickled code (a callable, a class) is refused, never run. Every failure is a
    :class:`CheckpointError` naming the file."""
    import pickle

    import torch

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what}: {path} does not exist")
    if not path.is_file():
        raise CheckpointError(f"{what}: {path} is not a file")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{what}: {path} is empty")
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch warns about pickle protocols of foreign files; the error below says more
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        text = str(e)
        m = re.search(r"(unsupported GLOBAL \S+|Unsupported global: \S+ \S+)", text)
        if m:
            raise CheckpointError(f"{what}: {path} holds pickled objects other than tensors and plain data ({m.group(1)}); "
                                  "refusing to load it: unpickling it could run code") from None
        reason = next((ln.strip() for ln in text.splitlines() if ln.strip().startswith("Unsupported")), "not a torch file")
        raise CheckpointError(f"{what}: {path} is not a readable torch file ({reason[:160]})") from None
    except Exception as e:  # noqa: BLE001 - torch and pickle raise many types on corrupt files
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise CheckpointError(f"{what}: {path} is not a readable torch file (truncated or corrupt: {first[:160]})") from None
