"""One picture of a scene of many shapes: the barrel preset without and with fluid, bubbles and a varying mucus film.

Renders one frame of ``barrel`` twice at the same pose and seed (the preset as it is, then with
``--fluid.fill-mm 6 --bubbles.count 60 --mucus.film-variation 0.6``) and writes, side by side: the two
RGB frames (as the 8-bit PNG stores them), the object-id mask of the second (colon, fluid, bubbles)
and its ground-truth depth (the first surface hit). Seeds: the scenes are built at ``simset.COMMITTED_SEED_SCHEME``, the
committed picture's seed scheme.

    python benchmarks/shapes_picture.py --out benchmarks/results/shapes_barrel.png
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from simset import committed  # noqa: E402
from colonorm.files import atomic_write_bytes  # noqa: E402
from colonorm.layout import encode_color, png_bytes  # noqa: E402
from simlab.config import apply_overrides, load_preset, override  # noqa: E402
from simlab.strips import colorize_depth  # noqa: E402
from simlab.sequence import frame_seed  # noqa: E402
from simlab.simulation import Simulation  # noqa: E402

OBJECT_COLOURS = np.array([[0, 0, 0], [200, 110, 100], [230, 190, 40], [90, 200, 255]], dtype=np.uint8)
"""Colour of each object id in the picture: none, colon, fluid, bubbles."""


def main(out: Path, frame: int = 30, resolution: tuple[int, int] = (320, 256), overwrite: bool = False) -> None:
    """Write the picture to OUT (PNG).

    Args:
        out: The PNG to write.
        frame: Frame of the barrel trajectory shown.
        resolution: Image width and height.
        overwrite: Replace an existing OUT.
    """
    import cv2

    if out.exists() and not overwrite:
        raise SystemExit(f"shapes_picture: error: {out}: exists; pass --overwrite to replace it")
    base = committed(apply_overrides(load_preset("barrel"), resolution=resolution))
    extra = override(override(override(base, "fluid", fill_mm=6.0), "bubbles", count=60), "mucus", film_variation=0.6)
    tiles = []
    for cfg in (base, extra):
        sim = Simulation.from_config(cfg)
        r = sim.renderer
        r.set_pose(sim.trajectory.world_T_cam[frame])
        gt = r.ground_truth(extras=False)
        tiles.append(encode_color(r.rgb(seed=frame_seed(cfg.seed, frame, cfg.seed_scheme)), cfg.render.color_encoding))
    tiles += [OBJECT_COLOURS[np.minimum(gt.object_id, 3)], colorize_depth(gt.depth_mm)]
    names = ["barrel", "+ fluid, bubbles, film", "object ids", "depth (first hit)"]
    for t, n in zip(tiles, names):
        cv2.putText(t, n, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    atomic_write_bytes(out, png_bytes(np.concatenate(tiles, axis=1)))
    print(f"wrote {out}")


if __name__ == "__main__":
    tyro.cli(main)
