"""What machine a benchmark ran on: the CPU model and the vector units that decide the networks' speed.

``describe()`` is written beside every timing: the same code runs about twice as fast in bfloat16 on a
CPU with AVX-512 BF16 / AMX as in float32 on one with AVX2 only.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

UNITS = (("avx2", "AVX2"), ("avx512f", "AVX-512"), ("avx512_bf16", "AVX-512 BF16"), ("amx_bf16", "AMX"))
"""(/proc/cpuinfo flag, name) of the vector units that matter here, from the oldest."""


def cpu_info(text: str | None = None) -> dict:
    """``{"model": ..., "units": [...]}`` from ``/proc/cpuinfo`` (or ``text``); the platform's processor name elsewhere."""
    if text is None:
        p = Path("/proc/cpuinfo")
        text = p.read_text(errors="replace") if p.is_file() else ""
    model, flags = None, set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and model is None:
            model = value.strip()
        elif key.strip() == "flags" and not flags:
            flags = set(value.split())
    return {"model": model or platform.processor() or "unknown CPU", "units": [name for flag, name in UNITS if flag in flags]}


def describe() -> dict:
    """The machine: CPU model, vector units, logical CPUs, platform."""
    return {**cpu_info(), "cpu_count": os.cpu_count(), "platform": platform.platform()}


def one_line(m: dict | None = None) -> str:
    """``AMD EPYC (AVX2), 2 CPUs`` for a report."""
    m = describe() if m is None else m
    return f"{m['model']} ({', '.join(m['units']) or 'no AVX2'}), {m['cpu_count']} CPUs"
