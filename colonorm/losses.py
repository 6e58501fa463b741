"""Self-supervised losses of NormDepth (Eq. 2-6) and the supervised losses of the refinement stage.

Every loss is a pure function returning a per-pixel map ``(B, 1, H, W)`` (or a scalar where the
paper's loss is a scalar); :func:`init_loss` weighs and masks them as in Eq. 6. Thin ``nn.Module``
wrappers hold only the weights. Shapes follow :mod:`colonorm.geometry`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import kornia
import torch
import torch.nn.functional as F
from torch import nn

from colonorm.geometry import (
    check_depth,
    check_intrinsics,
    check_pose,
    check_tensor,
    normals_from_depth,
    reproject,
    rotate,
    rays,
    sample,
    unit,
)
from colonorm.configs import InitLossWeights, MONODEPTH2  # noqa: F401  (defined there, torch-free)

# ----------------------------------------------------------------------------------------------
# Photometric
# ----------------------------------------------------------------------------------------------


def ssim(x: torch.Tensor, y: torch.Tensor, c1: float = 0.01**2, c2: float = 0.03**2) -> torch.Tensor:
    """Per-pixel, per-channel SSIM ``(B, C, H, W)`` over 3x3 windows (uniform weights, reflection
    padding: Monodepth2's form), clamped to [-1, 1]; images in [0, 1].

    The five local means come from one 3x3 box filter of the stacked ``x, y, x^2, y^2, xy``: a
    depthwise convolution with weights 1/9, the same sums as Monodepth2's ``AvgPool2d(3, 1)``, which
    oneDNN runs ~3x faster than the CPU's average pooling (forward and backward).
    """
    C = x.shape[1]
    xp, yp = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    stack = torch.cat([xp, yp, xp * xp, yp * yp, xp * yp], 1)
    box = torch.full((5 * C, 1, 3, 3), 1.0 / 9.0, dtype=stack.dtype, device=stack.device)
    mx, my, sxx, syy, sxy = F.conv2d(stack, box, groups=5 * C).split(C, 1)
    var_x, var_y, cov = sxx - mx * mx, syy - my * my, sxy - mx * my
    num = (2 * mx * my + c1) * (2 * cov + c2)
    den = (mx * mx + my * my + c1) * (var_x + var_y + c2)
    return (num / den).clamp(-1.0, 1.0)


def photometric_error(pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Monodepth2's ``alpha (1 - SSIM) / 2 + (1 - alpha) |pred - target|`` averaged over channels,
    ``(B, 1, H, W)``; SSIM from :func:`ssim` (3x3, C1 = 0.01^2, C2 = 0.03^2)."""
    check_tensor("pred", pred)
    check_tensor("target", target, channels=pred.shape[1])
    l1 = (pred - target).abs().mean(1, keepdim=True)
    return alpha * (1.0 - ssim(pred, target).mean(1, keepdim=True)) / 2.0 + (1.0 - alpha) * l1


def min_reprojection(warped_errors: list[torch.Tensor], identity_errors: list[torch.Tensor] | None = None,
                     margin: float = 1e-5) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel minimum over source frames, with Monodepth2's auto-masking.

    ``warped_errors``: photometric errors of the warped sources; ``identity_errors``: those of the
    un-warped sources. Returns the minimum warped error and the auto-mask (1 where warping beats
    every un-warped source by more than ``margin``, i.e. the pixel is not stationary; ties and
    float noise count as stationary).
    """
    reproj = torch.cat(warped_errors, 1).min(1, keepdim=True).values
    if identity_errors is None:
        return reproj, torch.ones_like(reproj)
    ident = torch.cat(identity_errors, 1).min(1, keepdim=True).values
    return reproj, (reproj < ident - margin).to(reproj.dtype)


def smoothness(depth: torch.Tensor, image: torch.Tensor, depth_range_mm: tuple[float, float] | None = None) -> torch.Tensor:
    """Edge-aware smoothness (Monodepth2's ``get_smooth_loss``) of the mean-normalised disparity, a scalar:
    the network's sigmoid disparity when ``depth_range_mm`` (min, max) is given (:func:`scale_disparity`),
    else ``1 / depth``. ``image`` at the depth's resolution."""
    check_depth("depth", depth)
    disp = scale_disparity(depth, depth_range_mm) if depth_range_mm is not None else 1.0 / depth
    disp = disp / (disp.mean((2, 3), keepdim=True) + 1e-7)
    return kornia.losses.inverse_depth_smoothness_loss(disp, image)


# ----------------------------------------------------------------------------------------------
# Geometric consistency
# ----------------------------------------------------------------------------------------------


def normal_consistency(normals_src_at_p: torch.Tensor, normals_tgt: torch.Tensor, src_T_tgt: torch.Tensor) -> torch.Tensor:
    """Eq. 2: ``|| N_s<p_s> - R_{t->s} N_t ||_1`` per pixel, ``(B, 1, H, W)``."""
    check_tensor("normals_src_at_p", normals_src_at_p, channels=3)
    check_tensor("normals_tgt", normals_tgt, channels=3)
    return (normals_src_at_p - rotate(src_T_tgt[:, :3, :3], normals_tgt)).abs().sum(1, keepdim=True)


def orthogonality(normals: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Eq. 3-4: ``|N(p) . V(p)|`` with ``V`` the unit vector between the 3-D points of the two
    diagonal neighbour pairs (top-left/bottom-right and top-right/bottom-left), averaged over both
    pairs; ``(B, 1, H, W)``, zero on the one-pixel border. **(choice)**: absolute value and unit V,
    so the loss is scale-free."""
    check_tensor("normals", normals, channels=3)
    check_depth("depth", depth)
    X = depth * rays(K, depth.shape[-2], depth.shape[-1])
    n = normals[:, :, 1:-1, 1:-1]
    v1 = X[:, :, :-2, :-2] - X[:, :, 2:, 2:]
    v2 = X[:, :, :-2, 2:] - X[:, :, 2:, :-2]

    def cos(v):  # |n . v| / |v| without materialising the unit vector
        return (n * v).sum(1, keepdim=True).abs() * torch.rsqrt((v * v).sum(1, keepdim=True).clamp(min=1e-24))

    return F.pad(0.5 * (cos(v1) + cos(v2)), (1, 1, 1, 1))


def depth_consistency(depth_src_at_p: torch.Tensor, computed_depth: torch.Tensor) -> torch.Tensor:
    """Eq. 5 (SC-SfMLearner): ``|D_s<p_s> - d_s^t| / (D_s<p_s> + d_s^t)``, clamped to [0, 1]."""
    check_tensor("depth_src_at_p", depth_src_at_p, channels=1)
    check_tensor("computed_depth", computed_depth, channels=1)
    diff = (depth_src_at_p - computed_depth).abs() / (depth_src_at_p + computed_depth).abs().clamp(min=1e-6)
    return diff.clamp(0.0, 1.0)


# ----------------------------------------------------------------------------------------------
# Masks
# ----------------------------------------------------------------------------------------------


def specular_mask(image: torch.Tensor, threshold: float = 0.98, min_specular: float = 0.1, dilate: int = 1,
                  valid: torch.Tensor | None = None) -> torch.Tensor:
    """Pixels of specular highlights, ``(B, 1, H, W)`` float (1 = specular). **(choice)**

    The mucus reflects the light's white on top of the red tissue: a pixel is ``c rho + s (1, 1, 1)``
    with tissue colour ``rho``. With ``r0`` the tissue's min/max channel ratio (the image's median
    ratio over lit pixels: most pixels are tissue), ``s ~ (min - r0 max) / (1 - r0)`` estimates the
    white (specular) part. A pixel is specular when ``s > min_specular`` or when it is near
    saturation (grey > ``threshold``); the mask is then dilated by ``dilate`` pixels (soft rims).
    Darker vessels have a lower ratio than tissue and are not caught. ``valid`` ``(B, 1, H, W)``
    restricts the pixels that estimate ``r0`` (e.g. the field-of-view mask).
    """
    check_tensor("image", image, channels=3)
    grey = image.mean(1, keepdim=True)
    mx = image.max(1, keepdim=True).values
    mn = image.min(1, keepdim=True).values
    ratio = mn / mx.clamp(min=1e-6)
    lit = mx > 0.02
    if valid is not None:
        lit = lit & (valid > 0)
    r0 = torch.stack([r[l].median() if l.any() else r.new_tensor(0.0) for r, l in zip(ratio, lit)]).view(-1, 1, 1, 1)
    white = (mn - r0 * mx) / (1.0 - r0).clamp(min=1e-3)
    spec = (grey > threshold) | ((white > min_specular) & lit)
    m = spec.to(image.dtype)
    if dilate > 0:
        m = F.max_pool2d(m, 2 * dilate + 1, stride=1, padding=dilate)
    return m


def projection_mask(inside: torch.Tensor, computed_depth: torch.Tensor) -> torch.Tensor:
    """1 where the projected pixel falls inside the source image (``inside``, the mask
    :func:`colonorm.geometry.sample` returns: within its pixels' extent) and in front of its camera
    (``computed_depth`` > 0), ``(B, 1, H, W)`` in ``computed_depth``'s dtype."""
    return ((inside > 0) & (computed_depth > 0)).to(computed_depth.dtype)


def refined_normal_consistency(normals_tgt: list[torch.Tensor], normals_src: list[torch.Tensor], Ks: list[torch.Tensor],
                               depth_gt: torch.Tensor, depth_valid: torch.Tensor, src_T_tgt: torch.Tensor) -> torch.Tensor:
    """NR's L_norm summed over refinement steps: ``|N_s<p_s> - R_{t->s} N_t|_1`` averaged over the target
    pixels with ground-truth depth whose warp (by that depth) lands inside the source image. Step ``i``
    has the target's and source's normals ``(B, 3, h_i, w_i)`` and its intrinsics ``Ks[i]``; ``depth_gt``
    and ``depth_valid`` ``(B, 1, H, W)`` are resized to each step's size (nearest)."""
    total = depth_gt.new_zeros(())
    for n_t, n_s, K_i in zip(normals_tgt, normals_src, Ks):
        size = n_t.shape[-2:]
        d = F.interpolate(depth_gt, size=size, mode="nearest")
        valid = F.interpolate(depth_valid.float(), size=size, mode="nearest") * (d > 0).float()
        d = torch.where(valid > 0, d, torch.ones_like(d))
        pix, computed = reproject(d, K_i, src_T_tgt)
        n_at, inside = sample(n_s, pix)
        m = valid * projection_mask(inside, computed)
        err = normal_consistency(unit(n_at), n_t, src_T_tgt)
        total = total + (err * m).sum() / m.sum().clamp(min=1.0)
    return total


# ----------------------------------------------------------------------------------------------
# Eq. 6
# ----------------------------------------------------------------------------------------------


@dataclass
class InitLossTerms:
    """L_init and its parts (scalars, averaged over scales), for logging."""

    total: torch.Tensor
    photo: torch.Tensor
    normal: torch.Tensor
    depth: torch.Tensor
    orthogonality: torch.Tensor
    smoothness: torch.Tensor
    mask_fraction: torch.Tensor
    extras: dict = field(default_factory=dict)

    def as_floats(self) -> dict[str, float]:
        return {k: float(v.detach()) for k, v in vars(self).items() if isinstance(v, torch.Tensor)}


def upsample_depth(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Depth to ``size`` by bilinear upsampling (align_corners=False) of its inverse. Inverse depth is affine in
    the network's sigmoid, so this is Monodepth2's upsampling of the disparity, then its conversion to depth."""
    if tuple(depth.shape[-2:]) == tuple(size):
        return depth
    return 1.0 / F.interpolate(1.0 / depth, size=size, mode="bilinear", align_corners=False)


def scale_disparity(depth: torch.Tensor, depth_range_mm: tuple[float, float]) -> torch.Tensor:
    """The network's sigmoid output from its depth: ``(1/D - 1/max_d) / (1/min_d - 1/max_d)``."""
    lo, hi = 1.0 / depth_range_mm[1], 1.0 / depth_range_mm[0]
    return (1.0 / depth - lo) / (hi - lo)


def _check_same_size(name: str, x: torch.Tensor, channels: int, batch: int, size: tuple[int, int],
                     what: str = "at the target's") -> None:
    """``x`` has ``channels`` channels, batch ``batch`` and spatial size ``size`` ``(h, w)``; ``what`` names that size."""
    check_tensor(name, x, channels=channels)
    if x.shape[0] != batch or tuple(x.shape[-2:]) != tuple(size):
        raise ValueError(f"{name}: expected batch {batch} {what} {size[0]}x{size[1]}, got shape {tuple(x.shape)}")


def _check_init_loss_inputs(target, sources, depths_tgt, src_T_tgt, K, normals_tgt, depths_src, normals_src,
                            weights: InitLossWeights, depth_range_mm: tuple[float, float]) -> None:
    """The argument checks of :func:`init_loss` (shapes as its docstring says); a ``ValueError`` names the argument."""
    check_tensor("target", target, channels=3)
    check_intrinsics(K, target)
    if len(sources) != len(src_T_tgt) or not sources:
        raise ValueError(f"sources: expected one pose per source and at least one source, got {len(sources)} sources and {len(src_T_tgt)} poses")
    for i, (s, T) in enumerate(zip(sources, src_T_tgt)):
        check_tensor(f"sources[{i}]", s, channels=3)
        if s.shape != target.shape:
            raise ValueError(f"sources[{i}]: expected shape {tuple(target.shape)} like the target, got {tuple(s.shape)}")
        check_pose(f"src_T_tgt[{i}]", T, target.shape[0])
    H, W = target.shape[-2:]
    B = target.shape[0]
    if not depths_tgt:
        raise ValueError("depths_tgt: expected the target depth at one or more scales, got none")
    for s_, d in enumerate(depths_tgt):
        if H % 2**s_ or W % 2**s_:
            raise ValueError(f"depths_tgt: scale {s_} needs a target size divisible by {2**s_}, got {H}x{W}")
        _check_same_size(f"depths_tgt[{s_}]", d, 1, B, (H // 2**s_, W // 2**s_), f"at scale {s_}'s own resolution")
    if normals_tgt is not None:
        _check_same_size("normals_tgt", normals_tgt, 3, B, (H, W))
    for name, maps, c in (("depths_src", depths_src, 1), ("normals_src", normals_src, 3)):
        if maps is not None:
            if len(maps) != len(sources):
                raise ValueError(f"{name}: expected one map per source ({len(sources)}), got {len(maps)}")
            for i, m in enumerate(maps):
                _check_same_size(f"{name}[{i}]", m, c, B, (H, W))
    if weights.smoothness_of == "disparity" and not (0 < depth_range_mm[0] < depth_range_mm[1]):
        raise ValueError(f"depth_range_mm: expected 0 < min < max, got {depth_range_mm}")


def _warp_sources(target, sources, src_T_tgt, depth, K, weights: InitLossWeights, normals_tgt, depths_src, normals_src,
                  use_norm: bool, use_depth: bool):
    """Per-source maps of one scale, each a list with one ``(B, 1, H, W)`` map per source: the photometric error of
    the source warped into the target by ``depth`` ``(B, 1, H, W)`` mm, its valid-projection mask (empty unless
    ``weights.invalid_projections == 'mask'``), Eq. 2's L_norm (empty unless ``use_norm``) and Eq. 5's L_depth
    (empty unless ``use_depth``). The consistency terms reproject with a detached pose unless
    ``weights.consistency_to_pose``."""
    errors, valids, norm_terms, depth_terms = [], [], [], []
    for i, (src, T) in enumerate(zip(sources, src_T_tgt)):
        pix, computed = reproject(depth, K, T)
        warped, inside = sample(src, pix)
        errors.append(photometric_error(warped, target, weights.ssim_alpha))
        if weights.invalid_projections == "mask":
            valids.append(projection_mask(inside, computed))
        if (use_norm or use_depth) and not weights.consistency_to_pose:
            pix, computed = reproject(depth, K, T.detach())
        if use_norm:
            n_s, _ = sample(normals_src[i], pix)
            norm_terms.append(normal_consistency(unit(n_s), normals_tgt,
                                                 T if weights.consistency_to_pose else T.detach()))
        if use_depth:
            d_s, _ = sample(depths_src[i], pix)
            depth_terms.append(depth_consistency(d_s, computed.clamp(min=1e-6)))
    return errors, valids, norm_terms, depth_terms


def _photo_minimum(errors: list[torch.Tensor], valids: list[torch.Tensor], spec: torch.Tensor | None,
                   identity: torch.Tensor | None, weights: InitLossWeights):
    """The per-pixel minimum over the sources' errors and the masks of Eq. 6, all ``(B, 1, H, W)``.

    Returns ``photo`` (the minimum warped error), ``best`` (the index of the source attaining it),
    ``keep`` (its valid projection x (1 - specular)), ``mask`` (M: ``keep`` x the auto-mask) and ``photo_value``
    (with the auto-mask, Monodepth2's minimum over ``[un-warped - margin, warped]``; else ``photo``).
    ``identity``: the un-warped sources' minimum error (None: no auto-mask); ``spec``: 1 - specular mask or None.
    """
    err = torch.cat(errors, 1)
    if valids:  # invalid projections must not win the minimum
        valid_all = torch.cat(valids, 1)
        err = torch.where(valid_all > 0, err, err.detach().max() + 1.0)
        photo, best = err.min(1, keepdim=True)
        keep = valid_all.gather(1, best)
    else:
        photo, best = err.min(1, keepdim=True)
        keep = torch.ones_like(photo)
    if spec is not None:
        keep = keep * spec
    mask = keep
    if identity is not None:  # Monodepth2: the minimum over [un-warped - margin, warped]
        auto = (photo < identity - weights.automask_margin).to(photo.dtype)
        mask = keep * auto
        photo_value = torch.minimum(photo, identity - weights.automask_margin)
    else:
        photo_value = photo
    return photo, best, keep, mask, photo_value


def _reduce(x: torch.Tensor, m: torch.Tensor, photo_mean: str) -> torch.Tensor:
    """``x (.) m`` to a scalar: the mean over all pixels ("all") or over the mask ("masked"; see ``InitLossWeights.photo_mean``)."""
    return (x * m).mean() if photo_mean == "all" else (x * m).sum() / m.sum().clamp(min=1.0)


def _smoothness_term(depth_native: torch.Tensor, depth: torch.Tensor, target: torch.Tensor, weights: InitLossWeights,
                     depth_range_mm: tuple[float, float]) -> torch.Tensor:
    """L_sm of one scale: of its own output ``depth_native`` against the target area-resized to it, or of ``depth``
    (upsampled to the target's size) against the target (``weights.smoothness_scale``, ``weights.smoothness_of``)."""
    d_sm, img = (depth_native, F.interpolate(target, size=depth_native.shape[-2:], mode="area")) \
        if weights.smoothness_scale == "native" else (depth, target)
    return smoothness(d_sm, img, depth_range_mm if weights.smoothness_of == "disparity" else None)


def init_loss(
    target: torch.Tensor,
    sources: list[torch.Tensor],
    depths_tgt: list[torch.Tensor],
    src_T_tgt: list[torch.Tensor],
    K: torch.Tensor,
    normals_tgt: torch.Tensor | None = None,
    depths_src: list[torch.Tensor] | None = None,
    normals_src: list[torch.Tensor] | None = None,
    weights: InitLossWeights = InitLossWeights(),
    depth_range_mm: tuple[float, float] = (1.0, 100.0),
) -> InitLossTerms:
    """Eq. 6: ``L_init = (L_photo + l1 L_norm + l2 L_depth) (.) M + l3 L_orth + l4 L_sm``, the mean over scales.

    Args:
        target: ``(B, 3, H, W)`` target frame in [0, 1].
        sources: source frames, each ``(B, 3, H, W)``.
        depths_tgt: target depth at each scale s at its own resolution ``(B, 1, H/2^s, W/2^s)``; every scale is
            upsampled to full resolution for the warps (Monodepth2).
        src_T_tgt: relative pose of each source, ``(B, 4, 4)``.
        K: ``(B, 3, 3)`` intrinsics at full resolution.
        normals_tgt: predicted target normals ``(B, 3, H, W)`` (needed for L_norm and L_orth).
        depths_src: full-resolution source depth per source (needed for L_depth).
        normals_src: source normals per source (needed for L_norm).
        weights: the lambdas, mask switches and reading choices (:class:`InitLossWeights`).
        depth_range_mm: the network's (min_depth_mm, max_depth_mm), to recover its disparity for L_sm.

    M = valid projection (for the source that attains the minimum photometric error; see
    ``weights.invalid_projections``) x auto-mask x (1 - specular mask); ``weights.photo_mean`` says how the
    masked terms are averaged.
    """
    _check_init_loss_inputs(target, sources, depths_tgt, src_T_tgt, K, normals_tgt, depths_src, normals_src, weights, depth_range_mm)
    use_norm = weights.normal > 0 and normals_tgt is not None and normals_src is not None
    use_depth = weights.depth > 0 and depths_src is not None
    H, W = target.shape[-2:]
    identity = None
    if weights.automask:
        identity = torch.cat([photometric_error(s, target, weights.ssim_alpha) for s in sources], 1).min(1, keepdim=True).values
    spec = 1.0 - specular_mask(target) if weights.specular else None
    zero = target.new_zeros(())
    acc = {k: zero for k in ("total", "photo", "normal", "depth", "orthogonality", "smoothness", "mask_fraction")}
    for scale, depth_native in enumerate(depths_tgt):
        check_depth(f"depths_tgt[{scale}]", depth_native)
        depth = upsample_depth(depth_native, (H, W))
        errors, valids, norm_terms, depth_terms = _warp_sources(target, sources, src_T_tgt, depth, K, weights, normals_tgt,
                                                                depths_src, normals_src, use_norm, use_depth)
        photo, best, keep, mask, photo_value = _photo_minimum(errors, valids, spec, identity, weights)
        how = weights.photo_mean
        l_photo = _reduce(photo_value, keep, how) if how == "all" else _reduce(photo, mask, how)
        l_norm = _reduce(torch.cat(norm_terms, 1).gather(1, best), mask, how) if use_norm else zero
        l_depth = _reduce(torch.cat(depth_terms, 1).gather(1, best), mask, how) if use_depth else zero
        d_orth = depth if weights.orthogonality_to_depth else depth.detach()
        l_orth = orthogonality(normals_tgt, d_orth, K).mean() if (normals_tgt is not None and weights.orthogonality > 0) else zero
        l_sm = _smoothness_term(depth_native, depth, target, weights, depth_range_mm)
        total = l_photo + weights.normal * l_norm + weights.depth * l_depth + weights.orthogonality * l_orth + weights.smoothness / (2**scale) * l_sm
        for k, v in (("total", total), ("photo", l_photo), ("normal", l_norm), ("depth", l_depth), ("orthogonality", l_orth),
                     ("smoothness", l_sm), ("mask_fraction", mask.mean().detach())):
            acc[k] = acc[k] + v / len(depths_tgt)
    return InitLossTerms(**acc)


class InitLoss(nn.Module):
    """Holds :class:`InitLossWeights`; ``forward`` is :func:`init_loss`."""

    def __init__(self, weights: InitLossWeights = InitLossWeights()):
        super().__init__()
        self.weights = weights

    def forward(self, target, sources, depths_tgt, src_T_tgt, K, normals_tgt=None, depths_src=None, normals_src=None,
                depth_range_mm: tuple[float, float] = (1.0, 100.0)) -> InitLossTerms:
        return init_loss(target, sources, depths_tgt, src_T_tgt, K, normals_tgt, depths_src, normals_src, self.weights, depth_range_mm)


class PhotometricLoss(nn.Module):
    """Holds ``alpha``; ``forward`` is :func:`photometric_error`."""

    def __init__(self, alpha: float = 0.85):
        super().__init__()
        self.alpha = alpha

    def forward(self, pred, target):
        return photometric_error(pred, target, self.alpha)


class SmoothnessLoss(nn.Module):
    """``forward`` is :func:`smoothness`."""

    def forward(self, depth, image, depth_range_mm=None):
        return smoothness(depth, image, depth_range_mm)


class NormalConsistencyLoss(nn.Module):
    """``forward`` is :func:`normal_consistency` (Eq. 2)."""

    def forward(self, normals_src_at_p, normals_tgt, src_T_tgt):
        return normal_consistency(normals_src_at_p, normals_tgt, src_T_tgt)


class OrthogonalityLoss(nn.Module):
    """``forward`` is :func:`orthogonality` (Eq. 3-4)."""

    def forward(self, normals, depth, K):
        return orthogonality(normals, depth, K)


class DepthConsistencyLoss(nn.Module):
    """``forward`` is :func:`depth_consistency` (Eq. 5)."""

    def forward(self, depth_src_at_p, computed_depth):
        return depth_consistency(depth_src_at_p, computed_depth)


# ----------------------------------------------------------------------------------------------
# Refinement stage
# ----------------------------------------------------------------------------------------------


def median_scale(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``alpha = median(gt) / median(pred)`` per image over the mask, ``(B, 1, 1, 1)``."""
    B = pred.shape[0]
    out = []
    for b in range(B):
        m = mask[b].bool() if mask is not None else torch.ones_like(gt[b], dtype=torch.bool)
        out.append(gt[b][m].median() / pred[b][m].median().clamp(min=1e-12))
    return torch.stack(out).reshape(B, 1, 1, 1)


def gt_loss(normals_pred: list[torch.Tensor], depths_pred: list[torch.Tensor], normals_gt: torch.Tensor, depth_gt: torch.Tensor,
            mask: torch.Tensor | None = None, detach_scale: bool = True) -> torch.Tensor:
    """``L_gt = sum_i ||N - N_i||_1 + ||D - alpha_i D_i||_1`` (mean over valid pixels; the ground
    truth is resized to each prediction's resolution by nearest sampling). ``alpha_i`` is treated as
    a constant unless ``detach_scale=False``."""
    total = depth_gt.new_zeros(())
    for n_i, d_i in zip(normals_pred, depths_pred):
        size = d_i.shape[-2:]
        n_gt = F.interpolate(normals_gt, size=size, mode="nearest")
        d_gt = F.interpolate(depth_gt, size=size, mode="nearest")
        m = F.interpolate(mask.float(), size=size, mode="nearest") if mask is not None else (d_gt > 0).to(d_gt.dtype)
        alpha = median_scale(d_i.detach() if detach_scale else d_i, d_gt, m)
        denom = m.sum().clamp(min=1.0)
        total = total + ((n_gt - n_i).abs().sum(1, keepdim=True) * m).sum() / denom + ((d_gt - alpha * d_i).abs() * m).sum() / denom
    return total


def dfn_loss(depths: list[torch.Tensor], normals: list[torch.Tensor], K_per_scale: list[torch.Tensor],
             mask: torch.Tensor | None = None) -> torch.Tensor:
    """``L_dfn = sum_i ||N'_i - N_i||_1`` with ``N'_i`` the normals of the integrated depth ``D_i``."""
    total = depths[0].new_zeros(())
    for d_i, n_i, K_i in zip(depths, normals, K_per_scale):
        n_from_d = normals_from_depth(d_i, K_i)
        m = F.interpolate(mask.float(), size=d_i.shape[-2:], mode="nearest") if mask is not None else torch.ones_like(d_i)
        total = total + ((n_from_d - n_i).abs().sum(1, keepdim=True) * m).sum() / m.sum().clamp(min=1.0)
    return total


class GTLoss(nn.Module):
    """Holds ``detach_scale``; ``forward`` is :func:`gt_loss`."""

    def __init__(self, detach_scale: bool = True):
        super().__init__()
        self.detach_scale = detach_scale

    def forward(self, normals_pred, depths_pred, normals_gt, depth_gt, mask=None):
        return gt_loss(normals_pred, depths_pred, normals_gt, depth_gt, mask, self.detach_scale)


class DFNLoss(nn.Module):
    """``forward`` is :func:`dfn_loss`."""

    def forward(self, depths, normals, K_per_scale, mask=None):
        return dfn_loss(depths, normals, K_per_scale, mask)
