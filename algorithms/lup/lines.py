# Image lines l = (a, b, c), a^2 + b^2 = 1, with l^T [u, v, 1] = 0 for points on the line (Hesse
# normal form, undistorted pixels); interpretation-plane normal m = K^T l / |K^T l| (thesis 3.3.2).
"""Line estimation for RANSAC and the cylinder silhouette lines of Algorithm 2 (lines 3-8)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "LineEstimator",
    "fit_line_tls",
    "interpretation_normal",
    "line_extent",
]

FloatArray = NDArray[np.float64]


def fit_line_tls(points: FloatArray) -> FloatArray | None:
    """Total-least-squares line through (N, 2) pixels; None when N < 2 or the points coincide.

    Returns:
        (3,) line (a, b, c) with a^2 + b^2 = 1.
    """
    if points.shape[0] < 2:
        return None
    mu = points.sum(axis=0) / points.shape[0]  # = points.mean(axis=0), without its overhead
    d = points - mu
    (sxx, sxy), (_, syy) = (d.T @ d).tolist()
    if sxx + syy <= 1e-18:
        return None
    # Principal direction of the 2x2 scatter in closed form; the normal is perpendicular.
    phi = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    n0, n1 = -math.sin(phi), math.cos(phi)
    mu0, mu1 = mu.tolist()
    return np.array([n0, n1, -(n0 * mu0 + n1 * mu1)])


def interpretation_normal(line: FloatArray, K: FloatArray) -> FloatArray:
    """Unit normal K^T l / |K^T l| of the plane through the optical centre and the image line.

    With this normal, sign(m . X) = sign(l . [u, v, 1]) for a point X in front of the camera
    that projects to (u, v), so outward image lines give outward plane normals.
    """
    m = K.T @ line
    return m / math.sqrt(m @ m)


def line_extent(line: FloatArray, points: FloatArray) -> float:
    """Length (pixels) of the projection of (N, 2) points onto the line direction."""
    if points.shape[0] == 0:
        return 0.0
    a, b = line[:2].tolist()
    t = points @ np.array([-b, a])
    return float(t.max() - t.min())


class LineEstimator:
    """RANSAC estimator of one image line from 2-point samples; residual = point distance (px)."""

    sample_size = 2

    def __init__(self, points: FloatArray, hom: FloatArray | None = None) -> None:
        """Args: points: (N, 2) undistorted pixels; hom: optional (N, 3) [points, 1] (saves
        building it again)."""
        if points.ndim != 2 or points.shape[1] != 2:
            raise ValueError(f"points must be (N, 2), got {points.shape}")
        self.points = points
        if hom is None:
            hom = np.column_stack([points, np.ones(points.shape[0])])
        elif hom.shape != (points.shape[0], 3):
            raise ValueError(f"hom must be (N, 3), got {hom.shape}")
        self._hom_t = np.ascontiguousarray(hom.T)

    @property
    def num_data(self) -> int:
        return self.points.shape[0]

    def generate(self, samples: NDArray[np.int64]) -> FloatArray:
        p, q = self.points[samples[:, 0]], self.points[samples[:, 1]]
        dx, dy = q[:, 0] - p[:, 0], q[:, 1] - p[:, 1]
        nrm = np.hypot(dx, dy)
        ok = nrm > 1e-9
        inv = 1.0 / np.where(ok, nrm, 1.0)
        out = np.empty((samples.shape[0], 3))
        out[:, 0] = -dy * inv
        out[:, 1] = dx * inv
        out[:, 2] = -(out[:, 0] * p[:, 0] + out[:, 1] * p[:, 1])
        return out if ok.all() else out[ok]

    def residuals(self, models: FloatArray) -> FloatArray:
        out = models @ self._hom_t
        return np.abs(out, out=out)

    def refine(self, model: FloatArray, inliers: NDArray[np.bool_]) -> FloatArray | None:
        line = fit_line_tls(self.points[inliers])
        if line is None:
            return None
        return line if line[:2] @ model[:2] >= 0 else -line
