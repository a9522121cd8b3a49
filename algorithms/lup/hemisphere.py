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

import math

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
    t, ok = _scaled_rays_2pt(s1 + m_plus, s2 - s1, m_minus - m_plus)
    t[~ok] = np.nan
    return centre_from_scaled_ray(t, radius)


def _scaled_rays_2pt(a: FloatArray, ds: FloatArray, dm: FloatArray
                     ) -> tuple[FloatArray, NDArray[np.bool_]]:
    # Cramer's rule for Q^T t = 1 with rows a = s1 + m+, b = s1 + m-, c = s2 + m+:
    # t = (b x c + c x a + a x b) / det = (b - a) x (c - a) / det, with b - a = dm = m- - m+,
    # c - a = ds = s2 - s1, and det = a . (b x c) = a . (dm x ds). dm is one vector, so
    # dm x ds is one product with its cross-product matrix. Returns (B, 3) t and (B,) ok.
    d0, d1, d2 = dm.tolist()
    tu = ds @ np.array([[0.0, d2, -d1], [-d2, 0.0, d0], [d1, -d0, 0.0]])
    det = np.einsum("ij,ij->i", a, tu)
    ok = np.abs(det) > 1e-10
    tu /= np.where(ok, det, 1.0)[:, None]
    return tu, ok


def _valid_centres(t: FloatArray, ok: NDArray[np.bool_], radius: float) -> FloatArray:
    # `centre_from_scaled_ray` for the valid rows only (those of `ok` that give a cone): the
    # RANSAC drops the others anyway, so no NaN rows are built. With lambda = 1/|t| and
    # lambda = cos a - sin a, sin a = (sqrt(2 - lambda^2) - lambda) / 2, so the centre
    # t r / (|t| sin a) is t * 2r / (sqrt(2 |t|^2 - 1) - 1): the same number as through
    # asin and sin (to rounding), in fewer array operations.
    n2 = np.einsum("ij,ij->i", t, t)
    ok &= n2 > (1.0 + 1e-15) ** 2
    ok &= t[:, 2] > 0.0
    if not ok.all():
        t, n2 = t.compress(ok, axis=0), n2.compress(ok)
    n2 *= 2.0
    n2 -= 1.0
    den = np.sqrt(n2, out=n2)
    den -= 1.0
    return t * (2.0 * radius / den)[:, None]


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
    # Normal equations of the stacked rows s_i + m+- (A t = Q 1 with A = Q Q^T), accumulated
    # without stacking: A = 2 S + n_w (m+ m+^T + m- m-^T) + sum_i (s_i m^T + m s_i^T), m = m+ + m-.
    # The 3x3 algebra is in Python floats, which is cheaper than numpy calls on (3,) arrays.
    if weights is None:
        # ones @ rays = rays.sum(axis=0), 5x cheaper than a reduction over axis 0.
        sw, nw = (np.ones(rays.shape[0]) @ rays).tolist(), float(rays.shape[0])
        S = (rays.T @ rays).tolist()
    else:
        w = np.asarray(weights, np.float64)
        sw, nw = (w @ rays).tolist(), float(w.sum())
        S = ((rays.T * w) @ rays).tolist()
    p, q = m_plus.tolist(), m_minus.tolist()
    m = [p[0] + q[0], p[1] + q[1], p[2] + q[2]]
    A = [[2.0 * S[i][j] + nw * (p[i] * p[j] + q[i] * q[j]) + sw[i] * m[j] + m[i] * sw[j]
          for j in range(3)] for i in range(3)]
    rhs = [2.0 * sw[i] + nw * m[i] for i in range(3)]
    # Rank test on the eigenvalues of A (the squared singular values of Q^T): the smallest at
    # the rounding floor of A, eps * rows * the largest, means rank < 3.
    ev = _sym3_eigenvalues(A)
    if not ev[2] > 0.0 or ev[0] <= (2 * rays.shape[0] * 2.3e-16) * ev[2]:
        return None
    t = _solve3(A, rhs)
    if t is None:
        return None
    # centre_from_scaled_ray for one t, in Python floats.
    n2 = t[0] * t[0] + t[1] * t[1] + t[2] * t[2]
    nt = math.sqrt(n2)
    if not (math.isfinite(nt) and nt > 1.0 + 1e-15 and t[2] > 0.0):
        return None
    scale = radius / math.sin(0.5 * math.asin(1.0 - 1.0 / (nt * nt))) / nt
    return np.array([scale * t[0], scale * t[1], scale * t[2]])


def _solve3(A: list[list[float]], b: list[float]) -> list[float] | None:
    """Cramer's rule for a 3x3 system in Python floats; None when singular."""
    (a, b_, c), (d, e, f), (g, h, i) = A
    c0, c1, c2 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * c0 + b_ * c1 + c * c2
    if det == 0.0 or not math.isfinite(det):
        return None
    x, y, z = b
    return [(x * c0 + y * (c * h - b_ * i) + z * (b_ * f - c * e)) / det,
            (x * c1 + y * (a * i - c * g) + z * (c * d - a * f)) / det,
            (x * c2 + y * (b_ * g - a * h) + z * (a * e - b_ * d)) / det]


def _sym3_eigenvalues(A: list[list[float]]) -> tuple[float, float, float]:
    """Ascending eigenvalues of a symmetric 3x3 matrix (trigonometric closed form)."""
    a, b, c = A[0][0], A[1][1], A[2][2]
    d, e, f = A[0][1], A[0][2], A[1][2]
    p1 = d * d + e * e + f * f
    qm = (a + b + c) / 3.0
    if p1 == 0.0:
        lo, mid, hi = sorted((a, b, c))
        return lo, mid, hi
    p2 = (a - qm) ** 2 + (b - qm) ** 2 + (c - qm) ** 2 + 2.0 * p1
    pp = math.sqrt(p2 / 6.0)
    if pp == 0.0:
        return qm, qm, qm
    b00, b11, b22 = (a - qm) / pp, (b - qm) / pp, (c - qm) / pp
    b01, b02, b12 = d / pp, e / pp, f / pp
    detb = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
            + b02 * (b01 * b12 - b11 * b02))
    phi = math.acos(max(-1.0, min(1.0, 0.5 * detb))) / 3.0
    hi = qm + 2.0 * pp * math.cos(phi)
    lo = qm + 2.0 * pp * math.cos(phi + 2.0 * math.pi / 3.0)
    return lo, 3.0 * qm - hi - lo, hi


def cap_residuals(rays: FloatArray, centres: FloatArray, radius: float) -> FloatArray:
    """Signed angular distance (rad) of rays to the silhouette cones of spheres.

    Args:
        rays: (N, 3) unit rays.
        centres: (M, 3) sphere centres, metres.
        radius: metres.

    Returns:
        (M, N): angle(ray, centre) - asin(radius / |centre|); positive outside the silhouette.
    """
    if centres.shape[0] == 1:
        # One sphere: its direction and cone angle in Python floats, a (N,) product.
        c0, c1, c2 = centres[0].tolist()
        d = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        cosang = rays @ np.array([c0 / d, c1 / d, c2 / d])
        # (ndarray.clip with out= costs half of np.minimum + np.maximum)
        cosang.clip(-1.0, 1.0, out=cosang)
        # arccos is accurate to ~eps/sin(angle), 1e-14 rad at the > 0.5 deg cones of a cap.
        out = np.arccos(cosang, out=cosang)
        out -= math.asin(min(radius / d, 1.0))
        return out[None, :]
    d = np.sqrt(np.einsum("ij,ij->i", centres, centres))
    cosang = (centres / d[:, None]) @ rays.T
    cosang.clip(-1.0, 1.0, out=cosang)
    out = np.arccos(cosang, out=cosang)
    out -= np.arcsin(np.minimum(radius / d, 1.0))[:, None]
    return out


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
        self._rays_plus = rays + m_plus
        self._dm = m_minus - m_plus
        d0, d1, d2 = self._dm.tolist()
        self._dm_cross = np.array([[0.0, d2, -d1], [-d2, 0.0, d0], [d1, -d0, 0.0]])

    @property
    def num_data(self) -> int:
        return self.rays.shape[0]

    def generate(self, samples: NDArray[np.int64]) -> FloatArray:
        # `_scaled_rays_2pt` with row `take`s (cheaper than fancy indexing) and the
        # cross-product matrix of dm built once.
        i, j = samples[:, 0], samples[:, 1]
        ds = self.rays.take(j, axis=0)
        ds -= self.rays.take(i, axis=0)
        tu = ds @ self._dm_cross
        det = np.einsum("ij,ij->i", self._rays_plus.take(i, axis=0), tu)
        ok = np.abs(det) > 1e-10
        tu /= np.where(ok, det, 1.0)[:, None]
        return _valid_centres(tu, ok, self.radius)

    def residuals(self, models: FloatArray) -> FloatArray:
        r = cap_residuals(self.rays, models, self.radius)
        return np.abs(r, out=r)

    def refine(self, model: FloatArray, inliers: NDArray[np.bool_]) -> FloatArray | None:
        return fit_hemisphere_npt(self.rays.compress(inliers, axis=0), self.m_plus, self.m_minus,
                                  self.radius)
