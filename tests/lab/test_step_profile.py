"""``benchmarks/step_profile.py``'s count of convolution work. Oracle: the operation count of a convolution done by hand
(2 x outputs x inputs per output x kernel area; a transposed convolution: 2 x inputs x outputs per input x kernel area)."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import step_profile  # noqa: E402


def test_convolution_work_is_counted_per_part_from_the_shapes():
    model = torch.nn.Sequential()
    model.add_module("enc", torch.nn.Conv2d(3, 8, 3, padding=1))
    model.add_module("grouped", torch.nn.Conv2d(8, 4, (1, 3), padding=(0, 1), groups=2))
    model.add_module("up", torch.nn.ConvTranspose2d(4, 2, 4, stride=2, padding=1))
    x = torch.rand(2, 3, 10, 12)
    flops = step_profile.conv_flops(model, lambda: model(x))
    assert flops == {"enc": 2.0 * (2 * 8 * 10 * 12) * 3 * 9,
                     "grouped": 2.0 * (2 * 4 * 10 * 12) * (8 // 2) * 3,
                     "up": 2.0 * (2 * 4 * 10 * 12) * 2 * 16}
    assert model(x).shape == (2, 2, 20, 24)  # the transposed layer doubled the size: its work is per input pixel
    assert not model[0]._forward_hooks  # the hooks are gone
