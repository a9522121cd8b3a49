"""`lustwin view`: the interactive MuJoCo viewer on the twin scene, where a screen exists."""

from __future__ import annotations

import os
import sys


def has_display() -> bool:
    """True when a window can be opened (X11 or Wayland display set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def open_viewer(seed: int = 0) -> int:
    """Open the passive viewer and step the scene in real time until it is closed.

    Returns:
        Exit status: 0 after the window closes, 2 when no screen exists.
    """
    if not has_display():
        print(
            "lustwin view needs a screen: no DISPLAY or WAYLAND_DISPLAY is set here. "
            "Run it on a machine with a desktop, or use `lustwin demo` for a video.",
            file=sys.stderr,
        )
        return 2
    # The interactive viewer needs GLFW rather than headless EGL.
    os.environ["MUJOCO_GL"] = "glfw"
    import time

    import mujoco.viewer

    from twin.sim import Twin

    twin = Twin(seed=seed)
    with mujoco.viewer.launch_passive(twin.model, twin.data) as viewer:
        while viewer.is_running():
            start = time.perf_counter()
            twin.step()
            viewer.sync()
            time.sleep(max(0.0, twin.config.timestep - (time.perf_counter() - start)))
    return 0
