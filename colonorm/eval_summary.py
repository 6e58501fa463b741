"""The evaluation's aggregation and report: per-sequence results -> summaries over folds, view types
and sequences (:func:`summaries`), and the results as Markdown (:func:`markdown`, the paper's Table 1
and its breakdowns). Pure Python over :mod:`colonorm.metrics`' summaries; no file is read or written."""

from __future__ import annotations

import json
import math

from colonorm.metrics import DEPTH_METRICS, STATUS_NAMES, Summary, aggregate, summarize
from colonorm.configs import EvaluationError  # noqa: F401  (defined there, torch-free)


_TABLE_NAMES = {"abs_rel": "Abs Rel", "sq_rel": "Sq Rel", "rmse_mm": "RMSE (mm)", "log_rmse": "log RMSE"}


def _fmt(s: Summary | dict | None, digits: int = 3, std: bool = False) -> str:
    if s is None:
        return "-"
    d = s.to_dict() if isinstance(s, Summary) else s
    if d.get("n", 0) == 0 or d.get("mean") is None or not math.isfinite(d["mean"]):
        return "-"
    if std and d.get("n") == 1:  # a spread over one value says nothing: name the count instead
        return f"{d['mean']:.{digits}f} (n = 1)"
    return f"{d['mean']:.{digits}f}" + (f" +- {d['std']:.{digits}f}" if std and d.get("std") is not None else "")


POSE_NAMES = {"ground-truth": "ground-truth poses", "predicted": "predicted poses"}
"""How the table's Chamfer column names the pose source of the fusion (results.json ``poses``)."""


def _table(rows: list[tuple[str, dict, dict | None, int]], chamfer_digits: int = 3, poses: str | None = None) -> list[str]:
    """Markdown rows ``(method, depth summaries, Chamfer summary, failed frames)``; ``poses``: the fusion's pose
    source, named in the Chamfer column's head (None, a report older than the setting: not named)."""
    chamfer = "Chamfer (mm)" if poses is None else f"Chamfer (mm, {POSE_NAMES.get(poses, poses)})"
    head = "| Method | " + " | ".join(_TABLE_NAMES.values()) + f" | {chamfer} | failed frames |"
    lines = [head, "|" + "---|" * (len(_TABLE_NAMES) + 3)]
    for name, depth, ch, failed in rows:
        lines.append(f"| {name} | " + " | ".join(_fmt(depth.get(k)) for k in _TABLE_NAMES) + f" | {_fmt(ch, chamfer_digits, True)} | "
                     + (f"**{failed}**" if failed else "0") + " |")
    return lines


def _fold_means(records: list[dict]) -> dict:
    """Mean over folds of the per-fold frame means (std over folds)."""
    per_fold = aggregate(records, by="fold")
    return {k: summarize(per_fold[f][k].mean for f in per_fold) for k in DEPTH_METRICS}, per_fold


def summaries(per_seq: dict) -> dict:
    records = []
    failed: dict[str, int] = {}
    failed_fold: dict[int, int] = {}
    for s, r in per_seq.items():
        for f in r["frames"]:
            if f["depth"] is not None:
                records.append({"sequence": s, "fold": r["fold"], "view_type": f["view_type"], "depth": f["depth"]})
            elif f.get("failed"):
                failed[f["view_type"]] = failed.get(f["view_type"], 0) + 1
                failed_fold[r["fold"]] = failed_fold.get(r["fold"], 0) + 1
    if not records:
        raise EvaluationError("no frame with valid ground truth in any test sequence")
    overall, per_fold = _fold_means(records)
    by_view = aggregate(records, by="view_type")
    by_seq = aggregate(records, by="sequence")
    ch = {s: r.get("chamfer_mm") for s, r in per_seq.items()}
    chamfer = summarize(ch.values())
    ch_view = {}
    for vt in by_view:
        pure = [c for s, c in ch.items() if c is not None and {f["view_type"] for f in per_seq[s]["frames"]} == {vt}]
        ch_view[vt] = summarize(pure)
    ch_fold = {}
    for f in per_fold:
        ch_fold[f] = summarize(c for s, c in ch.items() if per_seq[s]["fold"] == f)
    pose = {k: summarize(r["pose"][k] for r in per_seq.values() if "pose" in r)
            for k in ("ate_rmse_mm", "rpe_trans_rmse_mm", "rpe_rot_rmse_rad")}
    cov = {k: summarize(r["coverage"][k] for r in per_seq.values() if r.get("coverage"))
           for k in ("hole_recall", "hole_precision", "seen_covered_fraction")}
    sym = summarize(r["chamfer"]["distance"]["symmetric_mm"] for r in per_seq.values() if "chamfer" in r)

    def d(x):
        return {k: v.to_dict() for k, v in x.items()}

    return {
        "overall": {"depth": d(overall), "chamfer_mm": chamfer.to_dict(), "symmetric_chamfer_mm": sym.to_dict(),
                    "pose": d(pose), "coverage": d(cov), "frames": len(records), "failed_frames": sum(failed.values())},
        "by_fold": {str(f): {"depth": d(per_fold[f]), "chamfer_mm": ch_fold[f].to_dict(), "failed_frames": failed_fold.get(f, 0)}
                    for f in per_fold},
        "by_view_type": {vt: {"depth": d(by_view[vt]), "chamfer_mm": ch_view[vt].to_dict(),
                              "frames": by_view[vt]["abs_rel"].n, "failed_frames": failed.get(vt, 0)} for vt in by_view},
        "by_sequence": {s: {"depth": d(by_seq[s]), "chamfer_mm": ch[s]} for s in by_seq},
    }


def _scored_on(report: dict) -> str:
    """The sentence saying which pixels were scored (``settings.score_on``; none before the setting existed)."""
    score_on = report.get("provenance", {}).get("settings", {}).get("score_on")
    if score_on == "tissue":
        return " Scored on tissue pixels only (the object-id mask; fluid and bubbles left out)."
    return " Scored on all pixels." if score_on == "all" else ""


def markdown(report: dict) -> list[str]:
    """The Markdown report (Table 1, by view type, per fold, poses, coverage, provenance)."""
    methods = report["methods"]
    k = report["folds"]["k"]
    n_seq = sum(len(t) for t in report["folds"]["test"])
    md = [f"# Table 1: depth and reconstruction ({k} fold{'s' if k != 1 else ''}, {n_seq} test sequence{'s' if n_seq != 1 else ''})", "",
          "Depth: per-image median scaling, valid ground truth in (0, 100) mm; mean over folds of the per-fold frame means. "
          "Chamfer: ground truth -> reconstruction after Procrustes (camera points) and a 1-D scale search, mm, "
          "mean +- std over test sequences" + ("." if report.get("poses") is None else
                                                f"; every row fused through the {POSE_NAMES.get(report['poses'], report['poses'])}.")
          + _scored_on(report), ""]
    poses = report.get("poses")
    md += _table([(m, v["overall"]["depth"], v["overall"]["chamfer_mm"], v["overall"].get("failed_frames", 0))
                  for m, v in methods.items()], poses=poses)
    for m, v in methods.items():
        nf = v["overall"].get("failed_frames", 0)
        if nf:
            md += ["", f"**{m}: {nf} of {nf + v['overall']['frames']} frames FAILED** (usable ground truth, no usable prediction, "
                   "e.g. all-zero depth); they are not in its depth means above, which therefore flatter it. See the per-sequence notes."]
    vts = sorted({vt for v in methods.values() for vt in v["by_view_type"]})
    if vts:
        md += ["", "## By view type", "", "Depth pools the frames of each type; Chamfer uses sequences made only of that type.", ""]
        for vt in vts:
            n = max((v["by_view_type"].get(vt, {}).get("frames", 0) for v in methods.values()), default=0)
            md += [f"### {vt} ({n} frames)", ""]
            md += _table([(m, v["by_view_type"].get(vt, {}).get("depth", {}), v["by_view_type"].get(vt, {}).get("chamfer_mm"),
                           v["by_view_type"].get(vt, {}).get("failed_frames", 0)) for m, v in methods.items()], poses=poses)
            md.append("")
    if k > 1:
        md += ["## Per fold", ""]
        for f in range(k):
            md += [f"### fold {f}: {', '.join(report['folds']['test'][f])}", ""]
            md += _table([(m, v["by_fold"].get(str(f), {}).get("depth", {}), v["by_fold"].get(str(f), {}).get("chamfer_mm"),
                           v["by_fold"].get(str(f), {}).get("failed_frames", 0))
                          for m, v in methods.items()], poses=poses)
            md.append("")
    ch_head = "Chamfer (mm)" if poses is None else f"Chamfer (mm, {POSE_NAMES.get(poses, poses)})"
    md += ["## Per sequence", "", f"| Method | Sequence | Abs Rel | RMSE (mm) | {ch_head} | symmetric (mm) | F@2mm | hole recall | hole precision | notes |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for m, v in methods.items():
        for s, r in v["sequences"].items():
            ch = r.get("chamfer", {}).get("distance", {})
            cov = r.get("coverage") or {}
            f2 = ch.get("fscore", {}).get("2")

            def num(x, dig=3):
                return "-" if x is None else f"{x:.{dig}f}"

            md.append(f"| {m} | {s} | {num(r['depth']['abs_rel']['mean'])} | {num(r['depth']['rmse_mm']['mean'], 2)} | "
                      f"{num(r.get('chamfer_mm'))} | {num(ch.get('symmetric_mm'))} | {num(f2)} | {num(cov.get('hole_recall'))} | "
                      f"{num(cov.get('hole_precision'))} | {'; '.join(r['notes'][:2]).replace('|', '/')} |")
    if any(v["overall"]["pose"]["ate_rmse_mm"]["n"] for v in methods.values()):
        md += ["", "## Poses (methods with pose.txt)", "", "| Method | ATE RMSE (mm) | RPE trans RMSE (mm) | RPE rot RMSE (deg) |", "|---|---|---|---|"]
        for m, v in methods.items():
            p = v["overall"]["pose"]
            rot = p["rpe_rot_rmse_rad"]
            rot_deg = {**rot, "mean": None if rot["mean"] is None else math.degrees(rot["mean"]),
                       "std": None if rot["std"] is None else math.degrees(rot["std"])}
            md.append(f"| {m} | {_fmt(p['ate_rmse_mm'], 3, True)} | {_fmt(p['rpe_trans_rmse_mm'], 3, True)} | {_fmt(rot_deg, 3, True)} |")
    md += ["", "## Provenance", "", f"- data root: `{report['data_root']}`; folds: `{report['folds']['path']}` (sha256 {report['folds']['sha256'][:12]})",
           f"- git revision: {report['provenance']['git_revision']}; versions: " +
           ", ".join(f"{a} {b}" for a, b in report["provenance"]["versions"].items()),
           f"- settings: `{json.dumps(report['provenance']['settings'])}`", f"- protocol: {report['protocol']}",
           *[f"- {m}: NR assumed the light mu {c['light']['mu']:g}, profile {c['light']['profile']}, offset {c['light']['offset_mm']} mm "
             f"({c['light']['source']})" for m, c in report["provenance"]["checkpoints"].items() if c.get("light")],
           f"- coverage status colours in *_coverage.ply: {', '.join(STATUS_NAMES)} = grey, green, red, blue, orange"]
    return md


__all__ = ["POSE_NAMES", "EvaluationError", "markdown", "summaries"]
