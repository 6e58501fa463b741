"""Photometric calibration of the spot light: recover ``mu`` and the intensity ``I0`` from frames.

Given target images of a known scene seen from known poses (a simlab sequence folder holds all of
it: ``meta.json`` with the scene config, ``pose.txt``, ``NNNN_color.png``), Adam on
``(mu, log I0)`` minimises the relative squared error between the differentiable render
(:class:`simlab.diffrender.DiffRenderer`) and the targets, over the pixels that hit the surface
and are not saturated in the target (clipped pixels carry no information about the radiance).

* ``I0`` starts at the least-squares scale of the render at the initial ``mu`` (unless given);
* mu and log I0 are strongly correlated (a wider beam looks like a brighter one), which makes plain
  Adam crawl along a valley. By default Adam steps on ``(mu, b)`` with ``b = log I0 + c mu``, a
  fixed linear change of variables: ``c = sum w img d_mu img / sum w img^2`` at the start (the
  image-weighted mean of ``d log img / d mu``, < 0), so that to first order ``b`` is the log of the
  overall brightness and ``mu`` only changes the shape of the falloff (``decorrelate=False``: plain
  ``(mu, log I0)``);
* the learning rate decays exponentially from ``lr`` to ``lr_final``;
* every iteration renders with a new seed, so Monte Carlo noise averages out instead of biasing.

The light's true ``mu`` / intensity in ``meta.json`` are never used by the fit; they are only
reported next to the result. Units: mm, linear radiance in [0, 1] image units.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from colonorm.layout.seeds import LEGACY_SEED_SCHEME, SEED_SCHEME, SEED_SCHEMES, seed_int
from colonorm.layout import DataError, frame_name, linearize_color, meta_response, parse_poses, read_color, read_meta, read_text


class CalibrationError(ValueError):
    """The inputs of a calibration cannot be used (missing files, bad frames, bad options)."""


@dataclass(frozen=True)
class CalibrationConfig:
    """Options of the light calibration."""

    iterations: int = 150
    """Adam steps."""
    lr: float = 0.1
    """Initial Adam learning rate (on mu and log intensity)."""
    lr_final: float = 0.001
    """Learning rate of the last step (exponential decay from ``lr``)."""
    init_mu: float = 1.0
    """Starting mu."""
    init_intensity: float | None = None
    """Starting intensity; None = least-squares scale of the render at ``init_mu``."""
    spp: int = 4
    """Samples per pixel of each differentiable render."""
    saturation: float = 0.98
    """Target pixels with any linear channel at or above this are left out (clipped highlights)."""
    seed: int = 0
    """Seed of the renders: iteration i of frame k renders with the ``calibration`` component at (i, k) (:func:`render_seed`)."""
    seed_scheme: int = SEED_SCHEME
    """2: the seed registry (colonorm.layout.seeds); 1: the scheme before it, seed + i * n_frames + k."""
    decorrelate: bool = True
    """Step on (mu, log I0 + c mu) instead of (mu, log I0) (see the module docstring)."""

    def __post_init__(self):
        def check(ok, name, expected, got):
            if not ok:
                raise CalibrationError(f"{name}: expected {expected}, got {got!r}")

        fin = lambda x: isinstance(x, (int, float)) and math.isfinite(x)  # noqa: E731
        check(isinstance(self.iterations, int) and self.iterations >= 1, "iterations", "an integer >= 1", self.iterations)
        check(fin(self.lr) and self.lr > 0, "lr", "> 0", self.lr)
        check(fin(self.lr_final) and 0 < self.lr_final <= self.lr, "lr_final", f"0 < lr_final <= lr ({self.lr})", self.lr_final)
        check(fin(self.init_mu) and self.init_mu >= 0, "init_mu", "a finite value >= 0", self.init_mu)
        check(self.init_intensity is None or (fin(self.init_intensity) and self.init_intensity > 0), "init_intensity", "> 0", self.init_intensity)
        check(isinstance(self.spp, int) and self.spp >= 1, "spp", "an integer >= 1", self.spp)
        check(fin(self.saturation) and 0 < self.saturation <= 1, "saturation", "a value in (0, 1]", self.saturation)
        check(isinstance(self.seed, int) and self.seed >= 0, "seed", "an integer >= 0", self.seed)
        check(type(self.seed_scheme) is int and self.seed_scheme in SEED_SCHEMES, "seed_scheme",
              f"one of {', '.join(map(str, SEED_SCHEMES))}", self.seed_scheme)


@dataclass
class CalibrationResult:
    """Recovered light and how the fit went."""

    mu: float
    intensity: float
    init_mu: float
    init_intensity: float
    final_loss: float
    """Relative squared error at the last iterate (before its step)."""
    history: dict = field(default_factory=dict)
    """Per iteration: 'mu', 'intensity', 'loss' (values at which that iteration's gradient was taken)."""
    n_pixels: int = 0
    """Pixels used (over all frames)."""
    n_saturated: int = 0
    """Hit pixels left out because the target is saturated."""
    seconds: float = 0.0
    """Wall time of the optimisation loop."""
    seconds_per_iteration: float = 0.0
    """Median wall time of one iteration (all frames: forward + backward render)."""
    first_iteration_s: float = 0.0
    """Wall time of the first iteration (includes kernel compilation)."""
    coupling: float = 0.0
    """The ``c`` of the change of variables ``b = log I0 + c mu`` (0 without ``decorrelate``)."""


def saturation_weight(target: np.ndarray, valid: np.ndarray, threshold: float) -> tuple[np.ndarray, int]:
    """``(H, W)`` float32 weights: 1 on valid pixels whose target is below ``threshold`` in every
    channel, else 0; and the number of valid pixels dropped as saturated."""
    sat = np.any(np.asarray(target) >= threshold, axis=-1)
    w = np.asarray(valid, dtype=bool) & ~sat
    return w.astype(np.float32), int((valid & sat).sum())


def _pixel_weights(renderer, poses: np.ndarray, targets: np.ndarray, valid, threshold: float) -> tuple[list[np.ndarray], int, int]:
    """Per frame the ``(H, W)`` weights of :func:`saturation_weight` (``valid`` None: the pixels whose
    ground-truth ray hits the surface), the valid pixels dropped as saturated and the pixels used."""
    weights, n_sat = [], 0
    for k, pose in enumerate(poses):
        if valid is None:
            renderer.set_pose(pose)
            v = renderer.ground_truth(extras=False).valid
        else:
            v = np.asarray(valid[k], dtype=bool)
        w, s = saturation_weight(targets[k], v, threshold)
        weights.append(w)
        n_sat += s
    n_pixels = int(sum(w.sum() for w in weights))
    if n_pixels == 0:
        raise CalibrationError("targets: no pixel hits the surface below the saturation threshold")
    return weights, n_sat, n_pixels


def render_seed(config: CalibrationConfig, it: int, k: int, n: int) -> int:
    """Seed of iteration ``it``'s render of frame ``k`` of ``n`` (iteration 0 also seeds the starting intensity and
    the coupling): the ``calibration`` component at ``(it, k)``; seed scheme 1: ``seed + it * n + k``."""
    if config.seed_scheme == LEGACY_SEED_SCHEME:
        return config.seed + it * n + k
    return seed_int(config.seed, "calibration", it, k)


def _least_squares_intensity(renderer, diff, poses, targets, weights, config: CalibrationConfig) -> float:
    """The intensity that scales the renders at ``init_mu`` onto the targets (weighted least squares)."""
    ref = renderer.light.intensity
    num = den = 0.0
    for k, pose in enumerate(poses):
        renderer.set_pose(pose)
        img = diff.render(config.init_mu, ref, seed=render_seed(config, 0, k, len(poses)), spp=config.spp)
        w = weights[k][..., None]
        num += float(np.sum(w * img * targets[k]))
        den += float(np.sum(w * img * img))
    if not (num > 0 and den > 0):
        raise CalibrationError("targets: the render at init_mu is black where the targets are not; cannot scale the intensity")
    return ref * num / den


def _coupling(renderer, diff, poses, weights, config: CalibrationConfig, intensity: float) -> float:
    """The ``c`` of ``b = log I0 + c mu``: ``sum w img d_mu img / sum w img^2`` over all frames at
    ``init_mu`` and ``intensity`` (0 when the renders are black)."""
    num = den = 0.0
    for k, pose in enumerate(poses):
        renderer.set_pose(pose)
        g = diff.render_with_gradients(config.init_mu, intensity, seed=render_seed(config, 0, k, len(poses)), spp=config.spp)
        w = weights[k][..., None]
        num += float(np.sum(w * g.image * g.d_mu))
        den += float(np.sum(w * g.image * g.image))
    return num / den if den > 0 else 0.0


def _adam(renderer, diff, poses, targets, weights, config: CalibrationConfig, init_intensity: float, coupling: float,
          progress: bool) -> tuple[float, float, dict, list[float], float]:
    """Adam on ``(mu, log I0 + coupling mu)`` from ``init_mu`` and ``init_intensity``, with the learning rate
    decaying from ``lr`` to ``lr_final``.

    Returns the final mu and intensity, the history of :class:`CalibrationResult`, the wall time of
    each iteration and of the whole loop (s).
    """
    import drjit as dr
    from tqdm import tqdm

    mi = renderer.mi
    n = len(poses)
    opt = dr.opt.Adam(lr=config.lr)
    opt["mu"] = mi.Float(float(config.init_mu))
    opt["log_brightness"] = mi.Float(math.log(init_intensity) + coupling * float(config.init_mu))
    history = {"mu": [], "intensity": [], "loss": []}
    it_times = []
    decay = (config.lr_final / config.lr) ** (1.0 / max(config.iterations - 1, 1))
    t_start = time.perf_counter()
    bar = tqdm(range(config.iterations), desc="simlab calibrate", unit="it", disable=not progress, dynamic_ncols=True)
    try:
        for it in bar:
            t0 = time.perf_counter()
            opt.set_learning_rate(config.lr * decay**it)
            mu_now = float(opt["mu"][0])
            li_now = float(opt["log_brightness"][0]) - coupling * mu_now
            loss = 0.0
            for k, pose in enumerate(poses):
                renderer.set_pose(pose)
                log_i = opt["log_brightness"] - coupling * opt["mu"]
                lg = diff.loss_gradients(opt["mu"], log_i, targets[k], weights[k],
                                         seed=render_seed(config, it, k, n), spp=config.spp)
                loss += lg.loss / n
            opt.step()
            opt["mu"] = dr.maximum(opt["mu"], 0.0)
            history["mu"].append(mu_now)
            history["intensity"].append(math.exp(li_now))
            history["loss"].append(loss)
            it_times.append(time.perf_counter() - t0)
            bar.set_postfix(mu=f"{mu_now:.3f}", I=f"{math.exp(li_now):.4g}", loss=f"{loss:.3g}")
    finally:
        bar.close()
    seconds = time.perf_counter() - t_start
    mu = float(opt["mu"][0])
    return mu, math.exp(float(opt["log_brightness"][0]) - coupling * mu), history, it_times, seconds


def calibrate_light(renderer, poses, targets, valid=None, config: CalibrationConfig = CalibrationConfig(),
                    progress: bool = False) -> CalibrationResult:
    """Fit ``mu`` and ``I0`` of ``renderer``'s light so its renders match ``targets``.

    Args:
        renderer: a :class:`simlab.render.Renderer` of the scene the targets show.
        poses: ``(N, 4, 4)`` ``world_T_cam`` of the targets.
        targets: ``(N, H, W, 3)`` linear radiance (clipped to [0, 1] like a written frame, or not).
        valid: ``(N, H, W)`` pixels to use (before the saturation mask); default: those whose
            ground-truth ray hits the surface.
        config: optimiser options.
        progress: show a tqdm bar.
    """
    from simlab.diffrender import DiffRenderer

    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    targets = np.asarray(targets, dtype=np.float32)
    shape = (len(poses), renderer.camera.height, renderer.camera.width, 3)
    if targets.shape != shape:
        raise CalibrationError(f"targets: expected shape {shape} (one image per pose), got {targets.shape}")
    if not np.all(np.isfinite(targets)):
        raise CalibrationError("targets: expected finite values, got NaN/inf")
    weights, n_sat, n_pixels = _pixel_weights(renderer, poses, targets, valid, config.saturation)

    diff = DiffRenderer(renderer)
    init_intensity = config.init_intensity
    if init_intensity is None:
        init_intensity = _least_squares_intensity(renderer, diff, poses, targets, weights, config)
    coupling = _coupling(renderer, diff, poses, weights, config, init_intensity) if config.decorrelate else 0.0
    mu, intensity, history, it_times, seconds = _adam(renderer, diff, poses, targets, weights, config, init_intensity,
                                                      coupling, progress)
    diff.restore()
    return CalibrationResult(
        mu=mu, intensity=intensity, init_mu=float(config.init_mu), init_intensity=float(init_intensity), coupling=coupling,
        final_loss=history["loss"][-1], history=history, n_pixels=n_pixels, n_saturated=n_sat, seconds=seconds,
        seconds_per_iteration=float(np.median(it_times)), first_iteration_s=it_times[0],
    )


# ----------------------------------------------------------------------------------------------
# Sequence folders
# ----------------------------------------------------------------------------------------------


def _ply_face_count(path: Path) -> int | None:
    """Number of faces a PLY header declares (None if unreadable)."""
    try:
        with open(path, "rb") as f:
            for _ in range(64):
                line = f.readline().decode("ascii", "replace").strip()
                if line.startswith("element face"):
                    return int(line.split()[-1])
                if line == "end_header" or not line:
                    return None
    except (OSError, ValueError):
        return None
    return None


def scaled_camera_config(cam, factor: int):
    """The camera config at ``1/factor`` of its resolution (pixel ``(u, v)`` of the new image covers
    the ``factor x factor`` block ending at ``factor (u + 1) - 1``)."""
    import dataclasses

    if factor == 1:
        return cam
    if cam.width % factor or cam.height % factor:
        raise CalibrationError(f"downscale: expected a factor that divides the {cam.width}x{cam.height} frames, got {factor}")
    change = {"width": cam.width // factor, "height": cam.height // factor}
    for name in ("fx", "fy"):
        if getattr(cam, name) is not None:
            change[name] = getattr(cam, name) / factor
    for name in ("cx", "cy"):
        if getattr(cam, name) is not None:
            change[name] = (getattr(cam, name) + 0.5) / factor - 0.5
    return dataclasses.replace(cam, **change)


def _block_mean(img: np.ndarray, f: int) -> np.ndarray:
    h, w = img.shape[0] // f, img.shape[1] // f
    return img[: h * f, : w * f].reshape(h, f, w, f, *img.shape[2:]).mean(axis=(1, 3))


@dataclass
class SequenceTargets:
    """What a calibration needs from a sequence folder."""

    renderer: object
    """A :class:`simlab.render.Renderer` of the sequence's scene (at the calibration resolution)."""
    poses: np.ndarray
    targets: np.ndarray
    """(N, H, W, 3) linear radiance at the calibration resolution."""
    saturated: np.ndarray
    """(N, H, W) bool: some full-resolution pixel of the block is saturated."""
    frames: tuple
    meta: dict


@dataclass
class SequenceFiles:
    """What :func:`read_sequence_folder` read from a simlab sequence folder (no scene built yet)."""

    meta: dict
    """meta.json."""
    config: object
    """The :class:`simlab.config.SceneConfig` in meta.json."""
    poses_all: np.ndarray
    """(N, 4, 4) ``world_T_cam`` of every line of pose.txt."""
    targets: np.ndarray
    """(F, H, W, 3) linear radiance of the chosen frames at the calibration resolution."""
    saturated: np.ndarray
    """(F, H, W) bool: some full-resolution pixel of the block is saturated."""
    frames: tuple


def read_sequence_folder(folder: str | Path, frames=(0,), downscale: int = 1, saturation: float = 0.98) -> SequenceFiles:
    """Read ``meta.json``, ``pose.txt`` and the chosen ``NNNN_color.png`` of a simlab sequence folder,
    with the format layer's readers (:mod:`colonorm.layout`).

    Every error is a :class:`CalibrationError` naming the file (or the option) and the problem.
    """
    from simlab.config import ConfigError, scene_from_dict

    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"sequence: {str(folder)!r} is not a folder")
    meta_path = folder / "meta.json"
    if not meta_path.is_file():
        raise CalibrationError(f"sequence: {str(folder)!r} has no meta.json (expected a folder written by `simlab render`)")
    try:
        meta = read_meta(meta_path, str(meta_path))
    except DataError as e:
        raise CalibrationError(str(e)) from None
    if "config" not in meta:
        raise CalibrationError(f"{meta_path}: no 'config' entry (expected meta.json of `simlab render`)")
    if not isinstance(meta["config"], dict):
        raise CalibrationError(f"{meta_path}: config: expected an object (the scene config), got {type(meta['config']).__name__}")
    try:
        cfg = scene_from_dict(meta["config"])
    except (ConfigError, TypeError, ValueError) as e:
        raise CalibrationError(f"{meta_path}: config: {e}") from None
    if not (isinstance(downscale, int) and downscale >= 1):
        raise CalibrationError(f"downscale: expected an integer >= 1, got {downscale!r}")
    frames = tuple(frames)
    if not frames:
        raise CalibrationError("frames: expected at least one frame index, got none")
    pose_path = folder / "pose.txt"
    if not pose_path.is_file():
        raise CalibrationError(f"sequence: {str(folder)!r} has no pose.txt")
    try:
        poses_all = parse_poses(read_text(pose_path, str(pose_path)), str(pose_path))
    except DataError as e:
        raise CalibrationError(str(e)) from None
    for i in frames:
        if not (isinstance(i, int) and 0 <= i < len(poses_all)):
            raise CalibrationError(f"frames: expected indices in [0, {len(poses_all) - 1}] (pose.txt has {len(poses_all)} lines), got {i!r}")
        if not (folder / frame_name(i, "color")).is_file():
            raise CalibrationError(f"frames: {frame_name(i, 'color')} is missing in {str(folder)!r}")

    try:
        response = meta_response(meta, str(meta_path), default=cfg.render.color_encoding)
    except DataError as e:
        raise CalibrationError(str(e)) from None
    targets, saturated = [], []
    for i in frames:
        path = folder / frame_name(i, "color")
        try:
            lin = linearize_color(read_color(path, str(path)), response)  # linear radiance (the inverse of the curve written)
        except DataError as e:
            raise CalibrationError(str(e)) from None
        if lin.shape[:2] != (cfg.camera.height, cfg.camera.width):
            raise CalibrationError(f"{path}: expected {cfg.camera.width}x{cfg.camera.height} (meta.json), got {lin.shape[1]}x{lin.shape[0]}")
        sat = np.any(lin >= saturation, axis=-1)
        targets.append(_block_mean(lin, downscale))
        saturated.append(_block_mean(sat.astype(np.float32), downscale) > 0)
    return SequenceFiles(meta, cfg, poses_all, np.stack(targets), np.stack(saturated), frames)


def load_sequence(folder: str | Path, frames=(0,), downscale: int = 1, saturation: float = 0.98) -> SequenceTargets:
    """Read frames of a simlab sequence folder (:func:`read_sequence_folder`) and build the Renderer of its scene.

    The scene is rebuilt from the config in ``meta.json`` (the colon is deterministic in its config
    and seed; ``colon.ply``, if present, must have the same number of faces).
    """
    from simlab.simulation import Simulation

    folder = Path(folder)
    files = read_sequence_folder(folder, frames, downscale, saturation)
    cfg = files.config
    sim = Simulation.from_config(cfg, camera=scaled_camera_config(cfg.camera, downscale))
    colon = sim.colon
    ply = folder / "colon.ply"
    if ply.is_file():
        n_ply = _ply_face_count(ply)
        if n_ply is not None and n_ply != len(colon.faces):
            raise CalibrationError(f"{ply}: has {n_ply} faces, but the config in meta.json builds {len(colon.faces)}")
    return SequenceTargets(sim.renderer, files.poses_all[list(files.frames)], files.targets, files.saturated, files.frames,
                           files.meta)


def calibrate_sequence(folder: str | Path, frames=(0,), downscale: int = 1, config: CalibrationConfig = CalibrationConfig(),
                       progress: bool = False) -> tuple[CalibrationResult, SequenceTargets]:
    """:func:`load_sequence` then :func:`calibrate_light`; pixels whose full-resolution block holds a
    saturated pixel are left out (a block mean can be below the threshold and still be clipped)."""
    seq = load_sequence(folder, frames, downscale, config.saturation)
    valid, n_sat = [], 0
    for pose, sat in zip(seq.poses, seq.saturated):
        seq.renderer.set_pose(pose)
        hit = seq.renderer.ground_truth(extras=False).valid
        valid.append(hit & ~sat)
        n_sat += int((hit & sat).sum())
    result = calibrate_light(seq.renderer, seq.poses, seq.targets, np.stack(valid), config, progress)
    result.n_saturated += n_sat
    return result, seq


# ----------------------------------------------------------------------------------------------
# Outputs
# ----------------------------------------------------------------------------------------------


def result_json(result: CalibrationResult, config: CalibrationConfig, source: dict) -> dict:
    """The result with provenance: options, inputs, the true light if the sequence records it, versions."""
    from simlab import __version__
    from simlab.backend import versions
    from simlab.sequence import git_revision

    out = {
        "mu": result.mu,
        "intensity": result.intensity,
        "init_mu": result.init_mu,
        "init_intensity": result.init_intensity,
        "final_loss": result.final_loss,
        "coupling": result.coupling,
        "n_pixels": result.n_pixels,
        "n_saturated": result.n_saturated,
        "timing_s": {"total": round(result.seconds, 3), "per_iteration_median": round(result.seconds_per_iteration, 4),
                     "first_iteration": round(result.first_iteration_s, 3)},
        "config": asdict(config),
        "source": source,
        "history": result.history,
        "versions": {"simlab": __version__, **versions()},
        "git_revision": git_revision(),
    }
    truth = source.get("true_light")
    if truth:
        out["error"] = {"mu": result.mu - truth["mu"], "intensity_rel": result.intensity / truth["intensity"] - 1.0}
    return out


def convergence_plot(result: CalibrationResult, truth: dict | None = None) -> bytes:
    """PNG bytes: mu, intensity and loss per iteration (dashed: the true light, if known)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = result.history
    it = np.arange(len(h["mu"]))
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.4), constrained_layout=True)
    ax[0].plot(it, h["mu"])
    ax[0].set(title="mu", xlabel="iteration")
    ax[1].plot(it, h["intensity"])
    ax[1].set(title="intensity", xlabel="iteration")
    ax[2].semilogy(it, h["loss"])
    ax[2].set(title="relative squared error", xlabel="iteration")
    if truth:
        ax[0].axhline(truth["mu"], ls="--", c="k", lw=0.8, label="true")
        ax[1].axhline(truth["intensity"], ls="--", c="k", lw=0.8)
        ax[0].legend()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


TOOL = "simlab calibrate"


def open_output(out: str | Path, overwrite: bool):
    """The locked output folder of a calibration (:class:`colonorm.files.OwnedFolder`): empty, or holding
    only an earlier calibration, which needs ``overwrite``; a folder with anything else is refused."""
    from colonorm.files import FolderError, OwnedFolder

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CalibrationError(f"out: {str(out)!r} exists and is not a folder")
    try:
        folder = OwnedFolder(out, TOOL).open()
    except FolderError as e:
        raise CalibrationError(str(e)) from None
    try:
        folder.refuse_foreign("calibrate writes only into an empty folder or one holding its own earlier calibration")
        if folder.manifest_tool not in (None, TOOL):
            raise CalibrationError(f"out: {out} was written by {folder.manifest_tool}, not {TOOL}; choose another folder")
        if folder.entries and not overwrite:
            raise CalibrationError(f"out: {str(out)!r} holds an earlier calibration; pass --overwrite to replace it")
    except FolderError as e:
        folder.close()
        raise CalibrationError(str(e)) from None
    except BaseException:
        folder.close()
        raise
    return folder


def write_outputs(out, result: CalibrationResult, config: CalibrationConfig, source: dict, overwrite: bool = False) -> dict:
    """Write ``calibration.json`` and ``calibration.png`` into ``out`` (a path, or the folder of
    :func:`open_output`), atomically and recorded in its manifest; returns the JSON data."""
    from colonorm.files import OwnedFolder

    if not isinstance(out, OwnedFolder):
        with open_output(out, overwrite) as folder:
            return write_outputs(folder, result, config, source)
    data = result_json(result, config, source)
    out.write_bytes("calibration.png", convergence_plot(result, source.get("true_light")))
    out.write_text("calibration.json", json.dumps(data, indent=2))
    return data


def calibrate_folder(sequence: str | Path, out: str | Path, frames=(0,), downscale: int = 1,
                     config: CalibrationConfig = CalibrationConfig(), overwrite: bool = False,
                     progress: bool = False) -> tuple[CalibrationResult, dict]:
    """``simlab calibrate``: :func:`calibrate_sequence` on ``frames`` of the sequence folder ``sequence``, then
    OUT/calibration.json and OUT/calibration.png (:func:`write_outputs`) in the locked folder of :func:`open_output`,
    the source recording the sequence, its frames and resolution and its meta.json light; (result, the JSON data)."""
    with open_output(out, overwrite) as folder:
        result, seq = calibrate_sequence(sequence, frames, downscale, config, progress=progress)
        light = seq.meta.get("light", {})
        source = {"sequence": str(sequence), "frames": list(seq.frames), "downscale": downscale,
                  "resolution": [seq.renderer.camera.width, seq.renderer.camera.height]}
        if "mu" in light and "intensity" in light:
            source["true_light"] = {"mu": light["mu"], "intensity": light["intensity"], "profile": light.get("profile")}
        return result, write_outputs(folder, result, config, source)
