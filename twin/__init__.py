"""lustwin's simulator: patient anatomy, scene, physics, rendering and ground truth.

Rendering is headless by default: importing `twin` sets `MUJOCO_GL=egl` unless the
user has chosen a backend (it must happen before MuJoCo's GL layer loads).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
