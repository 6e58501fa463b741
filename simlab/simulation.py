"""One scene config made real: the colon, the camera path, the camera and the renderer.

Every caller that renders or plans from a :class:`~simlab.config.SceneConfig` (``simlab render``,
``simlab calibrate``, ``simlab dataset``'s planning check, the benchmarks, the tests) builds the chain
preset -> colon -> trajectory -> camera -> renderer here, in one way:

    sim = Simulation.from_config(load_scene("scenes/barrel.toml"))
    sim.renderer.set_pose(sim.trajectory.world_T_cam[0])

The colon and trajectory are deterministic in the config and its seed. The renderer (which loads
Mitsuba) is built on first use, so planning alone never starts the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from simlab.cameras import Camera, make_camera
from simlab.colon import ColonMesh, build_colon
from simlab.config import CameraConfig, SceneConfig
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
    _renderer: Renderer | None = field(default=None, repr=False)

    @classmethod
    def from_config(cls, cfg: SceneConfig, camera: CameraConfig | None = None) -> Simulation:
        """Build the colon and trajectory of ``cfg`` (``ValueError`` when the trajectory cannot be planned in
        the colon) and its camera (``camera`` replaces ``cfg.camera``, e.g. a downscaled one)."""
        colon = build_colon(cfg.colon, cfg.seed)
        return cls(cfg, colon, make_trajectory(cfg.trajectory, colon, cfg.seed), make_camera(camera or cfg.camera))

    @property
    def renderer(self) -> Renderer:
        """The Mitsuba renderer of the colon seen by the camera, with the config's material, light and
        render settings (built on first use)."""
        if self._renderer is None:
            from simlab.render import Renderer
            from simlab.scene import Surface

            cfg = self.cfg
            self._renderer = Renderer(Surface.from_mesh(self.colon), self.camera, cfg.material, cfg.light, cfg.render, cfg.seed)
        return self._renderer


def planning_error(cfg: SceneConfig) -> str | None:
    """Why ``cfg``'s colon or trajectory cannot be planned (simlab's ValueError), or None when it can."""
    try:
        Simulation.from_config(cfg)
    except ValueError as e:
        return str(e)
    return None
