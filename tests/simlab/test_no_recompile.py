"""Moving camera and light between frames reuses the compiled kernels (no rebuild, no recompile)."""

import simlab  # noqa: F401  (must come first: it points drjit at a usable libLLVM)
import drjit as dr
import numpy as np
import trimesh

from simlab.cameras import CameraConfig, make_camera
from simlab.config import LightConfig, MaterialConfig, RenderConfig
from simlab.render import Renderer
from simlab.shapes import cylinder


def jit_kernels():
    return [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]


def test_second_pose_hits_the_kernel_cache():
    cam = make_camera(CameraConfig(width=40, height=32))
    r = Renderer(cylinder(15.0), cam, MaterialConfig(), LightConfig(offset_mm=(2.0, 0.0, 0.0)), RenderConfig(spp=2))
    scene = r.scene
    poses = []
    for k in range(4):
        p = trimesh.transformations.rotation_matrix(0.1 * k, [0, 1, 0])
        p[:3, 3] = [0.5 * k, -0.3 * k, 2.0 * k]
        poses.append(p)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        r.set_pose(poses[0])
        first_depth = r.ground_truth().depth_mm
        r.rgb(seed=0)
        dr.kernel_history()  # clears the history
        outputs = []
        for p in poses[1:]:
            r.set_pose(p)
            outputs.append(r.ground_truth().depth_mm)
            r.rgb(seed=1)
        later = jit_kernels()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert later, "no kernels were launched"
    assert all(k["cache_hit"] for k in later), [k["hash"] for k in later if not k["cache_hit"]]
    assert r.scene is scene
    # the frames really moved: different depth maps
    assert all(np.abs(o - first_depth).max() > 0.1 for o in outputs)
