"""One picture of what TensorBoard shows for a training run: its loss curves and its latest prediction panel.

Reads RUN/tensorboard/ (written by ``colonorm train-nd`` / ``train-nr``) with TensorBoard's own event reader,
plots every ``loss/*`` (or ``phase*/total``) scalar against the step and places the last
validation images (target | ground truth | depth at scale 0 | normals | error) below. For a README or a report where a browser is not
at hand; ``tensorboard --logdir RUN`` shows the same live.

    python benchmarks/training_picture.py RUN --out picture.png
"""

from __future__ import annotations

import io
import sys
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from colonorm.files import atomic_write_bytes  # noqa: E402


def method_name(run: Path) -> str:
    """The method a run trained, from its config.json: "NR" for train-nr, "Monodepth2", "NormDepth", or
    "NormDepth - L_norm" (the normdepth preset with the normal term's weight 0); the folder's name otherwise."""
    from colonorm.layout.codecs import read_json

    try:
        info = read_json(run / "config.json")
        cfg = info["config"]
    except (OSError, ValueError, KeyError, TypeError):
        return run.name
    if info.get("tool", "").endswith("train-nr") or "preset" not in cfg:
        return "NR"
    if cfg["preset"] == "normdepth":
        return "NormDepth - L_norm" if float(cfg.get("weights", {}).get("normal", 1.0)) == 0.0 else "NormDepth"
    return {"monodepth2": "Monodepth2"}.get(cfg["preset"], cfg["preset"])


def main(run: tyro.conf.Positional[Path], out: Path, overwrite: bool = False, title: str | None = None) -> None:
    """Write the picture of RUN's TensorBoard events to OUT (PNG).

    Args:
        run: A train-nd or train-nr output folder.
        out: The PNG to write.
        overwrite: Replace an existing OUT.
        title: The method shown in the title (None: read from RUN/config.json, see method_name).
    """
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    if out.exists() and not overwrite:
        raise SystemExit(f"training_picture: error: {out}: exists; pass --overwrite to replace it")
    events = run / "tensorboard" / run.resolve().name  # colonorm.events.run_folder
    if not events.is_dir():
        raise SystemExit(f"training_picture: error: {events}: no such folder (a run of train-nd / train-nr writes it)")
    ea = EventAccumulator(str(events), size_guidance={"scalars": 0, "images": 0})
    ea.Reload()
    tags = [t for t in ea.Tags()["scalars"] if (t.startswith("loss/") or t.endswith("/total")) and not t.endswith("mask_fraction")]
    order = ("val/target", "val/depth_gt", "val/depth_scale0", "val/normals", "val/error")
    images = [t for t in order if t in ea.Tags()["images"]]
    panel = None
    if images:
        last = [ea.Images(t)[-1] for t in images]
        tiles = [cv2.imdecode(np.frombuffer(e.encoded_image_string, np.uint8), cv2.IMREAD_COLOR)[..., ::-1] for e in last]
        gap = np.full((tiles[0].shape[0], 4, 3), 255, np.uint8)
        panel = np.concatenate([x for t in tiles for x in (t, gap)][:-1], 1)
    # the panel's row as tall as the panel is at the figure's width (no empty band below a wide strip)
    panel_h = 8.0 * panel.shape[0] / panel.shape[1] + 0.5 if panel is not None else 0.0
    fig, axes = plt.subplots(2 if panel is not None else 1, 1, figsize=(9, 3.8 + panel_h),
                             gridspec_kw={"height_ratios": [3.8, panel_h]} if panel is not None else None)
    ax = axes[0] if panel is not None else axes
    for t in tags:
        ev = ea.Scalars(t)
        v = np.array([e.value for e in ev])
        if np.ptp(v) > 0:
            ax.plot([e.step for e in ev], v / v[0], label=t)
    ax.set(xlabel="step", ylabel="relative to its first value", title=f"{title or method_name(run)}: loss terms (TensorBoard scalars)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)  # beside the curves
    if panel is not None:
        axes[1].imshow(panel)
        axes[1].set_axis_off()
        axes[1].set_title(f"{' | '.join(images)}, step {last[0].step}", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(out, buf.getvalue())
    print(f"wrote {out}")


if __name__ == "__main__":
    tyro.cli(main)
