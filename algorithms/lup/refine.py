# Minimises sum_i rho(f * e_i(x)) over the 5-DoF pose x = [tip (3), w_m, w_v], where e_i is the
# angular distance of contour ray i to the predicted spherocylinder silhouette: m+-(x) . s_i for
# line points (m+- the tangent-plane normals) and angle(s_i, tip) - asin(r/|tip|) for cap points;
# rho is Huber, f the focal length (so residuals are in pixels).
"""Nonlinear full-silhouette refinement of the LUP pose, and its covariance."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dposv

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
    m = m / math.sqrt(m @ m)
    return m, cross(axis, m)


def perturb_axis(axis: FloatArray, m: FloatArray, v: FloatArray, w_m: float,
                 w_v: float) -> FloatArray:
    """Axis rotated by w_m about m (moves it along -v) and w_v about v (along +m), to first order
    exactly, then renormalised."""
    a = axis - w_m * v + w_v * m
    return a / math.sqrt(a @ a)


def cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """Cross product over the last axis; np.cross's generality costs ~10 us a call."""
    if a.ndim == 1 and b.ndim == 1:  # Python floats: one numpy call instead of ten
        a0, a1, a2 = a.tolist()
        b0, b1, b2 = b.tolist()
        return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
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


# A Gauss-Newton step below these is taken without evaluating there. Steps shrink by 10-200x
# an iteration near the optimum (measured on the bench's masks), so the pose is left within
# ~0.5 um and ~1e-5 rad of the fixed point: under 1 % of the estimate's own errors
# (0.1 mm, 3e-3 rad on exact masks), for one evaluation fewer in most poses.
_CONVERGED_M, _CONVERGED_RAD = 5e-6, 1e-4
_STEPS = np.array([1e-7, 1e-7, 1e-7, 1e-6, 1e-6])
_ZERO2 = np.zeros(2)
_STEP_T, _STEP_W = float(_STEPS[0]), float(_STEPS[3])
_INV_STEPS = 1.0 / _STEPS
_INV_STEPS_LIST = _INV_STEPS.tolist()


def _tangent_planes_py(t: tuple[float, float, float], a: tuple[float, float, float],
                       radius: float) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    # `tangent_planes_batch` for one pose in Python floats: a numpy call on a (3,) array costs
    # as much as the whole scalar computation.
    ta = t[0] * a[0] + t[1] * a[1] + t[2] * a[2]
    c0, c1, c2 = t[0] - ta * a[0], t[1] - ta * a[1], t[2] - ta * a[2]
    rho = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    if not rho > radius * (1.0 + 1e-12):
        return None
    c0, c1, c2 = c0 / rho, c1 / rho, c2 / rho
    s0, s1, s2 = a[1] * c2 - a[2] * c1, a[2] * c0 - a[0] * c2, a[0] * c1 - a[1] * c0
    q = radius / rho
    b = math.sqrt(1.0 - q * q)
    return ((-q * c0 + b * s0, -q * c1 + b * s1, -q * c2 + b * s2),
            (-q * c0 - b * s0, -q * c1 - b * s1, -q * c2 - b * s2))


class _Problem:
    """The refinement's data sorted once into [line+ (n1), line- (n2), cap] blocks, with the
    residuals and their forward-difference Jacobian at a pose x = [tip, w_m, w_v] relative to
    `frame` = (axis0, m0, v0)."""

    __slots__ = ("cap", "frame", "k", "line_m", "line_p", "n", "radius")

    def __init__(self, rays: FloatArray, kind: NDArray[np.int8], radius: float,
                 frame: tuple[FloatArray, FloatArray, FloatArray]) -> None:
        # Transposed, (3, n_block), so that residuals of all probes are one (6, N) product.
        srt = rays.take(self.order(kind), axis=0).T
        n1 = int(np.count_nonzero(kind == 1))
        self.k = n1 + int(np.count_nonzero(kind == -1))
        self.line_p = np.ascontiguousarray(srt[:, :n1])
        self.line_m = np.ascontiguousarray(srt[:, n1:self.k])
        self.cap = np.ascontiguousarray(srt[:, self.k:])
        self.n = rays.shape[0]
        self.radius = float(radius)
        self.set_frame(frame)

    def set_frame(self, frame: tuple[FloatArray, FloatArray, FloatArray]) -> None:
        self.frame = tuple(tuple(f.tolist()) for f in frame)

    def order(self, kind: NDArray[np.int8]) -> NDArray[np.intp]:
        """Indices of the original rays in the sorted order."""
        return np.argsort(_RANK.take(kind + 1), kind="stable")

    def evaluate(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(N,) residuals (rad) at x and the (5, N) transposed Jacobian, in the sorted order."""
        (a0, a1, a2), (m0, m1, m2), (v0, v1, v2) = self.frame
        t0, t1, t2, wm, wv = x.tolist()
        h, st = _STEP_T, _STEP_W
        # The probes x and x + step e_i, as in a forward difference: four tips on the axis of
        # x, then x's tip on the two rotated axes.
        axes = []
        for w_m, w_v in ((wm, wv), (wm + st, wv), (wm, wv + st)):
            b0 = a0 - w_m * v0 + w_v * m0
            b1 = a1 - w_m * v1 + w_v * m1
            b2 = a2 - w_m * v2 + w_v * m2
            nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
            axes.append((b0 / nb, b1 / nb, b2 / nb))
        ax0 = axes[0]
        tip = (t0, t1, t2)
        tips = (tip, (t0 + h, t1, t2), (t0, t1 + h, t2), (t0, t1, t2 + h))
        r = self.radius
        planes = [_tangent_planes_py(tips[0], ax0, r), _tangent_planes_py(tips[1], ax0, r),
                  _tangent_planes_py(tips[2], ax0, r), _tangent_planes_py(tips[3], ax0, r),
                  _tangent_planes_py(tip, axes[1], r), _tangent_planes_py(tip, axes[2], r)]
        n, k = self.n, self.k
        n1 = self.line_p.shape[1]
        out = np.empty((6, n))  # row 0: residuals; rows 1-5: the transposed Jacobian
        if None not in planes:
            # Line residuals are linear in the plane normals: the difference quotients of the
            # normals times the rays are the Jacobian rows, one (6, 3) x (3, n) product a block.
            (p0, q0) = planes[0]
            rows_p, rows_m = [p0], [q0]
            for (pi, qi), inv in zip(planes[1:], _INV_STEPS_LIST, strict=True):
                rows_p.append(((pi[0] - p0[0]) * inv, (pi[1] - p0[1]) * inv,
                               (pi[2] - p0[2]) * inv))
                rows_m.append(((qi[0] - q0[0]) * inv, (qi[1] - q0[1]) * inv,
                               (qi[2] - q0[2]) * inv))
            out[:, :n1] = np.array(rows_p) @ self.line_p
            out[:, n1:k] = np.array(rows_m) @ self.line_m
        else:
            # A probe without tangent planes: residual _BIG for its line points.
            zero = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            pl = [zero if q is None else q for q in planes]
            R = np.empty((6, k))
            R[:, :n1] = np.array([q[0] for q in pl]) @ self.line_p
            R[:, n1:] = np.array([q[1] for q in pl]) @ self.line_m
            R[[j for j, q in enumerate(planes) if q is None]] = _BIG
            out[0, :k] = R[0]
            np.subtract(R[1:], R[0], out=out[1:, :k])
            out[1:, :k] *= _INV_STEPS[:, None]
        if n > k:
            # Cap residuals angle(s, c) - asin(r / |c|) at the four tips; the rotations do not
            # move the sphere, so their Jacobian rows are zero.
            cn, asn = [], []
            for c0, c1, c2 in tips:
                d = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
                cn.append((c0 / d, c1 / d, c2 / d))
                asn.append(math.asin(min(r / d, 1.0)))
            cosang = np.array(cn) @ self.cap
            cosang.clip(-1.0, 1.0, out=cosang)
            cap = np.arccos(cosang, out=cosang)
            cap -= np.array(asn)[:, None]
            out[0, k:] = cap[0]
            jt = out[1:4, k:]
            np.subtract(cap[1:], cap[0], out=jt)
            jt *= _INV_STEPS[0]
            out[4:, k:] = 0.0
        return out[0], out[1:]


def silhouette_jacobian(tip: FloatArray, axis: FloatArray, rays: FloatArray,
                        kind: NDArray[np.int8], radius: float
                        ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Jacobian of `silhouette_residuals` at (tip, axis), by forward differences.

    Returns:
        (J, m, v): J is (N, 5), rad per [m, m, m, rad, rad] of [tip, w_m, w_v]; (m, v) the
        rotation axes of w_m and w_v (thesis Sec. 2.4.1 frame).
    """
    axis = axis / np.linalg.norm(axis)
    m, v = axis_frame(tip, axis)
    prob = _Problem(rays, kind, radius, (axis, m, v))
    J = np.empty((rays.shape[0], 5))
    J[prob.order(kind)] = prob.evaluate(np.r_[tip, 0.0, 0.0])[1].T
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
    # k / max(|r|, k): exactly 1 inside the Huber scale, k / |r| outside.
    return k / np.maximum(np.abs(r_px), k)


def _solve_spd(A: FloatArray, b: FloatArray) -> FloatArray | None:
    """x of A x = b for symmetric positive definite (5, 5) A, None when singular.

    LAPACK's Cholesky solver directly: np.linalg.solve's wrapper costs 7x more than the work.
    A matrix that is not positive definite (rank-deficient J) goes to np.linalg.solve, as before.
    """
    _, x, info = dposv(A, b)
    if info == 0:
        return x
    try:
        return np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        return None


def _inv_spd(A: FloatArray) -> FloatArray:
    """Inverse of symmetric positive definite (5, 5) A (Cholesky solve of A X = I); NaN where
    singular."""
    _, X, info = dposv(A, _EYE5)
    if info == 0:
        return X
    try:
        return np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return np.full(A.shape, np.nan)


_EYE5 = np.eye(5)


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
    tip = np.array(tip0, dtype=np.float64)
    axis = axis0 / math.sqrt(axis0 @ axis0)
    m, v = axis_frame(tip, axis)
    # The order of the residuals is irrelevant to the fit: sort once into contiguous blocks.
    prob = _Problem(rays, kind, radius, (axis, m, v))
    kh = huber_px / focal_px  # the Huber scale in radians
    x = np.concatenate((tip, _ZERO2))
    r, JT = prob.evaluate(x)
    w = _huber_weights(r, kh)
    cost = float((w * r) @ r)
    iterations, lam = 0, 1e-3
    A = None  # J^T W J at the current (r, JT, w), once built
    for _ in range(max_iterations):
        iterations += 1
        JW = JT * w
        A, g = JW @ JT.T, JW @ r
        improved = converged = False
        dA = A * _EYE5
        dA += 1e-30 * _EYE5
        for _ in range(6):
            dx = _solve_spd(A + lam * dA, g)
            if dx is None:
                break
            d0, d1, d2, d3, d4 = dx.tolist()
            if (max(abs(d0), abs(d1), abs(d2)) < _CONVERGED_M
                    and max(abs(d3), abs(d4)) < _CONVERGED_RAD):
                # Converged: take the last (micrometre) step without evaluating there; the
                # residuals and Jacobian of the previous point serve for the covariance.
                x, improved, converged = x - dx, True, True
                break
            xn = x - dx
            rn, JTn = prob.evaluate(xn)
            wn = _huber_weights(rn, kh)
            cn = float((wn * rn) @ rn)
            if cn <= cost:
                x, r, JT, w, cost, improved = xn, rn, JTn, wn, cn, True
                A = None
                lam = max(lam * 0.3, 1e-9)
                break
            lam *= 10.0
        if not improved or converged:
            break
    tip, a0 = x[:3].copy(), axis
    x3, x4 = x[3:].tolist()
    axis = perturb_axis(axis, m, v, x3, x4)
    if max(abs(x3), abs(x4)) > 1e-4:
        # Express the covariance in the frame of the final axis, not the starting one: with
        # b = axis0 - w_m v0 + w_v m0 and the final frame (m1, v1), the rotations w' about it
        # relate to w by dw = T^-1 dw', T = [[v1.v0, -v1.m0], [-m1.v0, m1.m0]] / |b|, so the
        # Jacobian's rotation rows become T^-T J_w (no evaluation in the new frame needed).
        m1, v1 = axis_frame(tip, axis)
        b = a0 - x3 * v + x4 * m
        nb = math.sqrt(b @ b)
        t00, t01, t10, t11 = v1 @ v / nb, -(v1 @ m) / nb, -(m1 @ v) / nb, m1 @ m / nb
        det = t00 * t11 - t01 * t10
        JT = JT.copy()
        JT[3:] = np.array([[t11, -t10], [-t01, t00]]) @ JT[3:] / det  # T^-T J_w
        A = None
    dof = max(rays.shape[0] - 5, 1)
    # cost = (w r) . r at the current point, and A, when still current, is J^T W J there.
    cov = _inv_spd((JT * w) @ JT.T if A is None else A)
    cov *= cost / dof
    rc = r.compress(w >= 1.0)
    rms = math.sqrt(rc @ rc / rc.size) * focal_px if rc.size else float("nan")
    return RefinedPose(tip=tip, axis=axis, cov=cov, rms_px=rms, iterations=iterations)
