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
    n = points.shape[0]
    if n < 2:
        return None
    # = points.mean(axis=0): a product with ones is 5x cheaper than a reduction over axis 0.
    mu = np.ones(n) @ points
    mu /= n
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
    (k00, k01, k02), (k10, k11, k12), (k20, k21, k22) = K.tolist()
    l0, l1, l2 = line.tolist()
    # K^T l in Python floats: cheaper than two numpy calls on (3,) arrays.
    m0 = k00 * l0 + k10 * l1 + k20 * l2
    m1 = k01 * l0 + k11 * l1 + k21 * l2
    m2 = k02 * l0 + k12 * l1 + k22 * l2
    nm = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
    return np.array([m0 / nm, m1 / nm, m2 / nm])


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
        # l = p x q for homogeneous p, q, then l / |(l_0, l_1)|: 1-D `take`s of contiguous
        # coordinates are 5x cheaper than fancy indexing of (N, 2) rows.
        x, y = self._hom_t[0], self._hom_t[1]
        i, j = samples[:, 0], samples[:, 1]
        xi, yi, xj, yj = x.take(i), y.take(i), x.take(j), y.take(j)
        out = np.empty((samples.shape[0], 3))
        a, b, c = out[:, 0], out[:, 1], out[:, 2]
        np.subtract(yi, yj, out=a)
        np.subtract(xj, xi, out=b)
        np.multiply(xi, yj, out=c)
        xj *= yi
        c -= xj
        nrm = np.hypot(a, b)
        ok = nrm > 1e-9
        if not ok.all():
            out, nrm = out[ok], nrm[ok]
        out /= nrm[:, None]
        return out

    def residuals(self, models: FloatArray) -> FloatArray:
        out = models @ self._hom_t
        return np.abs(out, out=out)

    def refine(self, model: FloatArray, inliers: NDArray[np.bool_]) -> FloatArray | None:
        line = fit_line_tls(self.points.compress(inliers, axis=0))
        if line is None:
            return None
        return line if line[:2] @ model[:2] >= 0 else -line
