"""lustwin's gymnasium environments, registered on import.

```python
import gymnasium as gym
import scenarios.envs  # noqa: F401  (registers the ids)

env = gym.make("lustwin/FindTumour-v0", render_mode="rgb_array")
obs, info = env.reset(seed=0)   # obs: laparoscope, ultrasound, joints, force; info["gt"]
```

See docs/envs.md for spaces, rewards and options.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from scenarios.envs.base import LusEnv
from scenarios.envs.options import ActionMode, EnvOptions, GTMode
from scenarios.envs.tasks import FindTumourEnv, SweepEnv, TrackEnv

__all__ = ["ENV_IDS", "ActionMode", "EnvOptions", "FindTumourEnv", "GTMode", "LusEnv",
           "SweepEnv", "TrackEnv"]

# id -> (entry point, max_episode_steps): 6, 12 and 10 s of surgery at 25 steps/s.
_ENVS = {
    "lustwin/FindTumour-v0": ("scenarios.envs.tasks:FindTumourEnv", 150),
    "lustwin/Sweep-v0": ("scenarios.envs.tasks:SweepEnv", 300),
    "lustwin/Track-v0": ("scenarios.envs.tasks:TrackEnv", 250),
}
ENV_IDS = tuple(_ENVS)

for _id, (_entry, _steps) in _ENVS.items():
    # Importing twice (e.g. through a gymnasium entry point and directly) must not warn.
    if _id not in registry:
        register(id=_id, entry_point=_entry, max_episode_steps=_steps)
