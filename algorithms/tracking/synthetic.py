# Probe geometry of the twin (DESIGN.md `head` frame): head capsule from the articulation
# A = tip - L h to the tip, shaft capsule ending at A with direction s_head = (-sin l1, 0, cos l1)
# (lever l1 bends the head about its +y, the image-plane normal; l2 at rest).
"""Exact synthetic probe masks and trajectories with known GT, for tests, studies and benches."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from algorithms.spherocylinder import silhouette_mask
from algorithms.tracking.frames import pose_matrix, rotation_from_axis_normal, unit

__all__ = ["ProbeShape", "look_at_head", "probe_masks", "shaft_axis_cam", "sweep_trajectory"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ProbeShape:
    """Probe dimensions, metres: radius of head and shaft, articulation-to-tip length, shaft
    length behind the articulation."""

    radius: float = 0.005
    head_length: float = 0.030
    shaft_length: float = 0.30


def shaft_axis_cam(T_cam_head: FloatArray, lever_l1: float) -> FloatArray:
    """(3,) unit shaft axis (handle -> articulation) in the cam frame for lever l1 (rad)."""
    s_head = np.array([-math.sin(lever_l1), 0.0, math.cos(lever_l1)])
    return T_cam_head[:3, :3] @ s_head


def probe_masks(T_cam_head: FloatArray, lever_l1: float, K: FloatArray,
                dist: FloatArray | None, size_wh: tuple[int, int],
                shape: ProbeShape | None = None) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Exact (head, shaft) masks sampled at pixel centres; the head occludes the shaft.

    Args:
        T_cam_head: (4, 4) GT head pose. lever_l1: bend (rad). K: (3, 3). dist: OpenCV or None.
        size_wh: (width, height) px. shape: ProbeShape.

    Returns:
        (H, W) bool head mask and (H, W) bool shaft mask.
    """
    p = shape or ProbeShape()
    tip, h = T_cam_head[:3, 3], T_cam_head[:3, 2]
    A = tip - p.head_length * h
    head = silhouette_mask(tip, h, p.radius, p.head_length, K, dist, size_wh)
    shaft = silhouette_mask(A, shaft_axis_cam(T_cam_head, lever_l1), p.radius, p.shaft_length,
                            K, dist, size_wh)
    return head, shaft & ~head


def look_at_head(tip: FloatArray, h: FloatArray, n: FloatArray) -> FloatArray:
    """(4, 4) T_cam_head with tip, axis h and imaging-plane normal n (made orthogonal)."""
    return pose_matrix(rotation_from_axis_normal(np.asarray(h, float), np.asarray(n, float)),
                       np.asarray(tip, float))


def sweep_trajectory(num: int, rng: np.random.Generator, centre: FloatArray | None = None,
                     surface_normal: FloatArray | None = None, amplitude: float = 0.012,
                     fps: float = 25.0) -> tuple[FloatArray, FloatArray]:
    """Head poses of a probe swept over a planar surface (the MSPDR assumptions hold).

    The head lies flat on the plane (h perpendicular to its normal g, g towards the camera),
    the transducer faces the surface (x = -g) and the probe moves sideways, along the image
    plane's normal y = -unit(h x g), with a slow drift along h and a slow turn of h in the plane.

    Args:
        num: frames. rng: generator (random phases). centre: (3,) plane point, cam frame, m.
        surface_normal: (3,) plane normal (oriented here towards the camera).
        amplitude: sweep half-width, m. fps: frame rate.

    Returns:
        ((num, 4, 4) T_cam_head, (num,) timestamps in s).
    """
    c = np.array([0.0, 0.01, 0.11]) if centre is None else np.asarray(centre, float)
    g = unit(np.array([0.0, -0.5, -1.0]) if surface_normal is None
             else np.asarray(surface_normal, float))
    g = g if float(g @ -c) > 0 else -g
    e1 = unit(np.cross(g, [1.0, 0.0, 0.0]))
    e2 = np.cross(g, e1)
    t = np.arange(num) / fps
    ph = rng.uniform(0, 2 * math.pi, 3)
    yaw = 0.6 + 0.25 * np.sin(0.4 * t + ph[0])
    lateral = amplitude * np.sin(0.9 * t + ph[1])
    along = 0.6 * amplitude * np.sin(0.5 * t + ph[2])
    T = np.zeros((num, 4, 4))
    for i in range(num):
        h = math.cos(yaw[i]) * e1 + math.sin(yaw[i]) * e2
        y = -unit(np.cross(h, g))
        tip = c + lateral[i] * y + along[i] * h + 0.005 * g
        T[i] = pose_matrix(np.column_stack([np.cross(y, h), y, h]), tip)
    return T, t
