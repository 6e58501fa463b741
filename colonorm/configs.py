"""The option dataclasses of colonorm's commands, importable without torch.

``colonorm --help`` and every subcommand's ``--help`` are built by tyro from these classes (their fields,
defaults and docstrings are the flags, defaults and help lines); the modules that compute with them
(:mod:`colonorm.data`, :mod:`colonorm.models`, :mod:`colonorm.losses`, :mod:`colonorm.recon`,
:mod:`colonorm.evaluate`, :mod:`colonorm.train`, :mod:`colonorm.train_nr`) re-export them under their
old names, so ``colonorm.train.TrainConfig`` is ``colonorm.configs.TrainConfig``. This module imports the
standard library, tyro, :mod:`colonorm.layout` and the metric settings of :mod:`colonorm.metrics` (numpy
only) and nothing that loads torch.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, TypeVar, Union

import tyro

from colonorm.layout import LIGHT_PROFILES as PROFILES  # the profiles meta.json's light.profile names
from colonorm.layout.seeds import LEGACY_SEED_SCHEME, SEED_SCHEME
from colonorm.layout import to_jsonable
from colonorm.metrics import AlignConfig, ChamferConfig, CoverageConfig, DepthMetricConfig


_T = TypeVar("_T")
OrNone = Annotated[Union[_T, None], tyro.conf.DisallowNone]
"""A flag that is off (None) unless given: ``--threads INT`` in the help, not ``--threads {None}|INT``."""


Device = Literal["auto", "cpu", "cuda"]
"""Where a run computes: 'auto' (CUDA when torch sees a device, else the CPU), 'cpu' or 'cuda'."""


DEPTH_MODES = ("tangent", "nearest")


@dataclass(frozen=True)
class ViewConfig:
    """How frames are re-gridded to the pinhole view the networks see."""

    resolution: tuple[int, int] | None = (320, 256)
    """Output (width, height) in pixels; None keeps the (cropped) native size."""
    fov_deg: float = 100.0
    """Horizontal field of view (degrees) of the pinhole an omnidirectional camera is undistorted to; a pinhole camera keeps its own."""
    crop: OrNone[tuple[int, int, int, int]] = None
    """(x0, y0, width, height) crop of the native image, applied before undistortion or resizing."""
    depth_mode: str = "tangent"
    """Depth re-gridding: 'tangent' (nearest pixel moved along its tangent plane onto the new ray) or 'nearest' (nearest pixel's z as is)."""

    def __post_init__(self):
        if self.resolution is not None and (len(self.resolution) != 2 or any(int(v) != v or v < 2 for v in self.resolution)):
            raise ValueError(f"resolution: expected (width, height) integers >= 2, got {self.resolution}")
        if not (0.0 < self.fov_deg < 180.0):
            raise ValueError(f"fov_deg: expected 0 < fov_deg < 180, got {self.fov_deg}")
        if self.crop is not None and (len(self.crop) != 4 or self.crop[2] < 2 or self.crop[3] < 2 or min(self.crop[:2]) < 0):
            raise ValueError(f"crop: expected (x0, y0, width, height) with x0, y0 >= 0 and a size >= 2, got {self.crop}")
        if self.depth_mode not in DEPTH_MODES:
            raise ValueError(f"depth_mode: expected one of {DEPTH_MODES}, got {self.depth_mode!r}")


UNKNOWN_ENCODINGS = ("linear", "srgb", "gamma")
"""How :class:`TupleConfig` may read frames of unknown colour encoding ('gamma': 2.2)."""


@dataclass(frozen=True)
class TupleConfig:
    """Frame tuples for training and evaluation."""

    k: Annotated[int, tyro.conf.arg(name="frame_offset")] = 1
    """Sources at frame offsets -N and +N from the target (the frame offset N; this field is k in config.json)."""
    view: ViewConfig = field(default_factory=ViewConfig)
    """Crop, undistortion and resizing to the pinhole view the networks see."""
    ground_truth: bool = True
    """Load the target's depth, normals and masks (sources: colour only)."""
    augment: bool = False
    """Colour augmentation (rgb_aug; rgb stays untouched)."""
    jitter: tuple[float, float, float, float] = (0.2, 0.2, 0.2, 0.1)
    """Brightness, contrast, saturation (factors in 1 +- x) and hue (shift in +- x of a turn), as Monodepth2."""
    jitter_prob: float = 0.5
    """Probability that a tuple is colour-augmented (when augment is on)."""
    linearize: bool = True
    """Decode each sequence's colour encoding (meta.json) to linear values; off: the values as stored."""
    unknown_encoding: str = "linear"
    """Curve of frames of unknown encoding (real C3VD, clinical video): 'linear' (as stored, as the paper), 'srgb' or 'gamma'."""
    gain_normalize: bool = False
    """Divide each frame by its recorded exposure gain (off, as in the paper; needs linearize)."""

    def __post_init__(self):
        if isinstance(self.k, bool) or not isinstance(self.k, int) or self.k < 1:
            raise ValueError(f"k: expected an integer >= 1, got {self.k!r}")
        if len(self.jitter) != 4 or any(not (0 <= j < 1) for j in self.jitter[:3]) or not 0 <= self.jitter[3] <= 0.5:
            raise ValueError(f"jitter: expected (brightness, contrast, saturation) in [0, 1) and hue in [0, 0.5], got {self.jitter}")
        if not 0 <= self.jitter_prob <= 1:
            raise ValueError(f"jitter_prob: expected a probability in [0, 1], got {self.jitter_prob}")
        if self.unknown_encoding not in UNKNOWN_ENCODINGS:
            raise ValueError(f"unknown_encoding: expected one of {', '.join(UNKNOWN_ENCODINGS)}, got {self.unknown_encoding!r}")
        if self.gain_normalize and not self.linearize:
            raise ValueError("gain_normalize: expected linearize on (a gain divides linear values, not encoded ones)")


@dataclass(frozen=True)
class ModelConfig:
    """The networks' hyper-parameters."""

    min_depth_mm: float = 1.0
    """Depth at sigmoid 1 (mm)."""
    max_depth_mm: float = 100.0
    """Depth at sigmoid 0 (mm); 100 mm is the range of the C3VD depth encoding."""
    normals: bool = True
    """Build the normal decoder (False: the Monodepth2 baseline)."""
    num_scales: int = 4
    """Depth output scales 0..num_scales-1 (scale s at 1/2^s of the input size)."""
    normal_scales: int = 1
    # L_init uses full-resolution normals only (colonorm.losses): coarser normal heads would stay untrained
    # (and DistributedDataParallel would find unused parameters)
    """Normal output scales 0..normal_scales-1."""
    normal_head: str = "decoder"
    # 'decoder': a second full Monodepth2 decoder on the shared encoder; 'shared': a 3x3 convolution on the
    # depth decoder's full-resolution features (the same trunk for both, ~no extra inference time; scale 0 only)
    """Normal head: 'decoder' (the paper's separate normal decoder) or 'shared' (a convolution on the depth decoder)."""
    pose_translation_mm: float = 30.0
    # (choice) 30, not Monodepth2's 1 (its metres read as mm): with 1 the initial translations (~1e-3 mm) give
    # the depth network almost no gradient (~100x less than the pose network's), rotation alone explains the
    # flow, and smoothness collapses the depth to a constant; 30 avoided that on simulated colons
    # (benchmarks/enface_vs_barrel.py)
    """mm of translation per unit of the pose head's (x0.01) output (Monodepth2: 1; see the README)."""

    def __post_init__(self):
        if not (0 < self.min_depth_mm < self.max_depth_mm):
            raise ValueError(f"min_depth_mm, max_depth_mm: expected 0 < min < max, got {self.min_depth_mm}, {self.max_depth_mm}")
        if not 1 <= self.num_scales <= 5:
            raise ValueError(f"num_scales: expected 1..5, got {self.num_scales}")
        if not 1 <= self.normal_scales <= 5:
            raise ValueError(f"normal_scales: expected 1..5, got {self.normal_scales}")
        if self.normal_head not in ("decoder", "shared"):
            raise ValueError(f"normal_head: expected 'decoder' or 'shared', got {self.normal_head!r}")
        if self.normal_head == "shared" and self.normal_scales != 1:
            raise ValueError(f"normal_scales: the shared normal head predicts scale 0 only, got {self.normal_scales}")
        if not self.pose_translation_mm > 0:
            raise ValueError(f"pose_translation_mm: expected > 0, got {self.pose_translation_mm}")


class _TermWeight:
    """The mark of a lambda of L_init: a field of :class:`InitLossWeights` typed :data:`TermWeight`."""

    def __repr__(self) -> str:
        return "TermWeight"


TermWeight = Annotated[float, _TermWeight()]
"""The type of an :class:`InitLossWeights` field that weighs a term of L_init (the term of the same name in
:data:`colonorm.losses.TERMS`); :data:`TERM_WEIGHTS` lists them."""


@dataclass(frozen=True)
class InitLossWeights:
    """Weights and reading choices of L_init (Eq. 6). The paper does not publish its lambdas: these are
    this project's. Each way this objective can be read is a named field below; the defaults are the
    paper's reading where the paper is explicit (the mask M of stationary, invalid-projected and specular
    pixels), Monodepth2's where the paper defers to it ("their implementation of L_photo and L_sm":
    smoothness of the disparity at each scale's own resolution, the mean over all pixels), and a measured
    choice where neither says (the gradient routing). :data:`MONODEPTH2` is Monodepth2's objective exactly.
    """

    normal: TermWeight = 0.2
    """lambda_1: normal consistency L_norm (0 gives the 'NormDepth - L_norm' ablation)."""
    depth: TermWeight = 0.5
    """lambda_2: depth consistency L_depth (SC-SfMLearner's geometry-consistency weight)."""
    orthogonality: TermWeight = 0.1
    """lambda_3: normal-depth orthogonality L_orth."""
    smoothness: TermWeight = 1e-3
    """lambda_4: edge-aware smoothness, divided by 2^scale at each scale (Monodepth2)."""
    automask: bool = True
    """Mask stationary pixels (Monodepth2's auto-masking: the minimum also runs over the un-warped sources)."""
    automask_margin: float = 1e-5
    # Monodepth2 adds 1e-5 N(0, 1) noise to the un-warped errors instead; a constant of the same size breaks ties
    # the same way deterministically (identical frames count as stationary) and moves the loss by at most 1e-5
    """Tie-break of the auto-mask: the un-warped errors enter the minimum lowered by this constant."""
    specular: bool = True
    """Mask specular highlights of the target (specular_mask); the paper's M. Monodepth2: False."""
    invalid_projections: Literal["mask", "border"] = "mask"
    # "mask": the paper's M masks invalid projected pixels: such a source does not compete in the per-pixel
    # minimum, and a pixel with no valid source is masked. "border": Monodepth2: every source competes,
    # sampled with border padding
    """Sources projecting out of view or behind the camera: 'mask' (the paper's M) or 'border' (Monodepth2)."""
    photo_mean: Literal["all", "masked"] = "all"
    # "all": Monodepth2's mean over all pixels of the per-pixel minimum (stationary pixels count with their
    # un-warped error, which carries no gradient), the paper's other mask factors (specular, invalid) zeroing
    # their pixels: Eq. 6's (.) M, then Monodepth2's mean. "masked": the mean over the pixels where M is 1 (the
    # photometric gradient then grows as 1 / mask fraction)
    """How the masked terms become a scalar: 'all' (the mean over all pixels, Monodepth2) or 'masked' (over M)."""
    smoothness_scale: Literal["native", "full"] = "native"
    # "native": on the scale's own H/2^s x W/2^s output against the target resized to that size (area average;
    # Monodepth2's data loader resizes with PIL's antialiasing filter, which torch lacks). "full": on the output
    # upsampled to full resolution (coarse scales then weigh 0.09-0.42 of Monodepth2's)
    """Where L_sm of scale s is evaluated: 'native' (its own resolution, Monodepth2) or 'full' (upsampled)."""
    smoothness_of: Literal["disparity", "inverse_depth"] = "disparity"
    # "disparity" is recovered exactly from the depth and the network's depth range; "inverse_depth" differs from
    # it by the range's offset 1/max_d
    """What L_sm smooths, mean-normalised: 'disparity' (the sigmoid output, Monodepth2) or 'inverse_depth'."""
    ssim_alpha: float = 0.85
    """Weight of SSIM in the photometric error."""
    orthogonality_to_depth: bool = False
    # (choice, measured) False: only the normal decoder (and the encoder it shares with the depth) learns from
    # it; with True, NormDepth trained from scratch flattens its depth to a plane facing the camera
    # (benchmarks/normdepth_coupling.py)
    """Let L_orth's gradient reach the depth (off: measured, see the README)."""
    consistency_to_pose: bool = False
    # (choice, measured) False: the pose learns from L_photo only; with True the pose network shrinks its
    # translations (both terms vanish without motion), the depth shrinks with them to the minimum depth and
    # the network stops learning
    """Let L_norm's and L_depth's gradients reach the pose (off: measured, see the README)."""

    def __post_init__(self):
        for name, allowed in (("invalid_projections", ("mask", "border")), ("photo_mean", ("all", "masked")),
                              ("smoothness_scale", ("native", "full")), ("smoothness_of", ("disparity", "inverse_depth"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: expected one of {allowed}, got {getattr(self, name)!r}")
        for name in (*TERM_WEIGHTS, "automask_margin"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v >= 0 and v == v and v != float("inf")):
                raise ValueError(f"{name}: expected a finite weight >= 0, got {v!r}")


_HINTS = typing.get_type_hints(InitLossWeights, include_extras=True)
TERM_WEIGHTS = tuple(f.name for f in dataclasses.fields(InitLossWeights)
                     if any(isinstance(m, _TermWeight) for m in getattr(_HINTS[f.name], "__metadata__", ())))
"""The lambdas of L_init: the :data:`TermWeight` fields of :class:`InitLossWeights`, in their order."""


MONODEPTH2 = InitLossWeights(**{**dict.fromkeys(TERM_WEIGHTS, 0.0), "smoothness": 1e-3}, automask=True, specular=False,
                             invalid_projections="border", photo_mean="all", smoothness_scale="native",
                             smoothness_of="disparity")
"""Monodepth2's training objective (its ``trainer.py`` ``compute_losses`` with default options): photometric
minimum with auto-masking averaged over all pixels, border-padded warps, smoothness of each scale's own
disparity; every other term of L_init off. What remains different, each below float noise in the loss or a documented field above:
``automask_margin`` (a constant for its random tie-break, the value moves by < 1e-5); the image at scale s for
the smoothness weight (area average of the float target; Monodepth2 resizes the uint8 frame with PIL's
antialiasing filter); the projection divides by z (Monodepth2 by z + 1e-7). The warp samples with
``align_corners=True``, the grid Monodepth2 builds (``(u / (W - 1) - 0.5) * 2``) and the behaviour of the torch
0.4.1 it was published with; on torch >= 1.3 its unchanged ``grid_sample`` call defaults to
``align_corners=False``, half a pixel off its own grid."""


INTEGRATORS = ("neural", "analytic")


NORMAL_INPUTS = ("depth", "previous")


@dataclass(frozen=True)
class RefineConfig:
    """Hyper-parameters of the NR networks and their multi-scale recursion."""

    iterations: int = 1
    """n of "n x NR": refinement steps at every scale."""
    coarsest: int = 64
    """Smaller image side of the coarsest scale is in [coarsest, 2 coarsest) (whole image if smaller)."""
    mu: float = 2.0
    """Angular attenuation exponent of the light field input (the scope's spot light; train-nr --light
    sets it from a calibration.json or the sequences' meta.json)."""
    profile: str = "cos"
    """Angular profile of the light field: 'cos' (cos^mu) or 'exp'."""
    light_offset: OrNone[tuple[float, float, float]] = None
    """Light position in the camera frame, mm (None: the camera centre)."""
    integrator: str = "neural"
    """Depth from the refined normals: 'neural' (the U-net integrator) or 'analytic' (least squares)."""
    normal_input: str = "depth"
    """Normal channel and residual base: 'depth' (from the current depth) or 'previous' (last refined normals)."""
    mask_channel: bool = True
    """Feed the mask as an 11th input channel (FastNFPS)."""
    width: int = 32
    """Channels of the normal net's first level (then 2x and 4x)."""
    resblocks: int = 2
    """Residual blocks at each of the normal net's two upper levels (one at the bottom)."""
    integrator_width: int = 16
    """Channels of the neural integrator's first level (then 2x and 4x)."""
    max_log_step: float = 1.0
    """Bound of one neural log-depth update (tanh times this)."""
    residual_clip: float = 10.0
    """Neural integrator inputs: gradient residuals in 1/(image height), clipped to +- this."""
    flat_depth: float = 1.0
    """Depth (mm) of the flat init; it sets the scale of the outputs when no initial depth is given."""
    detach_steps: bool = False
    """Stop gradients between refinement steps (truncated back-propagation)."""
    detach_between_scales: bool = False
    # False lets a later scale's loss reach the earlier scales' outputs
    """Stop gradients between scales: the upsampled depth and normals start each scale detached (FastNFPS)."""
    separate_first_scale: bool = False
    # the first step is the coarsest scale's first iteration, from the initial depth (FastNFPS's 'base'
    # networks); another pair serves every later step ('rec')
    """Own normal net and integrator for the first step (FastNFPS's 'base' / 'rec' networks)."""
    detach_integration: bool = False
    # False lets the depth terms train the normal net too (phase 1 relies on it)
    """Integrate detached normals, so depth losses train only the integrator (FastNFPS)."""
    grazing_eps: float = 0.05
    # Safeguard (no counterpart in the paper or FastNFPS, whose integrator is a network). A refined normal
    # almost in its ray's tangent plane (n.r ~ 0) makes the normal-implied log-depth step ~1 / (eps f) per
    # pixel, so with colonorm.integrate's own 1e-3 one such pixel moved the integrated depth by 10^4-10^5
    # and, through the mean anchor, the whole map (tests/colonorm/test_refine.py); its huge gradient then
    # threw the optimiser off for a few steps. 0.05 (87 deg) bounds that step and leaves the integration of
    # rendered normals as it was (benchmarks/nr_spikes.py, BENCHMARKS.md). Models saved before it: 1e-3.
    """Analytic integrator's grazing guard: -n.r/|r| of a refined normal counts as at least this (cosine)."""

    def __post_init__(self):
        for name in ("iterations", "coarsest", "width", "resblocks", "integrator_width"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator: expected one of {INTEGRATORS}, got {self.integrator!r}")
        if self.normal_input not in NORMAL_INPUTS:
            raise ValueError(f"normal_input: expected one of {NORMAL_INPUTS}, got {self.normal_input!r}")
        if self.profile not in PROFILES:
            raise ValueError(f"profile: expected one of {PROFILES}, got {self.profile!r}")
        if not (math.isfinite(self.mu) and self.mu >= 0):
            raise ValueError(f"mu: expected a finite angular attenuation >= 0, got {self.mu}")
        if not (math.isfinite(self.grazing_eps) and 0 < self.grazing_eps < 1):
            raise ValueError(f"grazing_eps: expected a cosine in (0, 1), got {self.grazing_eps}")
        for name in ("max_log_step", "residual_clip", "flat_depth"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive number, got {v}")
        if self.light_offset is not None and len(self.light_offset) != 3:
            raise ValueError(f"light_offset: expected (x, y, z) in mm, got {self.light_offset}")
        for name in ("mask_channel", "detach_steps", "detach_between_scales", "separate_first_scale", "detach_integration"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected true or false, got {getattr(self, name)!r}")


class ReconError(ValueError):
    """Input fusion cannot use (shapes, NaN, frame counts, empty depth, volume too large); the message says which."""


@dataclass(frozen=True)
class FusionConfig:
    """TSDF fusion settings (mm)."""

    voxel_mm: float = 1.0
    """Edge of a voxel."""
    trunc_mm: float = 4.0
    """Truncation distance of the signed distance (at least one voxel; 3-5 voxels is usual)."""
    max_depth_mm: float = 100.0
    """Depth at or beyond this is ignored (C3VD's encoding saturates at 100 mm)."""
    max_weight: float = 64.0
    """Cap on a voxel's accumulated weight (lets late frames still move the surface)."""
    margin_mm: OrNone[float] = None
    """Margin added around the bounds of all back-projected points (None: trunc_mm + 2 voxels)."""
    bounds_stride: int = 4
    """Pixel stride of the pass over all frames that finds the volume's bounds."""
    max_voxels: int = 200_000_000
    """Refuse volumes larger than this (memory: 8 bytes per voxel); raise voxel_mm instead."""
    device: str = "auto"
    """'auto' (CUDA when present, else CPU), 'cpu', 'cuda' or any torch device string."""
    cpu_threads: OrNone[int] = None
    # 1 is much faster on a small, shared machine where the other threads wait for busy cores
    """torch intra-op threads while fusing on the CPU (restored afterwards); None keeps torch's setting."""

    def __post_init__(self):
        for name in ("voxel_mm", "trunc_mm", "max_depth_mm", "max_weight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ReconError(f"{name}: expected a finite value > 0, got {v!r}")
        if self.trunc_mm < self.voxel_mm:
            raise ReconError(f"trunc_mm: expected >= voxel_mm ({self.voxel_mm}), got {self.trunc_mm}")
        if self.margin_mm is not None and not (math.isfinite(self.margin_mm) and self.margin_mm >= 0):
            raise ReconError(f"margin_mm: expected None or >= 0, got {self.margin_mm!r}")
        if not (isinstance(self.bounds_stride, int) and self.bounds_stride >= 1):
            raise ReconError(f"bounds_stride: expected an integer >= 1, got {self.bounds_stride!r}")
        if self.cpu_threads is not None and not (isinstance(self.cpu_threads, int) and self.cpu_threads >= 1):
            raise ReconError(f"cpu_threads: expected None or an integer >= 1, got {self.cpu_threads!r}")
        if not (isinstance(self.max_voxels, int) and self.max_voxels >= 1):
            raise ReconError(f"max_voxels: expected an integer >= 1, got {self.max_voxels!r}")

    @property
    def margin(self) -> float:
        return self.trunc_mm + 2 * self.voxel_mm if self.margin_mm is None else self.margin_mm

    def torch_device(self):
        """The torch device fusion runs on (torch is loaded here, not when the settings are made)."""
        import torch

        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        try:
            return torch.device(self.device)
        except RuntimeError as e:
            raise ReconError(f"device: expected 'auto', 'cpu', 'cuda' or a torch device, got {self.device!r} ({e})") from None


class EvaluationError(ValueError):
    """Inputs that cannot be evaluated as asked (missing sequences or frames, mismatched counts); names the path.
    (:mod:`colonorm.report`, where the aggregation raises it, and :mod:`colonorm.evaluate` export the same class.)"""


POSE_SOURCES = ("ground-truth", "predicted")
"""Where the poses that fuse every row's depth come from (:data:`PROTOCOL`)."""


@dataclass(frozen=True)
class EvalSettings:
    """Everything that decides the numbers (recorded in results.json; a change invalidates the cache)."""

    depth: DepthMetricConfig = field(default_factory=DepthMetricConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    chamfer: ChamferConfig = field(default_factory=ChamferConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    coverage: CoverageConfig = field(default_factory=CoverageConfig)
    surfaces: bool = True
    """Fuse meshes and compute Chamfer / coverage (False: depth and pose metrics only)."""
    view: Union[Annotated[ViewConfig, tyro.conf.subcommand("pinhole-view", prefix_name=False)],
                Annotated[None, tyro.conf.subcommand("own-camera", prefix_name=False)]] = None
    """Compare in this pinhole view: the ground truth (depth, colour) is re-gridded to it as the networks
    see the frames (:class:`colonorm.data.View`; an omnidirectional camera is undistorted), and fusion
    uses its intrinsics. Needed for omnidirectional sequences such as real C3VD, whose predictions are
    made in an undistorted view. None: the sequence's own camera (pinhole for the Chamfer distance)."""
    resize_predictions: bool = False
    # valid only when the prediction's view is a plain resize of the ground-truth image
    """Resize predicted depth of another size to the ground truth's (nearest neighbour, as Monodepth2's evaluation)."""
    score_on: Literal["all", "tissue"] = "all"
    # 'tissue' uses the sequence's object-id mask (NNNN_objects.png): fluid and bubbles are left out of the depth
    # metrics and of the fused surface; a sequence without that mask is all tissue.
    """Pixels scored: all valid ground truth (default) or tissue only (by the object-id mask)."""
    poses: Annotated[Literal["ground-truth", "predicted"], tyro.conf.Suppress] = "ground-truth"
    # set by evaluate's --poses; 'ground-truth' as benchmarks/enface_vs_barrel.py fuses, so a depth-only row
    # and a row with poses are fused alike
    """Poses that fuse every row's depth: 'ground-truth' or 'predicted' (the method's pose.txt; see PROTOCOL)."""

    def __post_init__(self):
        if self.poses not in POSE_SOURCES:
            raise EvaluationError(f"poses: expected one of {', '.join(POSE_SOURCES)}, got {self.poses!r}")


DEPTH_UNITS = ("relative", "mm")


@dataclass(frozen=True)
class NRLossWeights:
    """Weights of the refinement losses. The paper does not publish lambda_1 and lambda_2."""

    normal: float = 0.1
    """lambda_1: L_norm on the refined normals of the target and its first source (0 skips the source pass)."""
    dfn: float = 0.5
    """lambda_2: L_dfn in phase 3 (phase 2 trains on L_dfn alone)."""
    depth_unit: str = "relative"
    """Depth term of L_gt: 'relative' (ground truth over its masked median) or 'mm'."""

    def __post_init__(self):
        if self.depth_unit not in DEPTH_UNITS:
            raise ValueError(f"depth_unit: expected one of {DEPTH_UNITS}, got {self.depth_unit!r}")
        for name in ("normal", "dfn"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a weight >= 0, got {v}")


@dataclass(frozen=True)
class RunConfig:
    """What the two trainings (train-nd, train-nr) share: the data, the output folder, the optimiser's
    batch and rate, the seed, the device and precision, logging, checkpoints and resumption. Each training's
    own fields follow; a field a training redeclares keeps its place here with that training's default and help."""

    data: tuple[Path, ...] = ()
    """Sequence folders (C3VD layout) to train on; with --folds, the one data root holding the sequences."""
    out: Path = Path("runs/normdepth")
    """Output folder (relative to the current folder): config.json, checkpoint.pt, log.jsonl, loss_curves.png."""
    folds: OrNone[Path] = None
    """Fold file (colonorm folds): train on the fold's training split of the data root, validate on its test split."""
    fold: int = 0
    """Which fold of --folds."""
    val_data: tuple[Path, ...] = ()
    """Validation sequences with ground truth (default: the fold's test split with folds, else none)."""
    batch_size: int = 8
    """Tuples per step and process."""
    lr: float = 1e-4
    """Adam learning rate (Monodepth2)."""
    seed: int = 0
    """Seed of the initialisation, the data order and the augmentation (where there is one)."""
    seed_scheme: Annotated[int, tyro.conf.Suppress] = SEED_SCHEME
    # not a flag: a new run takes the current scheme, a resumed one the scheme its checkpoint recorded
    """How the seed becomes the data order and the item draws: 2 the seed registry, 1 the formulas before it (colonorm.layout.seeds)."""
    device: Device = "auto"
    """'auto' (CUDA when present), 'cpu' or 'cuda'."""
    amp: bool = True
    # the losses and the geometry stay float32 either way (colonorm.precision)
    """bfloat16 autocast of the networks where the device has bfloat16 units; --no-amp: float32 everywhere."""
    amp_cpu: bool = True
    """Mixed precision on the CPU too (only where it has AVX-512 BF16 / AMX units; otherwise float32)."""
    channels_last: bool = True
    """Networks and images in channels_last (NHWC) memory format (the fast layout of oneDNN and cuDNN)."""
    num_workers: int = 0
    # 0 in both trainings: the numbers do not depend on it (train-nd's augmentation is seeded per item), a
    # small run is faster without worker start-up, and a large run says how many cores it has (README)
    """DataLoader worker processes per training process."""
    log_every: int = 10
    """Steps between log.jsonl records."""
    checkpoint_every: int = 500
    """Steps between checkpoints (a killed run loses at most this many)."""
    val_tuples: int = 64
    """At most this many validation targets (spread evenly)."""
    tensorboard: bool = True
    """Write TensorBoard event files under OUT/tensorboard/<OUT name> (every loss term, validation metrics, images)."""
    image_every: int = 250
    """Steps between TensorBoard images of a fixed validation tuple (target, ground truth, depth per scale, normals, error); 0: none."""
    progress: bool = True
    """Show a progress bar (main process only)."""
    resume: bool = False
    """Continue from OUT/checkpoint.pt (starts afresh when there is none); without it a folder holding a
    checkpoint is refused."""


@dataclass(frozen=True)
class TrainNRConfig(RunConfig):
    """One NR training run (three phases)."""

    out: Path = Path("runs/nr")
    """Output folder (relative to the current folder): config.json, log.jsonl, checkpoint.pt, model.pt, loss_curves.png."""
    model: RefineConfig = field(default_factory=RefineConfig)
    """NR networks and recursion."""
    tuples: TupleConfig = field(default_factory=TupleConfig)
    """Frame tuples and the view the networks see (resolution, crop, undistortion)."""
    weights: NRLossWeights = field(default_factory=NRLossWeights)
    """Loss weights."""
    steps: tuple[int, int, int] = (2000, 1000, 1000)
    """Optimiser steps of phases 1, 2 and 3 (0 skips a phase)."""
    batch_size: int = 4
    """Tuples per step."""
    lr: float = 1e-4
    """Adam learning rate (a new optimiser per phase)."""
    init: str = "flat"
    """Initial depth: 'flat', 'precomputed:DIR' or 'normdepth:CKPT' (see the module docstring)."""
    light: str = "assumed"
    # 'assumed': model.mu / profile / light_offset as given; 'sequence': the training sequences' meta.json light
    """The light NR assumes: 'assumed', 'sequence' or the path of simlab calibrate's calibration.json."""
    device: Device = "auto"
    """Torch device of the networks (the analytic integrator always solves on the CPU)."""
    checkpoint_every: int = 200
    """Steps between checkpoints (and one at each phase end)."""
    val_tuples: int = 32
    """At most this many validation targets (spread evenly)."""
    image_every: int = 250
    """Global steps between TensorBoard images (target, ground truth, depth per refinement step, normals, error) of a fixed tuple, and at each
    phase end; 0: none."""

    def __post_init__(self):
        if len(self.steps) != 3 or any(int(s) != s or s < 0 for s in self.steps):
            raise ValueError(f"steps: expected three step counts >= 0 (phases 1, 2, 3), got {self.steps}")
        for name in ("batch_size", "log_every", "checkpoint_every", "val_tuples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr: expected a positive learning rate, got {self.lr}")
        if not (self.init == "flat" or self.init.startswith("precomputed:") or self.init.startswith("normdepth:")):
            raise ValueError(f"init: expected 'flat', 'precomputed:DIR' or 'normdepth:CKPT', got {self.init!r}")
        if not isinstance(self.light, str) or not self.light.strip():
            raise ValueError(f"light: expected 'assumed', 'sequence' or the path of a calibration.json, got {self.light!r}")
        if isinstance(self.image_every, bool) or not isinstance(self.image_every, int) or self.image_every < 0:
            raise ValueError(f"image_every: expected an integer >= 0, got {self.image_every!r}")


PRESETS = ("normdepth", "normdepth-no-lnorm", "monodepth2")


@dataclass(frozen=True)
class TrainConfig(RunConfig):
    """NormDepth training; the resolved config is saved as ``config.json`` beside the checkpoint."""

    data: tuple[Path, ...] = ()
    """Sequence folders (C3VD layout, simulated or real) or clinical video files (see video_intrinsics); with
    --folds, the one data root holding the sequences."""
    preset: Literal["normdepth", "normdepth-no-lnorm", "monodepth2"] = "normdepth"
    """Defaults of the networks and loss (explicit flags win): L_init, L_init with lambda_1 = 0, or Monodepth2's objective."""
    video_intrinsics: Annotated[OrNone[tuple[float, float, float, float]], tyro.conf.arg(metavar="FX FY CX CY")] = None
    """fx, fy, cx, cy (pixels) of the video files among --data (clinical video: no ground truth, no folds)."""
    video_every: int = 1
    """Keep every N-th frame of each video."""
    width: Annotated[int, tyro.conf.Suppress] = 320
    """Network input width (a multiple of 32, >= 64); on the command line --resolution WIDTH HEIGHT."""
    height: Annotated[int, tyro.conf.Suppress] = 256
    """Network input height (a multiple of 32, >= 64)."""
    k: Annotated[int, tyro.conf.arg(name="frame_offset")] = 1
    """Sources at frame offsets -N and +N from the target (the frame offset N; this field is k in config.json)."""
    steps: int = 20000
    """Optimisation steps in total."""
    lr_decay_at: float = 0.75
    """Fraction of the steps after which the learning rate is multiplied by lr_gamma (Monodepth2: 15 of 20 epochs)."""
    lr_gamma: float = 0.1
    """Learning-rate decay factor."""
    weight_decay: float = 0.0
    """Adam weight decay."""
    augment: bool = True
    """Colour augmentation of the network inputs (the losses see the original colours)."""
    linearize: bool = True
    """Decode each sequence's colour encoding (meta.json) to linear values before the networks and losses see them."""
    unknown_encoding: Literal["linear", "srgb", "gamma"] = "linear"
    """Curve of frames of unknown encoding (real C3VD, clinical video): 'linear' reads them as stored, as the paper does."""
    gain_normalize: bool = False
    """Divide each frame by its recorded exposure gain (simlab's sensor_frames.jsonl); off, as in the paper."""
    model: ModelConfig = ModelConfig()
    """Networks (default: the preset's)."""
    weights: InitLossWeights = InitLossWeights()
    """Loss weights and reading choices (default: the preset's)."""
    encoder_weights: OrNone[Path] = None
    """A local torchvision ResNet-18 ImageNet state dict for both encoders (default: from scratch; nothing is downloaded)."""
    threads: OrNone[int] = None
    """torch CPU threads of each process (default: torch's choice; on a shared CPU 1 avoids oversubscription)."""
    compile_loss: bool = False
    # ~1.9x faster at 320x256 on the CPU after ~25 s of compiling, little gain at 160x128
    # (benchmarks/precision.py); the values differ from eager only by float rounding
    """torch.compile L_init (inductor): the same loss, faster at large sizes after ~25 s of compiling."""
    val_every: int = 1000
    """Steps between validations (and one at the end); 0 validates only at the end."""
    stop_after: OrNone[int] = None
    """Stop after this many steps of this invocation (checkpointing first), e.g. to split a run into jobs."""

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"preset: expected one of {PRESETS}, got {self.preset!r}")
        if self.preset != "normdepth" and self.model == ModelConfig() and self.weights == InitLossWeights():
            raise ValueError(f"preset: {self.preset!r} labels exactly the normdepth preset's networks and loss (a preset sets "
                             f"defaults, it overrides nothing): in Python build it with preset_config({self.preset!r}, ...); "
                             "on the command line these values are --preset normdepth")
        if self.width % 32 or self.height % 32 or self.width < 64 or self.height < 64:
            raise ValueError(f"width, height: expected multiples of 32 and at least 64, got {self.width}x{self.height}")
        for name in ("batch_size", "steps", "log_every", "checkpoint_every", "val_tuples", "video_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
        if isinstance(self.image_every, bool) or not isinstance(self.image_every, int) or self.image_every < 0:
            raise ValueError(f"image_every: expected an integer >= 0, got {self.image_every!r}")
        if not (0.0 < self.lr_decay_at <= 1.0):
            raise ValueError(f"lr_decay_at: expected a fraction in (0, 1], got {self.lr_decay_at}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device: expected 'auto', 'cpu' or 'cuda', got {self.device!r}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads: expected an integer >= 1 or None, got {self.threads}")
        if self.stop_after is not None and self.stop_after < 1:
            raise ValueError(f"stop_after: expected an integer >= 1 or None, got {self.stop_after}")


PRESET_DEFAULTS: dict[str, tuple[ModelConfig, InitLossWeights]] = {
    "normdepth": (ModelConfig(normals=True), InitLossWeights()),
    "normdepth-no-lnorm": (ModelConfig(normals=True), InitLossWeights(normal=0.0)),
    "monodepth2": (ModelConfig(normals=False), MONODEPTH2),
}
"""The networks and the objective each preset starts from: NormDepth's L_init as :class:`InitLossWeights`
reads it by default, its lambda_1 = 0 ablation, and Monodepth2's objective exactly (no normal decoder)."""


def preset_config(preset: str = "normdepth", **fields) -> TrainConfig:
    """A :class:`TrainConfig` that starts from ``preset``'s networks and objective; ``fields`` win. ``model`` and
    ``weights`` are either whole configs or dicts of changes to the preset's (``weights={"depth": 0.3}``).
    ``--preset`` on the command line does the same, flag by flag."""
    if preset not in PRESET_DEFAULTS:
        raise ValueError(f"preset: expected one of {PRESETS}, got {preset!r}")
    model, weights = PRESET_DEFAULTS[preset]
    for name, base in (("model", model), ("weights", weights)):
        if isinstance(fields.get(name), dict):
            fields[name] = dataclasses.replace(base, **fields[name])
    return TrainConfig(**{"preset": preset, "model": model, "weights": weights, **fields})


def config_to_dict(cfg) -> dict:
    """JSON-ready dict of a (nested) config dataclass (:func:`colonorm.layout.to_jsonable`: paths as strings)."""
    return to_jsonable(cfg)
