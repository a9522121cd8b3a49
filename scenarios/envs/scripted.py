"""A scripted TARGET_POSE controller for the envs: a force-controlled scan of the tumour."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scenarios.envs.base import LusEnv
from scenarios.policies import ContactSweep


@dataclass(slots=True)
class TumourScan:
    """Hold the probe on the surface above the env's target tumour, rocking over it.

    A `ContactSweep` on a small loop centred over the tumour (the preoperative model
    shows where it is), its joint targets given as normalised TARGET_POSE actions.
    It reads the force sensor and the probe pose as `ContactSweep` does (the pose
    stands in for the probe tracking).

    Attributes:
        env: the unwrapped env, built with `action_mode="target_pose"`.
        radii_xz: half-extents of the loop over the tumour, preop x and z, m.
        period: duration of one loop, s.
    """

    env: LusEnv
    radii_xz: tuple[float, float] = (0.006, 0.004)
    period: float = 6.0
    _sweep: ContactSweep = field(init=False)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Start again from the env's current probe target (call after `env.reset`)."""
        env = self.env
        c = env.twin.patient.tumours[env.target_tumour].vertices.mean(axis=0)
        self._sweep = ContactSweep(env.twin, centre_xz=(float(c[0]), float(c[2])),
                                   radii_xz=self.radii_xz, period=self.period,
                                   insertion=float(env.probe_target[2]))

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(6,) float32 action from the observation's force reading (N)."""
        env = self.env
        force = float(obs["force"][0]) if "force" in obs else env.twin.contact()[1]
        return env.normalise_pose(self._sweep(env.twin.time, force, env.dt))
