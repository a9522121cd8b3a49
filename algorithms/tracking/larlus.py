# LUP* (thesis 4.3.1): with lever l2 at rest the imaging plane contains the head axis h and the
# shaft axis s, so its normal is n = +-unit(h x s) and R_cam_head = [n x h, n, h]. The sign is a
# convention (TransducerSide): CONVEX puts the transducer (+x) on the outside of the bend,
# x . s > 0, i.e. n = +unit(h x s). Cam frame (OpenCV) throughout.
"""Sixth DoF from the shaft (LUP*) and the covariance of the 6-DoF pose it gives."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from numpy.typing import NDArray

from algorithms.lup.result import LupResult
from algorithms.tracking.frames import (
    axis_frame,
    rotate_about,
    rotation_from_axis_normal,
    self_rotation_between,
    signed_angle,
    unit,
)
from algorithms.tracking.shaft import ShaftLines, perturb_line, shaft_axis_from_lines

__all__ = ["LarlusOptions", "SixDofEstimate", "TransducerSide", "larlus_pose",
           "plane_normal_from_shaft"]

FloatArray = NDArray[np.float64]


class TransducerSide(Enum):
    """Which side of the head bend the transducer (+x of `head`) faces.

    CONVEX: the outside of the bend, x . s > 0 (the twin's probe with lever l1 < 0).
    CONCAVE: the inside of the bend, x . s < 0 (the twin's probe with l1 > 0).
    """

    CONVEX = "convex"
    CONCAVE = "concave"


@dataclass(frozen=True, slots=True)
class LarlusOptions:
    """Settings of LUP*.

    Attributes:
        side: sign convention of the normal when no previous normal is given.
        follow_previous: given a previous normal, take the sign closest to it (keeps the plane
            continuous when the lever passes through zero bend, where h x s flips).
        min_bend_deg: smallest angle between head and shaft axes; below it h x s is noise and
            the sixth DoF is unobservable from the shaft.
        head_length: articulation-to-tip distance, m (locates the shaft axis at the
            articulation for the shaft's interpretation plane).
    """

    side: TransducerSide = TransducerSide.CONVEX
    follow_previous: bool = True
    min_bend_deg: float = 5.0
    head_length: float = 0.030

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_bend_deg < 90.0 or not self.head_length > 0:
            raise ValueError("min_bend_deg in [0, 90) and head_length > 0")


def _nan(*shape: int) -> FloatArray:
    return np.full(shape, np.nan)


@dataclass(frozen=True, slots=True)
class SixDofEstimate:
    """A single-frame 6-DoF head pose (before filtering).

    Attributes:
        ok: whether a 6-DoF pose is given; reason: '' when ok, else why not.
        R: (3, 3) R_cam_head. tip: (3,) tip centre, cam frame, m.
        cov: (6, 6) covariance of [tip (m, cam frame), w_m, w_v, w_h (rad)], w_h the
            self-rotation about h; the 5x5 block is LUP's.
        aux_axis: (3,) the second axis that fixed the sixth DoF: the oriented shaft axis s
            (LARLUS) or the trajectory-plane normal g (MSPDR), cam frame.
        aux_plane_normal: (3,) normal about which aux_axis tilts in depth (the shaft's
            interpretation plane, LARLUS), NaN for MSPDR.
        aux_tilt_var: variance (rad^2) of that depth tilt, NaN for MSPDR.
        bend: angle between h and aux_axis (LARLUS) or between h and the plane (MSPDR), rad.
    """

    ok: bool
    reason: str
    R: FloatArray = field(default_factory=lambda: _nan(3, 3))
    tip: FloatArray = field(default_factory=lambda: _nan(3))
    cov: FloatArray = field(default_factory=lambda: _nan(6, 6))
    aux_axis: FloatArray = field(default_factory=lambda: _nan(3))
    aux_plane_normal: FloatArray = field(default_factory=lambda: _nan(3))
    aux_tilt_var: float = math.nan
    bend: float = math.nan

    def __post_init__(self) -> None:
        if self.R.shape != (3, 3) or self.cov.shape != (6, 6):
            raise ValueError("R must be (3, 3) and cov (6, 6)")
        for name in ("tip", "aux_axis", "aux_plane_normal"):
            if getattr(self, name).shape != (3,):
                raise ValueError(f"{name} must have shape (3,)")
        if self.ok != (self.reason == ""):
            raise ValueError("reason must be '' exactly when ok")


def plane_normal_from_shaft(h: FloatArray, s: FloatArray, side: TransducerSide,
                            prev_normal: FloatArray | None = None) -> tuple[FloatArray, float]:
    """Imaging-plane normal n = +-unit(h x s) and the bend angle between h and s.

    Args:
        h: (3,) unit head axis (articulation -> tip), cam frame.
        s: (3,) shaft axis, either sign (oriented here so that s . h > 0, true for bends below
            90 deg).
        side: sign convention used when `prev_normal` is None.
        prev_normal: optional (3,) previous normal; the sign with n . prev >= 0 is taken.

    Returns:
        ((3,) unit normal, bend angle in rad). The normal is NaN for a straight head.
    """
    s = s if float(s @ h) >= 0 else -s
    c = np.cross(h, s)
    sn = float(np.linalg.norm(c))
    bend = math.atan2(sn, float(h @ s))
    if sn < 1e-12:
        return np.full(3, np.nan), bend
    n = c / sn
    if prev_normal is not None and np.isfinite(prev_normal).all():
        n = n if float(n @ prev_normal) >= 0 else -n
    elif side is TransducerSide.CONCAVE:
        n = -n
    return n, bend


def larlus_pose(lup: LupResult, shaft: ShaftLines, K: FloatArray,
                options: LarlusOptions | None = None,
                prev_normal: FloatArray | None = None) -> SixDofEstimate:
    """LUP*: the 6-DoF head pose from a LUP 5-DoF pose and the shaft's silhouette lines.

    The rotation covariance is propagated to first order (central differences) from LUP's
    (w_m, w_v) covariance and the shaft lines' (phi, rho) covariance.

    Args:
        lup: LupResult (ok) of the head. shaft: ShaftLines (ok). K: (3, 3) intrinsics.
        options: LarlusOptions. prev_normal: optional (3,) previous imaging-plane normal.

    Returns:
        SixDofEstimate; ok=False with 'head: <reason>', 'shaft: <reason>' or 'shaft_straight'.
    """
    o = options or LarlusOptions()
    if not lup.ok:
        return SixDofEstimate(False, f"head: {lup.reason}")
    if not shaft.ok:
        return SixDofEstimate(False, f"shaft: {shaft.reason}")
    K = np.asarray(K, np.float64)
    h, tip = lup.axis, lup.tip
    s = shaft.axis if float(shaft.axis @ h) >= 0 else -shaft.axis
    n, bend = plane_normal_from_shaft(h, s, o.side, prev_normal if o.follow_previous else None)
    if not bend >= math.radians(o.min_bend_deg):
        return SixDofEstimate(False, "shaft_straight", bend=bend)
    R = rotation_from_axis_normal(h, n)
    sign = 1.0 if float(n @ np.cross(h, s)) > 0 else -1.0
    m, v = axis_frame(tip, h)
    # The shaft axis passes through the articulation, so its interpretation plane is (A, s).
    n_s = unit(np.cross(tip - o.head_length * h, s))

    def rotation(p: FloatArray) -> tuple[FloatArray, FloatArray]:
        hp = rotate_about(rotate_about(h, m, p[0]), v, p[1])
        lines = np.stack([perturb_line(shaft.lines[i], shaft.centroids[i], p[2 + 2 * i],
                                       p[3 + 2 * i]) for i in range(2)])
        sp = shaft_axis_from_lines(lines, K)[2]
        sp = sp if float(sp @ hp) >= 0 else -sp
        return rotation_from_axis_normal(hp, sign * np.cross(hp, sp)), sp

    eps = np.array([1e-6, 1e-6, 1e-6, 1e-3, 1e-6, 1e-3])
    J = np.zeros((3, 6))
    Jg = np.zeros(6)
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps[k]
        (Rp, sp), (Rm, sm) = rotation(d), rotation(-d)
        J[:, k] = (self_rotation_between(Rp, R, tip) - self_rotation_between(Rm, R, tip)) / (
            2 * eps[k])
        Jg[k] = (signed_angle(s, sp, n_s) - signed_angle(s, sm, n_s)) / (2 * eps[k])
    S = np.zeros((6, 6))
    S[:2, :2] = lup.cov[3:5, 3:5]
    S[2:, 2:] = shaft.line_params_cov
    cov = np.zeros((6, 6))
    cov[:3, :3] = lup.cov[:3, :3]
    cov[3:, 3:] = J @ S @ J.T
    cov[:3, 3:] = lup.cov[:3, 3:5] @ J[:, :2].T
    cov[3:, :3] = cov[:3, 3:].T
    # w_m and w_v are LUP's own: keep its values rather than their linearisation.
    cov[3:5, 3:5] = lup.cov[3:5, 3:5]
    gvar = float(Jg[2:] @ shaft.line_params_cov @ Jg[2:])
    return SixDofEstimate(True, "", R=R, tip=tip.copy(), cov=cov, aux_axis=s,
                          aux_plane_normal=n_s, aux_tilt_var=gvar, bend=bend)
