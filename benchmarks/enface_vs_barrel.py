"""En face vs down-the-barrel: the six rows of the paper's Table 1 on held-out simulated colons, over seeds.

One command, each stage resumable (rerunning, or ``--resume``, skips what is done), every training stage
repeated for each of ``--seeds`` seeds (initialisation, data order, augmentation):
  1. render the simulated set (``benchmarks/simset.py``): barrel, en face and transition sequences of
     several colons; the test colons' seeds are never used for training;
  2. train Monodepth2, NormDepth - L_norm and NormDepth self-supervised on the training sequences
     (``colonorm train-nd`` presets);
  3. train NR (three phases, ``colonorm train-nr``) supervised on the training sequences with the
     NormDepth init;
  4. predict the test sequences with every method: the three networks, ND init + 1xNR,
     ND init + 4xNR, flat init + 4xNR, and the ground-truth depth itself (the fusion floor);
  5. score them with ``colonorm evaluate`` (depth metrics with median scaling, fused meshes, Chamfer
     after Procrustes + scale), overall and per view type.
  6. for each of the paper's claims (NormDepth < Monodepth2, ...), overall and per view type: the mean
     paired difference in Abs Rel, a paired bootstrap 95 % interval over test frames and seeds, and a
     verdict: holds, reversed, or not resolved at this budget.
Depth is fused with the ground-truth poses for every method **(choice)**, so the Chamfer distance
measures depth, not pose drift. Writes OUT/enface_vs_barrel.{md,json} and the evaluation of seed k under
WORK/seed<k>/eval/ (meshes; figures for seed 0). The default size fits 2 CPU cores: one seed takes about
41 min in bfloat16 on a CPU with AVX-512 BF16 at 1 thread (Monodepth2 ~6, each NormDepth network ~13, NR
~6, scoring ~5; two seeds run side by side with ``--only-seeds k --threads 1``), about 70 min in float32 on
an AVX2-only CPU at 2 threads; ``--full`` is the size for a GPU. A run cut short continues where it stopped with the same command (add ``--resume``).

Seeds: ``Size.sim.seed_scheme`` (:data:`TABLE1_SEED_SCHEME`) pins seed scheme 1 (:mod:`colonorm.layout.seeds`) for
the renders of the set and every training: the committed numbers (and the networks the atlas reuses) were rendered and trained with it, and
an existing work folder resumes only with the scheme it began with. Scheme 2 would render other colons and
camera paths and draw other data orders, i.e. another experiment.

The report is rebuilt from committed numbers alone: every seed adds its rows to OUT/enface_vs_barrel_frames.json
(:func:`frame_records`: the Abs Rel of every test frame per method x seed x sequence, each sequence's Chamfer
distance, each evaluation's overall RMSE and Chamfer, the run's settings and seed 0's table), and the report
of a run is the one ``--report-from`` builds from that file (:func:`report_from_records`), so the two are the
same text and numbers. A seed whose rows the file holds is not run again, so seeds can be run on different days
and machines (``--only-seeds``, committing the file between); the report names each seed's machine, threads and
training precision. Each row carries the training budget (``nd_steps``), so files of several budgets can
be judged one budget at a time (``--budget``).

    python benchmarks/enface_vs_barrel.py --out benchmarks/results [--work out/enface_vs_barrel] [--seeds 3] [--full]
    python benchmarks/enface_vs_barrel.py --report-from benchmarks/results/enface_vs_barrel_frames.json [--out DIR]
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import machine  # noqa: E402
from simset import COMMITTED_SEED_SCHEME, SimSetConfig, build, holding  # noqa: E402

from colonorm.files import atomic_write_text, atomic_write_tiff  # noqa: E402
from colonorm.files.provenance import git_revision  # noqa: E402
from colonorm.data import open_sequence  # noqa: E402
from colonorm.data.folds import load_folds  # noqa: E402
from colonorm.data.regrid import View, ViewConfig  # noqa: E402
from colonorm.evaluate import EvalSettings, evaluate  # noqa: E402
from colonorm.layout import frame_name  # noqa: E402
from colonorm.metrics import ChamferConfig, paired_bootstrap  # noqa: E402  (paired_bootstrap: also imported from here)
from colonorm.models.refine import refine  # noqa: E402
from colonorm.train import load_checkpoint, preset_config, train_nd  # noqa: E402
from colonorm.train_nr import TrainNRConfig, fit_nr, load_refiner  # noqa: E402
from colonorm.data.dataset import TupleConfig  # noqa: E402

ND_PRESETS = ("monodepth2", "normdepth-no-lnorm", "normdepth")
ROWS = ("Monodepth2", "NormDepth - L_norm", "NormDepth", "ND init + 1xNR", "ND init + 4xNR", "flat init + 4xNR")


TABLE1_SEED_SCHEME = COMMITTED_SEED_SCHEME
"""The seed scheme of Table 1's renders and trainings (``Size.sim.seed_scheme``): 1, the committed results' scheme
(:data:`simset.COMMITTED_SEED_SCHEME`), see the module docstring."""


@dataclass(frozen=True)
class Size:
    """How big the experiment is."""

    sim: SimSetConfig = SimSetConfig(train_seeds=3, test_seeds=2, frames=24, width=160, height=128, spp=8,
                                     seed_scheme=TABLE1_SEED_SCHEME)
    """The simulated set (the networks see it at its render resolution); its ``seed_scheme`` is the trainings' too."""
    nd_steps: int = 500
    """Training steps of each NormDepth / Monodepth2 run (3 seeds x 500 steps: seeds matter more than steps
    for a verdict, since one seed's spread, ~0.01 Abs Rel, was larger than the differences)."""
    nr_steps: tuple[int, int, int] = (150, 75, 75)
    """Steps of the three NR phases."""
    batch_size: int = 4
    """Tuples per step."""
    lr: float = 2e-4
    """Learning rate of the self-supervised networks."""


SMALL = Size()
FULL = Size(sim=SimSetConfig(train_seeds=12, test_seeds=3, frames=80, width=320, height=256, spp=32, seed_scheme=TABLE1_SEED_SCHEME),
            nd_steps=20000, nr_steps=(4000, 2000, 2000), batch_size=8, lr=1e-4)


def nd_config(preset: str, data: Path, out: Path, size: Size, threads: int, seed: int):
    """Table 1's training config of ``preset`` (a ``colonorm train-nd`` preset) for one seed, into OUT (resuming a
    checkpoint there)."""
    return preset_config(preset, data=(data,), folds=data / "folds.json", out=out, width=size.sim.width,
                         height=size.sim.height, batch_size=size.batch_size, steps=size.nd_steps, lr=size.lr, num_workers=0,
                         val_every=max(size.nd_steps // 4, 1), val_tuples=16, checkpoint_every=100, threads=threads, seed=seed,
                         seed_scheme=size.sim.seed_scheme, resume=(out / "checkpoint.pt").is_file())


def nr_config(data: Path, out: Path, size: Size, normdepth: Path, seed: int, steps: tuple[int, int, int] | None = None):
    """Table 1's NR training config (three phases of ``size.nr_steps``, or ``steps``) on the NormDepth checkpoint
    ``normdepth``, into OUT (resuming)."""
    view = ViewConfig(resolution=(size.sim.width, size.sim.height))
    return TrainNRConfig(folds=data / "folds.json", data=(data,), out=out, tuples=TupleConfig(k=1, view=view),
                         steps=size.nr_steps if steps is None else steps, batch_size=size.batch_size,
                         init=f"normdepth:{normdepth}", checkpoint_every=50, seed=seed, seed_scheme=size.sim.seed_scheme, resume=True)


def train_all(work: Path, data: Path, size: Size, threads: int, seed: int,
              presets: tuple[str, ...] = ND_PRESETS) -> tuple[dict[str, Path], dict[str, float]]:
    """Train the networks of ``presets`` (the three of Table 1; "normdepth" among them) and NR on NormDepth for
    one seed under WORK/train (resuming); (checkpoints, seconds). A run that already reached its steps is read as
    it is, not resumed (so a finished run of an earlier version, whose config the resume guard may no longer
    match, is kept)."""
    if "normdepth" not in presets:
        raise ValueError(f"presets: NR refines NormDepth, so 'normdepth' must be one of them, got {list(presets)}")
    ckpts, secs = {}, {}
    for preset in presets:
        out = work / "train" / preset
        if (out / "checkpoint.pt").is_file() and load_checkpoint(out / "checkpoint.pt")[2] >= size.nd_steps:
            ckpts[preset], secs[preset] = out / "checkpoint.pt", 0.0
            continue
        t = time.perf_counter()
        train_nd(nd_config(preset, data, out, size, threads, seed))
        secs[preset] = time.perf_counter() - t
        print(f"seed {seed}, {preset}: trained in {secs[preset]:.0f} s", file=sys.stderr)
        ckpts[preset] = out / "checkpoint.pt"
    out = work / "train" / "nr"
    if (out / "model.pt").is_file():  # written once, when the last phase is done
        ckpts["nr"], secs["nr"] = out / "model.pt", 0.0
        return ckpts, secs
    t = time.perf_counter()
    fit_nr(nr_config(data, out, size, ckpts["normdepth"], seed))
    secs["nr"] = time.perf_counter() - t
    print(f"seed {seed}, NR: trained in {secs['nr']:.0f} s", file=sys.stderr)
    ckpts["nr"] = out / "model.pt"
    return ckpts, secs


@torch.no_grad()
def predict_all(work: Path, data: Path, ckpts: dict[str, Path], rows: tuple[str, ...] = (*ROWS, "ground truth")) -> dict[str, Path]:
    """The depth of every method of ``rows`` (default: all of Table 1's and the ground truth) for every test frame,
    as WORK/pred/<method>/<sequence>/NNNN_depth.tiff (float32); ``ckpts`` holds the networks they need."""
    if unknown := [r for r in rows if r not in (*ROWS, "ground truth")]:
        raise ValueError(f"rows: expected rows of {(*ROWS, 'ground truth')}, got {unknown}")
    folds = load_folds(data / "folds.json")
    tests = [s for f in range(folds.k) for s in folds.split(f, "test")]
    variants = {"ND init + 1xNR": ("normdepth", 1), "ND init + 4xNR": ("normdepth", 4), "flat init + 4xNR": (None, 4)}
    refined = [r for r in variants if r in rows]
    needed = {p for p, r in zip(ND_PRESETS, ROWS[:3]) if r in rows} | {variants[r][0] for r in refined if variants[r][0]}
    nets = {p: load_checkpoint(ckpts[p])[0] for p in ND_PRESETS if p in needed}
    refiner = load_refiner(ckpts["nr"]).eval() if refined else None
    cfg = refiner.cfg if refiner is not None else None
    dirs = {name: work / "pred" / name.replace(" ", "_").replace("+", "plus") for name in rows}
    for seq_name in tests:
        seq = open_sequence(data / seq_name)
        view = View(seq.camera, ViewConfig(resolution=(seq.camera.width, seq.camera.height)))
        K = torch.from_numpy(view.camera.K.astype(np.float32))[None]
        for d in dirs.values():
            (d / seq_name).mkdir(parents=True, exist_ok=True)
        for i in tqdm(range(len(seq)), desc=f"predict {seq_name}", file=sys.stderr):
            name = frame_name(i, "depth")
            if all((d / seq_name / name).is_file() for d in dirs.values()):
                continue
            frame = view.apply(seq.read_frame(i, gt=True))
            rgb = torch.from_numpy(np.ascontiguousarray(frame.rgb)).permute(2, 0, 1)[None]
            mask = torch.from_numpy(np.ascontiguousarray(frame.fov_mask))[None, None] if frame.fov_mask is not None else None
            out = {"ground truth": frame.depth_mm} if "ground truth" in rows else {}
            nd = {}
            for preset, row in zip(ND_PRESETS, ROWS[:3]):
                if preset not in nets:
                    continue
                depth, normals = nets[preset].predict_depth(rgb, K)
                nd[preset] = (depth[0], normals[0] if normals else None)
                if row in rows:
                    out[row] = depth[0][0, 0].numpy()
            for row in refined:
                init, n = variants[row]
                d0, n0 = nd[init] if init else (None, None)
                r = refine(rgb, K, refiner.normal_net, refiner.integrator, dataclasses.replace(cfg, iterations=n),
                           mask=mask, depth=d0, normals=n0)
                out[row] = r.depth[0, 0].numpy()
            for row, d in out.items():
                atomic_write_tiff(dirs[row] / seq_name / name, np.ascontiguousarray(d, dtype=np.float32))  # any unit
    return dirs


def copy_headline_pictures(figures: Path, out: Path) -> dict[str, str]:
    """The first depth/error figure of NormDepth per view type and the mesh pictures of NormDepth and of
    ground-truth fusion (coverage-coloured) on the barrel test colon, copied to OUT."""
    import shutil

    from colonorm.evaluate import folder_name

    picks = {}
    for preset in ("barrel", "enface"):
        found = sorted((figures / folder_name("NormDepth")).glob(f"{preset}_*_depth.png"))
        if found:
            picks[f"NormDepth depth and error, {preset}"] = found[len(found) // 2]
    for method in ("NormDepth", "ground truth"):
        found = sorted((figures / folder_name(method)).glob("barrel_*_mesh.png"))
        if found:
            picks[f"{method} fused mesh beside the coverage-coloured ground truth"] = found[0]
    copied = {}
    for k, src in picks.items():
        dst = out / ("enface_vs_barrel_" + src.parent.name + "_" + src.name)
        shutil.copyfile(src, dst)
        copied[k] = str(dst)
    return copied


# The paper's claims (its Table 1 on C3VD), each as "A has the lower Abs Rel than B".
CLAIMS = (
    ("NormDepth < Monodepth2", "NormDepth", "Monodepth2"),
    ("NormDepth < NormDepth - L_norm", "NormDepth", "NormDepth - L_norm"),
    ("ND + 1xNR < NormDepth", "ND init + 1xNR", "NormDepth"),
    ("ND + 1xNR < ND + 4xNR", "ND init + 1xNR", "ND init + 4xNR"),
    ("ND + 4xNR < flat + 4xNR", "ND init + 4xNR", "flat init + 4xNR"),
)
GROUPS = ("all", "barrel", "enface", "transition")
"""Frames the claims are judged on: all test frames; frames labelled barrel / en face (any sequence); the frames
of the transition sequences."""


def frame_scores(res: dict, method: str) -> list[tuple[str, int, str, float]]:
    """(sequence, frame, view type, Abs Rel) of every scored test frame of ``method`` in an evaluation result."""
    rows = []
    for seq, r in sorted(res["methods"][method]["sequences"].items()):
        for f in r["frames"]:
            d = f.get("depth") or {}
            if d.get("abs_rel") is not None and not f.get("failed"):
                rows.append((seq, int(f["frame"]), f.get("view_type", "unknown"), float(d["abs_rel"])))
    return rows


def in_group(group: str, seq: str, view_type: str) -> bool:
    return group == "all" or (group == "transition" and seq.startswith("transition")) or view_type == group


def verdict(ci: tuple[float, float]) -> str:
    return "holds" if ci[1] < 0 else "reversed" if ci[0] > 0 else "not resolved at this budget"


def judge_claims(results: list[dict], n_boot: int, seed: int = 0, claims: tuple = CLAIMS) -> list[dict]:
    """Every claim of ``claims`` (default: Table 1's) in every group: mean paired difference (A - B, Abs Rel), its
    bootstrap intervals and verdicts. Frames that either method failed (no usable prediction) are left out of the
    pair and counted."""
    rng = np.random.default_rng(seed)
    out = []
    for name, a, b in claims:
        for group in GROUPS:
            diffs, keys = [], None
            for res in results:
                sa = {(q, f): x for q, f, v, x in frame_scores(res, a) if in_group(group, q, v)}
                sb = {(q, f): x for q, f, v, x in frame_scores(res, b) if in_group(group, q, v)}
                common = set(sa) & set(sb)
                keys = sorted(common) if keys is None else [k for k in keys if k in common]
                diffs.append({k: sa[k] - sb[k] for k in common})
            if not keys:
                continue
            diff = np.array([[d[k] for k in keys] for d in diffs])
            ci_frames, ci_seqs = paired_bootstrap(diff, np.array([k[0] for k in keys]), n_boot, rng)
            per_seed = diff.mean(1)
            out.append({"claim": name, "a": a, "b": b, "group": group, "frames": len(keys), "sequences": len({k[0] for k in keys}),
                        "seeds": diff.shape[0], "mean_diff": float(diff.mean()), "ci95_frames": list(ci_frames),
                        "ci95_sequences": list(ci_seqs), "verdict": verdict(ci_frames), "verdict_sequences": verdict(ci_seqs),
                        "per_seed_diff": per_seed.tolist(), "seeds_agreeing": int((per_seed < 0).sum())})
    return out


def failed_frames(res: dict, method: str) -> int:
    """Test frames of ``method`` without a usable prediction."""
    return sum(bool(f.get("failed")) for r in res["methods"][method]["sequences"].values() for f in r["frames"])


def summarise(results: list[dict], names: tuple[str, ...]) -> dict:
    """Per method: mean and standard deviation over seeds of each seed's mean Abs Rel (all frames, per group),
    RMSE and Chamfer."""
    table = {}
    for m in names:
        row = {}
        for group in GROUPS:
            per_seed = []
            for res in results:
                v = [x for q, f, vt, x in frame_scores(res, m) if in_group(group, q, vt)]
                if v:
                    per_seed.append(float(np.mean(v)))
            row[f"abs_rel_{group}"] = per_seed
        row["rmse_mm"] = [res["methods"][m]["overall"]["depth"]["rmse_mm"]["mean"] for res in results]
        row["failed_frames"] = [failed_frames(res, m) for res in results]
        row["chamfer_mm"] = [res["methods"][m]["overall"]["chamfer_mm"]["mean"] for res in results]
        table[m] = row
    return table


def fmt(values: list, digits: int = 3) -> str:
    v = [x for x in values if x is not None]
    if not v:
        return "-"
    return f"{np.mean(v):.{digits}f} +- {np.std(v, ddof=1):.{digits}f}" if len(v) > 1 else f"{v[0]:.{digits}f}"


FRAMES_FORMAT = "enface-vs-barrel-frames"
FRAME_COLUMNS = ("budget", "method", "seed", "sequence", "frame", "view_type", "abs_rel", "failed")
"""Columns of a per-frame record (``abs_rel`` None for a failed frame; frames without usable ground truth are left out)."""


def frame_records(results: list[dict], names: tuple[str, ...], budget: int, info: dict, table1_seed0: str,
                  seeds: list[int] | None = None) -> dict:
    """The compact, committed form of a run: every scored or failed test frame of every method in every seed's
    evaluation (``results[i]`` is seed ``seeds[i]``'s; default seed i), each sequence's Chamfer distance, each
    evaluation's overall RMSE and Chamfer (the table's columns), the run's ``info`` and seed 0's table1.md. JSON-able."""
    rows, sequences, overall = [], [], []
    seeds = list(range(len(results))) if seeds is None else list(seeds)
    if len(seeds) != len(results):
        raise ValueError(f"seeds: expected one seed index per result, got {seeds} for {len(results)} results")
    for k, res in zip(seeds, results):
        for m in names:
            meth = res["methods"][m]
            for seq, r in sorted(meth["sequences"].items()):
                for f in r["frames"]:
                    d = f.get("depth") or {}
                    if f.get("failed") or d.get("abs_rel") is not None:
                        rows.append([budget, m, k, seq, int(f["frame"]), f.get("view_type", "unknown"),
                                     None if f.get("failed") else float(d["abs_rel"]), bool(f.get("failed"))])
                sequences.append([budget, m, k, seq, r.get("fold"), r.get("chamfer_mm")])
            overall.append([budget, m, k, meth["overall"]["depth"]["rmse_mm"]["mean"], meth["overall"]["chamfer_mm"]["mean"]])
    return {"format": FRAMES_FORMAT, "version": 1, "methods": list(names), "seeds": len(set(seeds)), "columns": list(FRAME_COLUMNS),
            "frames": rows, "sequence_columns": ["budget", "method", "seed", "sequence", "fold", "chamfer_mm"], "sequences": sequences,
            "overall_columns": ["budget", "method", "seed", "rmse_mm", "chamfer_mm"], "overall": overall,
            "info": info, "table1_seed0": table1_seed0}


def read_frame_records(path: Path) -> dict:
    """A file of :func:`frame_records`, checked (one line naming the file and the field when it is not one)."""
    try:
        rec = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable JSON file ({e})") from None
    if not isinstance(rec, dict) or rec.get("format") != FRAMES_FORMAT or rec.get("version") != 1:
        raise ValueError(f"{path}: format: expected {FRAMES_FORMAT!r} version 1 (written by enface_vs_barrel.py)")
    for key in ("methods", "frames", "sequences", "overall", "info", "table1_seed0"):
        if key not in rec:
            raise ValueError(f"{path}: {key}: missing")
    if rec.get("columns") != list(FRAME_COLUMNS):
        raise ValueError(f"{path}: columns: expected {list(FRAME_COLUMNS)}, got {rec.get('columns')}")
    if any(not isinstance(r, list) or len(r) != len(FRAME_COLUMNS) for r in rec["frames"]):
        raise ValueError(f"{path}: frames: expected rows of {len(FRAME_COLUMNS)} values")
    return rec


def budgets(records: dict) -> list[int]:
    """The training budgets (ND steps) a file of :func:`frame_records` holds."""
    return sorted({r[0] for r in records["frames"]})


def seeds_in(records: dict) -> list[int]:
    """The seeds whose rows a file of :func:`frame_records` holds."""
    return sorted({int(r[2]) for r in records["frames"]} | {int(r[2]) for r in records["overall"]})


def write_frame_records(path: Path, records: dict) -> dict:
    """``records`` to ``path``, one frame per line; the records as read back."""
    head = json.dumps({k: v for k, v in records.items() if k != "frames"}, separators=(",", ":"), default=str)
    text = head[:-1] + ',"frames":[\n' + ",\n".join(json.dumps(r, separators=(",", ":")) for r in records["frames"]) + "\n]}\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, text)
    return json.loads(text)


SEED_KEYED_INFO = ("runs", "checkpoints", "seconds", "same_as_table1")
"""Keys of a file's ``info`` that hold one entry per seed (str(seed) -> value), merged seed by seed (as are
``times.train_s`` and ``times.evaluate_s``)."""


def same_experiment(path: Path, old: dict, new: dict) -> None:
    """Refuse to merge ``new`` rows into the file ``path`` (holding ``old``) when they are of another experiment."""
    for field, a, b in (("methods", old["methods"], new["methods"]), ("info.size", old["info"].get("size"), new["info"].get("size")),
                        ("info.full", old["info"].get("full"), new["info"].get("full")),
                        *((("info.bootstrap", old["info"].get("bootstrap"), new["info"]["bootstrap"]),) if "bootstrap" in new["info"] else ())):
        if json.dumps(a, sort_keys=True, default=str) != json.dumps(b, sort_keys=True, default=str):
            raise ValueError(f"{path}: {field}: the file holds another experiment ({a} here, {b} in this run); "
                             "choose another --out or move the file")


def merge_frame_records(path: Path, records: dict) -> dict:
    """Add the rows of ``records`` (one or more seeds' :func:`frame_records`) to the per-frame file ``path``, replacing
    the rows of those seeds and creating the file when absent; returns the merged records as read back. This is how
    seeds run in several processes, or on several machines with the file committed between, make one file. Locked
    (``flock`` on the folder) for the read-modify-write, so processes of several seeds can share it; a file of
    another experiment (:func:`same_experiment`) is refused, not replaced."""
    with holding(path.parent):
        if not path.is_file():
            return write_frame_records(path, records)
        old = read_frame_records(path)
        same_experiment(path, old, records)
        new_seeds = set(seeds_in(records))
        merged = {**old, **{k: v for k, v in records.items() if k not in ("frames", "sequences", "overall", "info", "table1_seed0")}}
        for key in ("frames", "sequences", "overall"):
            merged[key] = [r for r in old[key] if int(r[2]) not in new_seeds] + records[key]
        info = {**old["info"], **records["info"]}
        for key in SEED_KEYED_INFO:
            if key in old["info"] or key in records["info"]:
                info[key] = {**old["info"].get(key, {}), **records["info"].get(key, {})}
        old_t, new_t = old["info"].get("times", {}), records["info"].get("times", {})
        info["times"] = {**old_t, **new_t, **{k: {**old_t.get(k, {}), **new_t.get(k, {})} for k in ("train_s", "evaluate_s")}}
        if 0 not in new_seeds:  # seed 0's pictures and table stay those of the run that scored seed 0
            info["pictures"] = old["info"].get("pictures", {})
        merged["info"] = info
        merged["table1_seed0"] = records["table1_seed0"] if 0 in new_seeds else old["table1_seed0"]
        merged["seeds"] = len(seeds_in(merged))
        return write_frame_records(path, merged)


def missing_seeds(path: Path, seeds: int) -> list[int]:
    """The seeds of 0..``seeds``-1 the per-frame file ``path`` does not hold yet, said on stderr when there are any
    (a run of some seeds writes no report until the others are in)."""
    present = seeds_in(read_frame_records(path)) if path.is_file() else []
    missing = [k for k in range(seeds) if k not in present]
    if missing:
        print(f"{path} holds seeds {present}; the report is written once seeds {missing} are scored too "
              f"(--only-seeds {' '.join(map(str, missing))}, here or on another machine with the file)", file=sys.stderr)
    return missing


def results_from_records(records: dict, budget: int | None = None) -> list[dict]:
    """Per seed, the part of an evaluation result that :func:`judge_claims` and :func:`summarise` read, rebuilt from
    :func:`frame_records` (``budget``: that budget's rows; None: the file's only budget)."""
    have = budgets(records)
    if budget is None:
        if len(have) != 1:
            raise ValueError(f"budget: the file holds budgets {have}; name one")
        budget = have[0]
    elif budget not in have:
        raise ValueError(f"budget: {budget} is not in the file (it holds {have})")
    present = seeds_in(records)
    if present != list(range(len(present))):
        want = list(range(max(present) + 1))
        raise ValueError(f"seeds: the file holds seeds {present}; a report needs seeds {want[0]}..{want[-1]}: run the "
                         f"missing ones with --only-seeds {' '.join(str(k) for k in want if k not in present)}")
    results = [{"methods": {m: {"sequences": {}, "overall": {}} for m in records["methods"]}} for _ in present]
    for b, m, k, seq, fold, ch in records["sequences"]:
        if b == budget:
            results[k]["methods"][m]["sequences"][seq] = {"fold": fold, "chamfer_mm": ch, "frames": []}
    for b, m, k, seq, frame, vt, x, failed in records["frames"]:
        if b == budget:
            results[k]["methods"][m]["sequences"][seq]["frames"].append(
                {"frame": frame, "view_type": vt, "depth": None if failed else {"abs_rel": x}, "failed": failed})
    for b, m, k, rmse, ch in records["overall"]:
        if b == budget:
            results[k]["methods"][m]["overall"] = {"depth": {"rmse_mm": {"mean": rmse}}, "chamfer_mm": {"mean": ch}}
    return results


def report_from_records(records: dict, out: Path, bootstrap: int | None = None, budget: int | None = None) -> tuple[dict, str]:
    """The whole report (the JSON of OUT/enface_vs_barrel.json and the Markdown) from :func:`frame_records` alone:
    the table, every claim's intervals and verdicts (``bootstrap`` replicates; None: the run's own count)."""
    info = records["info"]
    n_boot = info["bootstrap"] if bootstrap is None else bootstrap
    results = results_from_records(records, budget)
    names = tuple(records["methods"])
    claims = judge_claims(results, n_boot)
    table = summarise(results, names)
    pictures = info.get("pictures", {})
    # the command line in the report is the run's (its --out), wherever the report is rebuilt
    md = report(Path(info.get("out", out)), {**info, "bootstrap": n_boot}, table, claims, pictures, records["table1_seed0"])
    return {**info, "bootstrap": n_boot, "table": table, "claims": claims}, md


def write_report(out: Path, records: dict, bootstrap: int | None = None, budget: int | None = None) -> str:
    """OUT/enface_vs_barrel.{json,md} from :func:`frame_records`; returns the Markdown."""
    data, md = report_from_records(records, out, bootstrap, budget)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "enface_vs_barrel.json", json.dumps(data, indent=2, default=str))
    atomic_write_text(out / "enface_vs_barrel.md", md + "\n")
    return md


FRAMES_FILE = "enface_vs_barrel_frames.json"


def finish(out: Path, results: list[dict], names: tuple[str, ...], budget: int, info: dict, table1_seed0: str,
           seeds: list[int] | None = None) -> str | None:
    """Seeds' last stage: their rows added to OUT/enface_vs_barrel_frames.json (:func:`frame_records`,
    :func:`merge_frame_records`); once the file holds every seed of ``info["seeds"]``, the report built from its content
    as read back (so ``--report-from`` rebuilds it exactly), whose Markdown is returned (None before)."""
    records = frame_records(results, names, budget, json.loads(json.dumps(info, default=str)), table1_seed0, seeds)
    merged = merge_frame_records(out / FRAMES_FILE, records)
    if seeds_in(merged) != list(range(int(info["seeds"]))):
        return None
    return write_report(out, merged)


def main(out: Path = Path("benchmarks/results"), work: Path = Path("out/enface_vs_barrel"), full: bool = False,
         size: Size = SMALL, seeds: int = 3, threads: int = 2, bootstrap: int = 5000, resume: bool = True,
         only_seeds: tuple[int, ...] = (), report_from: Path | None = None, budget: int | None = None) -> None:
    """Render, train every seed, predict and evaluate; write OUT/enface_vs_barrel.{md,json} and OUT/enface_vs_barrel_frames.json.

    Args:
        out: Folder for the report.
        work: Folder for the data, checkpoints, predictions and evaluations (resumable).
        full: The GPU size (more colons, longer sequences, 320x256, full training); replaces --size.
        size: The experiment's size (the default fits 2 CPU cores).
        seeds: Training seeds per row (0, 1, ...).
        threads: torch CPU threads.
        bootstrap: Bootstrap replicates of each interval.
        resume: Continue what WORK and OUT hold (every stage skips what is complete; a seed whose scores are in
            OUT/enface_vs_barrel_frames.json is not run again); --no-resume refuses a WORK or OUT that holds runs.
        only_seeds: Train, predict and evaluate only these seeds: each adds its scores to OUT/enface_vs_barrel_frames.json,
            so one process per seed runs seeds in parallel (each with --threads 1), or one machine after another with
            the file committed between; the run that completes the seeds writes the report.
        report_from: Rebuild the report from this per-frame file (OUT/enface_vs_barrel_frames.json of a run) alone, into OUT.
        budget: With --report-from, the training budget (ND steps) to report when the file holds several.
    """
    if report_from is not None:
        md = write_report(out, read_frame_records(report_from), None, budget)
        print(md)
        return
    if seeds < 1:
        raise ValueError(f"seeds: expected >= 1, got {seeds}")
    if any(k < 0 or k >= seeds for k in only_seeds):
        raise ValueError(f"only_seeds: expected seeds in 0..{seeds - 1}, got {list(only_seeds)}")
    if not resume and ((work / "seed0").exists() or (out / FRAMES_FILE).exists()):
        raise ValueError(f"{work} or {out / FRAMES_FILE}: holds earlier runs; pass --resume to continue them or choose "
                         "another --work and --out")
    size = FULL if full else size
    frames_file = out / FRAMES_FILE
    done = []
    if frames_file.is_file():  # seeds scored earlier, perhaps on another machine (the file is committed)
        earlier = read_frame_records(frames_file)
        same_experiment(frames_file, earlier, {"methods": [*ROWS, "ground truth"],
                                               "info": {"size": dataclasses.asdict(size), "full": full, "bootstrap": bootstrap}})
        done = seeds_in(earlier)
        if extra := [k for k in done if k >= seeds]:
            raise ValueError(f"seeds: {frames_file} holds seeds {done}, more than --seeds {seeds} ({extra}); pass --seeds "
                             f"{max(done) + 1} or choose another --out")
    todo = [k for k in (sorted(set(only_seeds)) or range(seeds)) if k not in done]
    for k in sorted(set(only_seeds) or range(seeds)):
        if k in done:
            print(f"seed {k}: its scores are in {frames_file} (kept; move the file to score it again)", file=sys.stderr)
    torch.set_num_threads(threads)
    revision = git_revision()  # the code this process runs, read before it runs for hours
    t0 = time.perf_counter()
    data = work / "data"
    sim_info = build(data, size.sim, progress=True) if todo else None
    render_s = time.perf_counter() - t0
    names = (*ROWS, "ground truth")
    # sparser surface samples than the library's defaults: the poorly trained small-size networks fuse large,
    # noisy surfaces whose nearest-neighbour queries dominate otherwise (the floor moves by < 0.05 mm)
    chamfer = ChamferConfig() if full else ChamferConfig(gt_points=30_000, density_per_mm2=4.0, max_target_points=300_000)
    md = None
    for k in todo:
        run = work / f"seed{k}"
        t1 = time.perf_counter()
        ckpts, secs = train_all(run, data, size, threads, seed=k)
        dirs = predict_all(run, data, ckpts)
        t2 = time.perf_counter()
        res = evaluate(data, data / "folds.json", tuple(dirs[n] for n in names), run / "eval", names=names,
                       settings=EvalSettings(chamfer=chamfer), poses="ground-truth", figures=(k == 0), progress=True)
        evaluate_s = time.perf_counter() - t2
        pictures = copy_headline_pictures(run / "eval" / "figures", out) if k == 0 else {}
        info = {"size": dataclasses.asdict(size), "full": full, "seeds": seeds, "threads": threads, "bootstrap": bootstrap,
                "simset": sim_info, "machine": {**machine.describe(), "cuda": torch.cuda.is_available()},
                "times": {"train_s": {str(k): secs}, "evaluate_s": {str(k): evaluate_s}, "render_s": render_s,
                          "total_s": time.perf_counter() - t0},
                "runs": {str(k): {"machine": {**machine.describe(), "cuda": torch.cuda.is_available()}, "threads": threads,
                                  "precision": training_precision(run), "git": revision,
                                  "minutes": (time.perf_counter() - t1) / 60}},
                "checkpoints": {str(k): {n: str(v) for n, v in ckpts.items()}}, "pictures": pictures, "out": str(out)}
        table1_seed0 = (run / "eval" / "table1.md").read_text() if k == 0 else ""
        md = finish(out, [res], names, size.nd_steps, info, table1_seed0, seeds=[k])
        print(f"seed {k}: scores added to {frames_file}", file=sys.stderr)
    if missing_seeds(frames_file, seeds):
        return
    if md is None:  # every seed was scored earlier: the report from the file
        md = write_report(out, read_frame_records(frames_file))
    print(md)


def training_precision(run: Path) -> dict[str, str]:
    """``{network: its precision}`` of one seed's trainings (RUN/train/<network>/config.json, as each recorded it:
    bfloat16 autocast on a CPU with bfloat16 units, float32 elsewhere or with --no-amp): the same experiment in
    another precision is another set of networks, so the report names it."""
    found = {}
    for cfg in sorted((run / "train").glob("*/config.json")):
        prec = json.loads(cfg.read_text()).get("precision") or {}
        found[cfg.parent.name] = prec.get("networks", "not recorded")
    return found


def precision_line(precision: dict[str, str] | None) -> str:
    """``networks trained in bfloat16`` (or each precision with its runs) for the report; older files record none."""
    if not precision:
        return "training precision not recorded"
    kinds = sorted(set(precision.values()))
    if len(kinds) == 1:
        return f"networks trained in {kinds[0]}"
    return "networks trained in " + "; ".join(f"{p} ({', '.join(r for r, q in precision.items() if q == p)})" for p in kinds)


def runs_line(info: dict) -> str:
    """Where each seed ran: its machine, threads and training precision (one line when every seed shares them)."""
    runs = info.get("runs") or {"all": {"machine": info["machine"], "threads": info["threads"], "precision": info.get("precision")}}
    texts: dict[str, list[str]] = {}
    for k, r in sorted(runs.items()):
        m = r["machine"]
        texts.setdefault(f"{machine_line(m)}, {m['platform']}, CUDA {m['cuda']}, torch {r['threads']} threads; "
                         f"{precision_line(r.get('precision'))}", []).append(k)
    if len(texts) == 1:
        return "Machine: " + next(iter(texts))
    return "Machines: " + "; ".join(f"seed {', '.join(ks)}: {text}" for text, ks in texts.items())


def machine_line(m: dict) -> str:
    """The CPU model and vector units (:func:`machine.one_line`); older files name the CPU count only."""
    return machine.one_line(m) if "model" in m else f"{m['cpu_count']} CPUs"


def report(out: Path, info: dict, table: dict, claims: list[dict], pictures: dict, table1_seed0: str) -> str:
    """The Markdown report."""
    size = info["size"]
    t = info["times"]
    train_min = sum(sum(v.values()) for v in t["train_s"].values()) / 60
    score_min = sum(t.get("evaluate_s", {}).values()) / 60
    md = ["# En face vs down-the-barrel (simulated, held-out colons)", "",
          f"Command: `python benchmarks/enface_vs_barrel.py --out {out} --seeds {info['seeds']}{' --full' if info['full'] else ''}`. "
          f"{runs_line(info)}. Training {train_min:.1f} min and scoring {score_min:.1f} min over all seeds, counted when "
          "they ran (a stage found done counts 0).", "",
          f"Data: {len(info['simset']['train'])} training and {len(info['simset']['test'])} test sequences "
          f"({size['sim']['frames']} frames, {size['sim']['width']}x{size['sim']['height']}, {size['sim']['spp']} spp; test colons "
          f"never seen in training). NormDepth / Monodepth2: {size['nd_steps']} steps, batch {size['batch_size']}, lr {size['lr']}, "
          f"ResNet-18 from scratch, presets as defined in colonorm.train.PRESET_DEFAULTS (Monodepth2's objective exactly). NR: phases "
          f"{list(size['nr_steps'])} steps, ND init. {info['seeds']} seeds per row (initialisation, data order, augmentation; NR of "
          "seed k refines NormDepth of seed k). Every method's depth is fused with the ground-truth poses.", "",
          "## Table 1: mean +- standard deviation over seeds", "",
          "| Method | Abs Rel (all) | Abs Rel barrel frames | Abs Rel en face frames | Abs Rel transition seqs | RMSE mm | Chamfer mm | failed frames |",
          "|---|---|---|---|---|---|---|---|"]
    for m, r in table.items():
        md.append(f"| {m} | {fmt(r['abs_rel_all'])} | {fmt(r['abs_rel_barrel'])} | {fmt(r['abs_rel_enface'])} | "
                  f"{fmt(r['abs_rel_transition'])} | {fmt(r['rmse_mm'], 2)} | {fmt(r['chamfer_mm'], 2)} | {sum(r['failed_frames'])} |")
    md += ["", "## The paper's claims", "",
           f"Difference A - B in Abs Rel, the mean over test frames and seeds (paired: the same frames, the same seed "
           f"index). Two 95 % intervals of a paired bootstrap ({info['bootstrap']} replicates), both resampling the seeds: "
           "crossed with the frames (as if frames were independent), and crossed with whole test sequences (frames of one "
           "sequence are correlated: the honest interval for a claim about colons, wide with few sequences, and no more than "
           "a range of two values with two). Verdict: "
           "*holds* when the interval lies below 0, *reversed* when above, otherwise *not resolved at this budget*. Seeds "
           "agreeing: how many seeds' own mean difference is below 0. With 3 seeds, resampling seeds understates their "
           "spread (by a factor (S - 1) / S in variance).", "",
           "| claim | frames (sequences) | A - B | 95 % over frames | verdict | 95 % over sequences | verdict | seeds agreeing |",
           "|---|---|---|---|---|---|---|---|"]
    for c in claims:
        f, q = c["ci95_frames"], c["ci95_sequences"]
        md.append(f"| {c['claim']}, {c['group']} | {c['frames']} ({c['sequences']}) | {c['mean_diff']:+.4f} | "
                  f"[{f[0]:+.4f}, {f[1]:+.4f}] | {c['verdict']} | [{q[0]:+.4f}, {q[1]:+.4f}] | {c['verdict_sequences']} | "
                  f"{c['seeds_agreeing']} / {c['seeds']} |")
    md += ["", "## Seed 0 in full", ""] + [f"![{k}]({Path(v).name})" for k, v in pictures.items()]
    md += ["", table1_seed0]
    return "\n".join(md)


if __name__ == "__main__":
    tyro.cli(main)
