"""Self-supervised losses of NormDepth (Eq. 2-6) and the supervised losses of the refinement stage.

Every loss is a pure function returning a per-pixel map ``(B, 1, H, W)`` (or a scalar where the
paper's loss is a scalar); :func:`init_loss` weighs and masks them as in Eq. 6. Shapes follow
:mod:`colonorm.geometry`.

The terms of L_init are the table :data:`TERMS`: :func:`init_loss` computes, sums and reports each of them
from it, :class:`InitLossTerms` and train-nd's log.jsonl, TensorBoard scalars, loss curves and progress bar
name them by it, and train-nd asks the networks for the source maps (:func:`needed_inputs`) the terms that
are on read. Adding a term takes three things:

1. its function ``fn(s: ScaleInputs) -> scalar`` here (one scale; :meth:`ScaleInputs.at_best` reduces
   per-source maps as the masked terms of Eq. 6), and its :class:`InitTerm` row in :data:`TERMS` (its
   name, the optional ``init_loss`` inputs it needs, whether it is computed at lambda 0, its progress label);
2. its lambda: a field of :class:`colonorm.configs.InitLossWeights` of type ``TermWeight`` named as the term
   (it becomes ``--weights.<name>`` with its docstring as the help, the input check covers it,
   :data:`MONODEPTH2` has it at 0 and a config.json written before it existed reads it as 0: that run's loss
   had no such term);
3. its test (a closed form or an independent computation of its value, as tests/colonorm/test_loss_values.py).

``tests/colonorm/test_losses.py`` checks that every ``TermWeight`` field has its row and every weighted row
its field. (The refinement losses of train-nr are combined per phase in :func:`colonorm.train_nr.phase_losses`.)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import kornia
import torch
import torch.nn.functional as F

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
    """L_init and its parts (scalars, averaged over scales), for logging: ``total``, one part per term of
    :data:`TERMS` (``terms.photo``, ``terms.normal``, ... read ``parts``) and the fraction of pixels M keeps."""

    total: torch.Tensor
    parts: dict[str, torch.Tensor]
    """Each term's unweighted value, in :data:`TERMS`' order."""
    mask_fraction: torch.Tensor
    extras: dict = field(default_factory=dict)

    def __getattr__(self, name: str) -> torch.Tensor:
        parts = self.__dict__.get("parts", {})
        if name in parts:
            return parts[name]
        raise AttributeError(f"{type(self).__name__} has no term {name!r}")

    def as_floats(self) -> dict[str, float]:
        """``total``, every term and ``mask_fraction`` as floats (the keys of a log.jsonl ``loss`` record)."""
        values = {"total": self.total, **self.parts, "mask_fraction": self.mask_fraction}
        return {k: float(v.detach()) for k, v in values.items()}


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


def _warp_sources(target, sources, src_T_tgt, depth, K, weights: InitLossWeights, consistency: bool):
    """Per-source maps of one scale, each a list with one entry per source: the photometric error ``(B, 1, H, W)``
    of the source warped into the target by ``depth`` ``(B, 1, H, W)`` mm, its valid-projection mask (empty unless
    ``weights.invalid_projections == 'mask'``) and, when ``consistency``, the warp the consistency terms sample
    with: ``(pixels, computed depth, pose)``, reprojected with a detached pose unless ``weights.consistency_to_pose``."""
    errors, valids, warps = [], [], []
    for src, T in zip(sources, src_T_tgt):
        pix, computed = reproject(depth, K, T)
        warped, inside = sample(src, pix)
        errors.append(photometric_error(warped, target, weights.ssim_alpha))
        if weights.invalid_projections == "mask":
            valids.append(projection_mask(inside, computed))
        if consistency:
            T_c = T if weights.consistency_to_pose else T.detach()
            if not weights.consistency_to_pose:
                pix, computed = reproject(depth, K, T_c)
            warps.append((pix, computed, T_c))
    return errors, valids, warps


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


@dataclass
class ScaleInputs:
    """What every term of L_init sees at one scale: :func:`init_loss`'s arguments, the scale's depth and the
    photometric minimum's masks (``(B, 1, H, W)`` at the target's size unless said)."""

    target: torch.Tensor
    sources: list[torch.Tensor]
    src_T_tgt: list[torch.Tensor]
    K: torch.Tensor
    normals_tgt: torch.Tensor | None
    depths_src: list[torch.Tensor] | None
    normals_src: list[torch.Tensor] | None
    weights: InitLossWeights
    depth_range_mm: tuple[float, float]
    scale: int
    depth_native: torch.Tensor
    """The scale's own output ``(B, 1, H/2^s, W/2^s)``."""
    depth: torch.Tensor
    """``depth_native`` upsampled to the target's size (:func:`upsample_depth`)."""
    warps: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
    """Per source (pixels, computed depth, pose) of the consistency terms' warp (empty when none is on)."""
    photo: torch.Tensor
    best: torch.Tensor
    keep: torch.Tensor
    mask: torch.Tensor
    photo_value: torch.Tensor
    """:func:`_photo_minimum`'s outputs."""

    def at_best(self, maps: list[torch.Tensor]) -> torch.Tensor:
        """Per-source maps reduced as the masked terms of Eq. 6: the source attaining the photometric minimum, (.) M."""
        return _reduce(torch.cat(maps, 1).gather(1, self.best), self.mask, self.weights.photo_mean)


def _photo_term(s: ScaleInputs) -> torch.Tensor:
    """L_photo (.) M: the per-pixel minimum photometric error (:func:`_photo_minimum`)."""
    how = s.weights.photo_mean
    return _reduce(s.photo_value, s.keep, how) if how == "all" else _reduce(s.photo, s.mask, how)


def _normal_term(s: ScaleInputs) -> torch.Tensor:
    """Eq. 2's L_norm (.) M."""
    return s.at_best([normal_consistency(unit(sample(n_s, pix)[0]), s.normals_tgt, T)
                      for n_s, (pix, _, T) in zip(s.normals_src, s.warps)])


def _depth_term(s: ScaleInputs) -> torch.Tensor:
    """Eq. 5's L_depth (.) M."""
    return s.at_best([depth_consistency(sample(d_s, pix)[0], computed.clamp(min=1e-6))
                      for d_s, (pix, computed, _) in zip(s.depths_src, s.warps)])


def _orthogonality_term(s: ScaleInputs) -> torch.Tensor:
    """Eq. 3-4's L_orth, the mean over all pixels, against the detached depth unless ``orthogonality_to_depth``."""
    return orthogonality(s.normals_tgt, s.depth if s.weights.orthogonality_to_depth else s.depth.detach(), s.K).mean()


def _smoothness_term(s: ScaleInputs) -> torch.Tensor:
    """L_sm of one scale: of its own output against the target area-resized to it, or of the upsampled depth
    against the target (``weights.smoothness_scale``, ``weights.smoothness_of``)."""
    w = s.weights
    d_sm, img = (s.depth_native, F.interpolate(s.target, size=s.depth_native.shape[-2:], mode="area")) \
        if w.smoothness_scale == "native" else (s.depth, s.target)
    return smoothness(d_sm, img, s.depth_range_mm if w.smoothness_of == "disparity" else None)


@dataclass(frozen=True)
class InitTerm:
    """One term of L_init (Eq. 6) in :data:`TERMS`."""

    name: str
    """Its key in :class:`InitLossTerms`, log.jsonl and TensorBoard, and the :class:`InitLossWeights` field of
    its lambda (a ``TermWeight`` field) unless ``weighted`` is off."""
    fn: Callable[[ScaleInputs], torch.Tensor]
    """The term at one scale, a scalar."""
    needs: tuple[str, ...] = ()
    """The optional arguments of :func:`init_loss` it reads (``normals_tgt``, ``depths_src``, ``normals_src``);
    it is zero when one is None, and train-nd computes the source maps only for the terms that are on."""
    weighted: bool = True
    """Off: the term enters L_init as it is (L_photo)."""
    always: bool = False
    """Computed (and logged) even where its lambda is 0; else a term with lambda 0 is not computed (logged 0)."""
    per_scale: bool = False
    """Its lambda is divided by 2^scale at each scale (Monodepth2's smoothness)."""
    progress: str = ""
    """Its label on train-nd's progress bar ("": not shown there)."""
    digits: int = 3
    """Decimals of its value there."""

    def weight(self, weights: InitLossWeights, scale: int) -> float | None:
        """Its factor in L_init at ``scale`` (None: unweighted)."""
        if not self.weighted:
            return None
        w = getattr(weights, self.name)
        return w / (2**scale) if self.per_scale else w

    def on(self, weights: InitLossWeights) -> bool:
        """Whether it is computed under ``weights`` (given its inputs)."""
        return self.always or getattr(weights, self.name) > 0


TERMS: tuple[InitTerm, ...] = (
    InitTerm("photo", _photo_term, weighted=False, always=True, progress="photo", digits=4),
    InitTerm("normal", _normal_term, ("normals_tgt", "normals_src"), progress="norm"),
    InitTerm("depth", _depth_term, ("depths_src",), progress="depth"),
    InitTerm("orthogonality", _orthogonality_term, ("normals_tgt",), progress="orth"),
    InitTerm("smoothness", _smoothness_term, always=True, per_scale=True),
)
"""The terms of L_init in the order they are summed and logged."""

TERM_NAMES = tuple(t.name for t in TERMS)


def needed_inputs(weights: InitLossWeights) -> frozenset[str]:
    """The optional arguments of :func:`init_loss` that its terms read under ``weights``."""
    return frozenset(n for t in TERMS if t.on(weights) for n in t.needs)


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
    masked terms are averaged. The terms are those of :data:`TERMS`.
    """
    _check_init_loss_inputs(target, sources, depths_tgt, src_T_tgt, K, normals_tgt, depths_src, normals_src, weights, depth_range_mm)
    given = {"normals_tgt": normals_tgt, "depths_src": depths_src, "normals_src": normals_src}
    active = [t for t in TERMS if t.on(weights) and all(given[n] is not None for n in t.needs)]
    consistency = any({"depths_src", "normals_src"} & set(t.needs) for t in active)  # terms that sample the sources' maps
    H, W = target.shape[-2:]
    identity = None
    if weights.automask:
        identity = torch.cat([photometric_error(s, target, weights.ssim_alpha) for s in sources], 1).min(1, keepdim=True).values
    spec = 1.0 - specular_mask(target) if weights.specular else None
    zero = target.new_zeros(())
    acc = {k: zero for k in ("total", *TERM_NAMES, "mask_fraction")}
    for scale, depth_native in enumerate(depths_tgt):
        check_depth(f"depths_tgt[{scale}]", depth_native)
        depth = upsample_depth(depth_native, (H, W))
        errors, valids, warps = _warp_sources(target, sources, src_T_tgt, depth, K, weights, consistency)
        s = ScaleInputs(target, sources, src_T_tgt, K, normals_tgt, depths_src, normals_src, weights, depth_range_mm, scale,
                        depth_native, depth, warps, *_photo_minimum(errors, valids, spec, identity, weights))
        values = {t.name: (t.fn(s) if t in active else zero) for t in TERMS}
        total = None
        for t in TERMS:
            w = t.weight(weights, scale)
            part = values[t.name] if w is None else w * values[t.name]
            total = part if total is None else total + part
        for k, v in (("total", total), *values.items(), ("mask_fraction", s.mask.mean().detach())):
            acc[k] = acc[k] + v / len(depths_tgt)
    return InitLossTerms(acc.pop("total"), {k: acc[k] for k in TERM_NAMES}, acc["mask_fraction"])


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
