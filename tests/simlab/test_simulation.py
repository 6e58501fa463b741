"""Simulation.from_config: the one chain preset -> colon -> trajectory -> camera -> renderer.

Oracles: the primitives it composes (build_colon, make_trajectory, make_camera), and a colon that
cannot be built (a tube too long for its bends)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)
from simlab.camera_config import make_camera
from simlab.colon import ColonConfig, build_colon
from simlab.config import apply_overrides, load_scene, override
from simlab.simulation import Simulation, planning_error
from simlab.trajectory import make_trajectory

ROOT = Path(__file__).resolve().parents[2]


def test_from_config_composes_the_primitives():
    cfg = apply_overrides(load_scene(ROOT / "scenes" / "enface.toml"), frames=5, resolution=(64, 48))
    sim = Simulation.from_config(cfg)
    colon = build_colon(cfg.colon, cfg.seed)
    assert np.array_equal(sim.colon.vertices, colon.vertices) and np.array_equal(sim.colon.faces, colon.faces)
    traj = make_trajectory(cfg.trajectory, colon, cfg.seed)
    assert np.array_equal(sim.trajectory.world_T_cam, traj.world_T_cam) and sim.trajectory.view_type == traj.view_type
    assert sim.camera.width == 64 and sim.camera.height == 48
    assert sim._renderer is None  # planning never builds the renderer
    r = sim.renderer
    assert sim.renderer is r and r.n_faces == len(colon.faces)
    r.set_pose(traj.world_T_cam[0])
    assert np.isfinite(r.ground_truth().depth_mm).any()


def test_camera_replaces_the_configs():
    cfg = apply_overrides(load_scene(ROOT / "scenes" / "barrel.toml"), frames=3, resolution=(64, 48))
    pin = override(cfg, "camera", model="pinhole", width=32, height=32, fov_deg=90.0).camera
    sim = Simulation.from_config(cfg, camera=pin)
    want = make_camera(pin)
    assert (sim.camera.width, sim.camera.height) == (want.width, want.height) == (32, 32)
    assert np.array_equal(sim.trajectory.world_T_cam, Simulation.from_config(cfg).trajectory.world_T_cam)


def test_planning_error():
    cfg = load_scene(ROOT / "scenes" / "barrel.toml")
    assert planning_error(cfg) is None
    crowded = dataclasses.replace(cfg, colon=ColonConfig(length_mm=4000.0, n_bends=40, max_bend_angle_deg=180.0, segment="descending",
                                                         bend_radius_mm=30.0, ring_spacing_mm=2.0, n_around=32))
    reason = planning_error(crowded)
    assert reason is not None and reason.startswith("n_bends:")
