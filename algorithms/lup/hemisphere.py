# Solves Q^T t = 1 with Q = [s1 + m+, s1 + m-, s2 + m+] (thesis Eq. 3.3 scaled by 1/lambda), and
# its n-point least-squares form t = (Q^T)^+ 1 with Q = [s_i + m+, s_i + m-]_i (Eq. 3.4-3.5);
# then lambda = 1/|t|, sin(2a) = 1 - lambda^2 (erratum of Algorithm 1, line 3), d = r / sin(a).
# Inputs: unit bearing vectors s_i of hemisphere silhouette pixels and outward unit normals m+-
# of the cylinder's interpretation planes, all in the cam frame.
"""Hemisphere reconstruction of LUP: Algorithm 1 (2-point minimal) and Eq. 3.4-3.5 (n-point).

Eq. 3.1: s_i^T t_hat = cos(a); Eq. 3.2: m^T t_hat = cos(pi/2 + a) = -sin(a), where a is the
half-angle of the silhouette cone of the tip sphere, sin(a) = r / |t|. Summing them gives
(s_i + m)^T t_hat = cos(a) - sin(a) = lambda for every (point, line) pair.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "HemisphereEstimator",
    "cap_residuals",
    "centre_from_scaled_ray",
    "fit_hemisphere_2pt",
    "fit_hemisphere_2pt_batch",
    "fit_hemisphere_npt",
]

FloatArray = NDArray[np.float64]


def centre_from_scaled_ray(t: FloatArray, radius: float) -> FloatArray:
    """Hemisphere centres from scaled rays t = t_hat / lambda (Algorithm 1 lines 2-4, erratum).

    Args:
        t: (..., 3) solutions of Q^T t = 1.
        radius: metres.

    Returns:
        (..., 3) centres in the cam frame, metres; NaN where no valid cone exists
        (|t| <= 1, i.e. lambda >= 1, or the centre behind the camera).
    """
    nt = np.sqrt((t * t).sum(-1))
    ok = np.isfinite(nt) & (nt > 1.0 + 1e-15) & (t[..., 2] > 0.0)
    nt_s = np.where(ok, nt, 2.0)
    alpha = 0.5 * np.arcsin(1.0 - 1.0 / (nt_s * nt_s))
    centre = (radius / np.sin(alpha) / nt_s)[..., None] * np.where(ok[..., None], t, 0.0)
    return np.where(ok[..., None], centre, np.nan)


def fit_hemisphere_2pt(s1: FloatArray, s2: FloatArray, m_plus: FloatArray, m_minus: FloatArray,
                       radius: float) -> FloatArray | None:
    """Algorithm 1: hemisphere centre from two cap rays and two tangent planes.

    Args:
        s1, s2: (3,) unit rays of two hemisphere silhouette pixels, cam frame.
        m_plus, m_minus: (3,) outward unit normals of the cylinder's interpretation planes.
        radius: spherocylinder radius, metres.

    Returns:
        (3,) centre in the cam frame, metres, or None for a singular or invalid system. The
        system is singular when the two points are mirror images across the plane through the
        axis and the optical centre (the centre is then free in that plane), and when both are
        the lines' tangency points.
    """
    out = fit_hemisphere_2pt_batch(s1[None], s2[None], m_plus, m_minus, radius)[0]
    return None if np.isnan(out).any() else out


def fit_hemisphere_2pt_batch(s1: FloatArray, s2: FloatArray, m_plus: FloatArray,
                             m_minus: FloatArray, radius: float) -> FloatArray:
    """Algorithm 1 on (B, 3) pairs of rays at once; (B, 3) centres, NaN rows where invalid."""
    a, b, c = s1 + m_plus, s1 + m_minus, s2 + m_plus  # the columns of Q, rows of Q^T
    # Cramer's rule for Q^T t = 1: t = (b x c + c x a + a x b) / det, with det = a . (b x c);
    # b x c + c x a + a x b = (b - a) x (c - a), and b - a = m- - m+, c - a = s2 - s1.
    bc = _cross(b, c)
    det = (a * bc).sum(-1)
    ok = np.abs(det) > 1e-10
    t = _cross(np.broadcast_to(m_minus - m_plus, s1.shape), s2 - s1)
    t /= np.where(ok, det, 1.0)[:, None]
    t[~ok] = np.nan
    return centre_from_scaled_ray(t, radius)


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def fit_hemisphere_npt(rays: FloatArray, m_plus: FloatArray, m_minus: FloatArray,
                       radius: float, weights: FloatArray | None = None) -> FloatArray | None:
    """Eq. 3.4-3.5: least-squares hemisphere centre from n >= 2 cap rays and both planes.

    Args:
        rays: (n, 3) unit rays of hemisphere silhouette pixels, cam frame.
        m_plus, m_minus: (3,) outward unit plane normals.
        radius: metres.
        weights: optional (n,) non-negative weights per ray (both of its equations).

    Returns:
        (3,) centre, metres, or None when the system is rank-deficient or invalid.
    """
    if rays.shape[0] < 2:
        return None
    QT = np.concatenate([rays + m_plus, rays + m_minus], axis=0)
    rhs = np.ones(QT.shape[0])
    if weights is not None:
        w = np.sqrt(np.concatenate([weights, weights]))
        QT, rhs = QT * w[:, None], rhs * w
    t, _, rank, _ = np.linalg.lstsq(QT, rhs, rcond=None)
    if rank < 3:
        return None
    c = centre_from_scaled_ray(t, radius)
    return None if np.isnan(c).any() else c


def cap_residuals(rays: FloatArray, centres: FloatArray, radius: float) -> FloatArray:
    """Signed angular distance (rad) of rays to the silhouette cones of spheres.

    Args:
        rays: (N, 3) unit rays.
        centres: (M, 3) sphere centres, metres.
        radius: metres.

    Returns:
        (M, N): angle(ray, centre) - asin(radius / |centre|); positive outside the silhouette.
    """
    d = np.sqrt((centres * centres).sum(1))
    cosang = (centres / d[:, None]) @ rays.T
    # arccos is accurate to ~eps/sin(angle), 1e-14 rad at the > 0.5 deg cones of a visible cap.
    return np.arccos(np.clip(cosang, -1.0, 1.0)) - np.arcsin(np.clip(radius / d, 0.0, 1.0))[:, None]


class HemisphereEstimator:
    """RANSAC estimator of the tip centre (Algorithm 2 line 9) from candidate cap rays.

    Residual: |angular distance of a ray to the cap's silhouette cone| in radians.
    """

    sample_size = 2

    def __init__(self, rays: FloatArray, m_plus: FloatArray, m_minus: FloatArray,
                 radius: float) -> None:
        if rays.ndim != 2 or rays.shape[1] != 3:
            raise ValueError(f"rays must be (N, 3), got {rays.shape}")
        self.rays, self.m_plus, self.m_minus, self.radius = rays, m_plus, m_minus, radius

    @property
    def num_data(self) -> int:
        return self.rays.shape[0]

    def generate(self, samples: NDArray[np.int64]) -> FloatArray:
        c = fit_hemisphere_2pt_batch(self.rays[samples[:, 0]], self.rays[samples[:, 1]],
                                     self.m_plus, self.m_minus, self.radius)
        return c[~np.isnan(c).any(axis=1)]

    def residuals(self, models: FloatArray) -> FloatArray:
        return np.abs(cap_residuals(self.rays, models, self.radius))

    def refine(self, model: FloatArray, inliers: NDArray[np.bool_]) -> FloatArray | None:
        return fit_hemisphere_npt(self.rays[inliers], self.m_plus, self.m_minus, self.radius)
