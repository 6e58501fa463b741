"""``simlab`` command line: ``simlab render PRESET --out DIR [options]``.

Errors in the preset, the options or the output folder print one line naming the field
(``simlab: error: light.mu: expected a finite value >= 0, got -1.0``) and exit with status 2
before anything is written.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Literal

import tyro

from simlab.backend import BackendError
from simlab.config import ConfigError, SceneConfig, load_scene, override


def apply_overrides(cfg: SceneConfig, frames: int | None = None, resolution: tuple[int, int] | None = None,
                    spp: int | None = None, seed: int | None = None, camera_model: str | None = None,
                    mu: float | None = None) -> SceneConfig:
    """The preset with command-line overrides applied and validated like the TOML."""
    import dataclasses

    if frames is not None:
        cfg = override(cfg, "trajectory", n_frames=frames)
    cam = {}
    if camera_model is not None:
        cam["model"] = camera_model
    if resolution is not None:
        cam["width"], cam["height"] = resolution
    if cam:
        cfg = override(cfg, "camera", **cam)
    if spp is not None:
        cfg = override(cfg, "render", spp=spp)
    if mu is not None:
        cfg = override(cfg, "light", mu=mu)
    if seed is not None:
        try:
            cfg = dataclasses.replace(cfg, seed=seed)
        except ValueError as e:
            raise ConfigError(str(e)) from None
    return cfg


def render(
    preset: tyro.conf.Positional[Path],
    out: Path,
    frames: int | None = None,
    resolution: tuple[int, int] | None = None,
    spp: int | None = None,
    seed: int | None = None,
    camera_model: Literal["pinhole", "omni"] | None = None,
    mu: float | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> None:
    """Render a scene preset (scenes/*.toml) into a C3VD-layout sequence folder.

    Args:
        preset: Scene preset TOML file.
        out: Output folder; an interrupted run of the same config resumes, anything else needs --overwrite.
        frames: Number of frames (overrides trajectory.n_frames).
        resolution: Image width and height in pixels (overrides camera.width/height).
        spp: Samples per pixel of the RGB image (overrides render.spp).
        seed: Seed of the colon shape, texture and trajectory jitter.
        camera_model: Camera model (overrides camera.model).
        mu: Angular attenuation exponent of the spot light (overrides light.mu).
        overwrite: Replace an existing sequence in OUT (only files simlab writes are removed).
        progress: Show a progress bar.
    """
    from simlab.sequence import render_sequence

    cfg = apply_overrides(load_scene(preset), frames, resolution, spp, seed, camera_model, mu)
    stats = render_sequence(cfg, out, overwrite=overwrite, progress=progress)
    t = stats.times
    print(f"wrote {out}: {stats.frames_rendered} frames rendered, {stats.frames_resumed} already there; "
          f"{t['total']:.1f} s (setup {t['setup']:.1f}, ground truth {t['ground_truth']:.1f}, rgb {t['rgb']:.1f}, write {t['write']:.1f})")


def main(argv: list[str] | None = None) -> None:
    try:
        tyro.extras.subcommand_cli_from_dict({"render": render}, prog="simlab", args=argv,
                                             description="Synthetic colonoscopy sequences with exact ground truth.")
    except (ConfigError, BackendError, ValueError, OSError) as e:
        print(f"simlab: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
