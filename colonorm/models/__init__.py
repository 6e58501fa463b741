"""colonorm's networks.

* :mod:`colonorm.models.resnet`: ResNet-18 encoder with torchvision's parameter names
  (:class:`ResNet18Encoder`, :func:`load_torchvision_weights`);
* :mod:`colonorm.models.normdepth`: NormDepth / Monodepth2 (:class:`NormDepth`, :class:`ModelConfig`,
  :class:`NormDepthOutput`);
* :mod:`colonorm.models.refine`: normal-depth refinement (:class:`NormalDepthRefiner`, :class:`RefineConfig`,
  :class:`Refinement`, :class:`NormalNet`, :class:`NeuralIntegrator`, :func:`refine`).

Conventions: images ``(B, 3, H, W)`` in [0, 1] with H, W divisible by 32; ``K`` ``(B, 3, 3)``;
z-depth in mm; unit camera-frame normals facing the camera; poses ``src_T_tgt`` ``(B, 4, 4)``, mm.
"""

from colonorm.models.normdepth import (
    Decoder,
    ModelConfig,
    NormDepth,
    NormDepthOutput,
    PoseDecoder,
    pose_from_params,
    sigmoid_to_depth,
)
from colonorm.models.refine import NeuralIntegrator, NormalDepthRefiner, NormalNet, RefineConfig, Refinement, refine
from colonorm.models.resnet import ResNet18Encoder, load_torchvision_weights

__all__ = [
    "Decoder", "ModelConfig", "NeuralIntegrator", "NormDepth", "NormDepthOutput", "NormalDepthRefiner", "NormalNet",
    "PoseDecoder", "RefineConfig", "Refinement", "ResNet18Encoder", "load_torchvision_weights",
    "pose_from_params", "refine", "sigmoid_to_depth",
]
