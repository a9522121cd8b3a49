# Sphere of known radius r from its silhouette, two baselines to the LUP hemisphere:
#  - ellipse: Fitzgibbon direct LS ellipse C in pixels, cone M = K^T C K ~ c c^T - cos^2(a) I,
#    centre along the eigenvector of M's distinct eigenvalue at d = r / sin(a) (Wong et al.);
#  - 3-point (Toth & Hajder 2023): every silhouette ray s satisfies s^T w = 1 with
#    w = c_hat / cos(a), linear in w; 3 rays are minimal, more are solved in least squares.
"""Sphere-from-silhouette baselines (ellipse + cone; 3-point linear) and their RANSAC."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from algorithms.lup.hemisphere import cap_residuals
from algorithms.lup.ransac import RansacOptions, ransac

__all__ = [
    "SphereEstimator",
    "ellipse_conic",
    "sphere_from_ellipse",
    "sphere_from_rays",
    "sphere_from_rays_batch",
    "sphere_ransac",
]

FloatArray = NDArray[np.float64]


def ellipse_conic(centre: tuple[float, float], size: tuple[float, float],
                  angle_deg: float) -> FloatArray:
    """(3, 3) conic matrix C (x^T C x = 0 on the ellipse) of an OpenCV RotatedRect ellipse."""
    cx, cy = centre
    c, s = np.cos(np.deg2rad(angle_deg)), np.sin(np.deg2rad(angle_deg))
    T = np.array([[c, s, -(c * cx + s * cy)], [-s, c, s * cx - c * cy], [0.0, 0.0, 1.0]])
    D = np.diag([4.0 / size[0] ** 2, 4.0 / size[1] ** 2, -1.0])
    return T.T @ D @ T


def sphere_from_ellipse(points_px: FloatArray, K: FloatArray, radius: float) -> FloatArray | None:
    """Sphere centre from >= 5 undistorted silhouette pixels via a Fitzgibbon ellipse fit.

    Args:
        points_px: (n, 2) undistorted pixels on the sphere's silhouette.
        K: (3, 3). radius: metres.

    Returns:
        (3,) centre in the cam frame, metres, or None (too few points, not an ellipse, or not
        a cone of a sphere in front of the camera).
    """
    if points_px.shape[0] < 5:
        return None
    try:
        (cx, cy), (w, h), ang = cv2.fitEllipseDirect(points_px.astype(np.float32))
    except cv2.error:
        return None
    if not (w > 0 and h > 0 and np.isfinite([cx, cy, w, h, ang]).all()):
        return None
    M = K.T @ ellipse_conic((cx, cy), (w, h), ang) @ K
    ev, V = np.linalg.eigh(0.5 * (M + M.T))
    pos = ev > 0
    if pos.sum() == 2:  # scale so the distinct eigenvalue is the positive one
        ev, pos = -ev, ~pos
    if pos.sum() != 1:
        return None
    i = int(np.flatnonzero(pos)[0])
    others = -ev[~pos]
    tan2 = ev[i] / others.mean()
    c_hat = V[:, i] * np.sign(V[2, i])
    sin_a = np.sqrt(tan2 / (1.0 + tan2))
    if not 0.0 < sin_a < 1.0:
        return None
    return radius / sin_a * c_hat


def sphere_from_rays_batch(rays: FloatArray, radius: float) -> FloatArray:
    """3-point (or n-point LS) linear sphere centres for (B, n, 3) ray sets; NaN if invalid."""
    B, n, _ = rays.shape
    if n == 3:
        det = np.linalg.det(rays)
        ok = np.abs(det) > 1e-12
        w = np.full((B, 3), np.nan)
        if ok.any():
            w[ok] = np.linalg.solve(rays[ok], np.ones((int(ok.sum()), 3, 1)))[..., 0]
    else:
        # Normal equations, batched: S^T S w = S^T 1 (well conditioned for cap rays).
        A = np.einsum("bni,bnj->bij", rays, rays)
        b = rays.sum(axis=1)
        det = np.linalg.det(A)
        ok = np.abs(det) > 1e-18
        w = np.full((B, 3), np.nan)
        if ok.any():
            w[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    nw = np.linalg.norm(w, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_a = 1.0 / nw
        sin_a = np.sqrt(np.clip(1.0 - cos_a * cos_a, 0.0, None))
        c = (radius / sin_a / nw)[:, None] * w
    ok = (nw > 1.0) & np.isfinite(nw) & (w[:, 2] > 0) & (sin_a > 0)
    return np.where(ok[:, None], c, np.nan)


def sphere_from_rays(rays: FloatArray, radius: float) -> FloatArray | None:
    """Toth & Hajder linear sphere centre from (n >= 3, 3) unit silhouette rays."""
    if rays.shape[0] < 3:
        return None
    c = sphere_from_rays_batch(rays[None], radius)[0]
    return None if np.isnan(c).any() else c


class SphereEstimator:
    """RANSAC estimator for the 3-point sphere; residual = |angular distance to the cone|."""

    sample_size = 3

    def __init__(self, rays: FloatArray, radius: float) -> None:
        self.rays, self.radius = rays, radius

    @property
    def num_data(self) -> int:
        return self.rays.shape[0]

    def generate(self, samples: NDArray[np.int64]) -> FloatArray:
        c = sphere_from_rays_batch(self.rays[samples], self.radius)
        return c[~np.isnan(c).any(axis=1)]

    def residuals(self, models: FloatArray) -> FloatArray:
        return np.abs(cap_residuals(self.rays, models, self.radius))

    def refine(self, model: FloatArray, inliers: NDArray[np.bool_]) -> FloatArray | None:
        return sphere_from_rays(self.rays[inliers], self.radius)


def sphere_ransac(rays: FloatArray, radius: float, threshold_rad: float,
                  rng: np.random.Generator) -> tuple[FloatArray, NDArray[np.bool_]] | None:
    """Robust 3-point sphere: (centre (3,), inliers (n,)) or None."""
    res = ransac(SphereEstimator(rays, radius), RansacOptions(threshold=threshold_rad), rng)
    return None if res is None else (res.model, res.inliers)
