# Filtering of the quadruplet (alpha, gamma, theta, |t|) of thesis 4.3.1 (Fig. 2.7): each variable
# x has its own 1-D UKF with the constant-velocity model [x, x_dot]_k = F(dt) [x, x_dot]_{k-1} + w,
# w white acceleration, z = x + v. |t| is absolute; alpha (depth tilt of h about m), gamma (depth
# tilt of s about n) and theta (self-rotation about h) are accumulated from frame-to-frame
# increments expressed in the current frame, and the filter's correction of each is applied as a
# rotation about that frame's axis. Cam frame, metres, radians, seconds.
"""1-D constant-velocity UKFs (filterpy) on the LARLUS/MSPDR quadruplet."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from numpy.typing import NDArray

from algorithms.tracking.frames import (
    axis_frame,
    cross3,
    rotate_about,
    rotation_from_axis_normal,
    signed_angle,
    unit,
)
from algorithms.tracking.larlus import SixDofEstimate

__all__ = ["QuadrupletFilter", "ScalarCvUkf", "UkfOptions"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class UkfOptions:
    """Process and measurement noise of the quadruplet filters.

    Attributes:
        q_angle: white-acceleration spectral density of the angles, rad^2/s^3.
        q_depth: white-acceleration spectral density of |t|, m^2/s^3.
        min_sd_angle: floor of an angle's measurement sd, rad (LUP's covariance is optimistic).
        min_sd_depth: floor of |t|'s measurement sd, m.
        max_gap_s: a longer gap between updates restarts the filters.
        alpha, beta, kappa: Merwe sigma-point parameters.
    """

    q_angle: float = 0.5
    q_depth: float = 2e-4
    min_sd_angle: float = math.radians(0.5)
    min_sd_depth: float = 5e-4
    max_gap_s: float = 0.5
    alpha: float = 0.1
    beta: float = 2.0
    kappa: float = 1.0

    def __post_init__(self) -> None:
        if not (self.q_angle > 0 and self.q_depth > 0 and self.max_gap_s > 0):
            raise ValueError("q_angle, q_depth and max_gap_s must be positive")
        if not (self.min_sd_angle >= 0 and self.min_sd_depth >= 0):
            raise ValueError("measurement sd floors must be non-negative")


def _q_cv(dt: float, q: float) -> FloatArray:
    """filterpy's Q_discrete_white_noise(2, dt, q), without its generic-dimension overhead."""
    return q * np.array([[0.25 * dt ** 4, 0.5 * dt ** 3], [0.5 * dt ** 3, dt ** 2]])


def _chol_upper_2x2(P: FloatArray) -> FloatArray:
    """Upper Cholesky factor U (U^T U = P) of a 2x2 SPD matrix, as filterpy's sigma points
    take it (scipy.linalg.cholesky's default), without scipy's checks (~20x slower at 2x2)."""
    a = math.sqrt(P[0, 0])
    b = P[0, 1] / a
    return np.array([[a, b], [0.0, math.sqrt(max(P[1, 1] - b * b, 0.0))]])


def _inv_1x1(S: FloatArray) -> FloatArray:
    return np.array([[1.0 / S[0, 0]]])


def _fx(x: FloatArray, dt: float) -> FloatArray:
    return np.array([x[0] + dt * x[1], x[1]])


def _hx(x: FloatArray) -> FloatArray:
    return x[:1]


class ScalarCvUkf:
    """One variable with a constant-velocity 1-D UKF (state [x, x_dot])."""

    def __init__(self, q: float, options: UkfOptions) -> None:
        """Args: q: white-acceleration spectral density (units^2/s^3); options: UkfOptions."""
        self.q = q
        pts = MerweScaledSigmaPoints(2, alpha=options.alpha, beta=options.beta,
                                     sqrt_method=_chol_upper_2x2,
                                     kappa=options.kappa)
        self._ukf = UnscentedKalmanFilter(dim_x=2, dim_z=1, dt=1.0, hx=_hx, fx=_fx, points=pts)
        self._ukf.inv = _inv_1x1
        self.initialised = False

    @property
    def value(self) -> float:
        return float(self._ukf.x[0])

    @property
    def variance(self) -> float:
        return float(self._ukf.P[0, 0]) if self.initialised else math.inf

    def reset(self, z: float, r: float) -> None:
        """Start at measurement z with variance r, unknown (large) velocity."""
        self._ukf.x = np.array([z, 0.0])
        self._ukf.P = np.diag([r, 1e2 * r + 1e-6])
        self.initialised = True

    def step(self, z: float, r: float, dt: float) -> tuple[float, float]:
        """Predict over dt (s) and update with z (variance r); returns (value, variance)."""
        if not self.initialised:
            self.reset(z, r)
            return z, r
        dt = max(dt, 1e-4)
        self._ukf.Q = _q_cv(dt, self.q)
        self._ukf.predict(dt=dt)
        self._ukf.update(np.array([z]), R=np.array([[r]]))
        return self.value, self.variance

    def predict(self, dt: float) -> None:
        """Propagate without a measurement (a frame that gave no pose)."""
        if self.initialised:
            self._ukf.Q = _q_cv(max(dt, 1e-4), self.q)
            self._ukf.predict(dt=max(dt, 1e-4))


def _scale_cov(cov: FloatArray, B: FloatArray, idx: list[int], new_var: list[float]) -> FloatArray:
    """cov (6, 6) with the variances of components idx of the basis B (rows, 6x6) set to new_var,
    correlations kept (D C D with D = sqrt(new/old)), which keeps it positive semi-definite."""
    C = B @ cov @ B.T
    for i, nv in zip(idx, new_var, strict=True):
        if C[i, i] > 0 and math.isfinite(C[i, i]) and math.isfinite(nv):
            d = math.sqrt(nv / C[i, i])
            C[i, :] *= d
            C[:, i] *= d
        else:
            C[i, :], C[:, i] = 0.0, 0.0
            C[i, i] = nv
    return B.T @ C @ B


class QuadrupletFilter:
    """Independent 1-D UKFs on alpha, gamma, theta and |t| (thesis 4.3.1), one call per frame."""

    def __init__(self, options: UkfOptions | None = None) -> None:
        self.options = options or UkfOptions()
        o = self.options
        self.alpha = ScalarCvUkf(o.q_angle, o)
        self.gamma = ScalarCvUkf(o.q_angle, o)
        self.theta = ScalarCvUkf(o.q_angle, o)
        self.depth = ScalarCvUkf(o.q_depth, o)
        self._t: float | None = None
        self._h: FloatArray | None = None
        self._s: FloatArray | None = None
        self._x: FloatArray | None = None

    def reset(self) -> None:
        """Forget the history."""
        self.__init__(self.options)

    def predict(self, timestamp: float) -> None:
        """A frame without a pose: propagate the filters (or restart them after a long gap)."""
        if self._t is None:
            return
        dt = timestamp - self._t
        if dt > self.options.max_gap_s:
            self.reset()
            return
        for f in (self.alpha, self.gamma, self.theta, self.depth):
            f.predict(dt)
        self._t = timestamp

    def update(self, est: SixDofEstimate, timestamp: float) -> SixDofEstimate:
        """Filter one 6-DoF estimate.

        Args:
            est: SixDofEstimate (ok). For LARLUS, `aux_axis` is the shaft axis s and
                `aux_plane_normal` its interpretation-plane normal, whose depth tilt gamma is
                filtered; for MSPDR (NaN normal) gamma is skipped and the normal is kept.
            timestamp: s, increasing.

        Returns:
            The filtered SixDofEstimate with its covariance (the variances of depth, w_m and
            w_h replaced by the filters').
        """
        o = self.options
        if self._t is not None and timestamp - self._t > o.max_gap_s:
            self.reset()
        dt = 0.0 if self._t is None else timestamp - self._t
        first = self._t is None
        tip, R, cov = est.tip, est.R, est.cov
        h = R[:, 2]
        m, v = axis_frame(tip, h)
        t_hat = unit(tip)
        fa2, fd2 = o.min_sd_angle ** 2, o.min_sd_depth ** 2

        # |t| along the tip ray (absolute).
        r_d = max(float(t_hat @ cov[:3, :3] @ t_hat), fd2)
        d_f, var_d = self.depth.step(float(np.linalg.norm(tip)), r_d, dt)
        tip_f = d_f * t_hat

        # alpha: depth tilt of h about m; increment from the previous filtered axis.
        r_a = max(float(cov[3, 3]), fa2)
        if first or self._h is None or not self.alpha.initialised:
            self.alpha.reset(0.0, r_a)
            z_a, a_f, var_a = 0.0, 0.0, r_a
        else:
            z_a = self.alpha.value + signed_angle(self._h, h, m)
            a_f, var_a = self.alpha.step(z_a, r_a, dt)
        h_f = rotate_about(h, m, a_f - z_a)

        # gamma: depth tilt of the shaft axis about its interpretation-plane normal (LARLUS).
        n_img = R[:, 1]
        if np.isfinite(est.aux_plane_normal).all():
            s, n_s = est.aux_axis, est.aux_plane_normal
            r_g = max(float(est.aux_tilt_var), fa2)
            if self._s is None or not self.gamma.initialised:
                self.gamma.reset(0.0, r_g)
                z_g, g_f = 0.0, 0.0
            else:
                z_g = self.gamma.value + signed_angle(self._s, s, n_s)
                g_f, _ = self.gamma.step(z_g, r_g, dt)
            s_f = rotate_about(s, n_s, g_f - z_g)
            c = cross3(h_f, s_f)
            n_img = c * (1.0 if float(c @ R[:, 1]) >= 0 else -1.0)
            self._s = s_f
        else:
            self._s = None
            self.gamma.initialised = False
        R1 = rotation_from_axis_normal(h_f, n_img)

        # theta: self-rotation about h, increment of x from the previous filtered x.
        r_t = max(float(cov[5, 5]), fa2)
        if self._x is None or not self.theta.initialised or first:
            self.theta.reset(0.0, r_t)
            z_t, t_f, var_t = 0.0, 0.0, r_t
        else:
            z_t = self.theta.value + signed_angle(self._x, R1[:, 0], h_f)
            t_f, var_t = self.theta.step(z_t, r_t, dt)
        R_f = R1 @ np.array([[math.cos(t_f - z_t), -math.sin(t_f - z_t), 0.0],
                             [math.sin(t_f - z_t), math.cos(t_f - z_t), 0.0], [0.0, 0.0, 1.0]])

        w = cross3(t_hat, m)
        B = np.zeros((6, 6))
        B[:3, :3] = np.stack([w, t_hat, m])
        B[3:, 3:] = np.eye(3)
        cov_f = _scale_cov(cov, B, [1, 3, 5], [var_d, var_a, var_t])
        self._t, self._h, self._x = timestamp, h_f, R_f[:, 0]
        return SixDofEstimate(True, "", R=R_f, tip=tip_f, cov=cov_f, aux_axis=est.aux_axis,
                              aux_plane_normal=est.aux_plane_normal,
                              aux_tilt_var=est.aux_tilt_var, bend=est.bend)
