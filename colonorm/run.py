"""What every run of colonorm (train-nd, train-nr, predict) shares: the device it runs on."""

from __future__ import annotations

from typing import Literal, get_args

import torch

Device = Literal["auto", "cpu", "cuda"]
"""Where a run computes: 'auto' (CUDA when torch sees a device, else the CPU), 'cpu' or 'cuda'."""
DEVICES: tuple[str, ...] = get_args(Device)


def pick_device(pref: str, local_rank: int = 0) -> torch.device:
    """The torch device of :data:`Device` ``pref``: 'auto' and 'cuda' take this process's local rank's
    GPU; 'cuda' without one, or any other name, is a ``ValueError``."""
    if pref not in DEVICES:
        raise ValueError(f"device: expected one of {DEVICES}, got {pref!r}")
    if pref == "cuda" and not torch.cuda.is_available():
        raise ValueError("device: 'cuda' asked for, but torch sees no CUDA device")
    if pref in ("auto", "cuda") and torch.cuda.is_available():
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device("cpu")
