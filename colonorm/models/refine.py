"""NR, the normal-depth refinement stage (docs/METHOD.md section 2; Lichy et al.'s FastNFPS layout).

Conventions: as :mod:`colonorm.geometry` (OpenCV camera frame, pixel centres at integers, z-depth in
mm, unit normals facing the camera, ``(B, C, H, W)`` tensors, ``K`` ``(B, 3, 3)`` in pixels of the
tensor's own resolution).

One refinement step at a scale with current depth ``D`` (normalised to masked mean 1):

1. ``F, A = light_field(D, K_s, mu)`` (:mod:`colonorm.lightfield`), ``N_in = normals_from_depth(D)``;
2. :class:`NormalNet` on ``[RGB / masked mean, F, A, N_in, mask]`` (11 channels) predicts a residual;
   ``N = normalise(N_in + residual)``, reflected to face the camera;
3. the integrator turns ``N`` into the new depth: :class:`NeuralIntegrator` (a small U-net on the
   residuals between the normal-implied log-depth gradients and those of ``D``, plus the mask, with
   a tanh-bounded update ``log D <- log D + max_log_step tanh(.)``), or the analytic least-squares
   solve :func:`colonorm.integrate.integrate_normals` (phase 1 of training).

Recursion (:func:`refine`): scales from the coarsest (smaller side in [coarsest, 2 coarsest), or
the full image when it is smaller) to the input size, each twice the previous; ``iterations`` steps
("n x NR") at every scale **(choice: n refinement passes per scale, FastNFPS-style; the paper does
not say how iterations and scales interleave)**; between scales depth and normals are upsampled
bilinearly. The networks are shared across scales and iterations (unless ``separate_first_scale``).
Start: the "flat init" (constant depth, normals (0, 0, -1)) or a given depth and optionally normals
(the "ND init": NormDepth's output, or any precomputed maps), area-downsampled to the coarsest scale.
Depth is scale-free inside (divided by the masked mean of the initial depth, and renormalised to
masked mean 1 before each step, since ``A`` depends on scale); the outputs are multiplied back by the
initial depth's masked mean (so a flat init's outputs have masked mean ``flat_depth``).

``normal_input`` picks ``N_in``: ``'depth'`` (default; docs/METHOD.md section 2, the paper: normals computed from the
current depth) or ``'previous'`` (the previous step's refined normals, upsampled between scales; the
given initial normals on the first step).

The light (``mu``, ``profile``, ``light_offset``) is what ``colonorm train-nr --light`` resolved
(:class:`colonorm.lightfield.LightModel`, recorded with the model). An offset light is placed at
``light_offset`` mm against the depth in mm, i.e. at the initial depth's scale (the flat init's scale
is ``flat_depth`` mm); a co-located light is scale-free.

**Against FastNFPS** (Lichy et al.'s public code, ``dlichy/FastNFPSCode``, ``models/multiscale_net.py``,
``models/normal_pred_net.py``, ``models/normal_integration_net.py``, ``models/resnet_module.py``,
``train.py``), each difference is a field below or a fixed choice stated here:

* ``detach_between_scales`` (FastNFPS: ``detach_scale=True``, the upsampled depth and normals are
  detached before every scale) - default False here: the loss of a later scale also trains the
  earlier scales' outputs (the behaviour of every model trained so far).
* ``separate_first_scale`` (FastNFPS: ``*_base`` normal and integration networks for the first
  scale, which starts from the flat init, and ``*_rec`` networks shared by every later scale) -
  default False here: one normal net and one integrator for every step, the paper's single NR.
* ``detach_integration`` (FastNFPS: ``detach_integration=True``, the integration net gets detached
  normals, so depth losses train only the integrator) - default False here: training phase 1 trains
  the normal net through the differentiable analytic solve, which the detach would cut.
* BatchNorm (FastNFPS: ``nn.BatchNorm2d`` after every convolution of both networks, trained with
  batch size 1 by default) - **fixed choice: none here.** The networks are shared across scales, so
  one set of running statistics would mix 64-pixel and full-size features; NR runs on single frames
  at inference and trains on batches of 1-4; phase 2 freezes the normal net through
  ``requires_grad``, which would not stop BatchNorm from updating its running statistics; and a
  bit-for-bit resume is simpler without buffers. The near-identity start (small last layer, residual
  added to the input normal) gives the stable start instead. Not measured against BatchNorm.
* Fixed choices of the layout (docs/METHOD.md section 2's description): residual blocks end with a ReLU after the
  sum (FastNFPS: no ReLU after the sum), the normal net has additive skips between levels (FastNFPS:
  none), the integrator is a 16-wide plain U-net (FastNFPS: 32-wide, residual blocks, bicubic
  upsampling); ``iterations`` passes per scale (FastNFPS: one); three training phases (FastNFPS: one
  end-to-end loss).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from colonorm.geometry import check_depth, check_intrinsics, check_tensor, face_camera, normals_from_depth, rays, resize_intrinsics, unit
from colonorm.integrate import FactorCache, depth_log_gradients, integrate_normals, log_depth_gradients
from colonorm.lightfield import LightModel, light_field
from colonorm.precision import FLOAT32, Precision
from colonorm.configs import INTEGRATORS, NORMAL_INPUTS, RefineConfig  # noqa: F401  (defined there, torch-free)

SPIKE_FACTOR = 10.0
"""A refinement step whose depth leaves its input depth by more than this factor at some masked pixel
is an integration spike (:attr:`Refinement.jumps`; counted by train-nr). A healthy step moves a pixel by
well under 3x (the neural integrator cannot move it by more than ``exp(max_log_step)``)."""




@dataclass
class Refinement:
    """Outputs of every refinement step, coarsest first (``iterations`` steps per scale).

    ``depths[i]`` ``(B, 1, h, w)`` mm (up to the scale of the initial depth), ``normals[i]``
    ``(B, 3, h, w)`` the refined normals that produced it, ``K[i]`` and ``masks[i]`` (bool) at that
    resolution, ``scale[i]`` the scale index (0 = coarsest), ``iteration[i]`` the step at that scale.
    ``jumps[i]`` ``(B,)`` (detached) is that step's largest ``|log(D_out / D_in)|`` over the mask, the
    new depth against the depth the step started from (both at masked mean 1): the spike diagnostic
    (:data:`SPIKE_FACTOR`, :meth:`spikes`).
    """

    depths: list[torch.Tensor] = field(default_factory=list)
    normals: list[torch.Tensor] = field(default_factory=list)
    K: list[torch.Tensor] = field(default_factory=list)
    masks: list[torch.Tensor] = field(default_factory=list)
    scale: list[int] = field(default_factory=list)
    iteration: list[int] = field(default_factory=list)
    jumps: list[torch.Tensor] = field(default_factory=list)

    def spikes(self, factor: float = SPIKE_FACTOR) -> int:
        """How many (step, image) pairs moved some pixel by more than ``factor`` (integration spikes)."""
        return int(sum(int((j > math.log(factor)).sum()) for j in self.jumps))

    @property
    def depth(self) -> torch.Tensor:
        """Final depth at the input resolution, ``(B, 1, H, W)`` mm."""
        return self.depths[-1]

    @property
    def normal(self) -> torch.Tensor:
        """Final refined normals at the input resolution, ``(B, 3, H, W)``."""
        return self.normals[-1]


# ----------------------------------------------------------------------------------------------
# Pure helpers
# ----------------------------------------------------------------------------------------------


def scale_sizes(height: int, width: int, coarsest: int = 64) -> list[tuple[int, int]]:
    """Image sizes ``(h, w)`` of the recursion, coarsest first, ending with ``(height, width)``.

    Halves (rounding up) while the smaller side of the next scale stays >= ``coarsest``.
    """
    sizes = [(height, width)]
    while min(sizes[-1]) // 2 >= coarsest:
        h, w = sizes[-1]
        sizes.append(((h + 1) // 2, (w + 1) // 2))
    return sizes[::-1]


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` ``(B, C, H, W)`` over the mask ``(B, 1, H, W)`` and all channels, ``(B, 1, 1, 1)``."""
    m = mask.to(x.dtype).expand_as(x)
    return (x * m).sum((1, 2, 3), keepdim=True) / m.sum((1, 2, 3), keepdim=True).clamp(min=1.0)


def _resize(x: torch.Tensor, size: tuple[int, int], mode: str) -> torch.Tensor:
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if mode == "area":
        return F.interpolate(x, size=size, mode="area")
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def _pad_to(x: torch.Tensor, multiple: int) -> tuple[torch.Tensor, tuple[int, int]]:
    H, W = x.shape[-2:]
    ph, pw = (-H) % multiple, (-W) % multiple
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph), mode="replicate")
    return x, (H, W)


# ----------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------


class ResBlock(nn.Module):
    """``relu(x + conv3(relu(conv3(x))))``."""

    def __init__(self, channels: int):
        super().__init__()
        self.c1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.c2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.c2(F.relu(self.c1(x))))


class NormalNet(nn.Module):
    """FastNFPS normal refinement: conv7 -> ResBlocks(w) -> stride 2 -> ResBlocks(2w) -> stride 2 ->
    ResBlock(4w) -> transposed convs back up (additive skips) -> conv7 to 3 channels.

    ``forward(x, n_in, ray_dirs)``: ``x`` ``(B, in_channels, H, W)``, ``n_in`` ``(B, 3, H, W)``; returns
    unit normals ``normalise(n_in + residual)`` facing the camera. Any H, W (padded to a multiple of 4).
    """

    def __init__(self, in_channels: int = 11, width: int = 32, resblocks: int = 2):
        super().__init__()
        w = width
        self.in_channels = in_channels
        self.head = nn.Conv2d(in_channels, w, 7, padding=3)
        self.level1 = nn.Sequential(*[ResBlock(w) for _ in range(resblocks)])
        self.down1 = nn.Conv2d(w, 2 * w, 3, stride=2, padding=1)
        self.level2 = nn.Sequential(*[ResBlock(2 * w) for _ in range(resblocks)])
        self.down2 = nn.Conv2d(2 * w, 4 * w, 3, stride=2, padding=1)
        self.level3 = ResBlock(4 * w)
        self.up2 = nn.ConvTranspose2d(4 * w, 2 * w, 4, stride=2, padding=1)
        self.up1 = nn.ConvTranspose2d(2 * w, w, 4, stride=2, padding=1)
        self.tail = nn.Conv2d(w, 3, 7, padding=3)
        with torch.no_grad():  # start near the identity (small residuals), but not at zero: every layer learns
            self.tail.weight.mul_(0.1)
            self.tail.bias.zero_()

    def forward(self, x: torch.Tensor, n_in: torch.Tensor, ray_dirs: torch.Tensor) -> torch.Tensor:
        if x.shape[1] != self.in_channels:
            raise ValueError(f"x: expected {self.in_channels} input channels, got shape {tuple(x.shape)}")
        xp, (H, W) = _pad_to(x, 4)
        f1 = self.level1(F.relu(self.head(xp)))
        f2 = self.level2(F.relu(self.down1(f1)))
        f3 = self.level3(F.relu(self.down2(f2)))
        u2 = F.relu(self.up2(f3)) + f2
        u1 = F.relu(self.up1(u2)) + f1
        residual = self.tail(u1)[..., :H, :W]
        with torch.autocast(x.device.type, enabled=False):  # the unit normals in float32 (colonorm.precision)
            n = unit(n_in.float() + residual.float())
            return face_camera(n, ray_dirs.float())


class NeuralIntegrator(nn.Module):
    """Small U-net: ``[u - d/dx log D, v - d/dy log D, mask]`` -> ``max_log_step tanh(.)``, the update of ``log D``.

    ``u, v`` are the log-depth gradients the refined normals imply
    (:func:`colonorm.integrate.log_depth_gradients`), the others those of the current depth; the
    residuals are expressed per image height (resolution-free) and clipped.
    ``forward(normals, depth, K, mask)`` returns the new depth ``(B, 1, H, W)``.
    """

    def __init__(self, width: int = 16, max_log_step: float = 1.0, residual_clip: float = 10.0):
        super().__init__()
        w = width
        self.max_log_step, self.residual_clip = max_log_step, residual_clip

        def block(cin, cout, stride=1):
            return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1), nn.ReLU(),
                                 nn.Conv2d(cout, cout, 3, padding=1), nn.ReLU())

        self.e1 = block(3, w)
        self.e2 = block(w, 2 * w, 2)
        self.e3 = block(2 * w, 4 * w, 2)
        self.d2 = nn.Sequential(nn.Conv2d(6 * w, 2 * w, 3, padding=1), nn.ReLU())
        self.d1 = nn.Sequential(nn.Conv2d(3 * w, w, 3, padding=1), nn.ReLU())
        self.out = nn.Conv2d(w, 1, 3, padding=1)
        with torch.no_grad():
            self.out.weight.mul_(0.1)
            self.out.bias.zero_()

    def features(self, normals: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The 3 input channels ``(B, 3, H, W)``."""
        u, v = log_depth_gradients(normals, K)
        gx, gy = depth_log_gradients(depth)
        H = depth.shape[-2]
        m = mask.to(depth.dtype)
        res = torch.cat([u - gx, v - gy], 1) * H
        res = res.clamp(-self.residual_clip, self.residual_clip) * m
        return torch.cat([res, m], 1)

    def forward(self, normals: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        with torch.autocast(depth.device.type, enabled=False):  # log-depth gradients need float32 rays
            x, (H, W) = _pad_to(self.features(normals.float(), depth.float(), K.float(), mask), 4)
        f1 = self.e1(x)
        f2 = self.e2(f1)
        f3 = self.e3(f2)
        g2 = self.d2(torch.cat([F.interpolate(f3, size=f2.shape[-2:], mode="bilinear", align_corners=False), f2], 1))
        g1 = self.d1(torch.cat([F.interpolate(g2, size=f1.shape[-2:], mode="bilinear", align_corners=False), f1], 1))
        step = self.max_log_step * torch.tanh(self.out(g1)[..., :H, :W].float())
        return depth * torch.exp(step)


class StepNets(nn.Module):
    """Two networks of one kind (``separate_first_scale``): ``first`` runs the first refinement step,
    ``later`` every other one (FastNFPS's 'base' and 'rec' networks)."""

    def __init__(self, first: nn.Module, later: nn.Module):
        super().__init__()
        self.first, self.later = first, later

    def for_step(self, step: int) -> nn.Module:
        return self.first if step == 0 else self.later


def _step_net(net, step: int):
    return net.for_step(step) if isinstance(net, StepNets) else net


# ----------------------------------------------------------------------------------------------
# Recursion
# ----------------------------------------------------------------------------------------------


def _check_inputs(rgb, K, mask, depth, normals) -> torch.Tensor:
    check_tensor("rgb", rgb, channels=3)
    B, _, H, W = rgb.shape
    if H < 8 or W < 8:
        raise ValueError(f"rgb: expected an image of at least 8x8 pixels, got {W}x{H}")
    check_intrinsics(K, rgb)
    if mask is None:
        mask = torch.ones(B, 1, H, W, dtype=torch.bool, device=rgb.device)
    else:
        if not isinstance(mask, torch.Tensor):
            raise ValueError(f"mask: expected a torch.Tensor, got {type(mask).__name__}")
        if mask.shape != (B, 1, H, W):
            raise ValueError(f"mask: expected shape {(B, 1, H, W)} like rgb, got {tuple(mask.shape)}")
        mask = mask > 0.5 if mask.dtype != torch.bool else mask
        if mask.flatten(1).sum(1).min() == 0:
            raise ValueError("mask: expected at least one masked pixel in every image, got an empty mask")
    if depth is not None:
        check_depth("depth", depth)
        if depth.shape != (B, 1, H, W):
            raise ValueError(f"depth: expected the initial depth at the image's size {(B, 1, H, W)}, got {tuple(depth.shape)}")
    if normals is not None:
        check_tensor("normals", normals, channels=3)
        if normals.shape != (B, 3, H, W):
            raise ValueError(f"normals: expected the initial normals at the image's size {(B, 3, H, W)}, got {tuple(normals.shape)}")
    return mask


def _check_networks(normal_net, integrator, cfg: RefineConfig) -> None:
    """The integrator is a network or ``'analytic'``, and each network is a :class:`StepNets` pair exactly when
    ``cfg.separate_first_scale``."""
    if not (integrator == "analytic" or isinstance(integrator, nn.Module)):
        raise ValueError(f"integrator: expected a NeuralIntegrator or 'analytic', got {integrator!r}")
    for name, net in (("normal_net", normal_net), ("integrator", integrator)):
        if isinstance(net, nn.Module) and isinstance(net, StepNets) != cfg.separate_first_scale:
            raise ValueError(f"{name}: cfg.separate_first_scale is {cfg.separate_first_scale} but got "
                             f"{'a StepNets pair' if isinstance(net, StepNets) else 'one network'}; pass the refiner's own networks")


def _initial_state(rgb: torch.Tensor, K: torch.Tensor, mask: torch.Tensor, depth: torch.Tensor | None,
                   normals: torch.Tensor | None, cfg: RefineConfig, size: tuple[int, int]):
    """The recursion's start at the coarsest ``size`` ``(h, w)``: ``s0`` ``(B, 1, 1, 1)`` (the initial depth's
    masked mean in mm, or ``cfg.flat_depth``), the depth ``D`` ``(B, 1, h, w)`` divided by ``s0`` (area-downsampled;
    ones for the flat init) and, with ``cfg.normal_input == 'previous'``, the normals ``N`` ``(B, 3, h, w)`` (the
    given ones area-downsampled and facing the camera, or the flat init's (0, 0, -1)); else ``N`` is None."""
    B, _, H, W = rgb.shape
    dtype = rgb.dtype
    if depth is None:
        s0 = torch.full((B, 1, 1, 1), cfg.flat_depth, dtype=dtype, device=rgb.device)
        D = torch.ones(B, 1, *size, dtype=dtype, device=rgb.device)
    else:
        s0 = masked_mean(depth, mask)
        D = _resize(depth / s0, size, "area")
    N = None
    if normals is not None and cfg.normal_input == "previous":
        N = face_camera(unit(_resize(normals, size, "area")), rays(resize_intrinsics(K, size[1] / W, size[0] / H), *size))
    elif depth is None and cfg.normal_input == "previous":
        N = torch.zeros(B, 3, *size, dtype=dtype, device=rgb.device)
        N[:, 2] = -1.0
    return s0, D, N


def _scale_inputs(rgb: torch.Tensor, K: torch.Tensor, mask: torch.Tensor, mask_f: torch.Tensor, size: tuple[int, int]):
    """What a scale of size ``(h, w)`` sees: its intrinsics ``K_s`` ``(B, 3, 3)``, unit rays ``(B, 3, h, w)``, mask
    ``(B, 1, h, w)`` bool (area-resized, > 0.5; > 0 where that would leave an image without pixels) and the image
    area-resized and divided by its masked mean. ``mask_f``: ``mask`` as a float map."""
    H, W = rgb.shape[-2:]
    h, w = size
    K_s = resize_intrinsics(K, w / W, h / H)
    r_s = rays(K_s, h, w)
    m_s = _resize(mask_f, (h, w), "area") > 0.5 if (h, w) != (H, W) else mask
    if not m_s.flatten(1).any(1).all():
        m_s = _resize(mask_f, (h, w), "area") > 0  # a thin mask must not vanish at coarse scales
    rgb_s = _resize(rgb, (h, w), "area")
    rgb_s = rgb_s / masked_mean(rgb_s, m_s).clamp(min=1e-6)
    return K_s, r_s, m_s, rgb_s


def _to_next_scale(D: torch.Tensor, N: torch.Tensor | None, size: tuple[int, int], r_s: torch.Tensor, detach: bool):
    """The previous scale's depth and normals upsampled (bilinear) to ``size``, the normals renormalised to face
    the camera along the rays ``r_s``; detached first with ``detach`` (``cfg.detach_between_scales``)."""
    if detach:
        D = D.detach()
        N = N.detach() if N is not None else None
    D = _resize(D, size, "bilinear")
    if N is not None:
        N = face_camera(unit(_resize(N, size, "bilinear")), r_s)
    return D, N


def _refine_step(D, N, rgb_s, K_s, r_s, m_s, mm_per_unit, light_offset, normal_net, integrator, step: int,
                 cfg: RefineConfig, cache, precision: Precision):
    """One NR step (the module docstring's 1-3) at one scale: ``D`` ``(B, 1, h, w)`` renormalised to masked mean 1,
    the light field at it, the normal net's refined normals and the integrator's new depth.

    ``N``: the previous refined normals or None; ``mm_per_unit`` ``(B, 1, 1, 1)``: mm per unit of ``D`` (up to the
    initial depth's own scale); ``light_offset`` ``(3,)`` mm or None; ``step``: the index of this step over all
    scales (which :class:`StepNets` network runs). Returns the new depth, the refined normals ``(B, 3, h, w)`` and
    the updated ``mm_per_unit`` and the step's jump (:attr:`Refinement.jumps`).
    """
    mean = masked_mean(D, m_s)
    D = D / mean
    mm_per_unit = mm_per_unit * mean
    n_depth = normals_from_depth(D, K_s)
    n_in = N if (cfg.normal_input == "previous" and N is not None) else n_depth
    # the offset is in mm; D is scale-normalised, so the offset is expressed in D's unit
    offset = None if light_offset is None else light_offset.view(1, 3) / mm_per_unit.view(-1, 1)
    Fdir, A = light_field(D, K_s, cfg.mu, offset, cfg.profile)
    parts = [rgb_s, Fdir, A, n_in] + ([m_s.to(rgb_s.dtype)] if cfg.mask_channel else [])
    with precision.context():
        N = _step_net(normal_net, step)(precision.images(torch.cat(parts, 1)), n_in, r_s)
    N_int = N.detach() if cfg.detach_integration else N
    D_in = D
    if integrator == "analytic":
        D = integrate_normals(N_int, K_s, m_s, reference=D, eps=cfg.grazing_eps, cache=cache)
    else:
        with precision.context():
            D = _step_net(integrator, step)(N_int, D, K_s, m_s)
    with torch.no_grad():
        ratio = (D.float() / D_in.float()).clamp(min=1e-30).log().abs()
        jump = torch.where(m_s, ratio, torch.zeros_like(ratio)).flatten(1).max(1).values
    return D, N, mm_per_unit, jump


def refine(rgb: torch.Tensor, K: torch.Tensor, normal_net: NormalNet, integrator, cfg: RefineConfig,
           mask: torch.Tensor | None = None, depth: torch.Tensor | None = None, normals: torch.Tensor | None = None,
           cache: FactorCache | None = None, precision: Precision = FLOAT32) -> Refinement:
    """Run NR (see the module docstring).

    Args:
        rgb: ``(B, 3, H, W)`` image in [0, 1].
        K: ``(B, 3, 3)`` pinhole intrinsics at the image's resolution.
        normal_net: the :class:`NormalNet` (11 input channels with ``cfg.mask_channel``, else 10), or
            with ``cfg.separate_first_scale`` a :class:`StepNets` of two.
        integrator: a :class:`NeuralIntegrator` (a :class:`StepNets` of two with
            ``cfg.separate_first_scale``), or ``'analytic'`` for the least-squares solve.
        cfg: the recursion's hyper-parameters (``cfg.integrator`` is not read here).
        mask: ``(B, 1, H, W)`` valid pixels (e.g. the field of view); default all.
        depth: initial depth ``(B, 1, H, W)`` mm ("ND init"); None: the flat init.
        normals: initial normals ``(B, 3, H, W)`` (used with ``cfg.normal_input == 'previous'``).
        cache: factorisations for the analytic integrator.
        precision: the networks' precision (:mod:`colonorm.precision`): the normal net's and the neural
            integrator's convolutions run in it; the light field, rays and the analytic solve stay float32.
    """
    mask = _check_inputs(rgb, K, mask, depth, normals)
    _check_networks(normal_net, integrator, cfg)
    H, W = rgb.shape[-2:]
    mask_f = mask.to(rgb.dtype)
    sizes = scale_sizes(H, W, cfg.coarsest)
    s0, D, N = _initial_state(rgb, K, mask, depth, normals, cfg, sizes[0])

    out = Refinement()
    light_offset = None if cfg.light_offset is None else torch.tensor(cfg.light_offset, dtype=rgb.dtype, device=rgb.device)
    mm_per_unit = s0.detach().clone()
    for k, (h, w) in enumerate(sizes):
        K_s, r_s, m_s, rgb_s = _scale_inputs(rgb, K, mask, mask_f, (h, w))
        if k > 0:
            D, N = _to_next_scale(D, N, (h, w), r_s, cfg.detach_between_scales)
        for it in range(cfg.iterations):
            D, N, mm_per_unit, jump = _refine_step(D, N, rgb_s, K_s, r_s, m_s, mm_per_unit, light_offset, normal_net, integrator,
                                                   len(out.depths), cfg, cache, precision)
            out.jumps.append(jump)
            out.depths.append(D * s0)
            out.normals.append(N)
            out.K.append(K_s)
            out.masks.append(m_s)
            out.scale.append(k)
            out.iteration.append(it)
            if cfg.detach_steps:
                D, N = D.detach(), N.detach()
    return out


class NormalDepthRefiner(nn.Module):
    """NR: holds the :class:`NormalNet`, the :class:`NeuralIntegrator` (each a :class:`StepNets` pair
    with ``cfg.separate_first_scale``), the analytic integrator's factor cache, the
    :class:`RefineConfig` and ``light``, the :class:`colonorm.lightfield.LightModel` it assumes (from
    ``cfg``; :func:`colonorm.models.io.load_refiner` sets the recorded one); ``forward`` is :func:`refine`.

    ``forward(rgb, K, mask=None, depth=None, normals=None, integrator=None, precision=FLOAT32)``;
    ``integrator`` overrides ``cfg.integrator`` ('neural' or 'analytic').
    """

    def __init__(self, cfg: RefineConfig = RefineConfig(), light: LightModel | None = None):
        super().__init__()
        self.cfg = cfg

        def normal_net():
            return NormalNet(11 if cfg.mask_channel else 10, cfg.width, cfg.resblocks)

        def integrator():
            return NeuralIntegrator(cfg.integrator_width, cfg.max_log_step, cfg.residual_clip)

        if cfg.separate_first_scale:
            self.normal_net = StepNets(normal_net(), normal_net())
            self.integrator = StepNets(integrator(), integrator())
        else:
            self.normal_net = normal_net()
            self.integrator = integrator()
        self.cache = FactorCache(8)
        self.light = LightModel.of(cfg) if light is None else light
        if not self.light.same_field(LightModel.of(cfg)):
            raise ValueError(f"light: {self.light.describe()} is not the light of the config (mu {cfg.mu}, {cfg.profile}, "
                             f"offset {cfg.light_offset})")

    def forward(self, rgb, K, mask=None, depth=None, normals=None, integrator: str | None = None,
                precision: Precision = FLOAT32) -> Refinement:
        kind = integrator if integrator is not None else self.cfg.integrator
        if kind not in INTEGRATORS:
            raise ValueError(f"integrator: expected one of {INTEGRATORS}, got {kind!r}")
        return refine(rgb, K, self.normal_net, "analytic" if kind == "analytic" else self.integrator, self.cfg,
                      mask, depth, normals, self.cache, precision)


__all__ = ["INTEGRATORS", "SPIKE_FACTOR", "NeuralIntegrator", "NormalDepthRefiner", "NormalNet", "RefineConfig",
           "Refinement", "StepNets", "masked_mean", "refine", "scale_sizes"]
