"""Numeric precision of the networks: bfloat16 autocast and channels_last where the hardware gains from them.

bfloat16 autocast runs the convolutions (and the other autocast-listed ops) in bfloat16 with float32
accumulation; on a CUDA GPU with bfloat16 support, and on a CPU with bfloat16 units (AVX-512 BF16 or
AMX: oneDNN then uses them), it is about twice as fast as float32 (``benchmarks/speed.py``). With
``channels_last`` the weights and images are stored NHWC, the layout oneDNN's and cuDNN's fast
convolution kernels use.

What stays float32, and why (each place casts with ``.float()`` or leaves autocast):

* the decoders' outputs: the sigmoid-to-depth map (``1 / (a + b s)`` spans 1..100 mm: bfloat16's 8-bit
  mantissa would quantise depth to ~0.4 %, coarser than the photometric gradients it must follow) and
  the normal normalisation;
* geometry: pixel rays and reprojection (pixel coordinates up to ~1000 need more than bfloat16's ~3
  significant digits), rigid transforms, the light field;
* every loss: SSIM's variances are differences of squares (``E[x^2] - E[x]^2``), which cancel
  catastrophically in bfloat16; masked means and the minimum over sources are sums over ~10^5 pixels.

The losses receive float32 maps, so only the networks' own arithmetic changes; that this does not
change what is learned is measured in ``benchmarks/precision.py`` against the seed-to-seed spread.
"""

from __future__ import annotations

import contextlib
import functools
from dataclasses import dataclass
from pathlib import Path

import torch


@functools.lru_cache(maxsize=1)
def cpu_has_bf16() -> bool:
    """Whether this CPU has bfloat16 arithmetic units (AVX-512 BF16 or AMX-BF16) that oneDNN uses."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        flags = ""
    if flags:
        words = set(flags.split())
        return bool({"avx512_bf16", "amx_bf16"} & words) and torch.backends.mkldnn.is_available()
    check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    try:
        return bool(check()) if check is not None else False
    except RuntimeError:
        return False


@dataclass(frozen=True)
class Precision:
    """The precision a run uses on its device (recorded in config.json, logs and predict.json)."""

    autocast: bool
    """bfloat16 autocast of the networks."""
    channels_last: bool
    """Networks and images in channels_last (NHWC) memory format."""
    device_type: str
    """'cpu' or 'cuda'."""
    reason: str
    """Why this precision (e.g. 'CPU without bfloat16 units: float32')."""

    @property
    def name(self) -> str:
        return "bfloat16" if self.autocast else "float32"

    def context(self):
        """``torch.autocast`` in bfloat16 when on, else a no-op context."""
        if not self.autocast:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device_type, dtype=torch.bfloat16)

    def model(self, model: torch.nn.Module) -> torch.nn.Module:
        """``model`` in the memory format (in place, returned)."""
        return model.to(memory_format=torch.channels_last) if self.channels_last else model

    def images(self, x: torch.Tensor) -> torch.Tensor:
        """A 4-D image batch in the memory format (same values)."""
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last and x.ndim == 4 else x

    def to_dict(self) -> dict:
        return {"networks": self.name, "channels_last": self.channels_last, "device": self.device_type, "reason": self.reason,
                "float32": "losses, geometry, depth and normal outputs (colonorm.precision)"}


def choose_precision(device: torch.device | str, amp: bool = True, amp_cpu: bool = True, channels_last: bool = True) -> Precision:
    """bfloat16 autocast where asked and the device gains from it, else float32.

    ``amp``: mixed precision at all; ``amp_cpu``: also on the CPU (only where it has bfloat16 units).
    ``channels_last`` follows the choice: it pays off with bfloat16 kernels (and is harmless otherwise).
    """
    dev = torch.device(device)
    if not amp:
        if dev.type == "cuda":  # cuDNN and cuBLAS round float32 to TF32 by default: float32 means float32
            torch.backends.cudnn.allow_tf32 = False
            torch.backends.cuda.matmul.allow_tf32 = False
            return Precision(False, channels_last, "cuda", "float32 asked for (amp off; TF32 off)")
        return Precision(False, channels_last, dev.type, "float32 asked for (amp off)")
    if dev.type == "cuda":
        if torch.cuda.is_available() and torch.cuda.is_bf16_supported():
            return Precision(True, channels_last, "cuda", "CUDA device with bfloat16 support")
        return Precision(False, channels_last, "cuda", "CUDA device without bfloat16 support: float32")
    if dev.type != "cpu":
        return Precision(False, False, dev.type, f"device {dev.type!r}: float32")
    if not amp_cpu:
        return Precision(False, channels_last, "cpu", "float32 on the CPU asked for (amp_cpu off)")
    if cpu_has_bf16():
        return Precision(True, channels_last, "cpu", "CPU with bfloat16 units (AVX-512 BF16 / AMX)")
    return Precision(False, channels_last, "cpu", "CPU without bfloat16 units: float32")


FLOAT32 = Precision(False, False, "cpu", "float32")
