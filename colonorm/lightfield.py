"""The light field of the scope's spot light (Lichy et al.'s near-field model, one light).

For the back-projected point ``X = D K^-1 p`` and the light at ``O`` (the camera centre, or
``light_offset`` in the camera frame) pointing along the optical axis ``z``:

* ``F = (O - X) / |O - X|``: unit direction from the surface to the light, ``(B, 3, H, W)``;
* ``A = profile(cos theta) / |O - X|^2`` with ``cos theta = -F . z``, ``(B, 1, H, W)``;
  ``profile`` is ``cos^mu`` (the paper's model) or ``exp(-mu (1 - cos theta))``.

A Lambertian surface of albedo ``rho`` under a light of radiant intensity ``I0`` then has radiance
``I0 rho / pi * A * max(0, N . F)`` (:func:`lambertian_shading`).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from colonorm.geometry import backproject, check_depth, check_intrinsics, check_tensor

PROFILES = ("cos", "exp")


def _check_mu(mu) -> None:
    m = mu.detach() if isinstance(mu, torch.Tensor) else torch.tensor(float(mu))
    if not torch.isfinite(m).all() or (m < 0).any():
        raise ValueError(f"mu: expected a finite angular attenuation >= 0, got {m.tolist()}")


def angular_profile(cos_theta: torch.Tensor, mu, profile: str = "cos") -> torch.Tensor:
    """Relative intensity of the spot light at ``cos theta`` from its axis (1 on the axis, 0 behind)."""
    if profile not in PROFILES:
        raise ValueError(f"profile: expected one of {PROFILES}, got {profile!r}")
    _check_mu(mu)
    c = cos_theta.clamp(min=0.0)
    if profile == "cos":
        # cos^mu written as exp(mu log cos) so that mu can be a tensor (mu = 0: uniform over the front).
        safe = torch.where(c > 0, c, torch.ones_like(c))
        return torch.where(c > 0, torch.exp(mu * torch.log(safe)), torch.zeros_like(c))
    return torch.where(cos_theta > 0, torch.exp(-mu * (1.0 - c)), torch.zeros_like(c))


def light_field(depth: torch.Tensor, K: torch.Tensor, mu, light_offset=None, profile: str = "cos") -> tuple[torch.Tensor, torch.Tensor]:
    """``F`` ``(B, 3, H, W)`` and ``A`` ``(B, 1, H, W)`` for depth ``(B, 1, H, W)`` in mm.

    ``mu`` is a float or a tensor broadcastable to ``(B, 1, 1, 1)``; ``light_offset`` is the light's
    position in the camera frame, ``(3,)`` or ``(B, 3)`` mm (default: the camera centre).
    """
    check_depth("depth", depth)
    check_intrinsics(K, depth)
    X = backproject(depth, K)
    if light_offset is not None:
        O = torch.as_tensor(light_offset, dtype=depth.dtype, device=depth.device).reshape(-1, 3, 1, 1)
        L = O - X
    else:
        L = -X
    dist2 = (L * L).sum(1, keepdim=True)
    Fdir = L * torch.rsqrt(dist2)
    cos_theta = -Fdir[:, 2:3]
    A = angular_profile(cos_theta, mu, profile) / dist2
    return Fdir, A


def lambertian_shading(normals: torch.Tensor, Fdir: torch.Tensor, A: torch.Tensor, albedo=1.0, intensity=1.0) -> torch.Tensor:
    """Radiance ``I0 rho / pi * A * max(0, N . F)`` of a Lambertian surface, ``(B, C, H, W)``
    (C = channels of ``albedo``, 1 for a scalar)."""
    check_tensor("normals", normals, channels=3)
    check_tensor("F", Fdir, channels=3)
    check_tensor("A", A, channels=1)
    cos_i = (normals * Fdir).sum(1, keepdim=True).clamp(min=0.0)
    return intensity * albedo / math.pi * A * cos_i


class LightField(nn.Module):
    """Holds the light model (mu, profile, offset) and computes :func:`light_field`."""

    def __init__(self, mu: float = 2.0, profile: str = "cos", light_offset=None):
        super().__init__()
        _check_mu(mu)
        if profile not in PROFILES:
            raise ValueError(f"profile: expected one of {PROFILES}, got {profile!r}")
        self.mu, self.profile, self.light_offset = mu, profile, light_offset

    def forward(self, depth: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return light_field(depth, K, self.mu, self.light_offset, self.profile)
