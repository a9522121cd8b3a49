# MSPDR filtering by factor graph (thesis 4.3.2, Eq. 4.1-4.7), solved incrementally by iSAM2 over
# a fixed lag of W frames. Variables per frame i: the head pose psi_i = T_cam_head (gtsam Pose3,
# cam frame, local coordinates [w_body, v_body] of X.retract) and the plane pi_i = [n, d]
# (OrientedPlane3, n^T x + d = 0). Factors:
#   pose prior (4.1): Log(T_hat^-1 T)[w_x, w_y, v] ~ N(0, Sigma_hat), 5 rows: the self-rotation
#     w_z (about h) has zero precision;
#   kinematics (4.4): Log(pred^-1 T_i) ~ N(0, Sigma_k), pred = T_{i-1} Exp(r Log(T_{i-2}^-1
#     T_{i-1})), constant velocity over three poses, r = dt_i / dt_{i-1};
#   geometry (4.5): [n^T x + d, n^T h, n^T y] ~ N(0, diag(s_d, s_h, s_y)^2): the tip on the
#     plane, the head axis in it and, as MSPDR's Perpendicularity assumption (the imaging plane
#     contains n: the h x g of Algorithm 4), the imaging-plane normal y in it; this last row
#     is what observes the self-rotation;
#   plane init (4.7): Local(pi_hat, pi_i) ~ N(0, Sigma_pi) from the RANSAC fit of the window.
"""MSPDR + iSAM2: the factor graph of thesis Eq. 4.1-4.7 over a window of W poses (gtsam)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from algorithms.tracking.frames import axis_frame
from algorithms.tracking.larlus import SixDofEstimate
from algorithms.tracking.mspdr import TrajectoryPlane

__all__ = ["GraphOptions", "MspdrGraphFilter", "body_to_param_jacobian", "cv_residual",
           "geometry_residual", "pose_prior_residual"]

FloatArray = NDArray[np.float64]
_EPS = 1e-6


@dataclass(frozen=True, slots=True)
class GraphOptions:
    """Noise and window of the MSPDR factor graph.

    Attributes:
        window: W, the poses kept in the smoother (older ones are marginalised).
        q_rot: white angular-acceleration spectral density of the kinematic factor, rad^2/s^3.
        q_trans: white acceleration spectral density of the kinematic factor, m^2/s^3.
        sd_plane_distance: floor of the tip-to-plane sd, m (the fit's RMS otherwise).
        sd_axis_in_plane: sd of n^T h (rad): how flat the head lies on the surface.
        sd_normal_in_image: sd of n^T y (rad): how well the imaging plane contains n.
        min_sd_angle: floor added to the prior's rotation sds, rad (LUP's is optimistic).
        min_sd_depth: floor added to the prior's sd along the viewing ray, m.
        max_gap_s: a longer gap between updates restarts the graph.
        relinearize_threshold: iSAM2's relinearisation threshold.
    """

    window: int = 3
    q_rot: float = 0.5
    q_trans: float = 2e-4
    sd_plane_distance: float = 5e-4
    sd_axis_in_plane: float = math.radians(6.0)
    sd_normal_in_image: float = math.radians(2.0)
    min_sd_angle: float = math.radians(0.5)
    min_sd_depth: float = 5e-4
    max_gap_s: float = 0.5
    relinearize_threshold: float = 1e-3

    def __post_init__(self) -> None:
        if self.window < 3:
            raise ValueError("window must be >= 3 (the kinematic factor spans three poses)")
        if min(self.q_rot, self.q_trans, self.sd_plane_distance, self.sd_axis_in_plane,
               self.sd_normal_in_image, self.max_gap_s) <= 0:
            raise ValueError("noise figures and max_gap_s must be positive")


def body_to_param_jacobian(R: FloatArray, tip: FloatArray) -> FloatArray:
    """(6, 6) J with [w_body, v_body] = J [tip, w_m, w_v, w_h] to first order.

    [tip (m, cam), w_m, w_v, w_h (rad about m, v, h of the cam frame)] is `TrackedPose.cov`'s
    parameterisation; [w_body, v_body] are Pose3's local coordinates at T = (R, tip).
    """
    m, v = axis_frame(tip, R[:, 2])
    J = np.zeros((6, 6))
    J[:3, 3:] = R.T @ np.column_stack([m, v, R[:, 2]])
    J[3:, :3] = R.T
    return J


def _fmat(rows: int, cols: int) -> FloatArray:
    return np.zeros((rows, cols), order="F")


def _numeric_jacobians(fn: Callable[[list], FloatArray], values: list) -> list[FloatArray]:
    """Central-difference Jacobians of fn(values) on each manifold value (tests and the plane)."""
    out = []
    for k, x in enumerate(values):
        d = x.dim() if hasattr(x, "dim") else 6
        r0 = fn(values)
        Jk = np.zeros((r0.size, d))
        for j in range(d):
            e = np.zeros(d)
            e[j] = _EPS
            vp, vm = list(values), list(values)
            vp[k], vm[k] = x.retract(e), x.retract(-e)
            Jk[:, j] = (fn(vp) - fn(vm)) / (2 * _EPS)
        out.append(Jk)
    return out


_PRIOR_ROWS = [0, 1, 3, 4, 5]  # Pose3 local coordinates without w_z (the self-rotation)


def pose_prior_residual(T_hat: gtsam.Pose3, T: gtsam.Pose3,
                        jacobian: bool = False) -> tuple[FloatArray, list[FloatArray]]:
    """Eq. 4.1: Log(T_hat^-1 T) without the self-rotation row, and its Jacobian in T."""
    H = _fmat(6, 6)
    r = T_hat.localCoordinates(T, None, H) if jacobian else T_hat.localCoordinates(T)
    return r[_PRIOR_ROWS], [H[_PRIOR_ROWS]] if jacobian else []


def cv_residual(a: gtsam.Pose3, b: gtsam.Pose3, c: gtsam.Pose3, ratio: float,
                jacobian: bool = False) -> tuple[FloatArray, list[FloatArray]]:
    """Eq. 4.4 on SE(3): Log(pred^-1 c) with pred = b Exp(ratio Log(a^-1 b)), and Jacobians."""
    if not jacobian:
        pred = b.compose(gtsam.Pose3.Expmap(ratio * gtsam.Pose3.Logmap(a.between(b))))
        return gtsam.Pose3.Logmap(pred.between(c)), []
    Ha, Hb1, HL1, HE, Hb2, HE2, Hp, Hc, HL2 = (_fmat(6, 6) for _ in range(9))
    D = a.between(b, Ha, Hb1)
    xi = gtsam.Pose3.Logmap(D, HL1)
    E = gtsam.Pose3.Expmap(ratio * xi, HE)
    pred = b.compose(E, Hb2, HE2)
    e = pred.between(c, Hp, Hc)
    r = gtsam.Pose3.Logmap(e, HL2)
    chain = HL2 @ Hp
    via_xi = chain @ HE2 @ HE @ (ratio * HL1)
    return r, [via_xi @ Ha, chain @ Hb2 + via_xi @ Hb1, HL2 @ Hc]


def geometry_residual(T: gtsam.Pose3, P: gtsam.OrientedPlane3,
                      jacobian: bool = False) -> tuple[FloatArray, list[FloatArray]]:
    """Eq. 4.5 plus Perpendicularity: [n^T x + d, n^T h, n^T y], Jacobians in T and P."""
    c = P.planeCoefficients()
    n = c[:3]
    R = T.rotation().matrix()
    r = np.array([n @ T.translation() + c[3], n @ R[:, 2], n @ R[:, 1]])
    if not jacobian:
        return r, []
    # Body perturbations T Exp([w, v]): x -> x + R v, R e_k -> R e_k + R (w x e_k), so
    # d(n^T R e_k) / dw = e_k x R^T n; with e_z x a = (-a_y, a_x, 0), e_y x a = (a_z, 0, -a_x).
    a = n @ R
    JT = np.zeros((3, 6))
    JT[0, 3:] = a
    JT[1, :2] = (-a[1], a[0])
    JT[2, 0], JT[2, 2] = a[2], -a[0]
    # Plane retract: n -> n + B v[:2] (Unit3's tangent basis B), d -> d + v[2].
    B = P.normal().basis()
    JP = np.zeros((3, 3))
    JP[:, :2] = np.stack([T.translation(), R[:, 2], R[:, 1]]) @ B
    JP[0, 2] = 1.0
    return r, [JT, JP]


def _custom(noise: gtsam.noiseModel.Base, keys: list[int],
            fn: Callable[[gtsam.Values, list[int], bool], tuple[FloatArray, list[FloatArray]]]
            ) -> gtsam.CustomFactor:
    def err(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> FloatArray:
        r, Js = fn(v, this.keys(), H is not None)
        if H is not None:
            for i, J in enumerate(Js):
                H[i] = J
        return r

    return gtsam.CustomFactor(noise, keys, err)


def _pose_prior(key: int, T_hat: gtsam.Pose3, cov5: FloatArray) -> gtsam.CustomFactor:
    return _custom(gtsam.noiseModel.Gaussian.Covariance(cov5), [key],
                   lambda v, k, j: pose_prior_residual(T_hat, v.atPose3(k[0]), j))


def _cv_factor(keys: list[int], ratio: float, sd: FloatArray) -> gtsam.CustomFactor:
    return _custom(gtsam.noiseModel.Diagonal.Sigmas(sd), keys,
                   lambda v, k, j: cv_residual(*(v.atPose3(x) for x in k), ratio, j))


def _geometry_factor(pose_key: int, plane_key: int, sd: FloatArray) -> gtsam.CustomFactor:
    return _custom(gtsam.noiseModel.Diagonal.Sigmas(sd), [pose_key, plane_key],
                   lambda v, k, j: geometry_residual(v.atPose3(k[0]),
                                                     v.atOrientedPlane3(k[1]), j))


def _plane_prior(key: int, P_hat: gtsam.OrientedPlane3, sd: FloatArray) -> gtsam.CustomFactor:
    def fn(v: gtsam.Values, k: list[int], j: bool) -> tuple[FloatArray, list[FloatArray]]:
        P = v.atOrientedPlane3(k[0])
        r = P_hat.localCoordinates(P)
        return r, _numeric_jacobians(lambda x: P_hat.localCoordinates(x[0]), [P]) if j else []

    return _custom(gtsam.noiseModel.Diagonal.Sigmas(sd), [key], fn)


class MspdrGraphFilter:
    """Fixed-lag iSAM2 smoother of MSPDR poses and their trajectory planes (Eq. 4.1-4.7).

    One `update` per MSPDR frame; it returns the smoothed current pose with its marginal
    covariance in `TrackedPose.cov`'s parameterisation.
    """

    def __init__(self, options: GraphOptions | None = None) -> None:
        self.options = options or GraphOptions()
        self.reset()

    def reset(self) -> None:
        """Forget the graph (restart on the next update)."""
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.options.relinearize_threshold)
        params.relinearizeSkip = 1
        # Frame counts as timestamps: the lag keeps exactly the last W frames.
        self._smoother = gtsam.IncrementalFixedLagSmoother(self.options.window - 0.5, params)
        self._count = 0
        self._times: list[float] = []

    @property
    def num_frames(self) -> int:
        """Frames since the last restart."""
        return self._count

    def update(self, est: SixDofEstimate, plane: TrajectoryPlane,
               timestamp: float) -> SixDofEstimate:
        """Add frame `timestamp`'s MSPDR estimate and plane; return the smoothed pose.

        A gap above `max_gap_s` (or a time going backwards) restarts the graph first; a graph
        that gtsam cannot solve restarts too, and the frame's estimate is returned unfiltered.

        Args:
            est: ok SixDofEstimate of MSPDR (its 5-DoF part is the prior, its self-rotation
                only the initial value). plane: the window's TrajectoryPlane. timestamp: s.
        """
        o = self.options
        if not est.ok:
            raise ValueError("update needs an ok estimate")
        if self._times and (timestamp - self._times[-1] > o.max_gap_s
                            or timestamp <= self._times[-1]):
            self.reset()
        i = self._count
        X, P = gtsam.symbol("x", i), gtsam.symbol("p", i)
        R, tip = est.R, est.tip
        T_hat = gtsam.Pose3(gtsam.Rot3(R), tip)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()

        # Pose prior: LUP's 5-DoF covariance in Pose3's body coordinates, self-rotation dropped.
        C = np.asarray(est.cov, np.float64).copy()
        C[5, :] = C[:, 5] = 0.0
        ray = tip / np.linalg.norm(tip)
        C[:3, :3] += o.min_sd_depth ** 2 * np.outer(ray, ray) + 1e-10 * np.eye(3)
        C[3:5, 3:5] += o.min_sd_angle ** 2 * np.eye(2)
        J = body_to_param_jacobian(R, tip)
        Cb = J @ C @ J.T
        graph.add(_pose_prior(X, T_hat, Cb[np.ix_(_PRIOR_ROWS, _PRIOR_ROWS)]))

        # The plane of this frame's window, with its fit's covariance.
        P_hat = gtsam.OrientedPlane3(gtsam.Unit3(plane.normal), plane.d)
        sd_n = math.sqrt(max(float(np.max(np.linalg.eigvalsh(plane.normal_cov))),
                             math.radians(0.2) ** 2))
        sd_d = max(plane.rms / math.sqrt(max(plane.num_inliers, 1)), 1e-4)
        graph.add(_plane_prior(P, P_hat, np.array([sd_n, sd_n, sd_d])))
        graph.add(_geometry_factor(X, P, np.array([max(plane.rms, o.sd_plane_distance),
                                                   o.sd_axis_in_plane, o.sd_normal_in_image])))

        if i >= 2:
            dt1 = self._times[-1] - self._times[-2]
            dt2 = timestamp - self._times[-1]
            dt = 0.5 * (dt1 + dt2)
            # Second difference of a Wiener-velocity process: var = 2/3 q dt^3.
            sd = np.sqrt(2.0 / 3.0 * dt ** 3 * np.array([o.q_rot] * 3 + [o.q_trans] * 3))
            graph.add(_cv_factor([gtsam.symbol("x", i - 2), gtsam.symbol("x", i - 1), X],
                                 dt2 / max(dt1, 1e-6), sd))
        values.insert(X, T_hat)  # its self-rotation is h x g (Algorithm 4)
        values.insert(P, P_hat)
        stamps.insert((X, float(i)))
        stamps.insert((P, float(i)))
        try:
            self._smoother.update(graph, values, stamps)
            T = self._smoother.calculateEstimate().atPose3(X)
        except RuntimeError:
            # A degenerate linear system (gtsam raises): restart and pass the frame through.
            self.reset()
            return est
        self._count += 1
        self._times.append(timestamp)
        del self._times[:-3]

        Rf, tf = T.rotation().matrix(), T.translation()
        try:
            Sb = np.asarray(self._smoother.marginalCovariance(X))
            Jf = np.linalg.inv(body_to_param_jacobian(Rf, tf))
            cov = Jf @ Sb @ Jf.T
            cov = 0.5 * (cov + cov.T)
        except RuntimeError:
            cov = est.cov.copy()
        return SixDofEstimate(True, "", R=Rf, tip=np.asarray(tf, np.float64), cov=cov,
                              aux_axis=est.aux_axis, bend=est.bend)
