"""The commands of ``colonorm`` that compute with torch, as plain functions importable without it.

tyro builds each command's options and help from the signature and docstring here; the body imports
the module that does the work (:mod:`colonorm.train`, :mod:`colonorm.train_nr`, :mod:`colonorm.predict`,
:mod:`colonorm.evaluate`, :mod:`colonorm.view`) only when the command runs, so ``colonorm --help``,
each command's ``--help`` and a refused command line never load torch. Those modules re-export the
command under its old name (``colonorm.predict.predict`` is :func:`predict`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import tyro

from colonorm.configs import Device, EvalSettings, OrNone, TrainConfig, TrainNRConfig

MIN_POINTS = 100
"""Default least number of depth points in each frame of a measured pair (fewer: the pair is skipped)."""


def train_nd(cfg: Annotated[TrainConfig, tyro.conf.arg(name="")]):
    """Train NormDepth, its "- L_norm" ablation or Monodepth2 self-supervised on frame tuples.

    Run it under ``torchrun --nproc_per_node N -m colonorm.train ...`` for DistributedDataParallel
    (gloo on CPU, nccl on CUDA); --batch-size is per process.

    Args:
        cfg: The training configuration (see each option).
    """
    from colonorm.train import run_train_nd

    return run_train_nd(cfg)


def train_nr(cfg: Annotated[TrainNRConfig, tyro.conf.arg(name="")], config: OrNone[Path] = None) -> None:
    """Train NR (normal-depth refinement) in its three phases on sequences with ground truth.

    Writes config.json, log.jsonl, checkpoint.pt, model.pt and loss_curves.png into the output folder.

    --light picks the light NR assumes: 'assumed' (--model.mu, default 2), 'sequence' (the training
    sequences' meta.json) or a calibration.json of simlab calibrate; the model records it.

    Args:
        cfg: The training configuration (see each option).
        config: A run's config.json: train again as it was recorded (its values the defaults, flags win; give a new --out).
    """
    from colonorm.train_nr import fit_nr

    if config is not None:  # the command line reads it first (colonorm.config_io.nr_config_from_cli)
        raise ValueError("config: pass a run's config.json on the command line (colonorm train-nr --config ...)")

    fit_nr(cfg)  # its last line names what it wrote; the losses and validations are in OUT/log.jsonl


def predict(checkpoint: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="CHECKPOINT")],
            inputs: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SEQUENCE_OR_VIDEO")], out: Path,
            video_intrinsics: Annotated[OrNone[tuple[float, float, float, float]], tyro.conf.arg(metavar="FX FY CX CY")] = None,
            every: int = 1, count: OrNone[int] = None,
            batch_size: int = 8, device: Device = "auto", strip_frames: int = 6, overwrite: bool = False, amp: bool = True,
            fx: Annotated[OrNone[float], tyro.conf.Suppress] = None, fy: Annotated[OrNone[float], tyro.conf.Suppress] = None,
            cx: Annotated[OrNone[float], tyro.conf.Suppress] = None, cy: Annotated[OrNone[float], tyro.conf.Suppress] = None):
    """Predict depth, normals and poses of every frame of a sequence folder or a video with a train-nd checkpoint.

    Frames are re-gridded to the network's pinhole view (the checkpoint's width x height; an
    omnidirectional C3VD camera is undistorted as in training).

    Args:
        checkpoint: OUT/checkpoint.pt of colonorm train-nd.
        inputs: A sequence folder (C3VD layout; only NNNN_color.png is needed with meta.json) or a video file.
        out: Output folder (created; relative to the current folder).
        video_intrinsics: Video only: fx, fy, cx, cy (pixels) of the video's pinhole camera.
        every: Video only: keep every N-th frame.
        count: Video only: keep this many frames spread over the video instead.
        batch_size: Frames per network pass.
        device: 'auto' (CUDA when present), 'cpu' or 'cuda'.
        strip_frames: Frames shown in strip.png.
        overwrite: Replace an earlier prediction in OUT (only the files predict wrote there are removed).
        amp: bfloat16 autocast of the networks where the device has bfloat16 units (--no-amp: float32).
        fx: (Python only, as video_intrinsics) focal length x; fy, cx, cy likewise.
    """
    from colonorm.predict import run_predict

    if video_intrinsics is not None:
        if any(v is not None for v in (fx, fy, cx, cy)):
            raise ValueError("video_intrinsics: given together with fx, fy, cx, cy; give one of them")
        fx, fy, cx, cy = video_intrinsics

    res = run_predict(checkpoint, inputs, out, fx, fy, cx, cy, every, count, batch_size, device, strip_frames, overwrite, amp)
    print(f"wrote {res.frames} depth and normal frames ({res.width}x{res.height}), pose.txt, strip.png and predict.json to {res.out}/")
    return res


def predict_nr(model: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="MODEL")],
               sequence: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SEQUENCE")], out: Path,
               iterations: int = 1, overwrite: bool = False, amp: bool = True, device: Device = "auto") -> Path:
    """Predict the depth of every frame of a sequence folder with a train-nr model (ITERATIONS x NR).

    The refinement starts as the model was trained: from its NormDepth checkpoint (``--init normdepth:CKPT``)
    or flat; frames are seen in the NR training's view. Writes float32 ``NNNN_depth.tiff`` (mm, in that
    view) and ``predict.json`` (the model, the iterations, the init, the light the model assumes, the
    view's intrinsics) into OUT.

    Args:
        model: OUT/model.pt (or checkpoint.pt) of colonorm train-nr.
        sequence: A sequence folder (C3VD layout).
        out: Output folder (created; relative to the current folder).
        iterations: NR iterations at every scale.
        overwrite: Replace an earlier prediction in OUT (only the files predict wrote there are removed).
        amp: bfloat16 autocast of the networks where the device has bfloat16 units (--no-amp: float32).
        device: 'auto' (CUDA when present), 'cpu' or 'cuda'.
    """
    from colonorm.predict import load_nr_predictor

    import json

    written = load_nr_predictor(model, iterations, amp, device).predict(sequence, out, overwrite)
    frames = json.loads((written / "predict.json").read_text())["frames"]
    print(f"wrote {frames} depth frames and predict.json to {written}/")
    return written


def evaluate(
    data_root: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="DATA_ROOT")],
    folds: Path,
    predictions: tuple[Path, ...] = (),
    out: Path = Path("eval"),
    checkpoints: tuple[Path, ...] = (),
    refiners: tuple[Path, ...] = (),
    refiner_iterations: tuple[int, ...] = (1,),
    names: tuple[str, ...] = (),
    settings: EvalSettings = EvalSettings(),
    poses: Literal["ground-truth", "predicted"] = "ground-truth",
    figures: bool = True,
    figure_frames: int = 3,
    progress: bool = True,
    amp: bool = True,
    device: Literal["auto", "cpu", "cuda"] = "auto",
) -> dict:
    """Evaluate predicted depth (and poses) against ground truth: the paper's Table 1 as Markdown and JSON.

    Every test sequence of every fold is evaluated for every method. Writes OUT/table1.md,
    OUT/results.json (all numbers and provenance), OUT/report.html (both, the figures and a 3-D view, for a
    browser), OUT/meshes/ and OUT/figures/. Returns the results.

    Args:
        data_root: Folder with the ground-truth sequences (C3VD layout), as named in the folds file.
        folds: Folds JSON (colonorm folds); each fold's "test" sequences are evaluated.
        predictions: One folder per method, holding <sequence>/NNNN_depth.tiff (C3VD encoding) and optionally <sequence>/pose.txt.
        out: Output folder (relative to the current folder).
        checkpoints: colonorm train-nd checkpoints, each predicting every test sequence into OUT/predictions/<name>/.
        refiners: colonorm train-nr models (OUT/model.pt), each run from its training's init with every refiner_iterations.
        refiner_iterations: NR iterations per refiner row ("n x NR").
        names: Method names, per prediction folder, checkpoint, then refiner and count (default: the folder names).
        settings: Metric, fusion, Chamfer and coverage settings.
        poses: Poses that fuse every row for the Chamfer distance: ground-truth (default) or predicted (the rows' pose.txt).
        figures: Draw depth/error maps and mesh pictures (--no-figures skips them).
        figure_frames: Depth/error figures per sequence (evenly spaced frames).
        progress: Show progress bars.
        amp: Run checkpoints and refiners with bfloat16 networks where the CPU/GPU has bfloat16 units (--no-amp: float32).
        device: Device the checkpoints and refiners run on: 'auto' (CUDA when present), 'cpu' or 'cuda'.
    """
    from colonorm.evaluate import run_evaluate

    report = run_evaluate(data_root, folds, predictions, out, checkpoints, refiners, refiner_iterations, names, settings, poses,
                          figures, figure_frames, progress, amp, device)
    folders = [f"{d}/" for d, made in (("predictions", checkpoints or refiners), ("meshes", settings.surfaces), ("figures", figures))
               if made]
    print(f"wrote table1.md, results.json, report.html{''.join(', ' + f for f in folders)} to {out}/")
    return report


def view(sequence: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SEQUENCE")], every: int = 10,
         prediction: OrNone[Path] = None, mesh: Literal["auto", "gt", "fused", "none"] = "auto",
         screenshot: OrNone[Path] = None, overwrite: bool = False, size: tuple[int, int] = (1200, 800),
         points_per_frame: int = 4000, poses: Literal["as-stored", "row-major", "inverted"] = "as-stored",
         compare_poses: bool = False, voxel_mm: float = 1.0, frustum_mm: OrNone[float] = None,
         point_size: float = 3.0, min_points: int = MIN_POINTS):
    """Show a sequence in 3-D (camera path, frustums, back-projected depth, mesh) and print its frame-to-frame consistency.

    The consistency is the median distance (mm) from each shown frame's back-projected depth to the
    frame before it (nearest neighbour): a fraction of a mm when poses, camera and depth agree, millimetres
    when the poses are read wrongly (--compare-poses) or the intrinsics are wrong.

    Args:
        sequence: A sequence folder (C3VD layout: simlab output or real C3VD).
        every: Show every N-th frame.
        prediction: Also show this folder of predicted NNNN_depth.tiff (colonorm predict's output).
        mesh: Surface shown: auto (ground truth, else fused), gt, fused (TSDF of the shown frames) or none.
        screenshot: Write the picture to this PNG off-screen instead of opening a window (not inside a folder
            holding a manifest.jsonl: simlab and colonorm own those).
        overwrite: Replace an existing SCREENSHOT.
        size: Picture size (width height) in pixels.
        points_per_frame: About this many depth points per shown frame.
        poses: Read the poses as-stored, row-major (transposed) or inverted (to see what a wrong reading looks like).
        compare_poses: Also print the consistency under every pose reading.
        voxel_mm: Voxel size of the fused mesh.
        frustum_mm: Edge length of the frustums in mm (default: a quarter of the median distance to the points).
        point_size: Size of the depth points in pixels.
        min_points: Measure a frame pair only when both frames have at least this many depth points (else skip it).
    """
    from colonorm.view import run_view

    res = run_view(sequence, every, prediction, mesh, screenshot, overwrite, size, points_per_frame, poses, compare_poses,
                   voxel_mm, frustum_mm, point_size, min_points)
    if screenshot is not None:
        print(f"wrote {screenshot}")
    return res
