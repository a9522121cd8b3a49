"""Shared synthetic probe poses for the LUP tests (seeded, GT known exactly)."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

W, H = 960, 540
F = 617.5
K_HALF = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])
RADIUS = 0.005
LENGTH = 0.03


def unit_rays(px: np.ndarray) -> np.ndarray:
    """Unit viewing rays of (N, 2) undistorted pixels of `K_HALF`."""
    r = np.c_[px, np.ones(len(px))] @ np.linalg.inv(K_HALF).T
    return r / np.linalg.norm(r, axis=1, keepdims=True)


def pose_from_params(u_px: float, v_px: float, depth: float, az: float, el: float,
                     K: np.ndarray = K_HALF) -> tuple[np.ndarray, np.ndarray]:
    """Tip at pixel (u_px, v_px) and depth `depth` (m); axis at azimuth `az` about the viewing
    ray and elevation `el` (rad) out of the plane perpendicular to it (el = 0: side-on)."""
    ray = np.linalg.solve(K, [u_px, v_px, 1.0])
    tip = depth * ray / ray[2]
    th = tip / np.linalg.norm(tip)
    e1 = np.cross(th, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(th, e1)
    axis = np.cos(el) * (np.cos(az) * e1 + np.sin(az) * e2) + np.sin(el) * th
    return tip, axis / np.linalg.norm(axis)


@st.composite
def visible_poses(draw: st.DrawFn, max_el_deg: float = 50.0, margin: float = 130.0):
    """Probe poses with the cap well inside a 960x540 image and the head not end-on."""
    u = draw(st.floats(margin, W - 1 - margin))
    v = draw(st.floats(margin * 0.8, H - 1 - margin * 0.8))
    depth = draw(st.floats(0.06, 0.16))
    az = draw(st.floats(-np.pi, np.pi))
    el = np.deg2rad(draw(st.floats(-max_el_deg, max_el_deg)))
    return pose_from_params(u, v, depth, az, el)
