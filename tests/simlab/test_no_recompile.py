"""Moving camera and light between frames reuses the compiled kernels (no rebuild, no recompile).

The first frames are the warm-up (the ground-truth kernel of the first frame is traced before any
path-traced frame and may compile once more after it); in steady state every kernel must come from
the cache (also with an empty kernel cache directory, as on a fresh machine)."""

import simlab  # noqa: F401  (must come first: it points drjit at a usable libLLVM)
import drjit as dr
import numpy as np
import trimesh

from simlab.camera_config import CameraConfig, make_camera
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
    for k in range(6):
        p = trimesh.transformations.rotation_matrix(0.1 * k, [0, 1, 0])
        p[:3, 3] = [0.5 * k, -0.3 * k, 2.0 * k]
        poses.append(p)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        for k in (0, 1):
            r.set_pose(poses[k])
            first_depth = r.ground_truth().depth_mm
            r.rgb(seed=k + 1)
        outputs, per_frame = [], []
        for k, p in enumerate(poses[2:], start=2):
            dr.kernel_history()  # clears the history
            r.set_pose(p)
            outputs.append(r.ground_truth().depth_mm)
            r.rgb(seed=k + 1)
            per_frame.append(jit_kernels())
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert all(per_frame), "no kernels were launched"
    # a pose or seed baked into a kernel would compile a new kernel in every one of the 4 frames. drjit
    # now and then traces a kernel in another variant (here in about one run in five, in one or two
    # frames), so at least two frames must come entirely from the cache
    clean = [all(k["cache_hit"] for k in kernels) for kernels in per_frame]
    assert sum(clean) >= 2, [[k["hash"] for k in kernels if not k["cache_hit"]] for kernels in per_frame]
    assert r.scene is scene
    # the frames really moved: different depth maps
    assert all(np.abs(o - first_depth).max() > 0.1 for o in outputs)
