"""``colonorm evaluate``: the paper's Table 1 from predicted depth (and poses) against ground truth.

Inputs:

* a data root holding the ground-truth sequences (C3VD layout; simlab or real C3VD),
* a folds file (:mod:`colonorm.data.folds`): every sequence in a fold's ``test`` list is evaluated,
* one or more *prediction directories*, one per method: ``PRED/<sequence>/NNNN_depth.tiff`` for every
  frame of the sequence (C3VD encoding, uint16 ``65535 z / 100 mm``; a float32 TIFF is read as depth in
  any unit), and optionally ``PRED/<sequence>/pose.txt`` (C3VD pose format, any scale).

Per frame: depth metrics with per-image median scaling (:func:`colonorm.metrics.depth_metrics`). Per
sequence: the depth is fused into a mesh (:func:`colonorm.recon.fuse`) and compared with the
sequence's ``coverage_mesh.obj`` by the paper's Chamfer protocol (:func:`colonorm.metrics.align_and_chamfer`);
with simlab's ``colon.ply`` + ``face_seen_count.npy``, also the coverage / hole metrics; with
predicted poses, ATE and RPE.

**(choices)** :data:`PROTOCOL` (how poses, scale and aggregation are handled; also written into
results.json).

Outputs in ``out``: ``table1.md``, ``results.json`` (every number, per frame to per fold, plus
provenance: configuration, git revision, versions, and for each NR row the light its model assumed),
``meshes/<method>/<sequence>_recon.ply`` (aligned), ``..._coverage.ply`` (ground-truth mesh coloured
by coverage status), ``figures/<method>/...png`` (folder and file names are the method's and sequence's
with '/' as '__' and whitespace as '_': ``figures/nr_1xNR/``). Per-sequence results are cached under ``out/cache``
and reused when nothing changed (a rerun resumes).
"""

from __future__ import annotations

import hashlib
import json
import platform
import re
import sys
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from colonorm.files import MANIFEST, OwnedFolder, file_sha256, git_revision, versions
from colonorm.html_report import report_html
from colonorm.layout import DataError, predictions, read_mesh
from colonorm.layout.codecs import read_json, to_jsonable
from colonorm.metrics import (
    DEPTH_METRICS,
    MetricError,
    align_and_chamfer,
    align_trajectories,
    coverage,
    depth_metrics,
    pose_metrics,
    summarize,
)
from colonorm.recon import ReconError, coloured_coverage_mesh, fuse, write_ply
from colonorm.eval_summary import EvaluationError, markdown, summaries
from colonorm.configs import EvalSettings, POSE_SOURCES  # noqa: F401  (defined there, torch-free)
from colonorm.commands import evaluate  # noqa: F401  (the command; its work is run_evaluate)

CACHE_VERSION = 3
TOOL = "colonorm evaluate"


PROTOCOL = (
    "One pose source fuses every row (settings.poses, named in the table). 'ground-truth' (default): each depth "
    "map is median-scaled to the ground truth (the same factor as its depth metrics) and fused with the "
    "ground-truth poses, whether or not the method predicts poses. 'predicted': the method's pose.txt is first "
    "aligned to the ground truth by the Procrustes similarity on the camera points, the depth scaled by its "
    "scale, and the fusion runs in the ground-truth frame (so the voxel size is in mm); a row without pose.txt "
    "gets no Chamfer distance. The 1-D scale search follows either way. Aggregation: depth metrics are averaged "
    "over the frames of a fold, "
    "then over folds (``+-`` = std over folds); the Chamfer distance is averaged over all test sequences "
    "(``+-`` = std over sequences, as in the paper's table); by view type, depth metrics pool the frames of "
    "that type and the Chamfer distance uses the sequences whose frames are all of that type."
)
"""How poses, scale and aggregation are handled (the **(choices)** of this evaluation)."""


# ----------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------


def _as_evaluation_error(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` with the format layer's :class:`DataError` as an :class:`EvaluationError`."""
    try:
        return fn(*args, **kwargs)
    except DataError as e:
        raise EvaluationError(str(e)) from None


def decode_prediction(raw: np.ndarray, source: str) -> np.ndarray:
    """:func:`colonorm.layout.decode_prediction` (its errors as :class:`EvaluationError`)."""
    return _as_evaluation_error(predictions.decode_prediction, raw, source)


def prediction_frames(pred_dir: Path, n: int) -> list[Path]:
    """:func:`colonorm.layout.prediction_frames`: the depth files of frames ``0..n-1`` (errors as :class:`EvaluationError`)."""
    return _as_evaluation_error(predictions.prediction_frames, pred_dir, n)


def read_prediction(path: Path, shape: tuple[int, int], resize: bool = False) -> np.ndarray:
    """A predicted depth file as ``(H, W)`` float32 of the ground truth's ``shape`` (resized if asked, else an error)."""
    like = " like the ground truth (settings.resize_predictions resizes a prediction whose view is a plain resize)"
    return _as_evaluation_error(predictions.read_prediction, path, shape, resize, like)[0]


class _LazyDepth:
    """Depth maps read on demand (fusion reads each frame twice), each multiplied by its scale."""

    def __init__(self, paths, scales, shape, resize, keep=None):
        self.paths, self.scales, self.shape, self.resize = list(paths), list(scales), shape, resize
        self.keep = keep
        """None, or ``keep(i)``: the (H, W) bool pixels of depth map ``i`` that are fused (the others are 0)."""

    def __len__(self):
        return len(self.paths)

    def __getitem__(self, i):
        d = read_prediction(self.paths[i], self.shape, self.resize) * np.float32(self.scales[i])
        return d if self.keep is None else np.where(self.keep(i), d, 0.0).astype(np.float32)


class _GroundTruth:
    """The sequence's ground truth in the evaluation's view: its own camera, or ``settings.view``."""

    def __init__(self, seq, view_cfg, score_on: str = "all"):
        from colonorm.data.regrid import View

        self.seq = seq
        self.tissue_only = score_on == "tissue" and seq.has_objects
        self.view = View(seq.camera, view_cfg) if view_cfg is not None else None
        self.camera = self.view.camera if self.view is not None else seq.camera
        self.shape = (self.camera.height, self.camera.width)

    def depth(self, i):
        """Ground-truth z-depth (0 where invalid, and off tissue when scoring tissue only)."""
        from colonorm.layout import read_depth

        seq = self.seq
        if self.view is not None:
            f = self.view.apply(seq.read_frame(i, gt=True))
            d = np.where(f.depth_valid, f.depth_mm, 0.0).astype(np.float32)
        else:
            d = _as_evaluation_error(read_depth, seq.path(i, "depth"), f"{seq.name}/{seq.path(i, 'depth').name}")[0]
        return np.where(self.tissue(i), d, 0.0).astype(np.float32) if self.tissue_only else d

    def tissue(self, i):
        """(H, W) bool: the first surface hit is tissue (the sequence's object-id mask, in the evaluation's view)."""
        from colonorm.layout import read_objects

        seq = self.seq
        if self.view is not None:
            return self.view.apply(seq.read_frame(i, gt=True)).tissue
        ids = _as_evaluation_error(read_objects, seq.path(i, "objects"), f"{seq.name}/{seq.path(i, 'objects').name}")
        return np.isin(ids, seq.tissue_ids)

    def rgb(self, i):
        if self.view is not None:
            return self.view.apply(self.seq.read_frame(i, gt=False)).rgb
        from colonorm.layout import read_color

        return read_color(self.seq.path(i, "color"))


def _load_mesh(path: Path):
    """:func:`colonorm.layout.read_mesh`, its :class:`DataError` as an :class:`EvaluationError`."""
    try:
        return read_mesh(path)
    except DataError as e:
        raise EvaluationError(str(e)) from None


# ----------------------------------------------------------------------------------------------
# One sequence
# ----------------------------------------------------------------------------------------------


def evaluate_sequence(gt_dir: Path, pred_dir: Path, settings: EvalSettings = EvalSettings(), out_mesh: Path | None = None,
                      fig_dir: Path | None = None, figure_frames: int = 3, progress: bool = False, label: str = "",
                      claim=None, pictures: "_Pictures | None" = None) -> dict:
    """Metrics of one predicted sequence against its ground truth (see the module docstring). JSON-able dict.

    ``out_mesh``: prefix for ``<prefix>_recon.ply`` / ``<prefix>_coverage.ply``; ``fig_dir``: folder for
    pictures (None: none). Picture failures are recorded under ``figure_errors``, not raised. ``claim``:
    called with each output path before it is written (:meth:`colonorm.files.OwnedFolder.claim`).
    ``pictures``: draw the pictures on its background thread (their failures are recorded when
    :meth:`_Pictures.settle` waits for them); None: here, before returning.

    A frame whose ground truth is usable but whose prediction is not (all zero, say) is a *failed*
    frame of the method: ``frames[i]["failed"]`` and a note; it is counted in the summaries' ``failed_frames``.
    """
    def _mkdir_claim(p):
        Path(p).parent.mkdir(parents=True, exist_ok=True)
        return Path(p)

    claim = claim if claim is not None else _mkdir_claim
    from colonorm.data import open_sequence, parse_poses

    seq = open_sequence(gt_dir)
    gtv = _GroundTruth(seq, settings.view, settings.score_on)
    n = len(seq)
    files = prediction_frames(pred_dir, n)
    res: dict = {"sequence_dir": str(gt_dir), "prediction_dir": str(pred_dir), "n_frames": n, "notes": [], "figure_errors": []}
    if settings.score_on == "tissue":
        res["scored_on"] = "tissue" if seq.has_objects else "all (no object-id mask: every pixel is tissue)"
    view_types = list(seq.view_types) if len(seq.view_types) == n else ["unknown"] * n

    frames, scales = [], []
    fig_idx = set(np.linspace(0, n - 1, min(figure_frames, n)).round().astype(int).tolist()) if fig_dir is not None and figure_frames > 0 else set()
    for i, p in enumerate(files):
        gt = gtv.depth(i)
        pred = read_prediction(p, gt.shape, settings.resize_predictions)
        try:
            m = depth_metrics(pred, gt, settings.depth)
        except MetricError as e:
            gt_ok = int(((gt > 0) & (gt < 100)).sum()) >= settings.depth.min_valid_pixels
            res["notes"].append(f"frame {i}: {'FAILED, no usable prediction' if gt_ok else 'skipped, no usable ground truth'} ({e})")
            frames.append({"frame": i, "view_type": view_types[i], "depth": None, "failed": gt_ok})
            scales.append(0.0)
            continue
        frames.append({"frame": i, "view_type": view_types[i], "depth": m.to_dict()})
        scales.append(m.scale)
        if i in fig_idx:
            _figure(res, "depth", _depth_picture(fig_dir, label, seq, gtv, i, gt, pred, m, claim), pictures)
    res["frames"] = frames
    used = [f for f in frames if f["depth"] is not None]
    res["depth"] = {k: summarize(f["depth"][k] for f in used).to_dict() for k in DEPTH_METRICS}

    pose_path = pred_dir / "pose.txt"
    pred_poses = None
    if pose_path.is_file():
        pred_poses = parse_poses(pose_path.read_text(), f"{pred_dir.name}/pose.txt")
        if len(pred_poses) != n:
            raise EvaluationError(f"{pose_path}: mismatched frame counts: {len(pred_poses)} predicted poses, the ground "
                                  f"truth has {n} frames")
        try:
            res["pose"] = pose_metrics(pred_poses, seq.world_T_cam).to_dict()
        except MetricError as e:
            res["notes"].append(f"no pose metrics: {e}")

    if settings.surfaces:
        _surfaces(res, seq, gtv, files, scales, pred_poses, settings, out_mesh, fig_dir, label, progress, claim, pictures)
    return res


def _figure(res, kind, fn, pictures=None):
    """Draw a picture with ``fn()`` (on ``pictures``' thread when given); a :class:`PictureError` is recorded, not raised."""
    from colonorm.pictures import PictureError

    if pictures is not None:
        pictures.draw(res, fn)
        return
    try:
        fn()
    except PictureError as e:
        res["figure_errors"].append(str(e))
        print(f"colonorm evaluate: warning: {e}", file=sys.stderr)


class _Pictures:
    """Draws an evaluation's pictures on one background thread while the scoring goes on (matplotlib and VTK
    run on that thread alone; the fusion's and the nearest-neighbour queries' native code runs beside them).
    :meth:`settle` waits for a result's pictures and records their failures as drawing them in place would."""

    def __init__(self):
        from concurrent.futures import ThreadPoolExecutor

        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="colonorm-pictures")
        self.jobs: list = []
        """(result dict, future) of every picture not settled yet, in the order they were asked for."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        """Wait for the pictures (those not started yet are cancelled when the block ends by an exception). The
        picture being drawn is always waited for, through any further Ctrl-C, so that none is written after the
        caller's output folder is sealed and released; the first Ctrl-C (the one that ended the block, else the first
        of the wait) is raised once it is over."""
        from concurrent.futures import wait

        interrupted = None
        while True:
            try:  # waits on the futures: a thread's join that a Ctrl-C interrupts takes the thread as ended
                self.pool.shutdown(wait=False, cancel_futures=exc[0] is not None or interrupted is not None)
                wait([f for _, f in self.jobs if not f.cancelled()])  # wait() never sees a cancelled one end
                self.pool.shutdown(wait=True)
                break
            except KeyboardInterrupt as e:
                interrupted = interrupted or e
        if interrupted is not None and not (exc[0] is not None and issubclass(exc[0], KeyboardInterrupt)):
            raise interrupted

    def draw(self, res: dict, fn) -> None:
        self.jobs.append((res, self.pool.submit(fn)))

    def done(self, res: dict) -> bool:
        """Whether every picture of ``res`` is drawn (or failed)."""
        return all(f.done() for r, f in self.jobs if r is res)

    def settle(self, res: dict | None = None) -> None:
        """Wait for the pictures of ``res`` (None: of every result); a failure goes into its result's ``figure_errors``."""
        mine = [(r, f) for r, f in self.jobs if res is None or r is res]
        self.jobs = [(r, f) for r, f in self.jobs if not (res is None or r is res)]
        for r, f in mine:
            _figure(r, "", f.result)


def _depth_picture(fig_dir, label, seq, gtv, i, gt, pred, m, claim):
    """The drawing of frame ``i``'s depth/error figure, to call later: its file is claimed and its image read here."""
    from colonorm.pictures import depth_error_figure

    rgb = None
    try:
        rgb = gtv.rgb(i)
    except Exception:  # noqa: BLE001 - the picture is still useful without the image
        rgb = None
    scaled = np.where(pred > 0, pred * m.scale, 0)
    path = claim(fig_dir / f"{folder_name(seq.name)}_{i:04d}_depth.png")
    title = f"{label} {seq.name} frame {i}: abs rel {m.abs_rel:.3f}, RMSE {m.rmse_mm:.2f} mm"
    return lambda: depth_error_figure(path, gt, scaled, rgb=rgb, title=title)


def _surfaces(res, seq, gtv, files, scales, pred_poses, settings, out_mesh, fig_dir, label, progress, claim, pictures=None):
    gt_T = seq.world_T_cam
    n = len(files)
    if getattr(gtv.camera, "model", None) != "pinhole":
        res["notes"].append(f"no Chamfer distance: fusion needs a pinhole camera, this sequence's is {getattr(gtv.camera, 'model', '?')!r} "
                            "(settings.view evaluates in an undistorted pinhole view)")
        return
    cover_path = seq.root / "coverage_mesh.obj"
    if not cover_path.is_file():
        res["notes"].append("no Chamfer distance: the sequence has no coverage_mesh.obj (ground-truth surface)")
        return
    if len(gt_T) != n:
        res["notes"].append(f"no Chamfer distance: pose.txt has {len(gt_T)} poses for {n} frames")
        return
    K = gtv.camera.K
    if settings.poses == "predicted" and pred_poses is None:
        res["notes"].append("no Chamfer distance: poses 'predicted' and the prediction has no pose.txt")
        return
    if settings.poses == "predicted":
        try:
            pre = align_trajectories(pred_poses, gt_T, settings.align)
        except MetricError as e:
            res["notes"].append(f"no Chamfer distance: the predicted trajectory cannot be aligned ({e})")
            return
        poses = pre.apply_poses(pred_poses)
        depths = _LazyDepth(files, [pre.scale] * n, gtv.shape, settings.resize_predictions, gtv.tissue if gtv.tissue_only else None)
        res["pre_alignment"] = pre.to_dict()
        res["fusion_poses"] = "predicted, Procrustes-aligned to the ground truth"
    else:
        keep = [i for i in range(n) if scales[i] > 0]
        poses = gt_T[keep]
        depths = _LazyDepth([files[i] for i in keep], [scales[i] for i in keep], gtv.shape, settings.resize_predictions,
                            (lambda j: gtv.tissue(keep[j])) if gtv.tissue_only else None)
        res["fusion_poses"] = "ground truth (depth median-scaled per frame)"
    try:
        with _fusion_threads(settings.fusion):
            fr = fuse(depths, poses, K, settings.fusion, progress=progress, desc=f"fusion {label} {seq.name}".strip())
    except ReconError as e:
        res["notes"].append(f"no Chamfer distance: fusion failed ({e})")
        return
    res["fusion"] = fr.summary()
    try:
        gt_mesh = _load_mesh(cover_path)
    except EvaluationError as e:
        res["notes"].append(f"no Chamfer distance: {e}")
        return
    ac = align_and_chamfer(gt_mesh, fr.mesh, gt_T, None, settings.chamfer, settings.align)
    res["chamfer"] = ac.to_dict()
    res["chamfer_mm"] = ac.distance.chamfer_mm
    recon = fr.mesh.copy()
    recon.vertices = ac.alignment.apply(recon.vertices)
    if out_mesh is not None:
        write_ply(claim(Path(f"{out_mesh}_recon.ply")), recon)
    colon_path, seen_path = seq.root / "colon.ply", seq.root / "face_seen_count.npy"
    status_colors = None
    full = None
    if colon_path.is_file() and seen_path.is_file():
        full = _load_mesh(colon_path)
        try:
            cov = coverage(full, np.load(seen_path), recon, gt_T, settings.coverage)
        except MetricError as e:
            res["notes"].append(f"no coverage: {e}")
        else:
            res["coverage"] = cov.to_dict()
            if out_mesh is not None:
                write_ply(claim(Path(f"{out_mesh}_coverage.ply")), coloured_coverage_mesh(full, cov.status), colours=True)
            from colonorm.metrics import STATUS_COLORS

            roi = cov.status > 0
            full = full.submesh([np.flatnonzero(roi)], append=True) if roi.any() else None
            status_colors = STATUS_COLORS[cov.status[roi]] if roi.any() else None
    else:
        res["notes"].append("no coverage: the sequence has no colon.ply + face_seen_count.npy (simlab only)")
    if fig_dir is not None:
        from colonorm.pictures import mesh_pair_picture

        shown = full if full is not None else gt_mesh
        title, path = f"{label} {seq.name}: Chamfer {ac.distance.chamfer_mm:.3f} mm", claim(fig_dir / f"{folder_name(seq.name)}_mesh.png")
        _figure(res, "mesh", lambda: mesh_pair_picture(path, recon, shown, title=title, camera_centres=gt_T[:, :3, 3],
                                                       face_colors=status_colors), pictures)


@contextmanager
def _fusion_threads(cfg: FusionConfig):
    """One torch thread while fusing unless ``cfg.cpu_threads`` names a count: the fusion's many small element-wise
    passes wait for busy cores with more (four times slower on two shared cores), the pictures' thread takes the
    other core, and the fused surface is the same with any count (each voxel is updated by itself)."""
    import torch

    old = torch.get_num_threads()
    if cfg.cpu_threads is None:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def folder_name(name: str) -> str:
    """The file or folder name of a method label or sequence name: '/' becomes '__' and whitespace '_'
    (the method "nr 1xNR" writes ``figures/nr_1xNR/``); the label itself stays as given in the tables."""
    return re.sub(r"\s", "_", name.replace("/", "__"))


# ----------------------------------------------------------------------------------------------
# Provenance, cache, tables
# ----------------------------------------------------------------------------------------------


def _jsonable(x):
    """``x`` as JSON data for results.json, non-finite numbers as null (:func:`colonorm.layout.to_jsonable`)."""
    return to_jsonable(x, finite=True)


META_PROVENANCE = ("git_revision", "timing_s", "versions")
"""meta.json entries that record how and when a sequence was written, not what it holds (a resumed render rewrites them)."""


def _content_fingerprint(paths) -> str:
    """SHA-256 over the names and contents of ``paths``: the files an evaluation reads, as they are, except the
    folder's manifest (bookkeeping of the tool that wrote it) and meta.json's :data:`META_PROVENANCE` entries;
    a folder among ``paths`` counts by its name alone."""
    h = hashlib.sha256()
    for p in paths:
        p = Path(p)
        if p.name == MANIFEST:
            continue
        if p.is_file() and p.name == "meta.json":
            try:
                meta = json.loads(p.read_text())
                digest = json.dumps({k: v for k, v in meta.items() if k not in META_PROVENANCE}, sort_keys=True)
            except (OSError, ValueError, AttributeError):
                digest = file_sha256(p)  # not a JSON object: its bytes decide, as any other file's
            h.update(f"{p.name}:{hashlib.sha256(digest.encode()).hexdigest()};".encode())
        elif p.is_file():
            h.update(f"{p.name}:{file_sha256(p)};".encode())
        else:
            h.update(f"{p.name}:{'folder' if p.is_dir() else 'missing'};".encode())
    return h.hexdigest()[:32]


def _fingerprint(paths) -> str:
    h = hashlib.sha256()
    for p in paths:
        try:
            st = p.stat()
            h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns};".encode())
        except OSError:
            h.update(f"{p.name}:missing;".encode())
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------------------------
# The command
# ----------------------------------------------------------------------------------------------


def _stamp_matches(folder, name: str, stamp: dict) -> bool:
    """Whether the evaluate-owned stamp file ``name`` records ``stamp`` (a prediction made by the same model)."""
    if not folder.verified(name):
        return False
    try:
        return read_json(folder.path / name) == stamp
    except (OSError, ValueError):
        return False


def _predict_checkpoint(checkpoint: Path, name: str, data_root: Path, folds: Path, folder, progress: bool, amp: bool = True,
                        device: str = "auto") -> Path:
    """Predict every test sequence of ``folds`` with a train-nd checkpoint into OUT/predictions/<name>/
    (skipping sequences already predicted by the same checkpoint); returns that folder."""
    from colonorm.data.folds import load_folds
    from colonorm.predict import TOOL as PREDICT_TOOL, predict

    fold_obj = load_folds(folds)
    root = folder.path / "predictions" / folder_name(name)
    stamp = {"checkpoint": str(checkpoint), "fingerprint": _fingerprint([checkpoint]), "amp": amp}
    for s in sorted({s for f in range(fold_obj.k) for s in fold_obj.test[f]}):
        rel = f"predictions/{folder_name(name)}/{s}"
        if _stamp_matches(folder, rel + ".source.json", stamp):
            continue
        if progress:
            print(f"evaluate: predicting {s} with {checkpoint}", file=sys.stderr)
        predict(checkpoint, data_root / s, folder.own_subfolder(rel, PREDICT_TOOL), overwrite=True, amp=amp, device=device)
        folder.write_text(rel + ".source.json", json.dumps(stamp, indent=2) + "\n")
    return root


def _predict_refiner(model_path: Path, iterations: int, name: str, data_root: Path, folds: Path, folder, progress: bool,
                     amp: bool = True, device: str = "auto") -> Path:
    """Predict every test sequence of ``folds`` with a ``colonorm train-nr`` model (:func:`colonorm.predict.load_nr_predictor`,
    ``iterations`` x NR, loaded once) into OUT/predictions/<name>/ (skipping sequences already predicted by the same
    model); returns that folder."""
    from colonorm.data.folds import load_folds
    from colonorm.predict import TOOL as PREDICT_TOOL, load_nr_predictor

    try:
        predictor = load_nr_predictor(model_path, iterations, amp, device)
    except (FileNotFoundError, ValueError) as e:
        raise EvaluationError(str(e)) from None
    fold_obj = load_folds(folds)
    root = folder.path / "predictions" / folder_name(name)
    stamp = {"model": str(model_path), "iterations": iterations, "fingerprint": _fingerprint([model_path]),
             "precision": predictor.precision.name}
    for sname in sorted({x for f in range(fold_obj.k) for x in fold_obj.test[f]}):
        rel = f"predictions/{folder_name(name)}/{sname}"
        if _stamp_matches(folder, rel + ".source.json", stamp):
            continue
        if progress:
            print(f"evaluate: refining {sname} with {model_path} ({iterations}xNR, {predictor.init.split(':')[0]} init)",
                  file=sys.stderr)
        predictor.predict(data_root / sname, folder.own_subfolder(rel, PREDICT_TOOL), overwrite=True)
        folder.write_text(rel + ".source.json", json.dumps(stamp, indent=2) + "\n")
    return root


def run_evaluate(data_root: Path, folds: Path, predictions: tuple[Path, ...], out: Path, checkpoints: tuple[Path, ...],
                 refiners: tuple[Path, ...], refiner_iterations: tuple[int, ...], names: tuple[str, ...], settings: EvalSettings,
                 poses: str, figures: bool, figure_frames: int, progress: bool, amp: bool, device: str) -> dict:
    """:func:`colonorm.commands.evaluate`'s work (its arguments, defaults and help are there only)."""
    from tqdm import tqdm

    t_start = time.perf_counter()
    data_root, out = Path(data_root), Path(out)
    if poses not in POSE_SOURCES:
        raise EvaluationError(f"poses: expected one of {', '.join(POSE_SOURCES)}, got {poses!r}")
    settings = replace(settings, poses=poses)
    methods = _methods(tuple(Path(p) for p in predictions), tuple(Path(c) for c in checkpoints), tuple(Path(r) for r in refiners),
                       refiner_iterations, names)
    fold_obj, tests = _test_sequences(data_root, Path(folds))
    with OwnedFolder(out, TOOL) as folder:
        folder.refuse_foreign("evaluate writes only into an empty folder or one it wrote itself")
        if folder.manifest_tool not in (None, TOOL):
            raise EvaluationError(f"out: {out} was written by {folder.manifest_tool}, not {TOOL}; choose another --out")
        run_configs = {m.name: m.record() for m in methods if m.kind != "predictions"}
        roots = [m.predictions_in(folder, data_root, folds, progress, amp, device) for m in methods]
        with _Pictures() as pictures, tqdm(total=len(methods) * len(tests), desc="evaluate", unit="seq", disable=not progress,
                                           dynamic_ncols=True) as bar:
            cache = _Cache(folder, settings, figures, figure_frames, pictures)
            scored = {m.name: _score_method(m.name, root, data_root, tests, cache, bar) for m, root in zip(methods, roots)}
            cache.flush(wait=True)  # every picture drawn, its failures in the results, every result cached
        report = _report(data_root, Path(folds), fold_obj, scored, run_configs, cache, roots, t_start)
        table = markdown(report)
        folder.write_text("results.json", json.dumps(report, indent=2) + "\n")
        folder.write_text("table1.md", "\n".join(table) + "\n")
        folder.write_text("report.html", report_html(folder.path, report, table))  # the same evaluation as one page for a browser
    return report


@dataclass(frozen=True)
class _Method:
    """One row of the table: a folder of predictions, a train-nd checkpoint, or a train-nr model run
    ``iterations`` times."""

    name: str
    kind: str
    """'predictions', 'checkpoint' or 'refiner'."""
    path: Path
    iterations: int = 0
    light: dict | None = None
    """A refiner's recorded light (:meth:`colonorm.lightfield.LightModel.to_dict`)."""

    def record(self) -> dict:
        """The provenance entry of a checkpoint or refiner row: its file, its run's config.json (and the light NR assumed)."""
        cfg_file = self.path.parent / "config.json"
        config = read_json(cfg_file) if cfg_file.is_file() else None
        if self.kind == "checkpoint":
            return {"checkpoint": str(self.path), "config": config}
        return {"refiner": str(self.path), "iterations": self.iterations, "light": self.light, "config": config}

    def predictions_in(self, folder, data_root: Path, folds: Path, progress: bool, amp: bool, device: str = "auto") -> Path:
        """The folder of this row's predictions (predicted into OUT/predictions/<name>/ first, for a checkpoint or refiner)."""
        if self.kind == "checkpoint":
            return _predict_checkpoint(self.path, self.name, data_root, folds, folder, progress, amp, device)
        if self.kind == "refiner":
            return _predict_refiner(self.path, self.iterations, self.name, data_root, folds, folder, progress, amp, device)
        return self.path


def _methods(predictions: tuple[Path, ...], checkpoints: tuple[Path, ...], refiners: tuple[Path, ...],
             refiner_iterations: tuple[int, ...], names: tuple[str, ...]) -> list[_Method]:
    """The table's rows, checked before anything is written: prediction folders, then checkpoints,
    then each refiner with each iteration count, named by ``names`` or by their folders."""
    from colonorm.models.io import load_checkpoint
    from colonorm.models.io import load_refiner

    for c in checkpoints:
        if not c.is_file():
            raise EvaluationError(f"{c}: checkpoint does not exist (expected OUT/checkpoint.pt of colonorm train-nd)")
    for r in refiners:
        if not r.is_file():
            raise EvaluationError(f"{r}: refiner model does not exist (expected OUT/model.pt of colonorm train-nr)")
    for c in checkpoints:  # a corrupt or code-carrying file stops the run here, before anything is written
        load_checkpoint(c)
    lights = {r: load_refiner(r).light.to_dict() for r in refiners}  # the same check; the light goes into the provenance
    if refiners and (not refiner_iterations or any(int(n) < 1 for n in refiner_iterations)):
        raise EvaluationError(f"refiner_iterations: expected counts >= 1, got {list(refiner_iterations)}")
    rows = ([("predictions", p, 0, p.name) for p in predictions] + [("checkpoint", c, 0, c.parent.name) for c in checkpoints]
            + [("refiner", r, int(n), f"{r.parent.name} {int(n)}xNR") for r in refiners for n in refiner_iterations])
    if not rows:
        raise EvaluationError("predictions, checkpoints, refiners: expected at least one method to evaluate")
    names = tuple(names) if names else tuple(row[3] for row in rows)
    if len(names) != len(rows):
        raise EvaluationError(f"names: expected one per prediction folder, checkpoint and refiner row ({len(rows)}), got {len(names)}")
    if len(set(names)) != len(names) or len({folder_name(n) for n in names}) != len(names):
        raise EvaluationError(f"names: expected distinct method names (also as folder names: spaces become '_'), "
                              f"got {list(names)} (pass --names)")
    for p in predictions:
        if not p.is_dir():
            raise EvaluationError(f"{p}: prediction folder does not exist")
    return [_Method(n, kind, path, it, lights.get(path)) for n, (kind, path, it, _) in zip(names, rows)]


def _test_sequences(data_root: Path, folds: Path):
    """(the folds, [(fold, sequence name)] of every fold's test split), each sequence checked to exist."""
    from colonorm.data.folds import load_folds

    if not data_root.is_dir():
        raise EvaluationError(f"{data_root}: data root is not a folder")
    fold_obj = load_folds(folds)
    tests = [(f, s) for f in range(fold_obj.k) for s in fold_obj.test[f]]
    if not tests:
        raise EvaluationError(f"{folds}: no test sequences in any fold")
    for _, s in tests:
        if not (data_root / s).is_dir():
            raise EvaluationError(f"{data_root / s}: test sequence of {folds.name} not found under the data root")
    return fold_obj, tests


class _Cache:
    """Per-sequence results in OUT/cache/<method>/<sequence>.json, keyed by the settings and the
    content of the ground truth's and the prediction's files (a changed input is scored again)."""

    def __init__(self, folder, settings: EvalSettings, figures: bool, figure_frames: int, pictures: _Pictures | None = None):
        self.folder, self.settings, self.figures, self.figure_frames = folder, settings, figures, figure_frames
        self.pictures = pictures
        """Draws the pictures in the background (None: each result's pictures are drawn before it is returned)."""
        self.pending: list = []
        """(cache file, key, result as scored, its JSON-able form) of results whose pictures are still being drawn."""
        self.settings_d = _jsonable(asdict(settings))
        self._hashes: dict = {}
        """folder -> :func:`_content_fingerprint` of its files (a ground-truth folder is hashed once per run)."""

    def key(self, gt_dir: Path, pred_dir: Path) -> dict:
        """What a cached result must match: the settings and the content of the ground truth's and the
        prediction's files (not their times or the code's revision: a copied or touched folder still matches),
        and of the C3VD calibration file the ground truth's camera is read from when it has no meta.json."""
        def content(d: Path):
            d = Path(d)
            if d not in self._hashes:
                self._hashes[d] = _content_fingerprint(sorted(d.iterdir())) if d.is_dir() else None
            return self._hashes[d]

        key = {"version": CACHE_VERSION, "settings": self.settings_d, "figures": self.figures, "figure_frames": self.figure_frames,
               "gt": content(gt_dir), "pred": content(pred_dir)}
        calibration = self._calibration(Path(gt_dir))
        if calibration is not None:
            key["calibration"] = calibration
        return key

    def _calibration(self, gt_dir: Path) -> str | None:
        """SHA-256 of the C3VD calibration file that a sequence without meta.json reads its camera from
        (:func:`colonorm.data.c3vd.c3vd_calibration_path`, possibly outside its folder); None when it reads none."""
        from colonorm.data.c3vd import c3vd_calibration_path

        if (gt_dir / "meta.json").is_file() or not gt_dir.is_dir():
            return None
        path = c3vd_calibration_path(gt_dir)
        if path is None:
            return None
        if path not in self._hashes:
            self._hashes[path] = file_sha256(path)
        return self._hashes[path]

    def result(self, name: str, seq: str, gt_dir: Path, pred_dir: Path) -> dict:
        """:func:`evaluate_sequence` of method ``name`` on sequence ``seq`` (its name in the folds file, which
        may hold folders: ``patient1/seq``), from the cache when its key matches."""
        out = self.folder.path
        cache_name = f"cache/{folder_name(name)}/{folder_name(seq)}.json"
        key = self.key(gt_dir, pred_dir)
        if self.folder.verified(cache_name):
            try:
                c = read_json(out / cache_name)
                if c.get("key") == key:  # the folders' places are not scores: they are the ones evaluated now
                    return {**c["result"], "sequence_dir": str(gt_dir), "prediction_dir": str(pred_dir)}
            except (OSError, ValueError, KeyError):
                pass
        r = evaluate_sequence(gt_dir, pred_dir, self.settings, out_mesh=out / "meshes" / folder_name(name) / folder_name(seq),
                              fig_dir=(out / "figures" / folder_name(name)) if self.figures else None,
                              figure_frames=self.figure_frames, progress=False, label=name, claim=self.folder.claim,
                              pictures=self.pictures)
        rj = _jsonable(r)
        self.pending.append((cache_name, key, r, rj))
        self.flush(wait=self.pictures is None)
        return dict(rj)  # a copy: the caller adds its fold, the cache file holds the result alone

    def flush(self, wait: bool = False) -> None:
        """Write the cache file of every pending result whose pictures are drawn (``wait``: of every one, once
        drawn), their failures recorded in its ``figure_errors`` (the list the returned copy shares)."""
        keep = []
        for cache_name, key, r, rj in self.pending:
            if not wait and self.pictures is not None and not self.pictures.done(r):
                keep.append((cache_name, key, r, rj))
                continue
            if self.pictures is not None:
                self.pictures.settle(r)
            rj["figure_errors"][:] = _jsonable(r["figure_errors"])
            self.folder.write_text(cache_name, json.dumps({"key": key, "result": rj}))
        self.pending = keep


def _score_method(name: str, pred_root: Path, data_root: Path, tests, cache: _Cache, bar) -> dict:
    """One method's per-sequence results on every test sequence and their :func:`summaries`."""
    per_seq = {}
    for fold, s in tests:
        r = cache.result(name, s, data_root / s, pred_root / s)
        r["fold"] = fold
        per_seq[s] = r
        bar.update(1)
    return {"prediction_dir": str(pred_root), "sequences": per_seq, **summaries(per_seq)}


def _report(data_root: Path, folds: Path, fold_obj, methods: dict, run_configs: dict, cache: _Cache, roots, t_start: float) -> dict:
    """results.json: every method's results, the protocol and the provenance."""
    report = {
        "format": "colonorm-evaluation",
        "format_version": 1,
        "data_root": str(data_root),
        "folds": {"path": str(folds), "sha256": file_sha256(folds), "k": fold_obj.k, "test": [list(t) for t in fold_obj.test]},
        "methods": methods,
        "poses": cache.settings.poses,
        "protocol": PROTOCOL,
        "provenance": {"checkpoints": run_configs, "settings": cache.settings_d, "figures": cache.figures,
                       "figure_frames": cache.figure_frames, "predictions": {n: str(p) for n, p in zip(methods, roots)},
                       "git_revision": git_revision(), "versions": versions(), "platform": platform.platform(),
                       "command": sys.argv, "time_s": round(time.perf_counter() - t_start, 2)},
    }
    return _jsonable(report)


__all__ = ["POSE_SOURCES", "EvalSettings", "EvaluationError", "decode_prediction", "evaluate", "evaluate_sequence", "markdown",
           "prediction_frames", "read_prediction"]
