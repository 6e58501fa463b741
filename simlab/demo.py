"""``make demo``: a short sequence of every preset at small size, and a picture strip of each.

    python -m simlab.demo --out out/demo [--frames 8] [--width 270] [--spp 16]
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import tyro

from colonorm.files import OwnedFolder
from colonorm.layout.codecs import read_json
from simlab.c3vd import read_frame
from simlab.config import SCENES, apply_overrides, load_scene, override, short_transition
from simlab.strips import write_strip
from simlab.sequence import render_sequence


def main(out: Path = Path("out/demo"), frames: int = 8, width: int = 270, spp: int = 16, scenes: Path = SCENES,
         overwrite: bool = True) -> None:
    """Render every preset in SCENES small and write OUT/<preset>/ plus OUT/<preset>_strip.png.

    Args:
        out: Output folder (relative to the current folder).
        frames: Frames per preset.
        width: Image width in pixels; each preset keeps its own aspect ratio, so this is not a --resolution.
        spp: Samples per pixel.
        scenes: Folder of scene presets.
        overwrite: Replace earlier demo output.
    """
    presets = sorted(Path(scenes).glob("*.toml"))
    if not presets:
        raise SystemExit(f"no presets (*.toml) in {scenes}")
    with OwnedFolder(out, "simlab demo") as folder:
        folder.refuse_foreign("the demo writes only into an empty folder or its own earlier output")
        _render_presets(folder, presets, frames, width, spp, overwrite)
    print(f"wrote the sequence and strip (<preset>_strip.png) of {len(presets)} preset{'s' if len(presets) != 1 else ''} to {out}/")


def _render_presets(folder: OwnedFolder, presets: list[Path], frames: int, width: int, spp: int, overwrite: bool) -> None:
    summary = {}
    for preset in presets:
        cfg = load_scene(preset)
        height = int(round(width * cfg.camera.height / cfg.camera.width))
        if cfg.trajectory.kind == "transition":  # keep the turn inside the short sequence
            cfg = override(cfg, "trajectory", n_frames=frames, transition_frames=short_transition(frames))
        cfg = apply_overrides(cfg, frames=frames, resolution=(width, height), spp=spp)
        t0 = time.perf_counter()
        seq = folder.own_subfolder(cfg.name, "simlab render")
        render_sequence(cfg, seq, overwrite=overwrite)
        picks = sorted(set(np.linspace(0, frames - 1, min(3, frames)).round().astype(int).tolist()))
        meta = read_json(seq / "meta.json")
        strip = write_strip(folder.claim(f"{cfg.name}_strip.png"), [read_frame(seq, i) for i in picks],
                            [f"#{i} {meta['view_type'][i]}" for i in picks])
        summary[cfg.name] = round(time.perf_counter() - t0, 1)
        print(f"{cfg.name}: {frames} frames {width}x{height} in {summary[cfg.name]} s -> {strip}")
    print("rendered in", ", ".join(f"{k} {v} s" for k, v in summary.items()))


def cli(argv: list[str] | None = None) -> None:
    """``python -m simlab.demo``: errors print one line and exit with status 2, Ctrl-C with 130."""
    from colonorm.files import one_line_errors

    with one_line_errors("simlab demo"):
        tyro.cli(main, args=argv)


if __name__ == "__main__":
    cli()
