"""NormDepth's networks: a depth decoder and a normal decoder on one ResNet-18 encoder, and a pose network.

Shapes and conventions (see :mod:`colonorm.geometry`): images ``(B, 3, H, W)`` in [0, 1] with H and
W divisible by 32 and at least 64; intrinsics ``K`` ``(B, 3, 3)`` in pixels of the input resolution; depth is
z-depth in mm; normals are unit vectors in the OpenCV camera frame facing the camera
(``n . ray <= 0``); poses are ``(B, 4, 4)`` ``src_T_tgt`` (target-camera points into the source
camera), translation in mm.

* Depth decoder: Monodepth2's layout (decoder channels 16, 32, 64, 128, 256, ELU, reflection
  padding, nearest x2 upsampling, skip connections), a sigmoid at scales 0..3 mapped to depth by
  ``depth = 1 / (1/max_d + (1/min_d - 1/max_d) * sigmoid)``. Scale ``s`` has size ``H/2^s x W/2^s``.
* Normal decoder: the same layout ending in 3 channels (at ``normal_scales`` scales, default 1), L2-normalised, then reflected about the
  plane orthogonal to the pixel's viewing ray where it faces away (``n - 2 max(0, n . r) r`` with
  ``r`` the unit ray): continuous, unit-preserving, and guaranteed to face the camera.
* Pose network: a separate ResNet-18 on two frames stacked to 6 channels; squeeze 1x1 to 256, two
  3x3 convolutions, 1x1 to 6, spatial mean, times 0.01: axis-angle (rad) and translation (times
  ``pose_translation_mm``, mm). Given the pair ``(a, b)`` in temporal order it predicts
  ``b_T_a``; a source before the target is inverted, as in Monodepth2.
"""

from __future__ import annotations

from dataclasses import dataclass

import kornia
import torch
import torch.nn.functional as F
from torch import nn

from colonorm.geometry import check_images, check_intrinsics, face_camera, invert_rigid, rays, resize_intrinsics, unit
from colonorm.models.resnet import NUM_CH_ENC, ResNet18Encoder
from colonorm.configs import ModelConfig  # noqa: F401  (defined there, torch-free)

NUM_CH_DEC = (16, 32, 64, 128, 256)


# ----------------------------------------------------------------------------------------------
# Pure functions
# ----------------------------------------------------------------------------------------------


def sigmoid_to_depth(sigmoid: torch.Tensor, min_depth_mm: float, max_depth_mm: float) -> torch.Tensor:
    """Monodepth2's ``1 / (1/max_d + (1/min_d - 1/max_d) * sigmoid)``, same shape, mm."""
    lo, hi = 1.0 / max_depth_mm, 1.0 / min_depth_mm
    return 1.0 / (lo + (hi - lo) * sigmoid)


def pose_from_params(axisangle: torch.Tensor, translation_mm: torch.Tensor) -> torch.Tensor:
    """``(B, 3)`` axis-angle (rad) and translation (mm) -> ``(B, 4, 4)`` ``[R | t]``."""
    B = axisangle.shape[0]
    T = torch.zeros(B, 4, 4, dtype=axisangle.dtype, device=axisangle.device)
    T[:, :3, :3] = kornia.geometry.conversions.axis_angle_to_rotation_matrix(axisangle)
    T[:, :3, 3] = translation_mm
    T[:, 3, 3] = 1.0
    return T


# ----------------------------------------------------------------------------------------------
# Modules
# ----------------------------------------------------------------------------------------------


class Conv3x3(nn.Module):
    """Reflection-padded 3x3 convolution."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(cin, cout, 3)

    def forward(self, x):
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """Conv3x3 + ELU."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = Conv3x3(cin, cout)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x):
        return self.nonlin(self.conv(x))


class Decoder(nn.Module):
    """Monodepth2's depth-decoder layout with ``out_channels`` raw outputs at ``num_scales`` scales.

    ``forward(features)`` returns a list, scale 0 first, of ``(B, out_channels, H/2^s, W/2^s)``
    (no final activation).
    """

    def __init__(self, out_channels: int, num_scales: int = 4, num_ch_enc=NUM_CH_ENC):
        super().__init__()
        self.num_scales = num_scales
        self.convs = nn.ModuleDict()
        for i in range(4, -1, -1):
            cin = num_ch_enc[-1] if i == 4 else NUM_CH_DEC[i + 1]
            self.convs[f"upconv_{i}_0"] = ConvBlock(cin, NUM_CH_DEC[i])
            cin = NUM_CH_DEC[i] + (num_ch_enc[i - 1] if i > 0 else 0)
            self.convs[f"upconv_{i}_1"] = ConvBlock(cin, NUM_CH_DEC[i])
        for s in range(num_scales):
            self.convs[f"outconv_{s}"] = Conv3x3(NUM_CH_DEC[s], out_channels)

    def forward(self, features: list[torch.Tensor], return_features: bool = False):
        """Raw outputs per scale; with ``return_features`` also the full-resolution features ``(B, 16, H, W)``."""
        out = [None] * self.num_scales
        x = features[-1]
        for i in range(4, -1, -1):
            x = self.convs[f"upconv_{i}_0"](x)
            x = F.interpolate(x, scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.convs[f"upconv_{i}_1"](x)
            if i < self.num_scales:
                out[i] = self.convs[f"outconv_{i}"](x)
        return (out, x) if return_features else out


class PoseDecoder(nn.Module):
    """Monodepth2's pose decoder for one frame pair: ``(B, 512, h, w)`` -> axis-angle, translation ``(B, 3)`` each (raw x 0.01)."""

    def __init__(self, num_ch_in: int = 512):
        super().__init__()
        self.squeeze = nn.Conv2d(num_ch_in, 256, 1)
        self.pose_0 = nn.Conv2d(256, 256, 3, 1, 1)
        self.pose_1 = nn.Conv2d(256, 256, 3, 1, 1)
        self.pose_2 = nn.Conv2d(256, 6, 1)
        self.relu = nn.ReLU()

    def forward(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.relu(self.squeeze(feature))
        x = self.relu(self.pose_0(x))
        x = self.relu(self.pose_1(x))
        x = 0.01 * self.pose_2(x).mean((2, 3))
        return x[:, :3], x[:, 3:]


@dataclass
class NormDepthOutput:
    """What :class:`NormDepth` predicts (shapes in the module docstring; S sources)."""

    depth_mm: list[torch.Tensor]
    """Target depth per scale, ``(B, 1, H/2^s, W/2^s)``, mm."""
    normals_cam: list[torch.Tensor] | None
    """Target unit normals per scale (``normal_scales`` of them), ``(B, 3, H/2^s, W/2^s)``, facing the camera (None without the normal decoder)."""
    src_T_tgt: list[torch.Tensor] | None = None
    """Per source, ``(B, 4, 4)`` target-to-source transform, mm (None without sources)."""
    axisangle: torch.Tensor | None = None
    """``(B, S, 3)`` raw pose output (rad) of each frame pair in temporal order."""
    translation_mm: torch.Tensor | None = None
    """``(B, S, 3)`` raw pose output (mm) of each frame pair in temporal order."""
    source_depth_mm: list[torch.Tensor] | None = None
    """Per source, its full-resolution depth ``(B, 1, H, W)`` (when asked for: L_depth needs it)."""
    source_normals_cam: list[torch.Tensor] | None = None
    """Per source, its full-resolution normals ``(B, 3, H, W)`` (when asked for: L_norm needs them)."""


class NormDepth(nn.Module):
    """Depth (+ normal) network and pose network; ``normals=False`` in the config gives Monodepth2.

    ``forward(target, K, sources, source_offsets, source_geometry)`` runs everything training needs
    in one call (so DistributedDataParallel sees one forward); :meth:`predict_depth` and
    :meth:`predict_pose` are the inference entry points.
    """

    def __init__(self, cfg: ModelConfig = ModelConfig()):
        super().__init__()
        self.cfg = cfg
        self.encoder = ResNet18Encoder(1)
        self.depth_decoder = Decoder(1, cfg.num_scales)
        self.normal_decoder = Decoder(3, cfg.normal_scales) if cfg.normals and cfg.normal_head == "decoder" else None
        self.normal_head = Conv3x3(NUM_CH_DEC[0], 3) if cfg.normals and cfg.normal_head == "shared" else None
        self.pose_encoder = ResNet18Encoder(2)
        self.pose_decoder = PoseDecoder(NUM_CH_ENC[-1])

    @property
    def has_normals(self) -> bool:
        """Whether the network predicts normals (False: the Monodepth2 baseline)."""
        return self.normal_decoder is not None or self.normal_head is not None

    # -- depth and normals ------------------------------------------------------------------

    def predict_depth(self, images: torch.Tensor, K: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor] | None]:
        """``(B, 3, H, W)`` images and ``(B, 3, 3)`` intrinsics -> (depth per scale, normals per scale or None), float32."""
        check_images("images", images, 3)
        if min(images.shape[-2:]) < 64:
            raise ValueError(f"images: expected height and width >= 64 (the decoders' reflection padding needs 2 pixels at 1/32), "
                             f"got {images.shape[-2]}x{images.shape[-1]}")
        check_intrinsics(K, images)
        feats = self.encoder(images)
        raw_depth, top = self.depth_decoder(feats, return_features=True)
        depth = [sigmoid_to_depth(torch.sigmoid(d.float()), self.cfg.min_depth_mm, self.cfg.max_depth_mm) for d in raw_depth]
        if not self.has_normals:
            return depth, None
        normals = []
        raw = self.normal_decoder(feats) if self.normal_decoder is not None else [self.normal_head(top)]
        with torch.autocast(images.device.type, enabled=False):  # rays need float32 (pixel coordinates up to ~1000)
            for s, n in enumerate(raw):
                K_s = resize_intrinsics(K.float(), 2.0**-s, 2.0**-s)
                normals.append(face_camera(unit(n.float(), eps=1e-6), rays(K_s, n.shape[-2], n.shape[-1])))
        return depth, normals

    # -- pose ---------------------------------------------------------------------------------

    def pair_pose(self, earlier: torch.Tensor, later: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw pose of a frame pair in temporal order: axis-angle (rad) and translation (mm) of ``later_T_earlier``, ``(B, 3)`` each."""
        check_images("earlier", earlier, 3)
        check_images("later", later, 3)
        if earlier.shape != later.shape:
            raise ValueError(f"later: expected the shape of earlier {tuple(earlier.shape)}, got {tuple(later.shape)}")
        aa, t = self.pose_decoder(self.pose_encoder(torch.cat([earlier, later], 1))[-1])
        return aa.float(), t.float() * self.cfg.pose_translation_mm

    def predict_pose(self, target: torch.Tensor, source: torch.Tensor, offset: int) -> torch.Tensor:
        """``src_T_tgt`` ``(B, 4, 4)`` for a source ``offset`` frames from the target (negative: before it)."""
        if offset == 0:
            raise ValueError("offset: expected a non-zero frame offset of the source, got 0")
        aa, t = self.pair_pose(source, target) if offset < 0 else self.pair_pose(target, source)
        with torch.autocast(target.device.type, enabled=False):
            T = pose_from_params(aa, t)
            return invert_rigid(T) if offset < 0 else T

    # -- training ----------------------------------------------------------------------------

    def forward(self, target: torch.Tensor, K: torch.Tensor, sources: torch.Tensor | None = None,
                source_offsets: tuple[int, ...] | None = None, source_geometry: bool = False) -> NormDepthOutput:
        """Target depth/normals, and with ``sources`` ``(B, S, 3, H, W)`` their poses (and their own depth/normals).

        ``source_offsets``: frame offset of each source (negative = before the target; default
        ``(-1, +1)`` for S = 2). ``source_geometry``: also predict the sources' full-resolution depth
        and normals (one encoder pass on target and sources together).
        """
        check_images("target", target, 3)
        B = target.shape[0]
        if sources is None:
            depth, normals = self.predict_depth(target, K)
            return NormDepthOutput(depth, normals)
        if not isinstance(sources, torch.Tensor) or sources.ndim != 5 or sources.shape[0] != B or sources.shape[2:] != target.shape[1:]:
            got = tuple(sources.shape) if isinstance(sources, torch.Tensor) else type(sources).__name__
            raise ValueError(f"sources: expected shape ({B}, S, {', '.join(map(str, target.shape[1:]))}), got {got}")
        S = sources.shape[1]
        offsets = tuple(source_offsets) if source_offsets is not None else ((-1, 1) if S == 2 else None)
        if offsets is None or len(offsets) != S or any(o == 0 for o in offsets):
            raise ValueError(f"source_offsets: expected {S} non-zero frame offsets, got {source_offsets}")
        out = NormDepthOutput([], None)
        if source_geometry:
            allimg = torch.cat([target] + [sources[:, i] for i in range(S)], 0)
            depth, normals = self.predict_depth(allimg, K.repeat(S + 1, 1, 1))
            out.depth_mm = [d[:B] for d in depth]
            out.source_depth_mm = [depth[0][B * (i + 1):B * (i + 2)] for i in range(S)]
            if normals is not None:
                out.normals_cam = [n[:B] for n in normals]
                out.source_normals_cam = [normals[0][B * (i + 1):B * (i + 2)] for i in range(S)]
        else:
            out.depth_mm, out.normals_cam = self.predict_depth(target, K)
        # all frame pairs through the pose encoder at once, in temporal order
        earlier = torch.cat([sources[:, i] if o < 0 else target for i, o in enumerate(offsets)], 0)
        later = torch.cat([target if o < 0 else sources[:, i] for i, o in enumerate(offsets)], 0)
        aa, t = self.pair_pose(earlier, later)
        out.axisangle = aa.reshape(S, B, 3).transpose(0, 1)
        out.translation_mm = t.reshape(S, B, 3).transpose(0, 1)
        out.src_T_tgt = []
        with torch.autocast(target.device.type, enabled=False):  # rigid transforms in float32
            for i, o in enumerate(offsets):
                T = pose_from_params(out.axisangle[:, i], out.translation_mm[:, i])
                out.src_T_tgt.append(invert_rigid(T) if o < 0 else T)
        return out
