# Head frame from its axis and the imaging-plane normal: z = h, y = n (the normal of the head's x-z
# image plane), x = y x z (towards the transducer), R_cam_head = [x y z]; and the 6x6 pose
# covariance over [tip (m, cam), w_m, w_v, w_h (rad)], the LUP 5x5 extended by self-rotation.
"""Shared geometry of the 6-DoF trackers: head frames, rotations, pose covariance and gating."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from algorithms.metrics import rotation_vector

__all__ = [
    "COV_MM_DEG",
    "axis_frame",
    "cross3",
    "covariance_norm_mm_deg",
    "pose_matrix",
    "rotate_about",
    "rotation_from_axis_normal",
    "self_rotation_between",
    "signed_angle",
    "unit",
]

FloatArray = NDArray[np.float64]

# Scales of [tip (m), w (rad)] to [mm, deg]: the gate compares mm^2 and deg^2 on one footing.
COV_MM_DEG = np.array([1e3, 1e3, 1e3, 180.0 / math.pi, 180.0 / math.pi, 180.0 / math.pi])


def cross3(a: FloatArray, b: FloatArray) -> FloatArray:
    """a x b of two (3,) vectors (np.cross's generic axis handling costs ~10x more)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def unit(v: FloatArray) -> FloatArray:
    """v / |v| over the last axis."""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def axis_frame(tip: FloatArray, axis: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(m, v) of thesis Sec. 2.4.1: m = unit(tip x h) (in-plane rotation axis), v = h x m."""
    m = unit(cross3(tip, axis))
    return m, cross3(axis, m)


def rotate_about(v: FloatArray, k: FloatArray, angle: float) -> FloatArray:
    """Rodrigues: (3,) or (N, 3) vectors v rotated by `angle` (rad) about the unit axis k."""
    c, s = math.cos(angle), math.sin(angle)
    if v.ndim == 1:
        return v * c + cross3(k, v) * s + (v @ k) * (1.0 - c) * k
    return v * c + np.cross(k, v) * s + np.outer(v @ k, k).reshape(v.shape) * (1.0 - c)


def signed_angle(a: FloatArray, b: FloatArray, k: FloatArray) -> float:
    """Angle (rad, in (-pi, pi]) rotating a onto b about k, after projecting both onto k^perp."""
    a_p = a - (a @ k) * k
    b_p = b - (b @ k) * k
    return math.atan2(float(cross3(a_p, b_p) @ k), float(a_p @ b_p))


def rotation_from_axis_normal(h: FloatArray, n: FloatArray) -> FloatArray:
    """R_cam_head with head +z = h and +y = n made orthogonal to h (Gram-Schmidt on n).

    Args:
        h: (3,) head axis, cam frame (normalised here).
        n: (3,) imaging-plane normal, not parallel to h.

    Returns:
        (3, 3) rotation [x, y, z] with x = y x z (towards the transducer).
    """
    z = unit(np.asarray(h, np.float64))
    y = unit(n - (n @ z) * z)
    return np.column_stack([cross3(y, z), y, z])


def pose_matrix(R: FloatArray, t: FloatArray) -> FloatArray:
    """(4, 4) T from (3, 3) R and (3,) t."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def self_rotation_between(R_a: FloatArray, R_b: FloatArray, tip: FloatArray) -> FloatArray:
    """Rotation vector of R_a R_b^T in [m, v, h] of (tip, h_b)."""
    m, v = axis_frame(tip, R_b[:, 2])
    w = rotation_vector(R_a @ R_b.T)
    return np.array([w @ m, w @ v, w @ R_b[:, 2]])


def covariance_norm_mm_deg(cov: FloatArray) -> float:
    """Spectral norm of a (6, 6) pose covariance in mm^2 / deg^2 (inf when not finite).

    This is the `norm(Sigma) < tau` of Algorithms 3 and 4 with tip and rotation on one scale:
    tau = 9 means no direction is more uncertain than a 3 mm or 3 deg sd.
    """
    c = np.asarray(cov, dtype=np.float64)
    if c.shape != (6, 6):
        raise ValueError(f"cov must be (6, 6), got {c.shape}")
    if not np.isfinite(c).all():
        return math.inf
    return float(np.linalg.norm(c * np.outer(COV_MM_DEG, COV_MM_DEG), 2))
