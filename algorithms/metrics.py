# Pose errors of thesis Sec. 2.4.1. Position: dt = t_est - t_gt in the frame [w, t_hat, m] at the
# GT tip (t_hat = unit(t), m = unit(t x h) the normal of the interpretation plane of the head
# axis, w = t_hat x m). Orientation: the rotation vector of R_est R_gt^T (or, for 5-DoF, of the
# shortest rotation h_gt -> h_est) in the frame [m, v, h] with v = h x m.
"""Evaluation metrics: LUS probe pose errors (thesis Sec. 2.4.1) and silhouette IoU."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from algorithms.spherocylinder import silhouette_mask

__all__ = [
    "PoseErrors",
    "error_frames",
    "pose_errors",
    "reprojected_iou",
    "rotation_vector",
    "silhouette_iou",
]

FloatArray = NDArray[np.float64]


def _unit(v: FloatArray) -> FloatArray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def error_frames(tip_gt: FloatArray, axis_gt: FloatArray
                 ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Axes (w, t_hat, m, v) of the Sec. 2.4.1 error frames at the GT pose.

    Args:
        tip_gt: (..., 3) GT hemisphere centre, cam frame, metres.
        axis_gt: (..., 3) GT unit head axis, cam frame.

    Returns:
        (..., 3) each: w = t_hat x m (in-plane lateral), t_hat = unit(tip) (in-plane depth),
        m = unit(tip x axis) (out-of-plane / in-plane rotation axis), v = axis x m
        (out-of-plane rotation axis).
    """
    t_hat = _unit(tip_gt)
    m = _unit(np.cross(tip_gt, axis_gt))
    return np.cross(t_hat, m), t_hat, m, np.cross(_unit(axis_gt), m)


def rotation_vector(R: FloatArray) -> FloatArray:
    """(..., 3) axis-angle vectors of (..., 3, 3) rotation matrices (angle in [0, pi])."""
    R = np.asarray(R, dtype=np.float64)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = np.linalg.norm(w, axis=-1)
    # |w| = 2 sin(angle) and trace = 1 + 2 cos(angle): atan2 keeps full precision for small
    # angles, where arccos of the trace alone loses half the digits.
    ang = np.arctan2(0.5 * s, 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0))
    small = s < 1e-12
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(small[..., None], 0.5 * w, w * (ang / np.where(small, 1.0, s))[..., None])
    near_pi = (ang > np.pi - 1e-6)
    if np.any(near_pi):
        # sin(angle) ~ 0: recover the axis from the symmetric part, R = 2 a a^T - I.
        B = 0.5 * (R + np.eye(3))
        a = np.sqrt(np.clip(np.diagonal(B, axis1=-2, axis2=-1), 0.0, None))
        i = np.argmax(a, axis=-1)
        col = np.take_along_axis(B, i[..., None, None].repeat(3, axis=-1), axis=-2)[..., 0, :]
        ax = _unit(col)
        out = np.where(near_pi[..., None], np.pi * ax, out)
    return out


@dataclass(frozen=True, slots=True)
class PoseErrors:
    """Signed pose errors of Sec. 2.4.1 (scalars or (N,) arrays), metres and radians.

    Attributes:
        out_of_plane: dt . m.
        in_plane_lateral: dt . w.
        in_plane_depth: dt . t_hat.
        in_plane_rot: rotation about m.
        out_of_plane_rot: rotation about v.
        self_rot: rotation about h (0 for 5-DoF estimates).
    """

    out_of_plane: FloatArray
    in_plane_lateral: FloatArray
    in_plane_depth: FloatArray
    in_plane_rot: FloatArray
    out_of_plane_rot: FloatArray
    self_rot: FloatArray

    def __post_init__(self) -> None:
        shapes = {np.shape(getattr(self, f)) for f in self.__slots__}
        if len(shapes) != 1:
            raise ValueError(f"all error components must share one shape, got {shapes}")

    def summary_mm_deg(self) -> dict[str, dict[str, float]]:
        """Per component, in mm and degrees (report units): the mean absolute error `mae`, the
        signed mean `mean` (bias) and the sd `sd` of the signed error; NaNs are left out."""
        out = {}
        for name in self.__slots__:
            a = np.asarray(getattr(self, name), dtype=np.float64).ravel()
            a = a[np.isfinite(a)]
            k = 1e3 if name in ("out_of_plane", "in_plane_lateral", "in_plane_depth") else (
                180.0 / np.pi)
            unit = "mm" if k == 1e3 else "deg"
            nan = float("nan")
            out[f"{name}_{unit}"] = {
                "mae": float(np.abs(a).mean() * k) if a.size else nan,
                "mean": float(a.mean() * k) if a.size else nan,
                "sd": float(a.std() * k) if a.size else nan,
            }
        return out


def pose_errors(tip_est: FloatArray, axis_est: FloatArray, tip_gt: FloatArray,
                axis_gt: FloatArray, R_est: FloatArray | None = None,
                R_gt: FloatArray | None = None) -> PoseErrors:
    """Pose errors of thesis Sec. 2.4.1, broadcast over leading dimensions.

    Args:
        tip_est, tip_gt: (..., 3) hemisphere centres, cam frame, metres.
        axis_est, axis_gt: (..., 3) head axes, cam frame (normalised here).
        R_est, R_gt: optional (..., 3, 3) full head rotations R_cam_head (head +z = axis);
            given both, the self-rotation is measured too, else the rotation is the shortest
            one taking axis_gt to axis_est and self_rot is 0.

    Returns:
        PoseErrors of the leading shape.
    """
    tip_est, tip_gt = np.asarray(tip_est, float), np.asarray(tip_gt, float)
    a_est, a_gt = _unit(np.asarray(axis_est, float)), _unit(np.asarray(axis_gt, float))
    w, t_hat, m, v = error_frames(tip_gt, a_gt)
    dt = tip_est - tip_gt
    if R_est is not None and R_gt is not None:
        rv = rotation_vector(np.asarray(R_est) @ np.swapaxes(np.asarray(R_gt), -1, -2))
    else:
        c = np.cross(a_gt, a_est)
        s = np.linalg.norm(c, axis=-1, keepdims=True)
        ang = np.arctan2(s, (a_gt * a_est).sum(-1, keepdims=True))
        rv = np.where(s > 1e-15, c / np.where(s > 1e-15, s, 1.0) * ang, 0.0)

    def dot(a: FloatArray, b: FloatArray) -> FloatArray:
        return (a * b).sum(-1)

    return PoseErrors(out_of_plane=dot(dt, m), in_plane_lateral=dot(dt, w),
                      in_plane_depth=dot(dt, t_hat), in_plane_rot=dot(rv, m),
                      out_of_plane_rot=dot(rv, v), self_rot=dot(rv, a_gt))


def silhouette_iou(mask_a: NDArray, mask_b: NDArray) -> float:
    """Intersection over union of two (H, W) masks; 1.0 when both are empty."""
    a, b = np.asarray(mask_a, bool), np.asarray(mask_b, bool)
    if a.shape != b.shape:
        raise ValueError(f"mask shapes differ: {a.shape} vs {b.shape}")
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union


def reprojected_iou(mask: NDArray, tip_cam: FloatArray, axis_cam: FloatArray, radius: float,
                    length: float, K: FloatArray, dist: FloatArray | None = None) -> float:
    """IoU of an observed (H, W) mask and the spherocylinder rendered at an estimated pose.

    Args:
        mask: (H, W) observed probe-head mask.
        tip_cam, axis_cam: (3,) estimated tip (m) and head axis, cam frame.
        radius, length: head radius and distance between the hemisphere centres, metres.
        K: (3, 3). dist: OpenCV distortion or None.
    """
    m = np.asarray(mask, bool)
    pred = silhouette_mask(tip_cam, axis_cam, radius, length, K, dist, (m.shape[1], m.shape[0]))
    return silhouette_iou(m, pred)
