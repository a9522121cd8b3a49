# Minimises sum_i rho(f * e_i(x)) over the 5-DoF pose x = [tip (3), w_m, w_v], where e_i is the
# angular distance of contour ray i to the predicted spherocylinder silhouette: m+-(x) . s_i for
# line points (m+- the tangent-plane normals) and angle(s_i, tip) - asin(r/|tip|) for cap points;
# rho is Huber, f the focal length (so residuals are in pixels).
"""Nonlinear full-silhouette refinement of the LUP pose, and its covariance."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from algorithms.lup.hemisphere import cap_residuals

__all__ = [
    "RefinedPose",
    "axis_frame",
    "cross",
    "perturb_axis",
    "refine_pose",
    "silhouette_jacobian",
    "silhouette_residuals",
    "tangent_planes_batch",
]

FloatArray = NDArray[np.float64]
_BIG = 1.0  # residual (rad) when the pose admits no tangent planes; far beyond any inlier


def axis_frame(tip: FloatArray, axis: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(m, v) of thesis Sec. 2.4.1: m = unit(tip x axis), v = axis x m."""
    m = cross(tip, axis)
    m = m / np.linalg.norm(m)
    return m, cross(axis, m)


def perturb_axis(axis: FloatArray, m: FloatArray, v: FloatArray, w_m: float,
                 w_v: float) -> FloatArray:
    """Axis rotated by w_m about m (moves it along -v) and w_v about v (along +m), to first order
    exactly, then renormalised."""
    a = axis - w_m * v + w_v * m
    return a / np.linalg.norm(a)


def cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """Cross product over the last axis; np.cross's generality costs ~10 us a call."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def tangent_planes_batch(tips: FloatArray, axes: FloatArray, radius: float
                         ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """`algorithms.spherocylinder.tangent_plane_normals` over (M, 3) tips and unit axes.

    Returns:
        (m_plus (M, 3), m_minus (M, 3), ok (M,)); rows with ok False are meaningless.
    """
    cperp = tips - (tips * axes).sum(1, keepdims=True) * axes
    rho = np.sqrt((cperp * cperp).sum(1))
    ok = rho > radius * (1.0 + 1e-12)
    rho_s = np.where(ok, rho, 1.0)
    ch = cperp / rho_s[:, None]
    side = cross(axes, ch)
    q = np.where(ok, radius / rho_s, 0.0)
    beta = np.sqrt(1.0 - q * q)
    mp = -q[:, None] * ch + beta[:, None] * side
    mm = -q[:, None] * ch - beta[:, None] * side
    return mp, mm, ok


def silhouette_residuals(x: FloatArray, rays: FloatArray, kind: NDArray[np.int8],
                         radius: float, frame: tuple[FloatArray, FloatArray, FloatArray]
                         ) -> FloatArray:
    """Angular residuals (rad) of classified contour rays under poses x.

    Args:
        x: (5,) or (M, 5) [tip (m), w_m, w_v (rad)] relative to the axis and (m, v) in `frame`.
        rays: (N, 3) unit rays, cam frame.
        kind: (N,) +1 for line+, -1 for line-, 0 for cap.
        radius: metres.
        frame: (axis0, m0, v0) the linearisation frame.

    Returns:
        (N,) or (M, N) signed residuals, positive outside the predicted silhouette.
    """
    X = np.atleast_2d(x)
    order = np.argsort(_RANK[kind + 1], kind="stable")
    n1, n2 = int(np.count_nonzero(kind == 1)), int(np.count_nonzero(kind == -1))
    out = np.empty((X.shape[0], rays.shape[0]))
    out[:, order] = _residuals_sorted(X, rays[order], n1, n2, radius, frame)
    return out[0] if np.ndim(x) == 1 else out


# Sort key of kind (-1, 0, +1) -> (1, 2, 0): line+ first, then line-, then cap.
_RANK = np.array([1, 2, 0])


def _residuals_sorted(X: FloatArray, rays: FloatArray, n1: int, n2: int, radius: float,
                      frame: tuple[FloatArray, FloatArray, FloatArray]) -> FloatArray:
    # `silhouette_residuals` for rays sorted as [line+ (n1), line- (n2), cap]: slices, no
    # fancy-index copies, which is most of the refinement's cost otherwise.
    tips = X[:, :3]
    axes = frame[0][None, :] - X[:, 3:4] * frame[2][None, :] + X[:, 4:5] * frame[1][None, :]
    axes = axes / np.sqrt((axes * axes).sum(1))[:, None]
    mp, mm, ok = tangent_planes_batch(tips, axes, radius)
    out = np.empty((X.shape[0], rays.shape[0]))
    k = n1 + n2
    out[:, :n1] = mp @ rays[:n1].T
    out[:, n1:k] = mm @ rays[n1:k].T
    if not ok.all():
        out[~ok, :k] = _BIG
    if rays.shape[0] > k:
        out[:, k:] = cap_residuals(rays[k:], tips, radius)
    return out


_STEPS = np.array([1e-7, 1e-7, 1e-7, 1e-6, 1e-6])
_PROBE = np.vstack([np.zeros(5), np.diag(_STEPS)])


def _residuals_and_jacobian(x: FloatArray, args: tuple) -> tuple[FloatArray, FloatArray]:
    # One batched evaluation at x and its five forward-difference neighbours; args are those
    # of _residuals_sorted after X.
    R = _residuals_sorted(x[None, :] + _PROBE, *args)
    return R[0], ((R[1:] - R[0][None, :]) / _STEPS[:, None]).T


def _sorted_args(rays: FloatArray, kind: NDArray[np.int8], radius: float,
                 frame: tuple[FloatArray, FloatArray, FloatArray]
                 ) -> tuple[tuple, NDArray[np.intp]]:
    order = np.argsort(_RANK[kind + 1], kind="stable")
    n1, n2 = int(np.count_nonzero(kind == 1)), int(np.count_nonzero(kind == -1))
    return (rays[order], n1, n2, radius, frame), order


def silhouette_jacobian(tip: FloatArray, axis: FloatArray, rays: FloatArray,
                        kind: NDArray[np.int8], radius: float
                        ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Jacobian of `silhouette_residuals` at (tip, axis).

    Returns:
        (J, m, v): J is (N, 5), rad per [m, m, m, rad, rad] of [tip, w_m, w_v]; (m, v) the
        rotation axes of w_m and w_v (thesis Sec. 2.4.1 frame).
    """
    axis = axis / np.linalg.norm(axis)
    m, v = axis_frame(tip, axis)
    args, order = _sorted_args(rays, kind, radius, (axis, m, v))
    J = np.empty((rays.shape[0], 5))
    J[order] = _residuals_and_jacobian(np.r_[tip, 0.0, 0.0], args)[1]
    return J, m, v


@dataclass(frozen=True, slots=True)
class RefinedPose:
    """Result of the refinement.

    Attributes:
        tip: (3,) metres, cam frame. axis: (3,) unit.
        cov: (5, 5) covariance of [tip (m), w_m, w_v (rad)] about (tip, axis).
        rms_px: RMS residual of the points with Huber weight 1, pixels.
        iterations: Gauss-Newton iterations run.
    """

    tip: FloatArray
    axis: FloatArray
    cov: FloatArray
    rms_px: float
    iterations: int

    def __post_init__(self) -> None:
        if self.tip.shape != (3,) or self.axis.shape != (3,) or self.cov.shape != (5, 5):
            raise ValueError("tip (3,), axis (3,), cov (5, 5)")


def _huber_weights(r_px: FloatArray, k: float) -> FloatArray:
    a = np.abs(r_px)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))


def refine_pose(rays: FloatArray, kind: NDArray[np.int8], tip0: FloatArray, axis0: FloatArray,
                radius: float, focal_px: float, huber_px: float = 1.0,
                max_iterations: int = 10) -> RefinedPose:
    """Levenberg-Marquardt with Huber IRLS weights on the full silhouette; with
    max_iterations = 0 it only evaluates the covariance at (tip0, axis0).

    Args:
        rays: (N, 3) unit rays of the classified contour points, cam frame.
        kind: (N,) +1 line+, -1 line-, 0 cap.
        tip0, axis0: (3,) starting pose.
        radius: metres. focal_px: pixels per radian near the optical axis.
        huber_px: Huber scale, pixels.
        max_iterations: most iterations.

    Returns:
        RefinedPose; the covariance is s^2 (J^T W J)^-1 with s^2 the weighted residual variance
        (N - 5 degrees of freedom), i.e. it is scaled by the observed residuals.
    """
    tip, axis = tip0.astype(np.float64).copy(), axis0 / np.linalg.norm(axis0)
    m, v = axis_frame(tip, axis)
    # The order of the residuals is irrelevant to the fit: sort once into contiguous blocks.
    args, _ = _sorted_args(rays, kind, radius, (axis, m, v))
    x = np.r_[tip, 0.0, 0.0]
    r, J = _residuals_and_jacobian(x, args)
    w = _huber_weights(r * focal_px, huber_px)
    cost = float(np.sum(w * r * r))
    iterations, lam = 0, 1e-3
    for _ in range(max_iterations):
        iterations += 1
        JW = J * w[:, None]
        A, g = JW.T @ J, JW.T @ r
        improved = False
        dx = np.zeros(5)
        for _ in range(6):
            try:
                dx = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-30), g)
            except np.linalg.LinAlgError:
                break
            rn, Jn = _residuals_and_jacobian(x + dx, args)
            wn = _huber_weights(rn * focal_px, huber_px)
            cn = float(np.sum(wn * rn * rn))
            if cn <= cost:
                x, r, J, w, cost, improved = x + dx, rn, Jn, wn, cn, True
                lam = max(lam * 0.3, 1e-9)
                break
            lam *= 10.0
        if not improved or (np.abs(dx[:3]).max() < 1e-6 and np.abs(dx[3:]).max() < 1e-5):
            break
    tip = x[:3].copy()
    axis = perturb_axis(axis, m, v, x[3], x[4])
    if np.abs(x[3:]).max() > 1e-4:
        # Express the covariance in the frame of the final axis, not the starting one.
        m, v = axis_frame(tip, axis)
        args = (*args[:4], (axis, m, v))
        r, J = _residuals_and_jacobian(np.r_[tip, 0.0, 0.0], args)
        w = _huber_weights(r * focal_px, huber_px)
    dof = max(rays.shape[0] - 5, 1)
    s2 = float(np.sum(w * r * r)) / dof
    try:
        cov = s2 * np.linalg.inv((J * w[:, None]).T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((5, 5), np.nan)
    core = w >= 1.0
    rms = float(np.sqrt(np.mean((r[core] * focal_px) ** 2))) if core.any() else float("nan")
    return RefinedPose(tip=tip, axis=axis, cov=cov, rms_px=rms, iterations=iterations)
