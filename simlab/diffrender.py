"""Differentiable rendering of a :class:`simlab.render.Renderer` frame w.r.t. the spot light.

The two light parameters are the angular attenuation exponent ``mu`` and the radiant intensity
``I0`` (differentiated through ``log I0``, so a step is a relative change). Both enter the scene
that the Renderer already built, through ``mi.traverse``:

* ``light.texture.data``: the profile texture is recomputed inside drjit from ``mu``
  (``cos(theta)^mu`` or ``exp(-mu (1 - cos theta))`` at the texel centres of
  :func:`simlab.scene.texel_cos_theta`), so it carries mu's derivative;
* ``light.intensity.value``: ``exp(log I0)`` on all three channels.

Images come from Mitsuba's ``prb`` integrator (path replay backpropagation) with the Renderer's
``max_depth``; its primal image is the same estimator as :meth:`Renderer.rgb`'s ``path``.
Per-pixel derivatives use forward mode (one extra pass per parameter); a scalar loss uses reverse
mode. With a point-like spot light and ``max_depth = 2`` (direct light only) the only Monte Carlo
noise is the pixel jitter, so low spp is enough.

Conventions as in :mod:`simlab.render`: images ``(H, W, 3)`` float32 linear radiance (not clipped),
camera pose moved with :meth:`Renderer.set_pose`. A :class:`DiffRenderer` *changes the light of the
Renderer's scene* (to the last mu / intensity it rendered); :meth:`DiffRenderer.restore` puts the
config's light back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from simlab.render import Renderer, sampler_seed
from simlab.scene import light_profile, texel_cos_theta


def _check_light(mu: float, intensity: float) -> None:
    if not (isinstance(mu, (int, float)) and math.isfinite(mu) and mu >= 0):
        raise ValueError(f"mu: expected a finite value >= 0, got {mu!r}")
    if not (isinstance(intensity, (int, float)) and math.isfinite(intensity) and intensity > 0):
        raise ValueError(f"intensity: expected a finite value > 0, got {intensity!r}")


@dataclass
class LightGradients:
    """One frame and its per-pixel derivatives w.r.t. the light, all ``(H, W, 3)`` float32."""

    image: np.ndarray
    """Linear radiance at (mu, intensity)."""
    d_mu: np.ndarray
    """d image / d mu."""
    d_log_intensity: np.ndarray
    """d image / d log(intensity) (= intensity * d image / d intensity)."""


@dataclass
class LossGradients:
    """A scalar image loss and its reverse-mode gradient."""

    loss: float
    d_mu: float
    d_log_intensity: float
    image: np.ndarray
    """(H, W, 3) float32 rendered image the loss was computed on."""


class DiffRenderer:
    """Renders a :class:`Renderer`'s scene differentiably in the light's ``mu`` and ``log I0``.

    Args:
        renderer: the Renderer whose scene, sensor and current pose are used (nothing is rebuilt).
        max_depth: longest light path of the ``prb`` integrator (default: the Renderer's).
    """

    def __init__(self, renderer: Renderer, max_depth: int | None = None):
        import drjit as dr

        self.renderer = renderer
        self.mi = mi = renderer.mi
        self.dr = dr
        depth = renderer.render_cfg.max_depth if max_depth is None else max_depth
        if not (isinstance(depth, int) and (depth >= 2 or depth == -1)):
            raise ValueError(f"max_depth: expected an integer >= 2 (or -1), got {depth!r}")
        hide = renderer.material.model != "emissive"
        self.integrator = mi.load_dict({"type": "prb", "max_depth": depth, "hide_emitters": hide})
        light = renderer.light
        self.profile = light.profile
        self._cos_theta = mi.TensorXf(texel_cos_theta(light)[..., None].astype(np.float32))

    # -- scene parameters -------------------------------------------------------------------------

    def _apply(self, mu, log_intensity) -> None:
        """Write the light texture and intensity (drjit Floats, possibly carrying gradients)."""
        params = self.renderer.params
        params["light.texture.data"] = light_profile(self._cos_theta, self.profile, mu, xp=self.dr)
        params["light.intensity.value"] = self.mi.Color3f(self.dr.exp(log_intensity))
        params.update()

    def restore(self) -> None:
        """Put the Renderer's configured light (mu, intensity) back into its scene."""
        light = self.renderer.light
        self._apply(self.mi.Float(float(light.mu)), self.mi.Float(math.log(light.intensity)))

    def _render(self, seed: int, spp: int):
        r = self.renderer
        return self.mi.render(r.scene, r.params, sensor=r.sensor, integrator=self.integrator, seed=sampler_seed(seed), spp=spp)

    @staticmethod
    def _numpy(img) -> np.ndarray:
        return np.array(img, dtype=np.float32)[..., :3]

    # -- public API -------------------------------------------------------------------------------

    def render(self, mu: float, intensity: float, seed: int = 0, spp: int = 4) -> np.ndarray:
        """Linear radiance ``(H, W, 3)`` at the current pose for the given light (no gradients)."""
        _check_light(mu, intensity)
        self._apply(self.mi.Float(float(mu)), self.mi.Float(math.log(intensity)))
        return self._numpy(self._render(seed, spp))

    def render_with_gradients(self, mu: float, intensity: float, seed: int = 0, spp: int = 4) -> LightGradients:
        """The image and its per-pixel derivatives in ``mu`` and ``log I0`` (forward mode).

        All three use ``seed``, but the derivative passes draw their own pixel jitter, so a
        derivative image is the derivative of another Monte Carlo estimate of the same image
        (per pixel they differ from the image's by its noise, e.g. along silhouettes).
        """
        _check_light(mu, intensity)
        dr, mi = self.dr, self.mi
        grads = {}
        image = None
        for name in ("mu", "log_intensity"):
            mu_v, li_v = mi.Float(float(mu)), mi.Float(math.log(intensity))
            var = mu_v if name == "mu" else li_v
            dr.enable_grad(var)
            self._apply(mu_v, li_v)
            img = self._render(seed, spp)
            dr.forward(var)
            grads[name] = self._numpy(dr.grad(img))
            if image is None:
                image = self._numpy(dr.detach(img))
        self._apply(mi.Float(float(mu)), mi.Float(math.log(intensity)))  # leave no gradient-carrying params
        return LightGradients(image=image, d_mu=grads["mu"], d_log_intensity=grads["log_intensity"])

    def loss_gradients(self, mu, log_intensity, target: np.ndarray, weight: np.ndarray, seed: int = 0, spp: int = 4) -> LossGradients:
        """Relative squared error ``sum w (img - target)^2 / sum w target^2`` and its gradient in
        ``(mu, log I0)`` (reverse mode).

        ``mu`` / ``log_intensity`` are floats, or drjit Floats with gradients enabled (then the
        gradient also accumulates into them, e.g. for ``mi.ad.Adam``). ``target`` is ``(H, W, 3)``
        linear radiance, ``weight`` ``(H, W)`` or ``(H, W, 3)`` (0 drops a pixel, e.g. saturated).
        """
        dr, mi = self.dr, self.mi
        cam = self.renderer.camera
        shape = (cam.height, cam.width, 3)
        target = np.asarray(target, dtype=np.float32)
        if target.shape != shape or not np.all(np.isfinite(target)):
            raise ValueError(f"target: expected a finite {shape} image, got {target.dtype} {target.shape}")
        weight = np.asarray(weight, dtype=np.float32)
        if weight.shape == shape[:2]:
            weight = np.repeat(weight[..., None], 3, axis=-1)
        if weight.shape != shape or not np.all(np.isfinite(weight)) or (weight < 0).any():
            raise ValueError(f"weight: expected finite non-negative weights of shape {shape[:2]} or {shape}, got {weight.shape}")
        norm = float(np.sum(weight * target * target))
        if norm <= 0:
            raise ValueError("weight: no pixel with weight > 0 and a non-black target")

        mu_v = mu if isinstance(mu, mi.Float) else mi.Float(float(mu))
        li_v = log_intensity if isinstance(log_intensity, mi.Float) else mi.Float(float(log_intensity))
        dr.enable_grad(mu_v, li_v)
        self._apply(mu_v, li_v)
        img = self._render(seed, spp)
        rgb = img[..., :3] if dr.shape(img)[-1] != 3 else img
        diff = rgb - mi.TensorXf(target)
        loss = dr.sum(mi.TensorXf(weight) * diff * diff, axis=None) / norm
        dr.backward(loss)
        out = LossGradients(loss=float(loss.array[0]), d_mu=float(dr.grad(mu_v)[0]), d_log_intensity=float(dr.grad(li_v)[0]),
                            image=self._numpy(dr.detach(img)))
        return out
