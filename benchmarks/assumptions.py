"""The atlas of the light model's assumptions: how far each can be violated before each method's gain is gone.

The light-field model and NR assume linear frames, a light of constant intensity and known shape at the
camera, no sensor noise, no blur and one Lambertian-plus-mucus tissue. Each row of :data:`NUISANCES`
violates one assumption at three or more levels, from none to clinical-like; a level is a set of scene
overrides (``section.field = value``) applied to the held-out test colons, so every level is an ordinary
simlab render that anyone can repeat with ``simlab render ... --section.field value``.

For every level:
  (a) ``lightfield``: the light-field model's error against the render: frames of the first held-out barrel
      colon with a uniform diffuse wall lit by direct light only (where the model is exact), the level's
      overrides on top, read back through colonorm's reader; the prediction
      ``I0 rho / pi * A * max(0, N . F)`` from the ground-truth depth and normals with the light NR assumes
      (mu 2, cos profile, co-located); median relative error over the usable pixels (hit within 100 mm, not
      occluding, tissue), raw and after refitting one brightness factor per frame;
  (b) ``calibration``: ``simlab calibrate`` on two frames of that render: its error in mu and intensity
      against the light the render used;
  (c) ``test`` (train ideal, test real): Monodepth2, NormDepth and ND init + 1xNR of the Table 1 runs
      (``benchmarks/enface_vs_barrel.py``, every seed) on the held-out test colons re-rendered with the
      level; Abs Rel (median scaling) per frame, its change against the level the networks were trained on,
      paired (same seed, sequence and frame), with a bootstrap 95 % interval that resamples seeds and whole
      sequences; and per level whether NR's gain over NormDepth (and NormDepth's over Monodepth2) holds;
  (d) ``train`` (train with it): for the two nuisances whose strongest level raised ND init + 1xNR's Abs Rel
      most in (c), Monodepth2, NormDepth and NR trained again (seed 0) on the training colons rendered at that
      level, then tested as in (c) beside the seed-0 networks trained on the ideal renders, which are also scored
      at the trained level: the loss to recover and the share taken back come from one set of networks.

Writes OUT/assumptions.{json,md}, OUT/assumptions.png ((c): nuisance x level x method, the change in Abs Rel
with its interval) and OUT/assumptions_model.png ((a) and (b)). Everything is cached under WORK/atlas/
(renders by their config's hash, scores per level and seed): the same command continues where it stopped.
The per-frame scores of (c) and (d) are also kept in OUT/assumptions_frames.json, which is committed: a run on a
new machine reuses them and computes only what is missing (another seed, another row), so the report is rebuilt
from that file alone when nothing is missing, and a seed can be added in a later session. The Table 1 data and
networks are those of enface_vs_barrel's work folder; when a seed's networks are missing and one of its scores is
needed, they are trained first (resumable; the time is printed before it starts). A run of some parts keeps the
other parts of an earlier OUT/assumptions.json, with that run's command and revision.

Seeds: the atlas keeps seed scheme 1 (:mod:`colonorm.layout.seeds`), the scheme its committed scores were rendered
and trained with: the Table 1 set and networks are built with ``Size.sim.seed_scheme`` (1, see
``benchmarks/enface_vs_barrel.py``; :func:`size_key` leaves scheme 1 out, so the committed entries keep their keys), every level's render takes the scheme of the held-out colon's meta.json (1:
no ``seed_scheme`` there), so :func:`config_key` hashes the dict it always hashed (:func:`simlab.config.to_dict`
leaves scheme 1 out), and (b)'s calibration renders with the scheme of the sequence it calibrates (its
``CalibrationConfig.seed_scheme``).

    python benchmarks/assumptions.py --out benchmarks/results [--work out/enface_vs_barrel] [--parts lightfield calibration test]
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import dataclasses
import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import tyro
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from enface_vs_barrel import SMALL, Size, paired_bootstrap, train_all, verdict  # noqa: E402
from lightfield import _torch  # noqa: E402  ((H, W[, C]) numpy -> (1, C, H, W) float64)
from simset import build  # noqa: E402
from machine import describe, one_line  # noqa: E402
from render_pool import render_many  # noqa: E402

from colonorm.data import open_sequence  # noqa: E402
from colonorm.data.dataset import ColourReading  # noqa: E402
from colonorm.data.folds import load_folds, write_folds  # noqa: E402
from colonorm.data.regrid import View, ViewConfig  # noqa: E402
from colonorm.files import atomic_write_text  # noqa: E402
from colonorm.layout.seeds import scheme_of  # noqa: E402
from colonorm.lightfield import LightModel, lambertian_shading, light_field  # noqa: E402
from colonorm.metrics import MetricError, depth_metrics  # noqa: E402
from simlab.calibrate import CalibrationConfig, calibrate_sequence  # noqa: E402
from simlab.camera_config import legacy_camera_dict  # noqa: E402
from simlab.config import override, scene_from_dict, to_dict  # noqa: E402
from simlab.sequence import git_revision, render_sequence  # noqa: E402

PARTS = ("lightfield", "calibration", "test", "train")
METHODS = ("Monodepth2", "NormDepth", "ND init + 1xNR")
GAINS = (("NR over NormDepth", "ND init + 1xNR", "NormDepth"), ("NormDepth over Monodepth2", "NormDepth", "Monodepth2"))
ALBEDO = (0.7, 0.4, 0.35)
ASSUMED = LightModel()  # what NR and the light-field terms assume: mu 2, cos profile, co-located


@dataclass(frozen=True)
class Level:
    """One degree of a nuisance: a label and the scene overrides that produce it."""

    label: str
    overrides: tuple[tuple[str, tuple[tuple[str, object], ...]], ...] = ()
    """((section, ((field, value), ...)), ...): applied with simlab.config.override, validated like the TOML."""
    reading: tuple[tuple[str, object], ...] = ()
    """How colonorm reads the frames (:class:`colonorm.data.dataset.ColourReading`'s options; default: as training does,
    each sequence's colour encoding decoded, no gain normalisation)."""


def level(label: str, reading: dict | None = None, **sections: dict) -> Level:
    """``level("gamma 2.2", sensor={"response": "gamma"})``: a :class:`Level` from plain dicts."""
    return Level(label, tuple((s, tuple(f.items())) for s, f in sections.items()), tuple((reading or {}).items()))


@dataclass(frozen=True)
class Nuisance:
    """One assumption of the light model, violated at increasing levels."""

    name: str
    assumption: str
    """What the model assumes, in words."""
    levels: tuple[Level, ...]
    """From none to clinical-like; ``levels[trained]`` is the condition the Table 1 networks were trained in."""
    trained: int = 0
    """Index of the Table 1 condition, the reference of part (c)."""


POOLS = tuple(x for i in range(10) for x in (i / 10, (i + 1) / 10))
"""Fluid in ten stretches of the colon, each pool at its own level (one level for the whole colon fills only
its lowest bend, out of most frames' view)."""

NUISANCES: tuple[Nuisance, ...] = (
    Nuisance("response", "frames are linear in radiance",
             (level("linear", sensor={"response": "linear"}), level("sRGB, decoded", sensor={"response": "srgb"}),
              level("sRGB, read as linear", reading={"linearize": False}, sensor={"response": "srgb"}),
              level("gamma 2.6, read as linear", reading={"linearize": False}, sensor={"response": "gamma", "gamma": 2.6}))),
    Nuisance("mu mismatch", "the light's angular attenuation is the assumed mu = 2",
             (level("mu 2", light={"mu": 2.0}), level("mu 1", light={"mu": 1.0}), level("mu 4", light={"mu": 4.0}),
              level("mu 8", light={"mu": 8.0}))),
    Nuisance("light offset", "the light sits at the camera centre",
             (level("0 mm", light={"offset_mm": (0.0, 0.0, 0.0)}), level("2 mm", light={"offset_mm": (2.0, 0.0, 0.0)}),
              level("3.5 mm", light={"offset_mm": (3.5, 0.0, 0.0)}), level("6 mm", light={"offset_mm": (6.0, 0.0, 0.0)}))),
    Nuisance("profile", "the angular profile is cos(theta)^mu",
             (level("cos^2", light={"profile": "cos", "mu": 2.0}), level("exp, mu 2", light={"profile": "exp", "mu": 2.0}),
              level("exp, mu 2.8", light={"profile": "exp", "mu": 2.8}))),
    Nuisance("specular strength", "the wall is Lambertian (specular pixels are masked)",
             (level("none", material={"model": "diffuse"}), level("mucus, ior 1.37", material={"model": "mucus", "ior": 1.37}),
              level("ior 1.6", material={"model": "mucus", "ior": 1.6}),
              level("ior 2.0, smooth", material={"model": "mucus", "ior": 2.0, "roughness": 0.06})), trained=1),
    Nuisance("texture contrast", "the albedo varies little (one tissue)",
             (level("uniform", material={"vessel_density": 0.0}), level("vessels x1", material={"vessel_density": 1.0}),
              level("vessels x2", material={"vessel_density": 2.0}), level("vessels x3", material={"vessel_density": 3.0})),
             trained=1),
    Nuisance("auto exposure", "the light's intensity, and the camera's gain, are the same in every frame",
             (level("fixed", sensor={"exposure": "fixed"}),
              level("AGC, mean, 3 frames", sensor={"exposure": "auto", "agc_metric": "mean", "agc_time_constant_frames": 3.0}),
              level("AGC, mean, instant", sensor={"exposure": "auto", "agc_metric": "mean", "agc_time_constant_frames": 0.0}),
              level("AGC, p95, instant", sensor={"exposure": "auto", "agc_metric": "percentile", "agc_percentile": 95.0,
                                                 "agc_target": 0.8, "agc_time_constant_frames": 0.0}),
              level("AGC, p95, instant, gain-normalised", reading={"gain_normalize": True},
                    sensor={"exposure": "auto", "agc_metric": "percentile", "agc_percentile": 95.0, "agc_target": 0.8,
                            "agc_time_constant_frames": 0.0}))),
    Nuisance("sensor noise", "the frame is the radiance, noise-free",
             (level("none", sensor={"full_well_e": 0.0, "read_noise_e": 0.0}),
              level("20000 e-, read 5", sensor={"full_well_e": 20000.0, "read_noise_e": 5.0}),
              level("5000 e-, read 10", sensor={"full_well_e": 5000.0, "read_noise_e": 10.0}),
              level("1000 e-, read 20", sensor={"full_well_e": 1000.0, "read_noise_e": 20.0}))),
    Nuisance("vignetting", "the lens passes the same fraction of light at every pixel",
             (level("none", sensor={"vignetting": "none"}),
              level("1 - 0.15 r^2", sensor={"vignetting": "poly", "vignetting_poly": (-0.15, 0.0, 0.0)}),
              level("1 - 0.35 r^2", sensor={"vignetting": "poly", "vignetting_poly": (-0.35, 0.0, 0.0)}),
              level("cos^4", sensor={"vignetting": "cos4"}))),
    Nuisance("motion blur", "the frame is taken at one pose",
             (level("none", sensor={"shutter": 0.0, "blur_samples": 1}),
              level("shutter 0.25", sensor={"shutter": 0.25, "blur_samples": 3}),
              level("shutter 0.5", sensor={"shutter": 0.5, "blur_samples": 4}),
              level("shutter 1", sensor={"shutter": 1.0, "blur_samples": 6}))),
    Nuisance("light colour", "the light is white and steady",
             (level("white", sensor={"light_rgb": (1.0, 1.0, 1.0), "flicker": 0.0}),
              level("warm LED", sensor={"light_rgb": (1.0, 0.9, 0.75), "flicker": 0.0}),
              level("warm, flicker 5 %", sensor={"light_rgb": (1.0, 0.9, 0.75), "flicker": 0.05}),
              level("warm, flicker 15 %", sensor={"light_rgb": (1.0, 0.9, 0.75), "flicker": 0.15}))),
    Nuisance("fluid", "every pixel sees tissue",
             (level("none", fluid={"fill_mm": 0.0}), level("pools 2 mm", fluid={"fill_mm": 2.0, "segments": POOLS}),
              level("pools 4 mm", fluid={"fill_mm": 4.0, "segments": POOLS}),
              level("pools 5 mm", fluid={"fill_mm": 5.0, "segments": POOLS}))),  # 5.5 mm reaches an en face test colon's camera path
    Nuisance("bubbles", "every pixel sees tissue",
             (level("none", bubbles={"count": 0}), level("100", bubbles={"count": 100, "radius_mm": (0.5, 2.0)}),
              level("500", bubbles={"count": 500, "radius_mm": (0.5, 2.0)}),
              level("2000", bubbles={"count": 2000, "radius_mm": (0.5, 2.0)}))),
)
"""The atlas's rows. Each level's overrides are checked against every preset by the tests."""


# ----------------------------------------------------------------------------------------------
# Configs and renders
# ----------------------------------------------------------------------------------------------


def apply_level(cfg, lv: Level):
    """``cfg`` with the level's overrides (each section validated like the TOML)."""
    for section, fields in lv.overrides:
        cfg = override(cfg, section, **dict(fields))
    return cfg


def config_key(cfg) -> str:
    """A short name for a scene config: the SHA-256 of its resolved dict (equal configs share renders), the
    camera section in its flat layout (:func:`simlab.camera_config.legacy_camera_dict`: the keys the
    committed scores were first made with)."""
    d = to_dict(cfg)
    d["camera"] = legacy_camera_dict(d["camera"])
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=list).encode()).hexdigest()[:12]


def reading_key(lv: Level) -> str:
    """The part of a cache key that names a level's colour reading ("" for the default reading)."""
    return "" if not lv.reading else "_" + hashlib.sha256(json.dumps(sorted(lv.reading)).encode()).hexdigest()[:8]


def model_base(cfg, spp: int = 16):
    """Part (a)'s world, where the light-field model is exact: a uniform diffuse wall, direct light only."""
    cfg = override(cfg, "material", model="diffuse", albedo=ALBEDO, vessel_density=0.0)
    return override(cfg, "render", max_depth=2, spp=spp, denoise="off")


def level_folder(cfg, renders: Path, name: str) -> Path:
    """Where the render of ``cfg`` lives: RENDERS/<config hash>/<name> (equal configs share one render)."""
    return renders / config_key(cfg) / name


def render_level(cfg, renders: Path, name: str) -> Path:
    """The render of ``cfg`` in :func:`level_folder` (resumes; a complete render of the same config is kept)."""
    folder = level_folder(cfg, renders, name)
    render_sequence(cfg, folder, progress=False)
    return folder


# ----------------------------------------------------------------------------------------------
# (a) the light-field model against the render, (b) calibration
# ----------------------------------------------------------------------------------------------


def lightfield_error(folder: Path, intensity: float, light: LightModel = ASSUMED, albedo=ALBEDO, reading: dict | None = None) -> dict:
    """Per frame of ``folder``: the median relative error of the Lambertian light-field prediction (from the
    ground-truth depth and normals, with ``light``) against the frame as colonorm reads it, raw and after the
    best brightness factor of the frame (robust: the median ratio), over every usable pixel (the model applied to
    whatever the pixel sees) and over the tissue pixels alone; and the fraction of usable pixels that are not tissue."""
    seq = open_sequence(folder)
    colour = ColourReading(seq, **(reading or {}))
    if seq.camera.model != "pinhole":
        raise ValueError(f"{folder}: the light-field check needs a pinhole sequence, got {seq.camera.model}")
    K = torch.tensor(seq.camera.K, dtype=torch.float64)[None]
    rho = torch.tensor(albedo, dtype=torch.float64).view(1, 3, 1, 1)
    per = {"raw": [], "refit": [], "tissue_refit": [], "non_tissue": []}
    for i in range(len(seq)):
        f = colour.apply(seq.read_frame(i, gt=True), i)
        use = f.depth_valid & f.normals_valid & (f.depth_mm < 100) & f.fov_mask
        tissue = f.tissue if getattr(f, "tissue", None) is not None else np.ones_like(use)
        if f.occlusion is not None:  # fold edges; a pool or a bubble hides the wall behind it, so all of it occludes
            use &= ~(f.occlusion & tissue)
        if use.sum() < 16:
            continue
        Fdir, A = light_field(_torch(np.where(f.depth_valid, f.depth_mm, 1.0)), K, light.mu,
                              light_offset=light.light_offset, profile=light.profile)
        pred = lambertian_shading(_torch(f.normals_cam), Fdir, A, rho, intensity)[0].permute(1, 2, 0).numpy()
        img = np.asarray(f.rgb, dtype=np.float64)
        ok = use[..., None] & (pred > 1e-6) & (img > 1e-6)
        if ok.sum() < 16:
            continue
        p, t = pred[ok], img[ok]
        s = float(np.median(t / p))
        per["raw"].append(float(np.median(np.abs(p - t) / t)))
        per["refit"].append(float(np.median(np.abs(s * p - t) / t)))
        okt = ok & tissue[..., None]
        pt, tt = pred[okt], img[okt]
        st = float(np.median(tt / pt)) if okt.sum() >= 16 else float("nan")
        per["tissue_refit"].append(float(np.median(np.abs(st * pt - tt) / tt)) if okt.sum() >= 16 else float("nan"))
        per["non_tissue"].append(float(1 - (use & tissue).sum() / use.sum()))
    if not per["raw"]:
        raise ValueError(f"{folder}: no frame with usable pixels")
    return {"frames": len(per["raw"]), "median_rel_error": float(np.median(per["raw"])),
            "median_rel_error_refit": float(np.median(per["refit"])),
            "median_rel_error_refit_tissue": float(np.nanmedian(per["tissue_refit"])),
            "non_tissue_fraction": float(np.mean(per["non_tissue"])), "per_frame": per}


def calibration_error(folder: Path, iterations: int, downscale: int) -> dict:
    """``simlab calibrate`` on frames 0 and 1 of ``folder`` (start mu = the true mu + 1): its errors in mu and intensity."""
    meta = json.loads((folder / "meta.json").read_text())
    true_mu, true_i = float(meta["light"]["mu"]), float(meta["light"]["intensity"])
    t = time.perf_counter()
    res, _ = calibrate_sequence(folder, frames=(0, 1), downscale=downscale,
                                config=CalibrationConfig(init_mu=true_mu + 1.0, iterations=iterations,
                                                         seed_scheme=scheme_of(meta["config"])))
    return {"true_mu": true_mu, "recovered_mu": res.mu, "mu_error": res.mu - true_mu,
            "intensity_rel_error": res.intensity / true_i - 1.0, "seconds": time.perf_counter() - t}


# ----------------------------------------------------------------------------------------------
# (c) train ideal, test real
# ----------------------------------------------------------------------------------------------

Predictor = Callable[[torch.Tensor, torch.Tensor, torch.Tensor | None], dict]
"""``(rgb (B, 3, H, W), K (B, 3, 3), fov mask (B, 1, H, W) or None) -> {method: (B, H, W) depth}``: each frame's
depth depends on that frame alone (the networks are in eval mode), so frames may be scored in batches."""

SCORE_BATCH = 12
"""Frames per network call when scoring: a batch keeps 2 cores busier than one frame at a time (the default
frame_step 2 scores 12 of a sequence's 24 frames in one call)."""


def network_predictor(ckpts: dict[str, Path]) -> Predictor:
    """Monodepth2, NormDepth and ND init + 1xNR of one Table 1 seed (checkpoints as ``train_all`` returns them)."""
    from colonorm.train import load_checkpoint
    from colonorm.train_nr import load_refiner

    return predictor_of(load_checkpoint(ckpts["monodepth2"])[0], load_checkpoint(ckpts["normdepth"])[0],
                        load_refiner(ckpts["nr"]).eval())


def predictor_of(md2, nd, refiner) -> Predictor:
    """The :data:`Predictor` of a Monodepth2, a NormDepth and an NR (in eval mode): NR refines NormDepth's depth and
    normals once per scale (ND init + 1xNR) with NR's own integrator."""
    from colonorm.models.refine import refine

    cfg1 = dataclasses.replace(refiner.cfg, iterations=1)

    @torch.no_grad()
    def predict(rgb, K, mask):
        d, n = nd.predict_depth(rgb, K)
        r = refine(rgb, K, refiner.normal_net, refiner.integrator, cfg1, mask=mask, depth=d[0], normals=n[0] if n else None)
        return {"Monodepth2": md2.predict_depth(rgb, K)[0][0][:, 0].numpy(), "NormDepth": d[0][:, 0].numpy(),
                "ND init + 1xNR": r.depth[:, 0].numpy()}

    return predict


def score_folder(folder: Path, predict: Predictor, frame_step: int, reading: dict | None = None,
                 batch: int = SCORE_BATCH) -> dict:
    """``{method: {frame: Abs Rel}}`` (median scaling, the evaluation's depth metric) of every ``frame_step``-th
    frame of ``folder``, ``batch`` frames per call of ``predict``; a frame a method cannot be scored on (no valid
    pixel) is left out."""
    seq = open_sequence(folder)
    colour = ColourReading(seq, **(reading or {}))
    view = View(seq.camera, ViewConfig(resolution=(seq.camera.width, seq.camera.height)))
    K = torch.from_numpy(view.camera.K.astype(np.float32))[None]
    out: dict[str, dict[int, float]] = {}
    wanted = list(range(0, len(seq), frame_step))
    for start in range(0, len(wanted), batch):
        index = wanted[start:start + batch]
        frames = [view.apply(colour.apply(seq.read_frame(i, gt=True), i)) for i in index]
        rgb = torch.stack([torch.from_numpy(np.ascontiguousarray(f.rgb, dtype=np.float32)).permute(2, 0, 1) for f in frames])
        masks = [f.fov_mask for f in frames]
        mask = None if masks[0] is None else torch.stack([torch.from_numpy(np.ascontiguousarray(m))[None] for m in masks])
        depths = predict(rgb, K.expand(len(index), 3, 3), mask)
        for j, (i, f) in enumerate(zip(index, frames)):
            tissue = getattr(f, "tissue", None)
            for method, depth in depths.items():
                try:
                    out.setdefault(method, {})[i] = depth_metrics(depth[j], f.depth_mm, mask=tissue).abs_rel
                except MetricError:
                    continue
    return out


def paired(scores_a: list[dict], scores_b: list[dict], a: str, b: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(seeds x frames) differences ``a - b`` over the (sequence, frame) pairs both have in every seed, and each
    column's sequence; ``scores_*[seed][sequence][method][frame]``. None when no pair is shared."""
    keys = None
    for sa, sb in zip(scores_a, scores_b):
        common = {(q, f) for q in sa for f in sa[q].get(a, {}) if f in sb.get(q, {}).get(b, {})}
        keys = common if keys is None else keys & common
    if not keys:
        return None
    keys = sorted(keys)
    diff = np.array([[sa[q][a][f] - sb[q][b][f] for q, f in keys] for sa, sb in zip(scores_a, scores_b)])
    return diff, np.array([q for q, _ in keys])


def compare(scores_a: list[dict], scores_b: list[dict], a: str, b: str, n_boot: int, seed: int = 0) -> dict | None:
    """Mean paired difference ``a - b`` (Abs Rel) and its 95 % interval over seeds x sequences."""
    pair = paired(scores_a, scores_b, a, b)
    if pair is None:
        return None
    diff, seqs = pair
    _, ci = paired_bootstrap(diff, seqs, n_boot, np.random.default_rng(seed))
    return {"mean_diff": float(diff.mean()), "ci95": list(ci), "frames": diff.shape[1], "sequences": len(set(seqs.tolist())),
            "seeds": diff.shape[0], "verdict": verdict(ci)}


def holds_up_to(gains: list[dict | None], labels: list[str]) -> str:
    """The plain sentence of a gain across levels: up to which level (in order) its interval stays below 0, and the
    later levels where it holds again (a gain the nuisance creates shows there)."""
    held = [g is not None and g["verdict"] == "holds" for g in gains]
    run = next((i for i, h in enumerate(held) if not h), len(held))
    later = [label for label, h in zip(labels[run:], held[run:]) if h]
    if run == len(held):
        return "holds at every level"
    head = "does not hold at the first level" if run == 0 else f"holds up to {labels[run - 1]}"
    where = ", ".join(f"'{label}'" for label in later)  # labels hold commas of their own
    return head + (f"; holds {'again ' if run else ''}at {where}" if later else "")


def nuisance_table(nu: Nuisance, scores: list[list[dict]], n_boot: int) -> dict:
    """Part (c) of one nuisance from ``scores[level][seed][sequence][method][frame]``: per level and method the
    change in Abs Rel against the trained level, and per level each gain of :data:`GAINS`."""
    ref = scores[nu.trained]
    rows = []
    for lv, sc in zip(nu.levels, scores):
        row = {"level": lv.label, "abs_rel": {}, "change": {}, "gains": {}}
        for m in METHODS:
            vals = [x for s in sc for q in s for x in s[q].get(m, {}).values()]
            row["abs_rel"][m] = float(np.mean(vals)) if vals else None
            row["change"][m] = compare(sc, ref, m, m, n_boot)
        for gname, a, b in GAINS:
            row["gains"][gname] = compare(sc, sc, a, b, n_boot)
        rows.append(row)
    labels = [lv.label for lv in nu.levels]
    return {"name": nu.name, "assumption": nu.assumption, "trained": nu.levels[nu.trained].label, "levels": rows,
            "verdicts": {g: holds_up_to([r["gains"][g] for r in rows], labels) for g, _, _ in GAINS}}


# ----------------------------------------------------------------------------------------------
# The run: caches, parts, report
# ----------------------------------------------------------------------------------------------


class Cache:
    """JSON results under WORK/atlas/cache/, one file per key (written atomically: a killed run loses one entry at most)."""

    def __init__(self, root: Path):
        self.root = root
        root.mkdir(parents=True, exist_ok=True)

    def has(self, key: str) -> bool:
        return (self.root / f"{key}.json").is_file()

    def get(self, key: str, compute: Callable[[], object]):
        path = self.root / f"{key}.json"
        if path.is_file():
            return json.loads(path.read_text())
        value = json.loads(json.dumps(compute()))  # as a later run reads it back (frame numbers become strings)
        atomic_write_text(path, json.dumps(value))
        return value


FRAMES_FORMAT = "colonorm-atlas-frames/1"


def size_key(size: Size) -> str:
    """A short name for the Table 1 experiment's size (the renders and trainings it fixes): the SHA-256 of its dict,
    without the set's ``seed_scheme`` when it is 1 (the dict of the sizes from before the field)."""
    d = dataclasses.asdict(size)
    if d["sim"].get("seed_scheme") == 1:
        del d["sim"]["seed_scheme"]
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=list).encode()).hexdigest()[:8]


class FrameScores:
    """The per-frame scores of parts (c) and (d), kept in OUT/assumptions_frames.json (committed with the report), so
    that a later run on another machine reuses them and only computes what is missing: another seed, another row.

    An entry is named by what it means, not by a file path: the part, the nuisance and its level (label and a hash of
    its overrides and reading), the seed or training arm, the sequence, the frame step and the experiment's size (which
    fixes the renders and the trainings). It records the hash of the scene config it was rendered from and is reused
    only while that hash is the same (a changed scene generator or Table 1 set is scored again), with the git revision
    it was computed at; the report lists the revisions that contributed."""

    def __init__(self, path: Path, size: Size = SMALL):
        self.path = path
        self.size = size_key(size)
        self.entries: dict[str, dict] = {}
        self.rescored = 0
        if path.is_file():
            data = json.loads(path.read_text())
            if data.get("format") != FRAMES_FORMAT:
                raise ValueError(f"{path}: expected format {FRAMES_FORMAT}, got {data.get('format')!r}")
            self.entries = data["entries"]

    def key(self, part: str, nu: "Nuisance", lv: Level, who: str, sequence: str, frame_step: int) -> str:
        definition = hashlib.sha256(json.dumps([lv.overrides, lv.reading], default=list).encode()).hexdigest()[:8]
        return f"{part}|{nu.name}|{lv.label}|{definition}|{who}|{sequence}|step{frame_step}|size{self.size}"

    def has(self, key: str, config: str) -> bool:
        """Whether the file holds the scores of ``key`` rendered from the scene config ``config``."""
        return self.entries.get(key, {}).get("config") == config

    def get(self, key: str, config: str, compute: Callable[[], dict]) -> dict:
        """The scores of ``key``: from the file when it was rendered from the same scene config, else computed (and the
        file rewritten at once: a killed run keeps them)."""
        old = self.entries.get(key)
        if old is None or old["config"] != config:
            self.rescored += old is not None
            scores = json.loads(json.dumps(compute()))  # as a later run reads it back (frame numbers become strings)
            self.entries[key] = {"scores": scores, "config": config, "git": git_revision()}
            self.save()
        return self.entries[key]["scores"]

    def save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        lines = ",\n".join(f"{json.dumps(k)}: {json.dumps(v, separators=(',', ':'))}" for k, v in sorted(self.entries.items()))
        atomic_write_text(self.path, f'{{"format": "{FRAMES_FORMAT}", "entries": {{\n{lines}\n}}}}\n')

    def revisions(self) -> list[str]:
        return sorted({str(e["git"]) for e in self.entries.values()})


class Networks:
    """Each Table 1 seed's predictor, loaded (or trained first, resumably) only when a score is missing."""

    def __init__(self, work: Path, data: Path, size: Size, threads: int):
        self.work, self.data, self.size, self.threads = work, data, size, threads
        self.loaded: dict[int, Predictor] = {}

    def __call__(self, seed: int) -> Predictor:
        if seed not in self.loaded:
            if not (self.work / f"seed{seed}" / "train" / "nr" / "model.pt").is_file():
                print(f"the Table 1 networks of seed {seed} are not in {self.work}: training them first, about "
                      f"{training_minutes(self.size, 1):.0f} min on 2 CPU cores (resumable: run the same command again)",
                      file=sys.stderr)
            self.loaded[seed] = network_predictor(table1_networks(self.work, self.data, self.size, self.threads, seed))
        return self.loaded[seed]


def _test_split(data: Path, which: str = "test") -> list[str]:
    folds = load_folds(data / "folds.json")
    return [s for f in range(folds.k) for s in folds.split(f, which)]


def _configs(data: Path, names: list[str]) -> dict:
    return {n: scene_from_dict(json.loads((data / n / "meta.json").read_text())["config"]) for n in names}


def run_model_parts(nuisances, data: Path, atlas: Path, parts, calibration_iterations: int, downscale: int, frames: int,
                    workers: int = 2) -> dict:
    """Parts (a) and (b) for every level of ``nuisances``, on the first held-out barrel colon (the renders a missing
    result needs made first, ``workers`` processes side by side)."""
    barrel = next(n for n in _test_split(data) if n.startswith("barrel"))
    base = model_base(override(_configs(data, [barrel])[barrel], "trajectory", n_frames=frames))
    cache = Cache(atlas / "cache")

    def keys(cfg, lv) -> dict:
        return {part: key for part, key in (("lightfield", f"a3_{config_key(cfg)}{reading_key(lv)}"),
                                            ("calibration", f"b_{config_key(cfg)}_{calibration_iterations}_{downscale}"))
                if part in parts}

    missing = {level_folder(cfg, atlas / "renders", barrel): cfg for nu in nuisances for lv in nu.levels
               for cfg in [apply_level(base, lv)] if not all(cache.has(k) for k in keys(cfg, lv).values())}
    render_many([(cfg, f) for f, cfg in missing.items()], workers, desc="(a, b) rendering the levels")
    out = {}
    for nu in tqdm(nuisances, desc="(a, b) light model", file=sys.stderr):
        rows = []
        for lv in nu.levels:
            cfg = apply_level(base, lv)
            row = {"level": lv.label, "config": config_key(cfg)}
            key = keys(cfg, lv)
            folder = lambda: render_level(cfg, atlas / "renders", barrel)  # noqa: E731  (only for a missing result)
            if "lightfield" in parts:
                row["lightfield"] = cache.get(key["lightfield"],
                                              lambda: lightfield_error(folder(), cfg.light.intensity, reading=dict(lv.reading)))
            if "calibration" in parts:
                row["calibration"] = cache.get(key["calibration"], lambda: calibration_error(folder(), calibration_iterations, downscale))
            rows.append(row)
        out[nu.name] = rows
    return out


def run_test_part(nuisances, data: Path, atlas: Path, networks: Callable[[int], Predictor], seeds: int, frame_step: int,
                  n_boot: int, store: FrameScores, workers: int = 2, times: dict | None = None) -> list[dict]:
    """Part (c): every level's re-rendered test colons scored with every seed's networks (scores already in ``store``
    are reused; the networks are loaded only for a missing one). The renders a missing score needs are made first,
    ``workers`` processes side by side (:func:`render_pool.render_many`), then scored here. ``times`` (when given)
    receives the seconds of each stage, ``render`` and ``score``."""
    tests = _test_split(data)
    configs = _configs(data, tests)
    cache = Cache(atlas / "cache")
    plan = []  # (position (nuisance, level), level, seed, sequence, scene config, its hash, store key, cache key)
    for i, nu in enumerate(nuisances):
        for j, lv in enumerate(nu.levels):
            for seed in range(seeds):
                for name in tests:
                    cfg = apply_level(configs[name], lv)
                    plan.append(((i, j), lv, seed, name, cfg, config_key(cfg), store.key("c", nu, lv, f"seed{seed}", name, frame_step),
                                 f"c_{config_key(cfg)}{reading_key(lv)}_seed{seed}_step{frame_step}"))
    missing = {level_folder(cfg, atlas / "renders", name): cfg for _, _, _, name, cfg, config, key, local in plan
               if not store.has(key, config) and not cache.has(local)}
    t0 = time.perf_counter()
    render_many([(cfg, f) for f, cfg in missing.items()], workers, desc="(c) rendering the levels")
    t1 = time.perf_counter()
    scores = {}
    for where, lv, seed, name, cfg, config, key, local in tqdm(plan, desc="(c) train ideal, test real", file=sys.stderr):
        compute = lambda: cache.get(local, lambda: score_folder(render_level(cfg, atlas / "renders", name),  # noqa: E731
                                                                networks(seed), frame_step, dict(lv.reading)))
        scores.setdefault(where, [{} for _ in range(seeds)])[seed][name] = store.get(key, config, compute)
    tables = [nuisance_table(nu, [scores[i, j] for j in range(len(nu.levels))], n_boot) for i, nu in enumerate(nuisances)]
    if times is not None:
        times.update(render=t1 - t0, score=time.perf_counter() - t1, renders=len(missing))
    return tables


def worst_nuisances(tables: list[dict], n: int = 2) -> list[str]:
    """The ``n`` nuisances whose strongest level raised ND init + 1xNR's Abs Rel most (part (c)'s mean change)."""
    def harm(t):
        ch = [r["change"]["ND init + 1xNR"] for r in t["levels"]]
        return max((c["mean_diff"] for c in ch if c is not None), default=float("-inf"))

    return [t["name"] for t in sorted(tables, key=harm, reverse=True)[:n]]


def run_train_part(names: list[str], data: Path, atlas: Path, size: Size, threads: int, ideal: Callable[[], Predictor],
                   n_boot: int, frame_step: int, store: FrameScores) -> list[dict]:
    """Part (d): for each nuisance in ``names``, Monodepth2, NormDepth and NR (seed 0) trained on the training colons
    rendered at its strongest level, and tested on its test renders beside the seed-0 networks trained on the ideal
    renders (``ideal()`` loads those). The same ideal networks are also scored at the trained level, so the loss to
    recover (at the level minus at the trained level) and the share that training with the nuisance takes back
    (:func:`recovered_share`) come from one set of networks: part (c)'s committed scores may come from an earlier
    training of the same configuration. Renders and trainings happen only for scores missing from ``store``."""
    by_name = {nu.name: nu for nu in NUISANCES}
    train, tests = _test_split(data, "train"), _test_split(data)
    configs = _configs(data, train + tests)
    cache = Cache(atlas / "cache")
    rows = []
    for name in names:
        nu = by_name[name]
        # the strongest level that training reads as it always does (a level read otherwise is a test-time reading)
        lv = [lv for lv in nu.levels if not lv.reading][-1]
        base = nu.levels[nu.trained]
        key = config_key(apply_level(configs[train[0]], lv))
        root = atlas / "train" / key
        trained: dict[str, object] = {}

        def rendered() -> Path:
            if "root" not in trained:
                for q in train + tests:  # the same colons and trajectories, rendered at the level, in one data root
                    render_sequence(apply_level(configs[q], lv), root / q, progress=False)
                if not (root / "folds.json").is_file():
                    write_folds(root / "folds.json", load_folds(data / "folds.json"), data_root=str(root))
                trained["root"] = root
            return root

        def with_it() -> Predictor:
            if "predict" not in trained:
                ckpts, trained["secs"] = train_all(atlas / "train" / f"nets_{key}", rendered(), size, threads, seed=0,
                                                   presets=("monodepth2", "normdepth"))
                trained["predict"] = network_predictor(ckpts)
            return trained["predict"]

        scores = {}
        # (arm, networks, level, the scene config an entry is kept under, the test folder)
        arms = (("ideal", ideal, lv, lambda q: key, lambda q: rendered() / q),
                ("with it", with_it, lv, lambda q: key, lambda q: rendered() / q),
                ("tested ideal", ideal, base, lambda q: config_key(apply_level(configs[q], base)),
                 lambda q: render_level(apply_level(configs[q], base), atlas / "renders", q)))
        for arm, predictor, at, config, folder in arms:
            per_seq = {}
            for q in tests:
                local = f"d_{key}_{arm}_{q}_step{frame_step}" if at is lv else f"d_{key}_{arm}_{config(q)}_step{frame_step}"
                compute = lambda: cache.get(local, lambda: score_folder(folder(q), predictor(), frame_step,  # noqa: E731
                                                                        dict(at.reading)))
                who = "ideal" if arm == "tested ideal" else arm  # the ideal networks at the trained level
                per_seq[q] = store.get(store.key("d", nu, at, who, q, frame_step), config(q), compute)
            scores[arm] = [per_seq]
        row = {"nuisance": name, "level": lv.label, "train_s": trained.get("secs"), "abs_rel": {}, "recovered": {},
               "loss": {}, "recovered_share": {}}
        for m in METHODS:
            for arm in scores:
                vals = [x for q in scores[arm][0].values() for x in q.get(m, {}).values()]
                row["abs_rel"][f"{m}, trained {arm}" if arm != "tested ideal" else f"{m}, trained ideal, tested ideal"] = (
                    float(np.mean(vals)) if vals else None)
            row["recovered"][m] = compare(scores["with it"], scores["ideal"], m, m, n_boot)
            row["loss"][m] = compare(scores["ideal"], scores["tested ideal"], m, m, n_boot)
            row["recovered_share"][m] = recovered_share(row["loss"][m], row["recovered"][m])
        rows.append(row)
        print(f"(d) {name}: {row['abs_rel']}", file=sys.stderr)
    return rows


def recovered_share(loss: dict | None, recovered: dict | None) -> float | None:
    """The share of a test-time loss (``loss``: Abs Rel at the nuisance minus at the trained level, trained ideal) that
    training with the nuisance takes back (``recovered``: trained with it minus trained ideal, both at the nuisance):
    1 all of it, 0 none, above 1 better than without the nuisance. None unless the loss is resolved (interval above 0)."""
    if loss is None or recovered is None or loss["ci95"][0] <= 0:
        return None
    return -recovered["mean_diff"] / loss["mean_diff"]


def _seeds(n: int) -> str:
    return "seed 0 only" if n == 1 else f"{n} seeds"


def _fmt_change(c: dict | None) -> str:
    if c is None:
        return "-"
    lo, hi = c["ci95"]
    return f"{c['mean_diff']:+.4f} [{lo:+.4f}, {hi:+.4f}]"


def _stage_minutes(result: dict) -> str:
    """``" (setup 0.1, ... min)"``: the invocation's minutes by stage, when recorded."""
    t = result.get("times_s")
    return f" ({', '.join(f'{k} {v / 60:.1f}' for k, v in t.items())} min)" if t else ""


def report(result: dict) -> str:
    """The Markdown report of whatever parts ran."""
    md = ["# The atlas of the light model's assumptions", "",
          f"Command: `{result['command']}`. Machine: {one_line(result['machine'])}, {result['machine']['platform']}; "
          f"{result['elapsed_s'] / 60:.1f} min for this invocation{_stage_minutes(result)}; git {result['git']}.", ""]

    def origin(part: str) -> list[str]:
        e = result.get("earlier", {}).get(part)
        machine = one_line(e["machine"]) if e and e.get("machine") else "?"
        return [f"From an earlier run: `{e.get('command')}`, git {e.get('git')}, {machine}.", ""] if e else []

    model = result.get("model")
    if model:
        md += ["## (a) The light-field model against the render, (b) light calibration", ""] + origin("model") + [
               "First held-out barrel colon, uniform diffuse wall, direct light only (where the model is exact), the level on "
               "top. (a): median relative error of the prediction with the assumed light (mu 2, cos, co-located) over the "
               "usable pixels, raw and after one brightness factor per frame, and the latter over the tissue pixels alone (the "
               "object-id mask: fluid and bubbles left out). (b): `simlab calibrate` on frames 0-1 (start: true mu + 1).", "",
               "| nuisance | level | (a) raw | (a) refit | (a) refit, tissue only | pixels not tissue | (b) mu error | (b) intensity error |",
               "|---|---|---|---|---|---|---|---|"]
        for name, rows in model.items():
            for r in rows:
                a, b = r.get("lightfield"), r.get("calibration")
                md.append(f"| {name} | {r['level']} | " + (f"{100 * a['median_rel_error']:.1f} % | {100 * a['median_rel_error_refit']:.1f} % | "
                                                            f"{100 * a['median_rel_error_refit_tissue']:.1f} % | "
                                                            f"{100 * a['non_tissue_fraction']:.1f} % | " if a else "- | - | - | - | ")
                          + (f"{b['mu_error']:+.3f} | {100 * b['intensity_rel_error']:+.1f} % |" if b else "- | - |"))
        md += ["", "![light model and calibration per nuisance](assumptions_model.png)", ""]
    tables = result.get("test")
    if tables:
        info = result["test_info"]
        md += ["## (c) Train ideal, test real", ""] + origin("test") + [
               f"Per-frame scores: `assumptions_frames.json` (computed at git {', '.join(result.get('frames_git', [])) or '?'}). "
               f"The Table 1 networks ({_seeds(info['seeds'])}) on {info['sequences']} held-out colons re-rendered at each level, every "
               f"{info['frame_step']}th frame. Change in Abs Rel against the level the networks were trained on (paired over "
               f"seed, sequence and frame; 95 % bootstrap interval over seeds x sequences, {result['bootstrap']} replicates)."
               + (" With one seed the interval covers the sequences only, not the spread between trainings (about 0.01 Abs "
                  "Rel in Table 1): `--seeds 3` adds seeds 1 and 2 to the committed scores." if info["seeds"] == 1 else ""), "",
               "| nuisance | level | " + " | ".join(f"{m}: Abs Rel, change" for m in METHODS) + " | NR gain over ND | verdict |",
               "|---|---|" + "---|" * (len(METHODS) + 2)]
        for t in tables:
            for r in t["levels"]:
                g = r["gains"]["NR over NormDepth"]
                cells = [f"{r['abs_rel'][m]:.4f}, {_fmt_change(r['change'][m])}" if r["abs_rel"][m] is not None else "-" for m in METHODS]
                md.append(f"| {t['name']} | {r['level']}{' (trained)' if r['level'] == t['trained'] else ''} | " + " | ".join(cells)
                          + f" | {_fmt_change(g)} | {g['verdict'] if g else '-'} |")
        md += ["", "Verdicts (a gain holds where its interval lies below 0, i.e. the refined depth is better):", ""]
        for t in tables:
            md.append(f"- {t['name']}: NR's gain over NormDepth {t['verdicts']['NR over NormDepth']}; NormDepth's gain over "
                      f"Monodepth2 {t['verdicts']['NormDepth over Monodepth2']}.")
        md += ["", "![change in Abs Rel per nuisance, level and method](assumptions.png)", ""]
    train = result.get("train")
    if train:
        md += ["## (d) Train with it", "", "Monodepth2, NormDepth and NR (seed 0) trained on the training colons rendered at the "
               "nuisance's strongest level, tested on its test renders beside the seed-0 networks trained on the ideal renders. "
               "Loss: the same ideal networks, Abs Rel at the level minus at the trained level (scored here, not read from (c), whose "
               "committed scores may come from an earlier training of the same configuration). Change: trained "
               "with it minus trained ideal, both at the level, with its 95 % interval over sequences. Recovered: the share of "
               "the loss the change takes back (1: all of it; shown where the loss is resolved).", "",
               "| nuisance | level | method | trained ideal, tested ideal | trained ideal | trained with it | loss | change | recovered |",
               "|---|---|---|---|---|---|---|---|---|"]

        def num(v):
            return "-" if v is None else f"{v:.4f}"
        for r in train:
            for m in METHODS:
                share = r.get("recovered_share", {}).get(m)
                md.append(f"| {r['nuisance']} | {r['level']} | {m} | {num(r['abs_rel'].get(f'{m}, trained ideal, tested ideal'))} | "
                          f"{num(r['abs_rel'].get(f'{m}, trained ideal'))} | {num(r['abs_rel'].get(f'{m}, trained with it'))} | "
                          f"{_fmt_change(r.get('loss', {}).get(m))} | {_fmt_change(r['recovered'][m])} | "
                          f"{'-' if share is None else f'{share:.0%}'} |")
        md.append("")
    return "\n".join(md)


def _grid(n: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(4, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.0 * rows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return plt, fig, list(axes.flat[:n])


def plot_test(tables: list[dict], path: Path) -> None:
    """Part (c) at a glance: one panel per nuisance, the change in Abs Rel per level and method with its interval;
    a filled marker where NR's gain over NormDepth holds at that level, hollow where it does not."""
    plt, fig, axes = _grid(len(tables))
    colours = dict(zip(METHODS, ("tab:grey", "tab:blue", "tab:red")))
    for ax, t in zip(axes, tables):
        x = np.arange(len(t["levels"]))
        for k, m in enumerate(METHODS):
            ch = [r["change"][m] for r in t["levels"]]
            y = np.array([c["mean_diff"] if c else np.nan for c in ch])
            lo = np.array([c["mean_diff"] - c["ci95"][0] if c else 0 for c in ch])
            hi = np.array([c["ci95"][1] - c["mean_diff"] if c else 0 for c in ch])
            ax.errorbar(x + (k - 1) * 0.08, y, yerr=[lo, hi], marker="o", ms=4, capsize=2, color=colours[m], label=m)
        ax.axhline(0, color="k", lw=0.6)
        top = ax.get_ylim()[1]
        for i, r in enumerate(t["levels"]):
            g = r["gains"]["NR over NormDepth"]
            holds = g is not None and g["verdict"] == "holds"
            ax.plot(i, top, marker="*", ms=9, color="tab:red", mfc="tab:red" if holds else "none", clip_on=False)
        ax.set_xticks(x, [r["level"] for r in t["levels"]], rotation=25, ha="right", fontsize=7)
        ax.set_title(t["name"], fontsize=9)
        ax.set_ylabel("change in Abs Rel", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=6, loc="upper left")
    fig.suptitle("Train ideal, test real: change in Abs Rel against the trained level (95 % interval over seeds x sequences); "
                 "star: NR's gain over NormDepth holds (filled) or not (hollow)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_model(model: dict, path: Path) -> None:
    """Parts (a) and (b): one panel per nuisance, the light-field error (%) and calibration's mu error per level."""
    plt, fig, axes = _grid(len(model))
    for ax, (name, rows) in zip(axes, model.items()):
        x = np.arange(len(rows))
        if all("lightfield" in r for r in rows):
            ax.plot(x, [100 * r["lightfield"]["median_rel_error"] for r in rows], "o-", color="tab:blue", label="(a) raw")
            ax.plot(x, [100 * r["lightfield"]["median_rel_error_refit"] for r in rows], "s--", color="tab:blue", label="(a) refit")
        ax.set_ylabel("light-field error (%)", fontsize=8, color="tab:blue")
        ax.set_ylim(0, max(5.0, ax.get_ylim()[1]))  # at least 0-5 %: a change within the quantisation's 0.7 % stays flat
        if all("calibration" in r for r in rows):
            ax2 = ax.twinx()
            mu_err = [r["calibration"]["mu_error"] for r in rows]
            ax2.plot(x, mu_err, "^-", color="tab:orange", label="(b) mu error")
            ax2.set_ylim(min(-0.1, 1.2 * min(mu_err)), max(0.1, 1.2 * max(mu_err)))  # at least +-0.1 (calibration's noise is ~0.01)
            ax2.axhline(0, color="tab:orange", lw=0.5, ls=":")
            ax2.set_ylabel("calibrated mu - true mu", fontsize=8, color="tab:orange")
            ax2.tick_params(labelsize=7)
        ax.set_xticks(x, [r["level"] for r in rows], rotation=25, ha="right", fontsize=7)
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=6, loc="upper left")
    fig.suptitle("(a) the light-field model against the render; (b) simlab calibrate's mu error", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table1_networks(work: Path, data: Path, size: Size, threads: int, seed: int) -> dict[str, Path]:
    """Monodepth2, NormDepth and NR of one Table 1 seed from enface_vs_barrel's work folder, trained or resumed there
    when not finished (the atlas needs no NormDepth - L_norm)."""
    return train_all(work / f"seed{seed}", data, size, threads, seed=seed, presets=("monodepth2", "normdepth"))[0]


def training_minutes(size: Size, seeds: int) -> float:
    """What training the Table 1 networks costs at ``size`` on 2 CPU cores, from enface_vs_barrel's measured rates
    (per seed at the default size: ~4 min Monodepth2, ~7 per NormDepth network, ~6 NR)."""
    scale = size.nd_steps / SMALL.nd_steps
    return seeds * (scale * (4 + 2 * 7) + 6 * sum(size.nr_steps) / sum(SMALL.nr_steps))


def keep_earlier_parts(result: dict, path: Path) -> None:
    """Carry the parts an earlier report at ``path`` has and this run did not compute into ``result``, each with the
    command, revision and machine of the run that computed it (``result["earlier"][part]``)."""
    if not path.is_file():
        return
    earlier = json.loads(path.read_text())
    for part, keys in (("model", ("model",)), ("test", ("test", "test_info", "frames_git")), ("train", ("train",))):
        if part in result or part not in earlier or (part == "train" and "test" in result):
            continue  # (d) is chosen by (c): an earlier (d) does not go beside a new (c)
        for k in keys:
            if k in earlier:
                result[k] = earlier[k]
        origin = earlier.get("earlier", {}).get(part) or {k: earlier.get(k) for k in ("command", "git", "machine")}
        result.setdefault("earlier", {})[part] = origin


def main(out: Path = Path("benchmarks/results"), work: Path = Path("out/enface_vs_barrel"), parts: tuple[str, ...] = PARTS[:3],
         nuisances: tuple[str, ...] = (), seeds: int = 3, frame_step: int = 2, model_frames: int = 6,
         calibration_iterations: int = 60, downscale: int = 2, bootstrap: int = 2000, threads: int = 2, render_workers: int = 2, size: Size = SMALL) -> None:
    """Run the parts of the atlas and write OUT/assumptions.{md,json,png} and OUT/assumptions_model.png.

    Args:
        out: Report folder.
        work: Work folder of benchmarks/enface_vs_barrel.py (its data and networks are reused; made here when missing).
        parts: Which parts: lightfield (a), calibration (b), test (c), train (d; needs test).
        nuisances: Only these rows of the atlas (default: all).
        seeds: Table 1 seeds whose networks are tested (trained first when missing).
        frame_step: Part (c) scores every frame_step-th frame of each test sequence.
        model_frames: Frames of the short barrel render of parts (a) and (b).
        calibration_iterations: Adam steps of each calibration in part (b).
        downscale: Part (b) calibrates on frames downscaled by this factor.
        bootstrap: Bootstrap replicates of each interval.
        threads: torch CPU threads.
        render_workers: Processes rendering the levels of parts (a)-(c) side by side (1: in this process, one at a time).
        size: Size of the Table 1 experiment (must match the enface_vs_barrel run whose networks are reused).
    """
    if render_workers < 1:
        raise ValueError(f"render_workers: expected >= 1, got {render_workers}")
    bad = [p for p in parts if p not in PARTS]
    if bad or not parts:
        raise ValueError(f"parts: expected some of {PARTS}, got {list(parts)}")
    if "train" in parts and "test" not in parts:
        raise ValueError("parts: train (d) picks its nuisances from test (c); add test")
    names = {nu.name for nu in NUISANCES}
    if set(nuisances) - names:
        raise ValueError(f"nuisances: expected some of {sorted(names)}, got {sorted(set(nuisances) - names)}")
    chosen = [nu for nu in NUISANCES if not nuisances or nu.name in nuisances]
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    data, atlas = work / "data", work / "atlas"
    build(data, size.sim, progress=True)  # resumes: nothing to do after enface_vs_barrel
    result = {"parts": list(parts), "nuisances": [dataclasses.asdict(nu) for nu in chosen], "bootstrap": bootstrap,
              "size": dataclasses.asdict(size), "machine": describe(), "git": git_revision(),
              "command": "python benchmarks/assumptions.py " + " ".join(sys.argv[1:])}
    times = result["times_s"] = {"setup": time.perf_counter() - t0}
    if {"lightfield", "calibration"} & set(parts):
        t = time.perf_counter()
        result["model"] = run_model_parts(chosen, data, atlas, parts, calibration_iterations, downscale, model_frames,
                                          render_workers)
        times["lightfield and calibration"] = time.perf_counter() - t
    if "test" in parts:
        store = FrameScores(out / "assumptions_frames.json", size)
        networks = Networks(work, data, size, threads)
        test_times: dict = {}
        result["test"] = run_test_part(chosen, data, atlas, networks, seeds, frame_step, bootstrap, store, render_workers, test_times)
        result["test_info"] = {"seeds": seeds, "sequences": len(_test_split(data)), "frame_step": frame_step,
                               "renders_made": test_times["renders"]}
        times["test: rendering"], times["test: scoring"] = test_times["render"], test_times["score"]
        if "train" in parts:
            t = time.perf_counter()
            result["train"] = run_train_part(worst_nuisances(result["test"]), data, atlas, size, threads, lambda: networks(0),
                                             bootstrap, frame_step, store)
            times["train"] = time.perf_counter() - t
        result["frames_git"] = store.revisions()
        if store.rescored:
            print(f"{store.rescored} committed scores were rendered from another scene config: scored again", file=sys.stderr)
    result["elapsed_s"] = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    keep_earlier_parts(result, out / "assumptions.json")
    atomic_write_text(out / "assumptions.json", json.dumps(result, indent=2, default=str))
    if result.get("model"):
        plot_model(result["model"], out / "assumptions_model.png")
    if result.get("test"):
        plot_test(result["test"], out / "assumptions.png")
    md = report(result)
    atomic_write_text(out / "assumptions.md", md + "\n")
    print(md)
    print(f"wrote {out / 'assumptions.md'}, {out / 'assumptions.json'} and the figures", file=sys.stderr)


if __name__ == "__main__":
    tyro.cli(main)
