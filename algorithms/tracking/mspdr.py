# MSPDR sixth DoF (thesis 4.3.2, Algorithm 4 line 10): RANSAC plane g^T x + d = 0 through the last
# N tip positions (cam frame), g oriented towards the camera (d > 0, the tissue lies beyond the
# trajectory); the transducer faces the surface, x = -unit(g - (g.h) h), so the imaging-plane
# normal is n = unit(g x h), i.e. +-h x g of the thesis with the sign fixed by the camera side.
"""Motion-based sixth-DoF recovery from the 5-DoF trajectory over a window of N frames."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from algorithms.lup.ransac import RansacOptions, ransac
from algorithms.tracking.frames import (
    axis_frame,
    cross3,
    rotate_about,
    rotation_from_axis_normal,
    self_rotation_between,
    unit,
)
from algorithms.tracking.larlus import SixDofEstimate

__all__ = ["MotionSixthDof", "MspdrOptions", "PlaneEstimator", "TrajectoryPlane",
           "fit_trajectory_plane"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class MspdrOptions:
    """Settings of MSPDR.

    Attributes:
        window: N, the number of most recent 5-DoF poses the plane is fitted to.
        min_poses: fewest poses before a plane is fitted (Algorithm 4 waits for N).
        plane_threshold: RANSAC inlier distance to the plane, m (LUP's depth noise is ~0.5 mm).
        min_inlier_ratio: smallest RANSAC consensus share.
        min_extent: smallest sd of the trajectory along its second principal direction, m
            (the Motion assumption: not only along the head axis).
        min_axis_plane_angle_deg: smallest angle between h and g (h x g degenerates when the
            head is seen along the surface normal).
        max_iterations: RANSAC samples. seed: RANSAC seed when no generator is passed.
    """

    window: int = 200
    min_poses: int = 200
    plane_threshold: float = 2e-3
    min_inlier_ratio: float = 0.6
    min_extent: float = 1e-3
    min_axis_plane_angle_deg: float = 30.0
    max_iterations: int = 300
    seed: int = 0

    def __post_init__(self) -> None:
        if not 3 <= self.min_poses <= self.window:
            raise ValueError("need 3 <= min_poses <= window")
        if not (self.plane_threshold > 0 and 0 < self.min_inlier_ratio <= 1):
            raise ValueError("plane_threshold > 0 and min_inlier_ratio in (0, 1]")


@dataclass(frozen=True, slots=True)
class TrajectoryPlane:
    """Plane g^T x + d = 0 of a tip trajectory.

    Attributes:
        normal: (3,) unit g, cam frame, towards the camera (d > 0).
        d: offset, m. rms: inlier RMS distance, m. num_inliers: consensus size.
        normal_cov: (2, 2) covariance (rad^2) of g's tilt along `basis`.
        basis: (2, 3) in-plane principal directions (largest spread first).
        extent: (2,) trajectory sd along `basis`, m.
    """

    normal: FloatArray
    d: float
    rms: float
    num_inliers: int
    normal_cov: FloatArray = field(default_factory=lambda: np.full((2, 2), np.nan))
    basis: FloatArray = field(default_factory=lambda: np.full((2, 3), np.nan))
    extent: FloatArray = field(default_factory=lambda: np.full(2, np.nan))

    def __post_init__(self) -> None:
        if self.normal.shape != (3,) or self.basis.shape != (2, 3) or self.extent.shape != (2,):
            raise ValueError("normal (3,), basis (2, 3), extent (2,)")
        if self.normal_cov.shape != (2, 2):
            raise ValueError("normal_cov must be (2, 2)")


def _pca_plane(X: FloatArray) -> tuple[FloatArray, float, FloatArray, FloatArray]:
    mu = X.mean(axis=0)
    _, sv, Vt = np.linalg.svd(X - mu, full_matrices=False)
    n = Vt[2]
    return n, -float(n @ mu), Vt[:2], sv / math.sqrt(X.shape[0])


class PlaneEstimator:
    """RANSAC estimator of a 3-D plane [n, d] from 3-point samples; residual = |n.x + d| (m)."""

    sample_size = 3

    def __init__(self, points: FloatArray) -> None:
        """Args: points: (N, 3) positions, cam frame, m."""
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {points.shape}")
        self.points = points

    @property
    def num_data(self) -> int:
        return self.points.shape[0]

    def generate(self, samples: NDArray[np.int64]) -> FloatArray:
        a, b, c = (self.points[samples[:, i]] for i in range(3))
        n = np.cross(b - a, c - a)
        nn = np.linalg.norm(n, axis=1)
        ok = nn > 1e-12
        n = n[ok] / nn[ok, None]
        return np.column_stack([n, -(n * a[ok]).sum(axis=1)])

    def residuals(self, models: FloatArray) -> FloatArray:
        return np.abs(models[:, :3] @ self.points.T + models[:, 3:4])

    def refine(self, model: FloatArray, inliers: NDArray[np.bool_]) -> FloatArray | None:
        if np.count_nonzero(inliers) < 3:
            return None
        n, d, _, _ = _pca_plane(self.points[inliers])
        return np.append(n, d) if n @ model[:3] >= 0 else -np.append(n, d)


def fit_trajectory_plane(points: FloatArray, rng: np.random.Generator,
                         options: MspdrOptions | None = None) -> TrajectoryPlane | str:
    """RANSAC plane of (N, 3) tip positions (cam frame, m); a reason string when it fails.

    Reasons: 'too_few_poses', 'no_plane', 'trajectory_not_planar' (small consensus),
    'motion_too_small' (the trajectory is a point or a line: the Motion assumption fails).
    """
    o = options or MspdrOptions()
    X = np.asarray(points, np.float64)
    if X.shape[0] < max(3, o.min_poses):
        return "too_few_poses"
    res = ransac(PlaneEstimator(X), RansacOptions(threshold=o.plane_threshold,
                                                  max_iterations=o.max_iterations), rng)
    if res is None:
        return "no_plane"
    k = int(np.count_nonzero(res.inliers))
    if k < o.min_inlier_ratio * X.shape[0]:
        return "trajectory_not_planar"
    inl = res.inliers
    n, d, _, _ = _pca_plane(X[inl])
    # Re-select at 3 robust sds of the consensus set: the fixed threshold must allow LUP's depth
    # noise, but near-plane outliers inside it would tilt the least-squares normal.
    r = np.abs(X @ n + d)
    sig = 1.4826 * float(np.median(r[inl]))
    tight = r < min(o.plane_threshold, max(3.0 * sig, 1e-5))
    if np.count_nonzero(tight) >= 3:
        inl = tight
    k = int(np.count_nonzero(inl))
    n, d, basis, sd = _pca_plane(X[inl])
    if sd[1] < o.min_extent:
        return "motion_too_small"
    if d < 0:
        n, d = -n, -d
    r = X[inl] @ n + d
    sigma2 = float(r @ r) / max(k - 3, 1)
    # Normal tilt of a least-squares plane: var = sigma^2 / (k * spread^2) per direction.
    cov = np.diag(sigma2 / (k * sd[:2] ** 2))
    return TrajectoryPlane(normal=n, d=d, rms=math.sqrt(float(r @ r) / k), num_inliers=k,
                           normal_cov=cov, basis=basis, extent=sd[:2].copy())


def normal_from_plane(h: FloatArray, g: FloatArray) -> FloatArray:
    """Imaging-plane normal n = unit(g x h): transducer (+x) facing away from the camera side."""
    return unit(cross3(g, h))


class MotionSixthDof:
    """The window of the last N 5-DoF poses and the sixth DoF it gives (Algorithm 4)."""

    def __init__(self, options: MspdrOptions | None = None,
                 rng: np.random.Generator | None = None) -> None:
        self.options = options or MspdrOptions()
        self.rng = rng if rng is not None else np.random.default_rng(self.options.seed)
        self._tips: deque[FloatArray] = deque(maxlen=self.options.window)
        self.plane: TrajectoryPlane | None = None

    @property
    def num_poses(self) -> int:
        return len(self._tips)

    def reset(self) -> None:
        """Forget the window (the laparoscope moved: the Staticity assumption broke)."""
        self._tips.clear()
        self.plane = None

    def push(self, tip: FloatArray) -> None:
        """Append a 5-DoF pose's (3,) tip (cam frame, m) to the window."""
        self._tips.append(np.asarray(tip, np.float64).copy())

    def estimate(self, tip: FloatArray, axis: FloatArray, cov5: FloatArray) -> SixDofEstimate:
        """6-DoF pose of the current frame from its 5-DoF pose and the window's plane.

        Args:
            tip: (3,) m, axis: (3,) unit h, cov5: (5, 5) LUP covariance, all cam frame.

        Returns:
            SixDofEstimate with aux_axis = g; ok=False with the failed assumption as reason.
        """
        o = self.options
        fit = fit_trajectory_plane(np.array(self._tips), self.rng, o)
        if isinstance(fit, str):
            self.plane = None
            return SixDofEstimate(False, fit)
        self.plane = fit
        g, h = fit.normal, unit(np.asarray(axis, np.float64))
        ang = math.acos(min(1.0, abs(float(g @ h))))
        if ang < math.radians(o.min_axis_plane_angle_deg):
            return SixDofEstimate(False, "axis_along_surface_normal", bend=ang)
        R = rotation_from_axis_normal(h, normal_from_plane(h, g))
        m, v = axis_frame(tip, h)

        def rot(p: FloatArray) -> FloatArray:
            hp = rotate_about(rotate_about(h, m, p[0]), v, p[1])
            gp = unit(g + p[2] * fit.basis[0] + p[3] * fit.basis[1])
            return rotation_from_axis_normal(hp, normal_from_plane(hp, gp))

        J = np.zeros((3, 4))
        for k in range(4):
            dp = np.zeros(4)
            dp[k] = 1e-6
            J[:, k] = (self_rotation_between(rot(dp), R, tip)
                       - self_rotation_between(rot(-dp), R, tip)) / 2e-6
        S = np.zeros((4, 4))
        S[:2, :2] = cov5[3:5, 3:5]
        S[2:, 2:] = fit.normal_cov
        cov = np.zeros((6, 6))
        cov[:5, :5] = cov5
        cov[5, 5] = float(J[2] @ S @ J[2])
        cov[:5, 5] = cov[5, :5] = np.append(cov5[:3, 3:5] @ J[2, :2], cov5[3:5, 3:5] @ J[2, :2])
        return SixDofEstimate(True, "", R=R, tip=np.asarray(tip, np.float64).copy(), cov=cov,
                              aux_axis=g, bend=ang)
