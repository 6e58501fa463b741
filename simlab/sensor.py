"""The camera pipeline: what a scope's camera does to the converged linear radiance before a frame is written.

:class:`Sensor` applies a :class:`simlab.config.SensorConfig` to each frame's radiance (after OIDN,
which stands in for a high-spp render: the noise added here is the camera's, not Monte Carlo noise),
in this order::

    radiance -> x light_rgb x flicker_n          (the light: colour and per-frame intensity)
             -> x vignetting(pixel)              (the lens: cos^4 or a radial polynomial)
             -> x gain_n                         (exposure: fixed, or the AGC's gain for this frame)
             -> Poisson(x * full_well_e) + N(0, read_noise_e^2), / full_well_e   (the sensor, in electrons)
             -> clip to [0, 1] -> response curve -> 8-bit quantisation (when the frame is encoded)

The gain acts before the noise, as a scope's exposure time and light power do: a raw value of 1 is
always ``full_well_e`` electrons. Light colour and flicker scale every light path alike (one light,
linear RGB), so multiplying the rendered radiance is exact. Outside the camera's field of view the
frame stays black (the scope's mask). Motion blur is not here: it needs renders at sub-frame poses
(:func:`simlab.sequence.subframe_poses`).

The AGC measures the brightness ``b_n`` (mean or percentile of the Rec. 709 luminance inside the field
of view) of frame n before its gain, wants the gain ``g*_n = agc_target / b_n``, and moves towards it in
log space: ``g_n = clip(g_{n-1} (g*_n / g_{n-1})^a, agc_gain_min, agc_gain_max)`` with
``a = 1 - exp(-1 / agc_time_constant_frames)`` (``a = 1`` for a time constant of 0) and ``g_{-1} = gain``.

Each frame's values go into a record (:meth:`Sensor.process` returns it): ``gain`` (the one applied),
``brightness`` (``b_n``), ``flicker`` (the factor applied), ``noise_seed`` (noise drawn by
``numpy.random.default_rng(noise_seed)``, flicker by ``default_rng([noise_seed, 1])``). Pure numpy.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from colonorm.layout import RESPONSE_CURVES, SENSOR_FRAMES_FILE, response_decode, response_encode  # noqa: F401
from simlab.config import SceneConfig, SensorConfig

LUMA = np.array([0.2126, 0.7152, 0.0722])
"""Rec. 709 luminance weights of linear RGB (what the AGC measures)."""


def is_identity(cfg: SensorConfig) -> bool:
    """True when ``cfg`` changes no value: no curve, unit fixed gain, no noise, vignetting, blur, tint or flicker."""
    return (cfg.response == "linear" and cfg.exposure == "fixed" and cfg.gain == 1.0 and cfg.full_well_e == 0
            and cfg.vignetting == "none" and cfg.shutter == 0 and tuple(cfg.light_rgb) == (1.0, 1.0, 1.0)
            and cfg.flicker == 0)


def effective_response(cfg: SceneConfig) -> str:
    """The response curve a scene writes: ``sensor.response``, or 'srgb' where the older spelling
    ``render.color_encoding = 'srgb'`` asks for it (the config forbids the two to disagree)."""
    return "srgb" if cfg.render.color_encoding == "srgb" else cfg.sensor.response


def response_entry(cfg: SceneConfig) -> dict:
    """meta.json's ``sensor.response``: the curve and its parameters, all a reader needs to invert it."""
    curve = effective_response(cfg)
    out = {"curve": curve}
    if curve == "gamma":
        out["gamma"] = cfg.sensor.gamma
    if curve == "table":
        out["table"] = list(cfg.sensor.response_table)
    return out


def encode(x: np.ndarray, curve: str, cfg: SensorConfig) -> np.ndarray:
    """Linear values in [0, 1] -> encoded values (float32: an 8-bit frame needs no more, and the curve is several
    times faster) by ``curve`` (:data:`RESPONSE_CURVES`) with ``cfg``'s parameters."""
    return response_encode(x, curve, cfg.gamma, cfg.response_table, dtype=np.float32)


def decode(y: np.ndarray, curve: str, cfg: SensorConfig) -> np.ndarray:
    """Inverse of :func:`encode`."""
    return response_decode(y, curve, cfg.gamma, cfg.response_table)


def vignette_map(cfg: SensorConfig, camera) -> np.ndarray | None:
    """The lens fall-off factor per pixel ``(H, W)`` float64, None for 'none'. 'cos4': ``cos^4`` of the
    angle between the pixel's ray (:meth:`Camera.pixel_rays`) and the optical axis; 'poly':
    ``1 + a1 r^2 + a2 r^4 + a3 r^6`` with r the distance of the pixel centre from the principal point
    over the half image diagonal."""
    if cfg.vignetting == "none":
        return None
    if cfg.vignetting == "cos4":
        d, _ = camera.pixel_rays()
        cos = d[..., 2] / np.linalg.norm(d, axis=-1)
        return np.clip(cos, 0.0, 1.0) ** 4
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    cx, cy = principal_point(camera)
    r2 = ((u - cx) ** 2 + (v - cy) ** 2) / (0.25 * (camera.width ** 2 + camera.height ** 2))
    a1, a2, a3 = cfg.vignetting_poly
    return 1.0 + r2 * (a1 + r2 * (a2 + r2 * a3))


def principal_point(camera) -> tuple[float, float]:
    """The pixel the optical axis goes through (:attr:`colonorm.layout.cameras.Camera.principal_point`)."""
    return camera.principal_point


def brightness(x: np.ndarray, fov: np.ndarray, cfg: SensorConfig) -> float:
    """What the AGC measures of ``x`` ``(H, W, 3)`` linear: the mean or ``agc_percentile`` of its luminance in ``fov``."""
    luma = np.asarray(x) @ LUMA.astype(np.asarray(x).dtype)
    luma = luma.astype(np.float64)[fov]
    if luma.size == 0:
        return 0.0
    return float(luma.mean() if cfg.agc_metric == "mean" else np.percentile(luma, cfg.agc_percentile))


def agc_step(previous: float, measured: float, cfg: SensorConfig) -> float:
    """The AGC's gain for a frame of brightness ``measured`` (before gain) after a frame at gain ``previous``."""
    lo, hi = cfg.agc_gain_min, cfg.agc_gain_max
    wanted = hi if measured <= 0 else min(max(cfg.agc_target / measured, lo), hi)
    tau = cfg.agc_time_constant_frames
    a = 1.0 if tau == 0 else 1.0 - math.exp(-1.0 / tau)
    return float(min(max(previous * (wanted / previous) ** a, lo), hi))


def flicker_factor(cfg: SensorConfig, noise_seed: int) -> float:
    """The frame's light intensity factor, uniform in [1 - flicker, 1 + flicker] (1 without flicker)."""
    if cfg.flicker == 0:
        return 1.0
    u = np.random.default_rng([noise_seed, 1]).random()
    return float(1.0 + cfg.flicker * (2.0 * u - 1.0))


POISSON_EXACT_BELOW_E = 100.0
"""Shot noise is drawn from the Poisson law below this many electrons, above it from its normal approximation
(same mean and variance; the Poisson skewness ``1 / sqrt(n)`` is below 0.1 there), which is several times faster."""


def standard_normal32(rng: np.random.Generator, shape) -> np.ndarray:
    """Standard normal float32 samples by the Box-Muller transform of uniform ones (exact in law; vectorised,
    several times faster than ``rng.standard_normal``)."""
    size = int(np.prod(shape))
    half = (size + 1) // 2
    r = rng.random(half, dtype=np.float32)
    np.subtract(np.float32(1.0), r, out=r)  # in (0, 1]: the log stays finite
    np.log(r, out=r)
    r *= np.float32(-2.0)
    np.sqrt(r, out=r)
    a = rng.random(half, dtype=np.float32)
    a *= np.float32(2 * np.pi)
    z = np.empty(2 * half, dtype=np.float32)
    np.cos(a, out=z[:half])
    np.sin(a, out=z[half:])
    z[:half] *= r
    z[half:] *= r
    return z[:size].reshape(shape)


def add_noise(x: np.ndarray, cfg: SensorConfig, rng: np.random.Generator) -> np.ndarray:
    """Poisson-Gaussian sensor noise on linear raw values ``x`` (float32): ``x`` holds ``n = x * full_well_e``
    electrons, shot noise is Poisson (see :data:`POISSON_EXACT_BELOW_E`), read noise Gaussian; back in raw
    units, with variance ``x / fw + (rn / fw)^2``."""
    if cfg.full_well_e == 0:
        return x
    fw, rn = np.float32(cfg.full_well_e), np.float32(cfg.read_noise_e)
    n = np.maximum(x, 0, dtype=np.float32)
    n *= fw
    z = standard_normal32(rng, n.shape)
    e = n + rn * rn
    np.sqrt(e, out=e)
    e *= z
    e += n
    dark = n < POISSON_EXACT_BELOW_E
    if dark.any():
        e[dark] = rng.poisson(n[dark]).astype(np.float32) + rn * z[dark]
    e /= fw
    return e


class Sensor:
    """The pipeline of one sequence: ``Sensor(scene_cfg, camera)``, then :meth:`process` each frame in order.

    ``active`` is False for the identity pipeline (the default config, with ``render.color_encoding``
    'linear' or 'srgb'): frames are then written exactly as before it existed.
    """

    def __init__(self, cfg: SceneConfig, camera):
        self.cfg = cfg.sensor
        self.curve = effective_response(cfg)
        self.active = not is_identity(cfg.sensor)
        v = vignette_map(self.cfg, camera)
        self.vignette = None if v is None else v.astype(np.float32)
        self.fov = camera.pixel_rays()[1]
        self.all_in_view = bool(self.fov.all())

    @staticmethod
    def is_active(cfg: SceneConfig) -> bool:
        """Whether the pipeline of ``cfg`` changes any value (:func:`is_identity` of its ``sensor``)."""
        return not is_identity(cfg.sensor)

    def raw(self, radiance: np.ndarray, gain: float, flicker: float) -> np.ndarray:
        """Linear raw values before noise: ``radiance x light_rgb x flicker x vignetting x gain`` (float32)."""
        x = np.nan_to_num(np.asarray(radiance, dtype=np.float32), nan=0.0, copy=True)
        x *= (np.asarray(self.cfg.light_rgb) * (flicker * gain)).astype(np.float32)
        if self.vignette is not None:
            x *= self.vignette[..., None]
        return x

    def process(self, radiance: np.ndarray, noise_seed: int, previous_gain: float) -> tuple[np.ndarray, dict]:
        """One frame: ``radiance`` ``(H, W, 3)`` linear -> encoded values in [0, 1] ``(H, W, 3)`` float32 (the
        8-bit quantisation is the writer's) and the frame's record (module docstring). ``previous_gain``: the
        gain of the frame before (``cfg.gain`` before the first)."""
        flicker = flicker_factor(self.cfg, noise_seed)
        before = self.raw(radiance, 1.0, flicker)
        measured = brightness(before, self.fov, self.cfg)
        gain = agc_step(previous_gain, measured, self.cfg) if self.cfg.exposure == "auto" else self.cfg.gain
        x = before * np.float32(gain) if gain != 1.0 else before
        x = add_noise(x, self.cfg, np.random.default_rng(noise_seed))
        np.clip(x, 0.0, 1.0, out=x)
        if not self.all_in_view:
            x[~self.fov] = 0.0
        y = encode(x, self.curve, self.cfg) if self.curve != "linear" else x
        return y, {"gain": gain, "brightness": measured, "flicker": flicker, "noise_seed": int(noise_seed)}


def meta_entry(cfg: SceneConfig, active: bool) -> dict:
    """meta.json's ``sensor``: whether the pipeline ran, its order, the response curve (:func:`response_entry`),
    every setting, and the per-frame record's file (None when inactive: gain 1, no flicker, no noise)."""
    return {
        "active": bool(active),
        "order": "radiance x light_rgb x flicker x vignetting x gain -> Poisson-Gaussian noise (electrons) -> clip [0, 1] "
                 "-> response curve -> 8-bit",
        "response": response_entry(cfg),
        "settings": {f: (list(v) if isinstance(v, tuple) else v) for f, v in dataclasses.asdict(cfg.sensor).items()},
        "frames_file": SENSOR_FRAMES_FILE if active else None,
    }
