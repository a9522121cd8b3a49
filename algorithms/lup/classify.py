# Classification of LUP's contour points beyond the consensus sets of Algorithm 2: the split
# of line and cap points at the projected tangency points tip + r m+- (and back + r m+-), the
# checks that a fitted cap is real (ahead of the tangency points, spanning the strip), and the
# test for an end-on view (an elliptical outline).
"""Contour-point classification and sanity checks of the LUP pipeline."""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from algorithms.lup.hemisphere import cap_residuals, fit_hemisphere_npt
from algorithms.lup.lines import fit_line_tls, interpretation_normal
from algorithms.lup.refine import cross
from algorithms.lup.result import Label, LupOptions

__all__ = [
    "LABEL_NAMES",
    "cap_is_seen",
    "end_side",
    "looks_end_on",
    "orient_axis",
    "project",
    "project_py",
    "reclassify",
    "reclassify_codes",
]

FloatArray = NDArray[np.float64]


def orient_axis(rays: FloatArray, centre: FloatArray, radius: float, u0: FloatArray) -> float:
    """Mean of n_i . u0 over cap rays (N, 3), n_i the sphere normal at ray i's tangency point:
    > 0 when the cap lies on the +u0 end of the cylinder (cam frame, centre in metres)."""
    # Tangency points X_i = (s_i . C) s_i; the cap's outward normals (X_i - C)/r lean towards +h.
    X = (rays @ centre)[:, None] * rays
    return float(np.mean((X - centre) @ u0) / radius)


def end_side(cap_px: FloatArray, line_px_mean: FloatArray, centre: FloatArray, u0: FloatArray,
             K: FloatArray) -> float:
    """Signed image distance (px) from the lines' centroid to the cap's centroid along the image
    of +u0 at the cap centre: > 0 when the cap is the +u0 end of the cylinder.

    Robust where `orient_axis` is not: it needs no 3D tangency points, only which end of the
    strip the cap's pixels lie at.
    """
    Kl, c = K.tolist(), centre.tolist()
    a0, a1 = _image_step(Kl, c, _along(c, u0.tolist(), 1e-3))
    nrm = math.hypot(a0, a1)
    if not nrm > 0:
        return 0.0
    c0, c1 = (np.ones(cap_px.shape[0]) @ cap_px / cap_px.shape[0] - line_px_mean).tolist()
    return (c0 * a0 + c1 * a1) / nrm


def _along(p: list[float], d: list[float], s: float) -> list[float]:
    """p + s d for 3-vectors as Python floats."""
    return [p[0] + s * d[0], p[1] + s * d[1], p[2] + s * d[2]]


def project_py(Kl: list[list[float]], X: list[float]) -> tuple[float, float]:
    """`project` in Python floats: K as nested lists, X a 3-list."""
    (k00, k01, k02), (k10, k11, k12), (k20, k21, k22) = Kl
    x, y, z = X
    w = k20 * x + k21 * y + k22 * z
    return (k00 * x + k01 * y + k02 * z) / w, (k10 * x + k11 * y + k12 * z) / w


def _dot2(p: tuple[float, float], h0: float, h1: float) -> float:
    return p[0] * h0 + p[1] * h1


def _image_step(Kl: list[list[float]], X: list[float], Y: list[float]) -> tuple[float, float]:
    """Image of Y minus image of X (px)."""
    (u0, v0), (u1, v1) = project_py(Kl, X), project_py(Kl, Y)
    return u1 - u0, v1 - v0


def looks_end_on(P: FloatArray, tol_px: float) -> bool:
    """Whether (N, 2) pixels lie within tol_px RMS of one ellipse (Fitzgibbon fit)."""
    # A head seen along its axis has an (almost) elliptical outline and no cylinder lines.
    if P.shape[0] < 6:
        return False
    (cx, cy), (w, h), ang = cv2.fitEllipseDirect(P.astype(np.float32))
    if not (w > 0 and h > 0):
        return False
    c, s = np.cos(np.deg2rad(ang)), np.sin(np.deg2rad(ang))
    d = P - [cx, cy]
    q = np.c_[(d @ [c, s]) / (0.5 * w), (d @ [-s, c]) / (0.5 * h)]
    err = (np.linalg.norm(q, axis=1) - 1.0) * 0.5 * min(w, h)
    return bool(np.sqrt(np.mean(err**2)) < tol_px)


def cap_is_seen(cap_px: FloatArray, tip: FloatArray, axis: FloatArray, m1: FloatArray,
                 m2: FloatArray, radius: float, K: FloatArray, coverage: float) -> bool:
    """Whether (N, 2) cap inlier pixels (undistorted) look like the visible cap of the head
    (tip (3,) m, axis (3,), plane normals m1, m2 (3,), cam frame)."""
    # A real cap lies ahead of the lines' tangency points and spans the strip between them; a
    # few stray points inside the strip can fit a far, spurious sphere but do neither.
    Kl, t = K.tolist(), tip.tolist()
    t1 = project_py(Kl, _along(t, m1.tolist(), radius))
    t2 = project_py(Kl, _along(t, m2.tolist(), radius))
    h0, h1 = _image_step(Kl, t, _along(t, axis.tolist(), 1e-3))
    a0, a1 = t2[0] - t1[0], t2[1] - t1[1]
    width = math.hypot(a0, a1)
    if width < 1e-9 or not (math.isfinite(h0) and math.isfinite(h1)):
        return False
    # (p - t) . ahead = p . ahead - t . ahead: one product for both tangency points.
    pa = cap_px @ np.array([h0, h1])
    front = pa > max(t1[0] * h0 + t1[1] * h1, t2[0] * h0 + t2[1] * h1) - math.hypot(h0, h1)
    c = cap_px @ np.array([a0 / width, a1 / width])
    spread = float(c.max() - c.min())
    return bool(np.count_nonzero(front) / front.size >= 0.8 and spread >= coverage * width)


def project(X: FloatArray, K: FloatArray) -> FloatArray:
    """Pinhole image (2,) of a point X (3,) of the cam frame."""
    (k00, k01, k02), (k10, k11, k12), (k20, k21, k22) = K.tolist()
    x, y, z = X.tolist()
    w = k20 * x + k21 * y + k22 * z
    return np.array([(k00 * x + k01 * y + k02 * z) / w, (k10 * x + k11 * y + k12 * z) / w])


# Integer label codes used inside the pipeline (string arrays cost more to fill and compare);
# LABEL_NAMES[code] is the `Label` value.
LABEL_NAMES = np.array([Label.OUTLIER.value, Label.LINE_PLUS.value, Label.LINE_MINUS.value,
                        Label.CAP.value, Label.BACK.value], dtype="<U7")
CODE_LINE_PLUS, CODE_LINE_MINUS, CODE_CAP, CODE_BACK = 1, 2, 3, 4


def reclassify(P: FloatArray, hom: FloatArray, rays: FloatArray, K: FloatArray,
               free: NDArray[np.bool_], lines: tuple[FloatArray, FloatArray],
               first_is_plus: bool, tip: FloatArray, axis: FloatArray,
               back: FloatArray | None, radius: float, focal: float, o: LupOptions
               ) -> tuple[NDArray[np.str_], FloatArray, FloatArray, FloatArray, FloatArray] | None:
    """`reclassify_codes` with the labels as `Label` strings."""
    out = reclassify_codes(P, hom, rays, K, free, lines, first_is_plus, tip, axis, back, radius,
                           focal, o)
    return None if out is None else (LABEL_NAMES[out[0]], *out[1:])


def reclassify_codes(P: FloatArray, hom: FloatArray, rays: FloatArray, K: FloatArray,
                     free: NDArray[np.bool_], lines: tuple[FloatArray, FloatArray],
                     first_is_plus: bool, tip: FloatArray, axis: FloatArray,
                     back: FloatArray | None, radius: float, focal: float, o: LupOptions
                     ) -> tuple[NDArray[np.int8], FloatArray, FloatArray, FloatArray,
                                FloatArray] | None:
    """Split line and cap points at the lines' tangency points with the cap, then refit.

    A line's consensus set also takes the cap points within the threshold of its tangency
    point; those bias the line and starve the hemisphere. Each point near a line goes to the
    cap when it lies beyond the projected tangency point tip + r m (towards the tip), else to
    the line; the lines (TLS), the hemisphere (Eq. 3.5) and the axis are then refitted. With
    the back sphere's centre `back` known, points behind its tangency points go to 'back'.
    """
    thr = max(o.line_threshold_px, o.cap_threshold_px)
    l_plus, l_minus = (lines[0], lines[1]) if first_is_plus else (lines[1], lines[0])
    keep_back = np.zeros(P.shape[0], bool)
    Kl = K.tolist()
    for _ in range(o.reclassify_rounds):
        m_plus, m_minus = interpretation_normal(l_plus, K), interpretation_normal(l_minus, K)
        # Projections in Python floats (a numpy call on a (3,) array costs as much).
        t, mp, mm = tip.tolist(), m_plus.tolist(), m_minus.tolist()
        h0, h1 = _image_step(Kl, t, _along(t, axis.tolist(), 1e-3))
        if math.hypot(h0, h1) < 1e-9:
            return None
        res = hom @ np.array([l_plus, l_minus]).T  # (N, 2) distances to both lines
        np.abs(res, out=res)
        res_p, res_m = res[:, 0], res[:, 1]
        res_c = cap_residuals(rays, tip[None, :], radius)[0]
        np.abs(res_c, out=res_c)
        res_c *= focal
        near_plus = res_p <= res_m
        # (P - t) . ahead = P . ahead - t . ahead: one product of P for all tangency points.
        pa = P @ np.array([h0, h1])
        t_plus = _dot2(project_py(Kl, _along(t, mp, radius)), h0, h1)
        t_minus = _dot2(project_py(Kl, _along(t, mm, radius)), h0, h1)
        beyond = pa > np.where(near_plus, t_plus, t_minus)
        base = free & ~beyond
        if back is not None:
            bk = back.tolist()
            b_plus = _dot2(project_py(Kl, _along(bk, mp, radius)), h0, h1)
            b_minus = _dot2(project_py(Kl, _along(bk, mm, radius)), h0, h1)
            behind = pa < np.where(near_plus, b_plus, b_minus)
            res_b = cap_residuals(rays, back[None, :], radius)[0]
            np.abs(res_b, out=res_b)
            keep_back = free & behind & (res_b <= thr / focal)
            base &= ~behind
            cap = free & ~keep_back & beyond & (res_c <= thr)
        else:
            cap = free & beyond & (res_c <= thr)
        lp = base & near_plus & (res_p <= thr)
        lm = base & ~near_plus & (res_m <= thr)
        if (min(np.count_nonzero(lp), np.count_nonzero(lm)) < o.min_line_inliers
                or np.count_nonzero(cap) < o.min_cap_inliers):
            return None
        new_p = fit_line_tls(P.compress(lp, axis=0))
        new_m = fit_line_tls(P.compress(lm, axis=0))
        if new_p is None or new_m is None:
            return None
        l_plus = new_p if new_p[:2] @ l_plus[:2] > 0 else -new_p
        l_minus = new_m if new_m[:2] @ l_minus[:2] > 0 else -new_m
        m_plus, m_minus = interpretation_normal(l_plus, K), interpretation_normal(l_minus, K)
        new_tip = fit_hemisphere_npt(rays.compress(cap, axis=0), m_plus, m_minus, radius)
        if new_tip is None:
            return None
        u0 = cross(m_plus, m_minus)
        u0 = u0 / math.sqrt(u0 @ u0)
        tip, axis = new_tip, (u0 if u0 @ axis > 0 else -u0)
    if float(m_plus @ cross(axis, tip)) < 0:  # the refit swapped sides; keep the convention
        return None
    out = np.zeros(P.shape[0], np.int8)  # LABEL_NAMES[0] = 'outlier'
    out[keep_back] = CODE_BACK
    out[lp] = CODE_LINE_PLUS
    out[lm] = CODE_LINE_MINUS
    out[cap] = CODE_CAP
    return out, tip, axis, m_plus, m_minus
