# Shaft axis of LUP* (thesis 4.3.1, Algorithm 3 line 5): the shaft is a cylinder of radius r; its
# two silhouette lines l+- back-project to tangent planes with outward normals
# n+- = K^T l / |K^T l|, and the axis is parallel to both planes: s = unit(n+ x n-) (cam, OpenCV).
"""Shaft silhouette lines and axis direction from the shaft mask (reuses `algorithms.lup`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from algorithms.lup.contour import extract_contour, undistort_pixels
from algorithms.lup.lines import LineEstimator, interpretation_normal, line_extent
from algorithms.lup.ransac import RansacOptions, ransac
from algorithms.tracking.frames import cross3

__all__ = ["ShaftLines", "ShaftOptions", "fit_shaft_lines", "shaft_axis_from_lines"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ShaftOptions:
    """Settings of the shaft line fit (pixels of the undistorted image).

    Attributes:
        line_threshold_px: RANSAC inlier distance of a silhouette line.
        min_line_inliers: fewest contour points per line.
        min_line_length_px: shortest extent of each line's inliers (shorter: shaft not visible).
        min_line_separation_px: smallest distance between the two lines.
        min_mask_area_px: smallest shaft blob accepted.
        noise_floor_px: smallest per-point line noise sd used for the line covariance (the
            quantisation of a binary mask, uniform on one pixel, has sd 0.29 px).
        contour_step: keep every n-th border point.
        max_contour_points: most contour points kept.
        occluder_margin_px: contour points this close to the occluder mask are left out.
    """

    line_threshold_px: float = 1.5
    min_line_inliers: int = 10
    min_line_length_px: float = 40.0
    min_line_separation_px: float = 3.0
    min_mask_area_px: float = 150.0
    noise_floor_px: float = 0.3
    contour_step: int = 3
    max_contour_points: int = 600
    occluder_margin_px: float = 3.0

    def __post_init__(self) -> None:
        if not (self.line_threshold_px > 0 and self.min_line_length_px > 0
                and self.noise_floor_px > 0):
            raise ValueError("thresholds must be positive")
        if self.min_line_inliers < 2 or self.contour_step < 1:
            raise ValueError("min_line_inliers >= 2 and contour_step >= 1")


def _nan3() -> FloatArray:
    return np.full(3, np.nan)


@dataclass(frozen=True, slots=True)
class ShaftLines:
    """The shaft's two silhouette lines and what they give.

    Attributes:
        ok: whether two consistent lines were found.
        reason: '' when ok, else 'no_shaft_mask', 'shaft_mask_too_small', 'several_blobs',
            'no_shaft_lines', 'shaft_lines_too_short', 'shaft_lines_coincide'.
        lines: (2, 3) outward image lines (a, b, c), undistorted pixels, a^2 + b^2 = 1.
        n_plus, n_minus: (3,) outward interpretation-plane normals of lines[0], lines[1], cam.
        axis: (3,) unit shaft direction unit(n+ x n-), cam frame, sign not yet oriented.
        line_params_cov: (4, 4) covariance of [phi_0, rho_0, phi_1, rho_1]: per line, the
            rotation (rad) of the line about its inlier centroid and its normal offset (px).
        centroids: (2, 2) inlier centroids of both lines, undistorted pixels.
    """

    ok: bool
    reason: str
    lines: FloatArray = field(default_factory=lambda: np.full((2, 3), np.nan))
    n_plus: FloatArray = field(default_factory=_nan3)
    n_minus: FloatArray = field(default_factory=_nan3)
    axis: FloatArray = field(default_factory=_nan3)
    line_params_cov: FloatArray = field(default_factory=lambda: np.full((4, 4), np.nan))
    centroids: FloatArray = field(default_factory=lambda: np.full((2, 2), np.nan))

    def __post_init__(self) -> None:
        if self.lines.shape != (2, 3) or self.centroids.shape != (2, 2):
            raise ValueError("lines must be (2, 3) and centroids (2, 2)")
        for name in ("n_plus", "n_minus", "axis"):
            if getattr(self, name).shape != (3,):
                raise ValueError(f"{name} must have shape (3,)")
        if self.line_params_cov.shape != (4, 4):
            raise ValueError("line_params_cov must be (4, 4)")
        if self.ok != (self.reason == ""):
            raise ValueError("reason must be '' exactly when ok")


def shaft_axis_from_lines(lines: FloatArray, K: FloatArray) -> tuple[FloatArray, FloatArray,
                                                                      FloatArray]:
    """(n+, n-, s) of two outward image lines: s = unit(n+ x n-), unoriented.

    Args:
        lines: (2, 3) image lines of the undistorted image. K: (3, 3) intrinsics.
    """
    n0, n1 = interpretation_normal(lines[0], K), interpretation_normal(lines[1], K)
    s = cross3(n0, n1)
    return n0, n1, s / math.sqrt(float(s @ s))


def perturb_line(line: FloatArray, centroid: FloatArray, dphi: float, drho: float) -> FloatArray:
    """Line rotated by dphi (rad) about `centroid` and shifted by drho (px) along its normal."""
    phi = math.atan2(line[1], line[0]) + dphi
    a, b = math.cos(phi), math.sin(phi)
    return np.array([a, b, -(a * centroid[0] + b * centroid[1]) - drho])


def fit_shaft_lines(mask_shaft: NDArray | None, K: FloatArray, dist: FloatArray | None = None,
                    rng: np.random.Generator | None = None,
                    options: ShaftOptions | None = None,
                    occluder: NDArray | None = None) -> ShaftLines:
    """Two RANSAC silhouette lines of the shaft mask (Algorithm 2 lines 3-7 applied to the shaft).

    Points on the image border are truncation, never silhouette. The articulation-side end cap
    and the head's occlusion are left out by the line consensus sets.

    Args:
        mask_shaft: (H, W) bool/uint8/float shaft mask of the distorted image, or None.
        K: (3, 3) intrinsics. dist: OpenCV distortion coefficients or None.
        rng: RANSAC generator (default seeded with 0).
        options: ShaftOptions.
        occluder: optional (H, W) mask of what hides the shaft (the head mask): contour points
            within `occluder_margin_px` of it are occlusion edges, never silhouette.

    Returns:
        ShaftLines; ok=False with a reason, never an exception, for an unusable mask.
    """
    o = options or ShaftOptions()
    rng = rng if rng is not None else np.random.default_rng(0)
    if mask_shaft is None or not np.any(mask_shaft):
        return ShaftLines(False, "no_shaft_mask")
    c = extract_contour(mask_shaft, step=o.contour_step, max_points=o.max_contour_points,
                        min_area_px=o.min_mask_area_px)
    if c.reason is not None:
        why = {"mask_too_small": "shaft_mask_too_small", "several_blobs": "several_blobs"}
        return ShaftLines(False, why.get(c.reason, "no_shaft_mask"))
    K = np.asarray(K, dtype=np.float64)
    P = undistort_pixels(c.points, K, None if dist is None else np.asarray(dist, np.float64))
    hom = np.column_stack([P, np.ones(P.shape[0])])
    free = ~c.on_border
    if occluder is not None:
        occ = np.asarray(occluder).astype(np.uint8)
        if occ.shape == np.asarray(mask_shaft).shape and occ.any():
            r = int(math.ceil(o.occluder_margin_px))
            # Dilate only the occluder's bounding box (padded by r): ~10x cheaper than the
            # whole frame for a head of a few thousand pixels.
            x, y, w, h = cv2.boundingRect(occ)
            x0, y0 = max(x - r, 0), max(y - r, 0)
            x1, y1 = min(x + w + r, occ.shape[1]), min(y + h + r, occ.shape[0])
            near = cv2.dilate(occ[y0:y1, x0:x1], np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0
            ij = np.rint(c.points).astype(np.intp) - [x0, y0]
            inside = ((ij[:, 0] >= 0) & (ij[:, 0] < x1 - x0) & (ij[:, 1] >= 0)
                      & (ij[:, 1] < y1 - y0))
            hit = np.zeros(len(ij), bool)
            hit[inside] = near[ij[inside, 1], ij[inside, 0]]
            free &= ~hit
    ropts = RansacOptions(threshold=o.line_threshold_px, max_iterations=500)
    lines, sets = [], []
    for _ in range(2):
        idx = np.flatnonzero(free)
        if idx.size < o.min_line_inliers:
            return ShaftLines(False, "no_shaft_lines")
        res = ransac(LineEstimator(P[idx], hom[idx]), ropts, rng)
        if res is None or res.inliers.sum() < o.min_line_inliers:
            return ShaftLines(False, "no_shaft_lines")
        members = idx[res.inliers]
        lines.append(res.model)
        sets.append(members)
        free[members] = False
    # Outward orientation: the other line's points on the negative side (as LUP's line 7).
    for a in (0, 1):
        if (hom[sets[1 - a]] @ lines[a]).sum() > 0:
            lines[a] = -lines[a]
    if min(line_extent(lines[i], P[sets[i]]) for i in range(2)) < o.min_line_length_px:
        return ShaftLines(False, "shaft_lines_too_short")
    sep = min(-float((hom[sets[1 - a]] @ lines[a]).mean()) for a in (0, 1))
    if sep < o.min_line_separation_px:
        return ShaftLines(False, "shaft_lines_coincide")
    L = np.stack(lines)
    n0, n1, s = shaft_axis_from_lines(L, K)
    if not np.isfinite(s).all():
        return ShaftLines(False, "shaft_lines_coincide")
    # TLS line covariance per line: var(rho) = sigma^2 / N at the centroid and
    # var(phi) = sigma^2 / sum(t_i^2) over the along-line coordinates t_i.
    cov = np.zeros((4, 4))
    cents = np.zeros((2, 2))
    for i in range(2):
        pts = P[sets[i]]
        cents[i] = pts.mean(axis=0)
        r = hom[sets[i]] @ L[i]
        sigma2 = max(float(r.var()), o.noise_floor_px ** 2)
        t = (pts - cents[i]) @ np.array([-L[i, 1], L[i, 0]])
        cov[2 * i, 2 * i] = sigma2 / max(float(t @ t), 1e-9)
        cov[2 * i + 1, 2 * i + 1] = sigma2 / pts.shape[0]
    return ShaftLines(True, "", lines=L, n_plus=n0, n_minus=n1, axis=s, line_params_cov=cov,
                      centroids=cents)
