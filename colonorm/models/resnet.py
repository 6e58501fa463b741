"""ResNet-18 encoder with torchvision's parameter names (torchvision itself is not used).

The module tree mirrors ``torchvision.models.resnet18`` (``conv1``, ``bn1``, ``layer1.0.conv1``, ...,
``layer4.1.bn2``, ``layerN.0.downsample.{0,1}``), without ``fc``, so an ImageNet checkpoint a user
has on disk loads with :func:`load_torchvision_weights`; nothing is ever downloaded. With
``num_input_images = 2`` the first convolution takes 6 channels (two stacked RGB frames, Monodepth2's
pose encoder); ImageNet ``conv1`` weights are then repeated over the frames and divided by 2.

Input: ``(B, 3 * num_input_images, H, W)`` images in [0, 1] with H and W divisible by 32; the
encoder normalises them as ``(x - 0.45) / 0.225`` (Monodepth2). Output: five feature maps, channels
64, 64, 128, 256, 512 at 1/2, 1/4, 1/8, 1/16 and 1/32 of the input size.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from colonorm.geometry import check_images

NUM_CH_ENC = (64, 64, 128, 256, 512)
"""Channels of the five encoder feature maps."""


def conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride, 1, bias=False)


class BasicBlock(nn.Module):
    """torchvision's ``BasicBlock`` (two 3x3 convolutions, identity or 1x1 projection shortcut)."""

    expansion = 1

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = conv3x3(cin, cout, stride)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = conv3x3(cout, cout)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Encoder(nn.Module):
    """ResNet-18 feature pyramid (module docstring). ``num_input_images`` frames are stacked along channels."""

    def __init__(self, num_input_images: int = 1):
        super().__init__()
        if not isinstance(num_input_images, int) or num_input_images < 1:
            raise ValueError(f"num_input_images: expected an integer >= 1, got {num_input_images!r}")
        self.num_input_images = num_input_images
        self.in_channels = 3 * num_input_images
        self.conv1 = nn.Conv2d(self.in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = 64
        for i, (cout, stride) in enumerate(zip((64, 128, 256, 512), (1, 2, 2, 2)), start=1):
            setattr(self, f"layer{i}", nn.Sequential(BasicBlock(cin, cout, stride), BasicBlock(cout, cout)))
            cin = cout
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    num_ch_enc = NUM_CH_ENC

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """``(B, 3 * num_input_images, H, W)`` in [0, 1] -> five feature maps (module docstring)."""
        check_images("images", images, self.in_channels)
        x = (images - 0.45) / 0.225
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]


def load_torchvision_weights(encoder: ResNet18Encoder, path: str | Path) -> list[str]:
    """Load a torchvision ResNet-18 checkpoint (e.g. ``resnet18-f37072fd.pth``) from ``path`` into ``encoder``.

    Accepts a bare state dict or one under ``'state_dict'`` / ``'model'``, with or without a
    ``'module.'`` prefix; ``fc.*`` and ``num_batches_tracked`` entries are ignored. For a
    multi-frame encoder, ``conv1.weight`` ``(64, 3, 7, 7)`` is repeated over the frames and divided
    by their number. Returns the ignored keys. Raises ``FileNotFoundError`` for a missing file and
    ``ValueError`` naming the keys when names or shapes do not match.
    """
    from colonorm.files import load_torch_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"encoder weights: {path} does not exist (expected a torchvision ResNet-18 state dict, "
                                "e.g. resnet18-f37072fd.pth; nothing is downloaded)")
    state = load_torch_file(path, "encoder weights")
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and key in state and isinstance(state[key], dict):
            state = state[key]
    if not isinstance(state, dict):
        raise ValueError(f"encoder weights: {path}: expected a state dict, got {type(state).__name__}")
    state = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state.items()}
    ignored = sorted(k for k in state if k.startswith("fc.") or k.endswith("num_batches_tracked"))
    state = {k: v for k, v in state.items() if k not in ignored}
    own = encoder.state_dict()
    own_keys = {k for k in own if not k.endswith("num_batches_tracked")}
    missing, unexpected = sorted(own_keys - state.keys()), sorted(state.keys() - own_keys)
    if missing or unexpected:
        raise ValueError(f"encoder weights: {path}: not a torchvision ResNet-18 state dict: missing {len(missing)} keys "
                         f"({', '.join(missing[:4])}{', ...' if len(missing) > 4 else ''}), unexpected {len(unexpected)} "
                         f"({', '.join(unexpected[:4])}{', ...' if len(unexpected) > 4 else ''})")
    n = encoder.num_input_images
    w = state["conv1.weight"]
    if n > 1 and tuple(w.shape) == (64, 3, 7, 7):
        state["conv1.weight"] = w.repeat(1, n, 1, 1) / n
    bad = [f"{k}: expected {tuple(own[k].shape)}, got {tuple(v.shape)}" for k, v in state.items() if tuple(v.shape) != tuple(own[k].shape)]
    if bad:
        raise ValueError(f"encoder weights: {path}: shapes differ from ResNet-18: {'; '.join(bad[:3])}")
    encoder.load_state_dict(state, strict=False)
    return ignored
