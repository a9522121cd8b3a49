"""lustwin's scenarios: what composes the twin and the algorithms (demo, benchmarks, CLI).

Like `twin`, it selects headless EGL rendering unless the user chose a backend,
before any module of it can load MuJoCo.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
