# Exact perspective image of a spherocylinder (capsule): the set of points within `radius` of the
# segment [tip - length*axis, tip] in the cam frame (OpenCV: +x right, +y down, +z forward).
"""Analytic projection of a spherocylinder, with intrinsics K and OpenCV distortion.

The capsule is convex, so its image is the convex hull of the images of its two end spheres:
the outline is two silhouette lines (the images of the cylinder's contour generators) and the
outer arcs of the two sphere silhouettes. A pixel is covered when its viewing ray passes within
`radius` of the axis segment; both facts are computed in closed form, vectorised over pixels.

Pixel (u, v) = (col, row) samples the image at its centre, integer coordinates, as in OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "SilhouetteContour",
    "capsule_hits",
    "pixel_rays",
    "project_points",
    "ray_segment_distance",
    "silhouette_contour",
    "silhouette_mask",
    "tangent_plane_normals",
]

FloatArray = NDArray[np.float64]


def _as_vec3(x: object, name: str) -> FloatArray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {a.shape}")
    return a


def _check_camera(K: object, dist: object | None) -> tuple[FloatArray, FloatArray]:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    if dist is None:
        d = np.zeros(5)
    else:
        d = np.asarray(dist, dtype=np.float64).reshape(-1)
        if d.size not in (4, 5, 8, 12, 14):
            raise ValueError(f"dist must have 4, 5, 8, 12 or 14 coefficients, got {d.size}")
    return K, d


@lru_cache(maxsize=8)
def _pixel_rays_cached(k_bytes: bytes, d_bytes: bytes, w: int, h: int) -> FloatArray:
    K = np.frombuffer(k_bytes, dtype=np.float64).reshape(3, 3)
    d = np.frombuffer(d_bytes, dtype=np.float64)
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([uu.ravel(), vv.ravel()], axis=1)
    if np.any(d != 0.0):
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        xy = cv2.undistortPoints(pix.reshape(-1, 1, 2), K, d, criteria=crit).reshape(-1, 2)
    else:
        xy = (pix - K[:2, 2]) @ np.linalg.inv(K[:2, :2]).T
    rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    rays.setflags(write=False)
    return rays


def pixel_rays(K: object, dist: object | None, size_wh: tuple[int, int]) -> FloatArray:
    """Unit viewing rays of every pixel centre, cached per camera.

    Args:
        K: (3, 3) intrinsics.
        dist: OpenCV distortion coefficients or None.
        size_wh: image (width, height) in pixels.

    Returns:
        (H*W, 3) unit rays in the cam frame, row-major over (v, u); read-only.
    """
    K, d = _check_camera(K, dist)
    w, h = int(size_wh[0]), int(size_wh[1])
    return _pixel_rays_cached(K.tobytes(), d.tobytes(), w, h)


def project_points(X_cam: FloatArray, K: object, dist: object | None = None) -> FloatArray:
    """Project points of the cam frame to (distorted) pixels.

    Args:
        X_cam: (N, 3) points in the cam frame, metres, with z > 0.
        K: (3, 3) intrinsics.
        dist: OpenCV distortion coefficients or None.

    Returns:
        (N, 2) pixels (u, v).
    """
    K, d = _check_camera(K, dist)
    X = np.asarray(X_cam, dtype=np.float64).reshape(-1, 3)
    if X.shape[0] == 0:
        return np.zeros((0, 2))
    if np.any(d != 0.0):
        uv, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, d)
        return uv.reshape(-1, 2)
    x = X @ K.T
    return x[:, :2] / x[:, 2:3]


def silhouette_mask(
    tip_cam: object,
    axis_cam: object,
    radius: float,
    length: float,
    K: object,
    dist: object | None,
    size_wh: tuple[int, int],
) -> NDArray[np.bool_]:
    """Binary image of a spherocylinder, sampled at pixel centres.

    Args:
        tip_cam: (3,) centre of the front hemisphere in the cam frame, metres.
        axis_cam: (3,) head axis, from the back towards the tip (normalised here).
        radius: capsule radius, metres.
        length: distance between the two hemisphere centres, metres (>= 0).
        K: (3, 3) intrinsics.
        dist: OpenCV distortion coefficients (k1, k2, p1, p2[, k3...]) or None.
        size_wh: image (width, height) in pixels.

    Returns:
        (H, W) bool mask: True where the pixel centre's viewing ray (t >= 0) meets the capsule.
    """
    tip = _as_vec3(tip_cam, "tip_cam")
    u = _as_vec3(axis_cam, "axis_cam")
    u = u / np.linalg.norm(u)
    w, h = int(size_wh[0]), int(size_wh[1])
    rays = pixel_rays(K, dist, (w, h))
    hit = capsule_hits(rays, (tip - float(length) * u)[None], (float(length) * u)[None], radius)
    return hit[0].reshape(h, w)


def ray_segment_distance(rays: FloatArray, A: FloatArray, e: FloatArray
                         ) -> tuple[FloatArray, FloatArray]:
    """Distance of each viewing ray from each segment A + s e (s in [0, 1]), and the ray's
    parameter (depth along the unit ray) at its closest point.

    Args:
        rays: (N, 3) unit viewing rays (t >= 0), cam frame. A: (C, 3) back ends, m.
        e: (C, 3) segment vectors (back to front), m.

    Returns:
        ((C, N) distances, m; (C, N) t >= 0, m).
    """
    A = np.asarray(A, dtype=np.float64).reshape(-1, 3)
    e = np.asarray(e, dtype=np.float64).reshape(-1, 3)
    # Closest points of the ray t*d (t >= 0) and the segment A + s*e (s in [0, 1]), Ericson's
    # clamped solve: exact because the squared distance is convex in (t, s).
    b = e @ rays.T
    p = A @ rays.T
    c = np.einsum("ij,ij->i", e, e)[:, None]
    q = np.einsum("ij,ij->i", e, A)[:, None]
    den = c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(den > 1e-15 * np.maximum(c, 1e-30), (b * p - q) / den, 0.0)
        s = np.clip(s, 0.0, 1.0)
        t = b * s + p
        s = np.where(t < 0.0, np.where(c > 0.0, np.clip(-q / c, 0.0, 1.0), 0.0), s)
    t = np.maximum(np.where(c > 0.0, t, p), 0.0)
    # |t d - A - s e|^2 expanded, with |d| = 1.
    aa = np.einsum("ij,ij->i", A, A)[:, None]
    d2 = t * t + aa + c * s * s - 2.0 * t * p - 2.0 * t * s * b + 2.0 * s * q
    return np.sqrt(np.maximum(d2, 0.0)), t


def capsule_hits(rays: FloatArray, A: FloatArray, e: FloatArray, radius: float
                 ) -> NDArray[np.bool_]:
    """Which viewing rays meet which capsules: the segments A + s e (s in [0, 1]) of radius
    `radius`.

    Args:
        rays: (N, 3) unit viewing rays (t >= 0), cam frame. A: (C, 3) back ends, m.
        e: (C, 3) segment vectors (back to front), m. radius: m.

    Returns:
        (C, N) bool: ray n passes within `radius` of segment c.
    """
    return ray_segment_distance(rays, A, e)[0] <= float(radius)


def tangent_plane_normals(
    tip_cam: object, axis_cam: object, radius: float
) -> tuple[FloatArray, FloatArray] | None:
    """Outward unit normals (m+, m-) of the two planes through the optical centre tangent to the
    cylinder of axis (tip, axis) and radius `radius` (thesis Eq. 3.2: m . tip = -radius).

    m+ is the one with m . (axis x tip) > 0. Returns None when the optical centre is within
    `radius` of the axis line (no tangent plane exists).
    """
    tip = _as_vec3(tip_cam, "tip_cam")
    u = _as_vec3(axis_cam, "axis_cam")
    u = u / np.linalg.norm(u)
    c_perp = tip - (tip @ u) * u
    rho = float(np.linalg.norm(c_perp))
    if rho <= radius * (1.0 + 1e-12):
        return None
    ch = c_perp / rho
    side = np.cross(u, ch)
    beta = np.sqrt(1.0 - (radius / rho) ** 2)
    m_plus = -(radius / rho) * ch + beta * side
    m_minus = -(radius / rho) * ch - beta * side
    return m_plus, m_minus


@dataclass(frozen=True, slots=True)
class SilhouetteContour:
    """Exact outline of a spherocylinder in pixels, by part.

    Attributes:
        line_plus: (N, 2) pixels on the silhouette line of m+, from back to front.
        cap: (M, 2) pixels on the front hemisphere's silhouette arc, from m+ to m-.
        line_minus: (N, 2) pixels on the silhouette line of m-, from front to back.
        back_cap: (M, 2) pixels on the back hemisphere's silhouette arc, from m- to m+.
        outline: (4N', 2) all parts in the order above: a closed polygon (counter-clockwise or
            clockwise depending on the view), duplicates at the joints removed.
        m_plus, m_minus: (3,) outward interpretation-plane normals, or NaN when the lines do
            not exist (optical centre within `radius` of the axis line).
    """

    line_plus: FloatArray
    cap: FloatArray
    line_minus: FloatArray
    back_cap: FloatArray
    outline: FloatArray
    m_plus: FloatArray
    m_minus: FloatArray

    def __post_init__(self) -> None:
        for name in ("line_plus", "cap", "line_minus", "back_cap", "outline"):
            a = getattr(self, name)
            if a.ndim != 2 or a.shape[1] != 2:
                raise ValueError(f"{name} must have shape (N, 2), got {a.shape}")
        for name in ("m_plus", "m_minus"):
            if getattr(self, name).shape != (3,):
                raise ValueError(f"{name} must have shape (3,)")


def _sphere_rim(centre: FloatArray, radius: float, n_dirs: FloatArray) -> FloatArray:
    # Contour generator of a sphere seen from the origin: X = C + r n with n . C = -r.
    return centre[None, :] + radius * n_dirs


def _rim_normals(centre: FloatArray, radius: float, phi: FloatArray, e1: FloatArray,
                 e2: FloatArray) -> FloatArray:
    d = float(np.linalg.norm(centre))
    ch = centre / d
    sa = radius / d
    ca = np.sqrt(max(1.0 - sa * sa, 0.0))
    return -sa * ch[None, :] + ca * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)


def silhouette_contour(
    tip_cam: object,
    axis_cam: object,
    radius: float,
    length: float,
    K: object,
    dist: object | None = None,
    n_line: int = 50,
    n_cap: int = 50,
) -> SilhouetteContour:
    """Exact outline points of a spherocylinder's image, by part, in (distorted) pixels.

    Points are images of the 3D contour generators: the cylinder's two tangent generators
    (tip - s*length*axis + radius*m, s in [0, 1]) and the rims {C + radius*n : n . C = -radius}
    of both end spheres restricted to their outer hemispheres (n . axis >= 0 at the tip,
    <= 0 at the back). Cap points are equally spaced in the rim angle.

    Args:
        tip_cam: (3,) front hemisphere centre in the cam frame, metres.
        axis_cam: (3,) head axis, back towards tip.
        radius: metres. length: metres, distance between the hemisphere centres.
        K: (3, 3) intrinsics. dist: OpenCV distortion or None.
        n_line: points per silhouette line (endpoints included).
        n_cap: points per hemisphere arc (endpoints included).

    Returns:
        SilhouetteContour. When the optical centre is within `radius` of the axis line the lines
        are empty and the outline is the full rim of the end sphere whose image contains the
        other's.

    Raises:
        ValueError: if the optical centre lies inside the capsule or a sphere centre is behind it.
    """
    tip = _as_vec3(tip_cam, "tip_cam")
    u = _as_vec3(axis_cam, "axis_cam")
    u = u / np.linalg.norm(u)
    back = tip - float(length) * u
    r = float(radius)
    if min(tip[2], back[2]) <= 0.0:
        raise ValueError("both hemisphere centres must be in front of the camera (z > 0)")
    if min(np.linalg.norm(tip), np.linalg.norm(back)) <= r:
        raise ValueError("the optical centre lies inside an end sphere")
    planes = tangent_plane_normals(tip, u, r)
    empty = np.zeros((0, 2))
    if planes is None:
        nan3 = np.full(3, np.nan)
        # One end sphere's image contains the other's; take the one with the wider cone.
        d_t, d_b = np.linalg.norm(tip), np.linalg.norm(back)
        big = tip if d_t <= d_b else back
        bh = big / np.linalg.norm(big)
        e1 = np.cross(bh, [1.0, 0.0, 0.0] if abs(bh[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(bh, e1)
        phi = np.linspace(0.0, 2.0 * np.pi, 4 * n_cap, endpoint=False)
        rim = project_points(_sphere_rim(big, r, _rim_normals(big, r, phi, e1, e2)), K, dist)
        cap = rim if big is tip else empty
        bcap = rim if big is back else empty
        return SilhouetteContour(empty, cap, empty, bcap, rim, nan3, nan3)
    m_plus, m_minus = planes
    s = np.linspace(0.0, 1.0, n_line)
    gen_plus = back[None, :] + (s * length)[:, None] * u[None, :] + r * m_plus[None, :]
    gen_minus = tip[None, :] - (s * length)[:, None] * u[None, :] + r * m_minus[None, :]

    def arc(centre: FloatArray, n_from: FloatArray, n_to: FloatArray, side: float) -> FloatArray:
        # Rotate the rim normal from n_from to n_to about the ray to the centre, on the side
        # that passes through +axis at the tip (or -axis at the back).
        ch = centre / np.linalg.norm(centre)
        w = n_from + r / np.linalg.norm(centre) * ch
        e1 = w / np.linalg.norm(w)
        e2 = np.cross(ch, e1)
        wt = n_to + r / np.linalg.norm(centre) * ch
        end = np.arctan2(wt @ e2, wt @ e1)
        # The two candidate arcs (positive or negative sweep); keep the outer one.
        sweep = end % (2.0 * np.pi)
        probe = _rim_normals(centre, r, np.array([0.5 * sweep]), e1, e2)[0]
        if side * (probe @ u) < 0.0:
            sweep -= 2.0 * np.pi
        phi = np.linspace(0.0, sweep, n_cap)
        return _sphere_rim(centre, r, _rim_normals(centre, r, phi, e1, e2))

    cap3 = arc(tip, m_plus, m_minus, 1.0)
    back3 = arc(back, m_minus, m_plus, -1.0)
    lp = project_points(gen_plus, K, dist)
    cp = project_points(cap3, K, dist)
    lm = project_points(gen_minus, K, dist)
    bp = project_points(back3, K, dist)
    outline = np.concatenate([lp[:-1], cp[:-1], lm[:-1], bp[:-1]], axis=0)
    return SilhouetteContour(lp, cp, lm, bp, outline, m_plus, m_minus)
