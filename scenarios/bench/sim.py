"""`lustwin bench sim`: physics and rendering speed of the twin beside bare MuJoCo.

Both are measured in the same run on the same compiled model, so that the
overhead is a ratio and the noise of a shared machine cancels out.
"""

from __future__ import annotations

import mujoco
import numpy as np

from scenarios.bench import rate
from twin.render import LaparoscopeRenderer
from twin.sim import ProbeCommand, Twin


def bench_sim(quick: bool = False) -> dict:
    """Steps/s, real-time factor and frames/s of the twin and of bare MuJoCo.

    Returns:
        A flat dict of figures (see docs/benchmarks.md for their meaning).
    """
    n_steps, n_frames = (100, 10) if quick else (500, 40)
    twin = Twin()
    m = twin.model
    dt = m.opt.timestep
    # Press the probe on the liver so that contacts are part of the cost.
    twin.set_probe(ProbeCommand(insertion=0.20))
    twin.step(100)
    in_contact = twin.contact()[0]

    ours_sps = rate(twin.step, n_steps)
    bare_data = mujoco.MjData(m)
    mujoco.mj_copyData(bare_data, m, twin.data)
    bare_sps = rate(lambda: mujoco.mj_step(m, bare_data), n_steps)

    intr = twin.config.intrinsics
    with LaparoscopeRenderer(twin) as ren:
        ours_rgb = rate(ren.render_rgb, n_frames)
        ours_full = rate(ren.render, n_frames)
        scene_option = ren.scene_option
    # Bare MuJoCo draws the same scene (same geom groups) into an image of the output size.
    bare = mujoco.Renderer(m, intr.height, intr.width)

    def bare_rgb() -> np.ndarray:
        bare.update_scene(twin.data, twin.camera_id, scene_option)
        return bare.render()

    def bare_full() -> None:
        bare_rgb()
        bare.enable_segmentation_rendering()
        bare.render()
        bare.disable_segmentation_rendering()
        bare.enable_depth_rendering()
        bare.render()
        bare.disable_depth_rendering()

    bare_rgb_fps = rate(bare_rgb, n_frames)
    bare_full_fps = rate(bare_full, n_frames)
    bare.close()
    return {
        "flex_vertices": int(m.nflexvert),
        "dofs": int(m.nv),
        "timestep_s": dt,
        "probe_in_contact": bool(in_contact),
        "steps_per_s": round(ours_sps, 1),
        "real_time_factor": round(ours_sps * dt, 3),
        "bare_mj_step_per_s": round(bare_sps, 1),
        "bare_real_time_factor": round(bare_sps * dt, 3),
        "step_overhead_ratio": round(bare_sps / ours_sps, 3),
        "image": f"{intr.width}x{intr.height}",
        "render_canvas": f"{twin.canvas.width}x{twin.canvas.height}",
        "rgb_fps": round(ours_rgb, 1),
        "bare_render_fps": round(bare_rgb_fps, 1),
        "rgb_overhead_ratio": round(bare_rgb_fps / ours_rgb, 3),
        "rgb_masks_depth_fps": round(ours_full, 1),
        "bare_rgb_seg_depth_fps": round(bare_full_fps, 1),
        "full_frame_overhead_ratio": round(bare_full_fps / ours_full, 3),
    }
