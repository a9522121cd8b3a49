"""The lustwin tasks: find the tumour, sweep a liver region, track a breathing tumour.

Rewards use the exact GT of the ultrasound frame (labels, coupling) and the probe's
force; every task shares the force terms of `LusEnv._force_terms`: a penalty of
`force_penalty` per newton above `force_soft` and, above `force_limit`, a one-off
`limit_penalty` that ends the episode (terminated).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from scenarios.envs.base import LusEnv
from twin.transforms import apply_T, inv_T

# Half-thickness of the transducer's footprint across the image plane (the elevation
# beam of a linear LUS array is a few millimetres wide), m.
_FOOTPRINT_HALF_WIDTH = 0.002
# Surface points between these distances along the beam from the transducer face
# count as under it (the face presses the surface in by up to a few millimetres), m.
_FOOTPRINT_DEPTH = (-0.002, 0.004)


class FindTumourEnv(LusEnv):
    """Find the target tumour and show its largest cross-section.

    Reward per step: the target tumour's area in the ultrasound slice, in cm^2, while
    the transducer is coupled (0 otherwise), plus the force terms. Terminated when
    the force exceeds `force_limit`. Info: `tumour_area_m2`.
    """

    def _task_step(self, info: dict[str, Any], first: bool = False) -> tuple[float, bool]:
        gt = info["gt"]
        s = gt["us_scale"]
        area = float(np.count_nonzero(gt["us_tumour_ids"] == self.target_tumour) * s[0] * s[1])
        info["tumour_area_m2"] = area
        penalty, exceeded = self._force_terms(info["contact_force"])
        reward = (1e4 * area if info["coupled"] else 0.0) + penalty
        return reward, exceeded


class SweepEnv(LusEnv):
    """Cover a liver-surface region with the coupled transducer.

    The region: the preop surface vertices within `sweep_radius` of the surface point
    above the target tumour that face anteriorly (a patch the probe can reach), each
    weighted by its share of the surface area. A vertex is covered when, at the end
    of a step, it lies under a coupled element: within the image's aperture, within
    2 mm of the image plane and -2 to 4 mm along the beam from the transducer face.
    Reward per step: the newly covered area in cm^2, plus the force terms.
    Terminated when `sweep_goal` of the region is covered or the force exceeds
    `force_limit`. Info: `coverage` (fraction), `covered_area_m2`.
    """

    def _task_init(self) -> None:
        liver = self.twin.patient.liver
        v, f = liver.vertices, liver.faces
        tri = v[f]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals = np.zeros_like(v)
        area = np.zeros(len(v))
        for k in range(3):
            np.add.at(normals, f[:, k], cross)
            np.add.at(area, f[:, k], 0.5 * np.linalg.norm(cross, axis=1) / 3.0)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
        centre = v[self._aim_vertex]
        # Preop +y is anterior: keep the front face, where the probe comes from.
        region = (np.linalg.norm(v - centre, axis=1) < self.options.sweep_radius) & (
            normals[:, 1] > 0.3)
        self.region = np.nonzero(region)[0]
        self.region_area = area[self.region]
        self._covered = np.zeros(len(self.region), dtype=bool)

    def _task_reset(self, rng: np.random.Generator) -> None:
        self._covered[:] = False

    def _under_coupled_elements(self, info: dict[str, Any]) -> np.ndarray:
        us = self._last_us
        X_us = apply_T(inv_T(us.T_world_us), self.twin.liver_surface_world()[self.region])
        u = X_us[:, 0] / us.scale[0]
        n_u = len(us.coupled_elements)
        inside = ((u >= -0.5) & (u <= n_u - 0.5) & (np.abs(X_us[:, 2]) < _FOOTPRINT_HALF_WIDTH)
                  & (X_us[:, 1] > _FOOTPRINT_DEPTH[0]) & (X_us[:, 1] < _FOOTPRINT_DEPTH[1]))
        col = np.clip(np.rint(u).astype(np.int64), 0, n_u - 1)
        return inside & us.coupled_elements[col]

    def _task_step(self, info: dict[str, Any], first: bool = False) -> tuple[float, bool]:
        new = self._under_coupled_elements(info) & ~self._covered
        self._covered |= new
        total = float(self.region_area.sum())
        covered = float(self.region_area[self._covered].sum())
        info["coverage"] = covered / total
        info["covered_area_m2"] = covered
        penalty, exceeded = self._force_terms(info["contact_force"])
        reward = 1e4 * float(self.region_area[new].sum()) + penalty
        return reward, exceeded or info["coverage"] >= self.options.sweep_goal


class TrackEnv(LusEnv):
    """Keep the target tumour centred in the ultrasound image while the liver breathes.

    The liver moves under a cranio-caudal body force (`breathing_accel`, default
    4 m/s^2 peak, one cycle per `breathing_period`, both jittered by +-10 % at reset),
    against its pinned attachment. Reward per step, while coupled and the tumour is
    in the image: 1 - |u_c - u_mid| / u_mid, where u_c is the column of the tumour
    section's centroid and u_mid the image's centre column (0 otherwise), plus the
    force terms. Terminated when the force exceeds `force_limit`.
    Info: `tumour_visible` (bool) and `tumour_offset_m` (u_c - u_mid along the
    transducer, m; 0 when unseen: not NaN, so that infos compare equal across runs).
    """

    default_breathing_accel = 4.0

    def _task_step(self, info: dict[str, Any], first: bool = False) -> tuple[float, bool]:
        gt = info["gt"]
        cols = np.nonzero(gt["us_tumour_ids"] == self.target_tumour)[1]
        mid = 0.5 * (gt["us_tumour_ids"].shape[1] - 1)
        penalty, exceeded = self._force_terms(info["contact_force"])
        if len(cols) and info["coupled"]:
            offset = float(cols.mean()) - mid
            info["tumour_visible"] = True
            info["tumour_offset_m"] = offset * float(gt["us_scale"][0])
            reward = 1.0 - abs(offset) / mid
        else:
            info["tumour_visible"] = False
            info["tumour_offset_m"] = 0.0
            reward = 0.0
        return reward + penalty, exceeded
