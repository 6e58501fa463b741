"""One scene config made real: the colon, the camera path, the shapes, the camera and the renderer.

Every caller that renders or plans from a :class:`~simlab.config.SceneConfig` (``simlab render``,
``simlab calibrate``, ``simlab dataset``'s planning check, the benchmarks, the tests) builds the chain
preset -> colon -> trajectory -> shapes (the colon, then fluid and bubbles: :mod:`simlab.objects`)
-> camera -> renderer here, in one way:

    sim = Simulation.from_config(load_scene("scenes/barrel.toml"))
    sim.renderer.set_pose(sim.trajectory.world_T_cam[0])

The colon and trajectory are deterministic in the config and its seed. The renderer (which loads
Mitsuba) is built on first use, so planning alone never starts the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from simlab.camera_config import Camera, make_camera
from simlab.colon import ColonMesh, build_colon
from simlab.config import CameraConfig, SceneConfig
from simlab.objects import scene_shapes
from simlab.scene import Shape
from simlab.trajectory import Trajectory, make_trajectory

if TYPE_CHECKING:  # pragma: no cover
    from simlab.render import Renderer


@dataclass
class Simulation:
    """The objects of one scene config (see the module docstring)."""

    cfg: SceneConfig
    colon: ColonMesh
    trajectory: Trajectory
    camera: Camera
    shapes: list[Shape] = field(default_factory=list)
    """The scene's shapes, the colon first (:func:`simlab.objects.scene_shapes`)."""
    _renderer: Renderer | None = field(default=None, repr=False)

    @classmethod
    def from_config(cls, cfg: SceneConfig, camera: CameraConfig | None = None) -> Simulation:
        """Build the colon, trajectory and shapes of ``cfg`` (``ValueError`` when the trajectory cannot be planned
        in the colon, or a pool of fluid would reach it) and its camera (``camera`` replaces ``cfg.camera``,
        e.g. a downscaled one)."""
        colon = build_colon(cfg.colon, cfg.seed, cfg.seed_scheme)
        trajectory = make_trajectory(cfg.trajectory, colon, cfg.seed, cfg.seed_scheme)
        return cls(cfg, colon, trajectory, make_camera(camera or cfg.camera), scene_shapes(cfg, colon, trajectory.world_T_cam))

    @property
    def renderer(self) -> Renderer:
        """The Mitsuba renderer of the shapes seen by the camera, with the config's material, light and
        render settings (built on first use)."""
        if self._renderer is None:
            from simlab.render import Renderer

            cfg = self.cfg
            self._renderer = Renderer(self.shapes, self.camera, cfg.material, cfg.light, cfg.render, cfg.seed)
        return self._renderer


def planning_error(cfg: SceneConfig) -> str | None:
    """Why ``cfg``'s colon or trajectory cannot be planned (simlab's ValueError), or None when it can."""
    try:
        Simulation.from_config(cfg)
    except ValueError as e:
        return str(e)
    return None
