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
from scipy.optimize import least_squares, minimize

from algorithms.lup.result import LupResult
from algorithms.metrics import rotation_vector
from algorithms.spherocylinder import (
    capsule_hits,
    pixel_rays,
    project_points,
    ray_segment_distance,
)
from algorithms.tracking.frames import (
    axis_frame,
    cross3,
    rotate_about,
    rotation_from_axis_normal,
    unit,
)
from algorithms.tracking.shaft import ShaftLines

__all__ = ["LarlusOptions", "SixDofEstimate", "TransducerSide", "fit_head_on_contour",
           "head_on_shaft", "larlus_pose", "plane_normal_from_shaft", "pose_on_shaft"]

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
        max_bend_deg: largest angle between head and shaft axes the lever can make (the
            twin's l1 range is +-63 deg); a larger one says the head pose or the shaft lines
            are wrong (default 180: no limit).
        head_length: articulation-to-tip distance, m (locates the shaft axis at the
            articulation for the shaft's interpretation plane).
        refine_with_shaft: refine LUP's tip and axis so that the articulation
            A = tip - head_length h lies on the shaft's axis, i.e. at distance `radius` inside
            both silhouette tangent planes (n+- . A = -radius), weighed against LUP's
            covariance (`refine_pose_with_shaft`).
        radius: shaft radius, m.
        min_sd_plane: floor of the sd of n+- . A, m (model error: mesh, rendering).
        fit_contour: then fit the head pose to LUP's contour points and the shaft's tangent
            planes jointly (`fit_head_on_contour`; not in the thesis). On the registration
            study's images it takes LUP*'s mean tip / axis error from 1.1 mm / 1.0 deg to
            0.7 mm / 0.55 deg (docs/tracking.md); off by default. The head pose
            must already make a bend within the lever's range: a head pose the shaft
            contradicts (an occluded head) is not fitted.
        shaft_weight: weight of each shaft-plane residual (px) against one contour point's.
    """

    side: TransducerSide = TransducerSide.CONVEX
    follow_previous: bool = True
    min_bend_deg: float = 5.0
    max_bend_deg: float = 180.0
    head_length: float = 0.030
    refine_with_shaft: bool = True
    radius: float = 0.005
    min_sd_plane: float = 1e-4
    fit_contour: bool = False
    shaft_weight: float = 5.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_bend_deg < 90.0 or not self.head_length > 0:
            raise ValueError("min_bend_deg in [0, 90) and head_length > 0")
        if not self.min_bend_deg < self.max_bend_deg <= 180.0:
            raise ValueError("max_bend_deg in (min_bend_deg, 180]")
        if not self.shaft_weight >= 0:
            raise ValueError("shaft_weight must be >= 0")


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
    c = cross3(h, s)
    sn = math.sqrt(float(c @ c))
    bend = math.atan2(sn, float(h @ s))
    if sn < 1e-12:
        return np.full(3, np.nan), bend
    n = c / sn
    if prev_normal is not None and np.isfinite(prev_normal).all():
        n = n if float(n @ prev_normal) >= 0 else -n
    elif side is TransducerSide.CONCAVE:
        n = -n
    return n, bend


def _rotate(x: FloatArray, k: FloatArray, a: FloatArray) -> FloatArray:
    """Rodrigues for (N, 3) vectors x about one unit axis k by (N,) angles a."""
    c, sn = np.cos(a)[:, None], np.sin(a)[:, None]
    return x * c + np.cross(k, x) * sn + np.outer(x @ k, k) * (1.0 - c)


def _unit_rows(x: FloatArray) -> FloatArray:
    return x / np.sqrt(np.einsum("ij,ij->i", x, x))[:, None]


def _central_differences(h: FloatArray, m: FloatArray, v: FloatArray, tip: FloatArray,
                         R: FloatArray, sign: float, s: FloatArray, n_s: FloatArray,
                         shaft: ShaftLines, K: FloatArray,
                         eps: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Central-difference Jacobians of the self-rotation vector (3, 6) and of the shaft's depth
    tilt (6,) with respect to [w_m, w_v, phi_0, rho_0, phi_1, rho_1], all 12 sides at once."""
    P = np.concatenate([np.diag(eps), -np.diag(eps)])  # (12, 6)
    n = P.shape[0]
    hp = _rotate(_rotate(np.tile(h, (n, 1)), m, P[:, 0]), v, P[:, 1])
    normals = []
    for i in range(2):
        line, c = shaft.lines[i], shaft.centroids[i]
        phi = math.atan2(line[1], line[0]) + P[:, 2 + 2 * i]
        a, b = np.cos(phi), np.sin(phi)
        lines = np.column_stack([a, b, -(a * c[0] + b * c[1]) - P[:, 3 + 2 * i]])
        normals.append(_unit_rows(lines @ K))  # rows of K^T l: the interpretation normals
    sp = _unit_rows(np.cross(normals[0], normals[1]))
    sp *= np.where(np.einsum("ij,ij->i", sp, hp) >= 0, 1.0, -1.0)[:, None]
    z = _unit_rows(hp)
    y = sign * np.cross(hp, sp)
    y = _unit_rows(y - np.einsum("ij,ij->i", y, z)[:, None] * z)
    Rp = np.stack([np.cross(y, z), y, z], axis=-1)  # (12, 3, 3), columns x, y, z
    w = rotation_vector(Rp @ R.T)
    f = w @ np.column_stack([m, v, R[:, 2]])  # components along m, v, h of R
    a_p = s - (s @ n_s) * n_s
    b_p = sp - np.outer(sp @ n_s, n_s)
    g = np.arctan2(np.cross(a_p, b_p) @ n_s, b_p @ a_p)
    k = eps.size
    J = ((f[:k] - f[k:]) / (2 * eps[:, None])).T
    Jg = (g[:k] - g[k:]) / (2 * eps)
    return J, Jg


def refine_pose_with_shaft(tip: FloatArray, h: FloatArray, cov5: FloatArray,
                           shaft: ShaftLines, K: FloatArray, radius: float, head_length: float,
                           min_sd_plane: float = 1e-4,
                           iterations: int = 2) -> tuple[FloatArray, FloatArray, FloatArray]:
    """LUP's 5-DoF pose refined by the shaft: the articulation lies on the shaft's axis.

    The shaft's outward tangent planes n+- (through the optical centre) are at distance r from
    its axis, which passes through the articulation A = tip - L h: n+- . A = -r. Gauss-Newton
    on p = [d_tip (3), w_m, w_v] (LUP's parameters) minimises p^T C^-1 p + sum_i
    (n_i . A(p) + r)^2 / sd_i^2, with sd_i from the line's (phi, rho) covariance at A's image.
    LUP's weakest directions, the depth and the axis' tilt in depth, are the ones the two
    planes observe.

    Args:
        tip: (3,) m, h: (3,) unit axis, cov5: (5, 5) LUP covariance, all cam frame.
        shaft: ok ShaftLines. K: (3, 3). radius: r, m. head_length: L, m.
        min_sd_plane: floor of sd_i, m. iterations: Gauss-Newton steps.

    Returns:
        (tip, h, cov5) refined; the input unchanged where the system is degenerate.
    """
    m, v = axis_frame(tip, h)
    C = np.asarray(cov5, np.float64)
    C = 0.5 * (C + C.T) + np.diag([1e-14] * 3 + [1e-12] * 2)
    try:
        Ci = np.linalg.inv(C)
    except np.linalg.LinAlgError:
        return tip, h, cov5
    Nrm = np.stack([shaft.n_plus, shaft.n_minus])
    f = 0.5 * (K[0, 0] + K[1, 1])
    A0 = tip - head_length * h
    a_px = (K @ A0)[:2] / A0[2]
    sd = np.zeros(2)
    for i in range(2):
        line = shaft.lines[i]
        t_a = float((a_px - shaft.centroids[i]) @ np.array([-line[1], line[0]]))
        var_px = shaft.line_params_cov[2 * i + 1, 2 * i + 1] + (
            shaft.line_params_cov[2 * i, 2 * i] * t_a ** 2)
        sd[i] = max(A0[2] * math.sqrt(var_px) / f, min_sd_plane)
    W = np.diag(1.0 / sd ** 2)
    p = np.zeros(5)
    H = Ci
    for _ in range(iterations):
        hp = rotate_about(rotate_about(h, m, p[3]), v, p[4])
        A = tip + p[:3] - head_length * hp
        r = Nrm @ A + radius
        J = np.zeros((2, 5))
        J[:, :3] = Nrm
        J[:, 3] = -head_length * (Nrm @ cross3(m, hp))
        J[:, 4] = -head_length * (Nrm @ cross3(v, hp))
        H = Ci + J.T @ W @ J
        g = Ci @ p + J.T @ W @ r
        try:
            p = p - np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            return tip, h, cov5
    hp = unit(rotate_about(rotate_about(h, m, p[3]), v, p[4]))
    cov = np.linalg.inv(H)
    return tip + p[:3], hp, 0.5 * (cov + cov.T)


def fit_head_on_contour(tip: FloatArray, h: FloatArray, contour_px: FloatArray,
                        shaft: ShaftLines | None, K: FloatArray, radius: float,
                        head_length: float, shaft_weight: float = 5.0,
                        f_scale_px: float = 0.5) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The head pose fitted to its silhouette points and the shaft's tangent planes.

    Robust least squares (soft L1, scale `f_scale_px`) on p = [d_tip (3), w_m, w_v] (LUP's
    parameters, from (tip, h)) of two kinds of residual, both in pixels:
    - per contour point q, the distance of its viewing ray from the head's axis segment
      (A = tip - L h to tip) minus the radius, times f / depth at the closest point: zero
      where the ray grazes the capsule, so the lines and the tip's cap count alike;
    - per shaft tangent plane n+-, (n . A + r) f / A_z times `shaft_weight` (the articulation
      on the shaft's axis, as `refine_pose_with_shaft`; the lines are fitted to hundreds
      of pixels).
    LUP's own final refinement (`lup.refine.refine_pose`) fits the same points alone, each by
    its label (an infinite tangent plane for a line point, the cap's sphere for a cap
    point). This residual needs no label: a point labelled 'line' that lies on the cap, or
    beyond the articulation, is measured against the capsule it does lie on. Measured on
    the study's six images: with LUP's residuals in place of these (and the shaft planes),
    the mean tip / axis / theta errors are 0.84 mm / 0.72 deg / 1.03 deg, against 0.71 mm /
    0.55 deg / 0.80 deg with these; without the shaft planes the fit wanders (p6_pneumo's
    axis 4.7 deg off), so the joint fit is what pins the depth and the tilt in depth.

    Args:
        tip: (3,) m, h: (3,) unit axis, cam frame: the start. contour_px: (N, 2) undistorted
            silhouette points of the head (LUP's 'line+', 'line-' and 'cap' points).
        shaft: ShaftLines, or None (or not ok) for the contour alone. K: (3, 3).
        radius: r, m. head_length: L, m.

    Returns:
        (tip, h, cov5): cov5 the (5, 5) covariance of p at the fit (residual variance times
        (J^T J)^-1). The start unchanged, cov5 NaN, with fewer than six contour points.
    """
    C = np.asarray(contour_px, np.float64).reshape(-1, 2)
    tip, h = np.asarray(tip, np.float64), unit(np.asarray(h, np.float64))
    if len(C) < 6:
        return tip, h, np.full((5, 5), np.nan)
    K = np.asarray(K, np.float64)
    f = 0.5 * (K[0, 0] + K[1, 1])
    rays = _unit_rows(np.column_stack([C, np.ones(len(C))]) @ np.linalg.inv(K).T)
    Nrm = (np.stack([shaft.n_plus, shaft.n_minus]) if shaft is not None and shaft.ok
           else np.zeros((0, 3)))
    m, v = axis_frame(tip, h)
    scale = np.array([1e-3, 1e-3, 1e-3, 1.0, 1.0])  # tip in mm for the solver

    def pose(p: FloatArray) -> tuple[FloatArray, FloatArray]:
        q = p * scale
        return tip + q[:3], unit(rotate_about(rotate_about(h, m, q[3]), v, q[4]))

    def residuals(p: FloatArray) -> FloatArray:
        t, hp = pose(p)
        A = t - head_length * hp
        d, depth = ray_segment_distance(rays, A, head_length * hp)
        r_c = f * (d[0] - radius) / np.maximum(depth[0], 1e-6)
        r_s = shaft_weight * f * (Nrm @ A + radius) / max(float(A[2]), 1e-6)
        return np.concatenate([r_c, r_s])

    res = least_squares(residuals, np.zeros(5), loss="soft_l1", f_scale=f_scale_px)
    t, hp = pose(res.x)
    J = res.jac / scale  # d residual / d [tip (m), w (rad)]
    dof = max(len(res.fun) - 5, 1)
    try:
        cov = 2.0 * res.cost / dof * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((5, 5), np.nan)
    return t, hp, 0.5 * (cov + cov.T)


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
        SixDofEstimate; ok=False with 'head: <reason>', 'shaft: <reason>', 'shaft_straight'
        or 'bend_beyond_lever'.
    """
    o = options or LarlusOptions()
    if not lup.ok:
        return SixDofEstimate(False, f"head: {lup.reason}")
    if not shaft.ok:
        return SixDofEstimate(False, f"shaft: {shaft.reason}")
    K = np.asarray(K, np.float64)
    h, tip, cov5 = lup.axis, lup.tip, lup.cov
    if o.refine_with_shaft:
        tip, h, cov5 = refine_pose_with_shaft(tip, h, cov5, shaft, K, o.radius, o.head_length,
                                              o.min_sd_plane)
    prev = prev_normal if o.follow_previous else None

    def plane(h: FloatArray) -> tuple[FloatArray, FloatArray, float, str]:
        s = shaft.axis if float(shaft.axis @ h) >= 0 else -shaft.axis
        n, bend = plane_normal_from_shaft(h, s, o.side, prev)
        reason = ("shaft_straight" if not bend >= math.radians(o.min_bend_deg) else
                  "bend_beyond_lever" if bend > math.radians(o.max_bend_deg) else "")
        return s, n, bend, reason

    s, n, bend, reason = plane(h)
    if not reason and o.fit_contour:
        tip, h, cov_fit = fit_head_on_contour(tip, h, lup.silhouette_points, shaft, K,
                                              o.radius, o.head_length, o.shaft_weight)
        cov5 = cov_fit if np.isfinite(cov_fit).all() else cov5
        s, n, bend, reason = plane(h)
    if reason:
        return SixDofEstimate(False, reason, bend=bend)
    R = rotation_from_axis_normal(h, n)
    sign = 1.0 if float(n @ cross3(h, s)) > 0 else -1.0
    m, v = axis_frame(tip, h)
    # The shaft axis passes through the articulation, so its interpretation plane is (A, s).
    n_s = unit(cross3(tip - o.head_length * h, s))

    eps = np.array([1e-6, 1e-6, 1e-6, 1e-3, 1e-6, 1e-3])
    J, Jg = _central_differences(h, m, v, tip, R, sign, s, n_s, shaft, K, eps)
    S = np.zeros((6, 6))
    S[:2, :2] = cov5[3:5, 3:5]
    S[2:, 2:] = shaft.line_params_cov
    cov = np.zeros((6, 6))
    cov[:3, :3] = cov5[:3, :3]
    cov[3:, 3:] = J @ S @ J.T
    cov[:3, 3:] = cov5[:3, 3:5] @ J[:, :2].T
    cov[3:, :3] = cov[:3, 3:].T
    # w_m and w_v are LUP's (or the fit's) own: keep them rather than their linearisation.
    cov[3:5, 3:5] = cov5[3:5, 3:5]
    gvar = float(Jg[2:] @ shaft.line_params_cov @ Jg[2:])
    return SixDofEstimate(True, "", R=R, tip=tip.copy(), cov=cov, aux_axis=s,
                          aux_plane_normal=n_s, aux_tilt_var=gvar, bend=bend)


def head_on_shaft(mask_head: NDArray, shaft: ShaftLines, K: FloatArray,
                  dist: FloatArray | None, radius: float, head_length: float,
                  bend_deg: tuple[float, float] = (5.0, 63.0), margin_px: int = 30
                  ) -> tuple[FloatArray, FloatArray, float] | None:
    """The head pose on the shaft, for when LUP's pose does not fit the shaft (a bend the lever
    cannot make, e.g. LUP misled by a partly occluded head).

    The shaft's two tangent planes and its radius give its axis line in 3D (n+- . A = -r);
    the articulation A lies on it and the head axis h makes a bend within `bend_deg` with
    it. Of these poses, the one whose capsule's image best matches the head mask (IoU over
    the mask's bounding box grown by `margin_px`) is kept: a grid over the position of A
    along the axis (2 mm), both directions of the shaft, the bend (5 deg) and the azimuth
    about the shaft (12 deg) on every 4th pixel, then Nelder-Mead from the five best cells on
    every pixel. Three unknowns instead of LUP's five, and the head's silhouette lines are
    not used, so an occluded underside does not tilt the axis.

    Args:
        mask_head: (H, W) head mask of the distorted image. shaft: ok ShaftLines.
        K: (3, 3). dist: OpenCV coefficients or None. radius, head_length: m.
        bend_deg: (min, max) head-shaft bend of the lever, deg.

    Returns:
        (tip (3,), h (3,) unit, IoU) in the cam frame, or None without head pixels, shaft
        or an admissible pose in front of the camera.
    """
    m = np.asarray(mask_head) != 0
    if not shaft.ok or not m.any():
        return None
    K = np.asarray(K, np.float64)
    H, W = m.shape
    N = np.stack([shaft.n_plus, shaft.n_minus])
    X0 = np.linalg.lstsq(N, np.full(2, -radius), rcond=None)[0]  # the axis point nearest C
    s = unit(shaft.axis)
    vs, us = np.nonzero(m)
    u0, u1 = max(int(us.min()) - margin_px, 0), min(int(us.max()) + margin_px, W - 1)
    v0, v1 = max(int(vs.min()) - margin_px, 0), min(int(vs.max()) + margin_px, H - 1)
    rays_all = pixel_rays(K, dist, (W, H))

    def roi(step: int) -> tuple[FloatArray, NDArray[np.bool_]]:
        vv, uu = np.mgrid[v0:v1 + 1:step, u0:u1 + 1:step]
        return rays_all[(vv * W + uu).ravel()], m[vv, uu].ravel()

    # Positions of A along the axis whose image falls in the box, every 2 mm.
    lam = np.arange(-0.3, 0.3, 0.002)
    P = X0 + lam[:, None] * s
    front = P[:, 2] > 0.01
    lam, P = lam[front], P[front]
    if not len(lam):
        return None
    uv = project_points(P, K, dist)
    lam = lam[(uv[:, 0] >= u0) & (uv[:, 0] <= u1) & (uv[:, 1] >= v0) & (uv[:, 1] <= v1)]
    if not len(lam):
        return None
    lo, hi = np.radians(bend_deg)

    def axis_of(sd: FloatArray, beta: FloatArray, phi: FloatArray) -> FloatArray:
        a = unit(cross3(sd, np.array([1.0, 0, 0]) if abs(sd[0]) < 0.9 else np.array([0, 1.0, 0])))
        b = cross3(sd, a)
        return (np.cos(beta)[..., None] * sd + np.sin(beta)[..., None]
                * (np.cos(phi)[..., None] * a + np.sin(phi)[..., None] * b))

    def iou(rays: FloatArray, obs: NDArray[np.bool_], A: FloatArray, h: FloatArray) -> FloatArray:
        hit = capsule_hits(rays, A, head_length * h, radius)
        return (hit & obs).sum(1) / np.maximum((hit | obs).sum(1), 1)

    rays4, obs4 = roi(4)
    beta, phi = np.meshgrid(np.arange(lo, hi + 1e-9, np.radians(5.0)),
                            np.radians(np.arange(0.0, 360.0, 12.0)))
    beta, phi = beta.ravel(), phi.ravel()
    cells = []
    for sign in (1.0, -1.0):
        h = axis_of(sign * s, beta, phi)
        for lm in lam:
            A = X0 + lm * s
            score = iou(rays4, obs4, np.broadcast_to(A, h.shape), h)
            k = int(np.argmax(score))
            cells.append((float(score[k]), float(lm), sign, float(beta[k]), float(phi[k])))
    cells.sort(key=lambda c: -c[0])
    rays1, obs1 = roi(1)
    best = (-1.0, X0, s)
    for _, lm, sign, b0, p0 in cells[:5]:
        def cost(x: FloatArray, sign: float = sign) -> float:
            if not lo <= x[1] <= hi:
                return 1.0
            h = axis_of(sign * s, np.array([x[1]]), np.array([x[2]]))
            return -float(iou(rays1, obs1, (X0 + x[0] * s)[None], h)[0])

        x0 = np.array([lm, b0, p0])
        simplex = np.vstack([x0, x0 + np.diag([1e-3, np.radians(2.0), np.radians(4.0)])])
        r = minimize(cost, x0, method="Nelder-Mead", options={
            "initial_simplex": simplex, "xatol": 1e-4, "fatol": 1e-4, "maxiter": 200})
        if -r.fun > best[0]:
            h = axis_of(sign * s, np.array([r.x[1]]), np.array([r.x[2]]))[0]
            best = (-float(r.fun), X0 + r.x[0] * s, h)
    score, A, h = best
    if score <= 0.0:
        return None
    return A + head_length * h, h, score


def pose_on_shaft(mask_head: NDArray, shaft: ShaftLines, K: FloatArray,
                  dist: FloatArray | None, options: LarlusOptions | None = None
                  ) -> SixDofEstimate:
    """The 6-DoF pose of `head_on_shaft` (bend within the options' [min_bend_deg,
    max_bend_deg]) with its sixth DoF from the shaft, as `larlus_pose` gives it. There is no
    covariance (NaN): the pose is for a single-frame use such as the registration's start,
    not for the tracker's filters.

    Returns:
        SixDofEstimate; ok=False with 'shaft: <reason>' or 'no_pose_on_shaft'.
    """
    o = options or LarlusOptions()
    if not shaft.ok:
        return SixDofEstimate(False, f"shaft: {shaft.reason}")
    max_bend = min(o.max_bend_deg, 89.0)  # the plane of h and s needs h . s > 0
    found = head_on_shaft(mask_head, shaft, K, dist, o.radius, o.head_length,
                          (o.min_bend_deg, max_bend))
    if found is None:
        return SixDofEstimate(False, "no_pose_on_shaft")
    tip, h, _ = found
    s = shaft.axis if float(shaft.axis @ h) >= 0 else -shaft.axis
    n, bend = plane_normal_from_shaft(h, s, o.side)
    return SixDofEstimate(True, "", R=rotation_from_axis_normal(h, n), tip=tip, aux_axis=s,
                          bend=bend)
