"""One picture of what TensorBoard shows for a training run: its loss curves and its latest prediction panel.

Reads RUN/tensorboard/ (written by ``colonorm train-nd`` / ``train-nr``) with TensorBoard's own event reader,
plots every ``loss/*`` (or ``phase*/total``) scalar against the step and places the last
"prediction (target | depth | normals | error)" image below. For a README or a report where a browser is not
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


def main(run: tyro.conf.Positional[Path], out: Path, overwrite: bool = False) -> None:
    """Write the picture of RUN's TensorBoard events to OUT (PNG).

    Args:
        run: A train-nd or train-nr output folder.
        out: The PNG to write.
        overwrite: Replace an existing OUT.
    """
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    if out.exists() and not overwrite:
        raise SystemExit(f"training_picture: error: {out}: exists; pass --overwrite to replace it")
    events = run / "tensorboard"
    if not events.is_dir():
        raise SystemExit(f"training_picture: error: {events}: no such folder (a run of train-nd / train-nr writes it)")
    ea = EventAccumulator(str(events), size_guidance={"scalars": 0, "images": 0})
    ea.Reload()
    tags = [t for t in ea.Tags()["scalars"] if (t.startswith("loss/") or t.endswith("/total")) and not t.endswith("mask_fraction")]
    images = ea.Tags()["images"]
    panel = None
    if images:
        last = ea.Images(images[0])[-1]
        panel = cv2.imdecode(np.frombuffer(last.encoded_image_string, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    fig, axes = plt.subplots(2 if panel is not None else 1, 1, figsize=(9, 7 if panel is not None else 3.5),
                             gridspec_kw={"height_ratios": [1, 1.2]} if panel is not None else None)
    ax = axes[0] if panel is not None else axes
    for t in tags:
        ev = ea.Scalars(t)
        v = np.array([e.value for e in ev])
        if np.ptp(v) > 0:
            ax.plot([e.step for e in ev], v / v[0], label=t)
    ax.set(xlabel="step", ylabel="relative to its first value", title=f"{run.name}: loss terms (TensorBoard scalars)")
    ax.legend(fontsize=7, ncol=3)
    if panel is not None:
        axes[1].imshow(panel)
        axes[1].set_axis_off()
        axes[1].set_title(f"{images[0]}, step {last.step}", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(out, buf.getvalue())
    print(f"wrote {out}")


if __name__ == "__main__":
    tyro.cli(main)
