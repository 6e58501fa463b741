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
