# Algorithm 2 (LUP): contour -> undistort -> RANSAC line, remove -> RANSAC line, remove ->
# outward lines -> drop points outside the cylinder -> RANSAC hemisphere (Algorithm 1, LS on the
# inliers, Eq. 3.5) -> axis h = unit(m+ x m-) oriented towards the cap -> optional refinement.
"""LUP: single-shot 5-DoF probe-head pose from a mask or from contour points."""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray

from algorithms.lup.classify import (
    CODE_BACK,
    CODE_CAP,
    CODE_LINE_MINUS,
    CODE_LINE_PLUS,
    LABEL_NAMES,
    cap_is_seen,
    end_side,
    looks_end_on,
    orient_axis,
    project_py,
    reclassify_codes,
)
from algorithms.lup.contour import extract_contour, undistort_pixels
from algorithms.lup.hemisphere import HemisphereEstimator, fit_hemisphere_npt
from algorithms.lup.lines import LineEstimator, interpretation_normal, line_extent
from algorithms.lup.ransac import RansacOptions, ransac, ransac_pair
from algorithms.lup.refine import cross, refine_pose
from algorithms.lup.result import Label, LupOptions, LupResult

__all__ = ["estimate_pose", "estimate_pose_from_contour", "pose_from_lines_and_cap"]

FloatArray = NDArray[np.float64]


def _fail(reason: str, contour: FloatArray | None = None) -> LupResult:
    c = np.zeros((0, 2)) if contour is None else contour
    return LupResult(ok=False, reason=reason, contour=c,
                     labels=np.full(c.shape[0], Label.OUTLIER.value, dtype="<U7"))


def _check_camera(K: object, dist: object | None, radius: float
                  ) -> tuple[FloatArray, FloatArray | None, str]:
    try:
        Ka = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        return np.eye(3), None, "bad_intrinsics"
    if Ka.shape != (3, 3) or not np.isfinite(Ka).all():
        return np.eye(3), None, "bad_intrinsics"
    (k00, _, _), (_, k11, _), (k20, k21, k22) = Ka.tolist()
    if not (k00 > 0 and k11 > 0 and k20 == 0 and k21 == 0 and abs(k22 - 1.0) < 1e-12):
        return np.eye(3), None, "bad_intrinsics"
    d = None
    if dist is not None:
        try:
            d = np.asarray(dist, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            return Ka, None, "bad_distortion"
        if d.size not in (4, 5, 8, 12, 14) or not np.isfinite(d).all():
            return Ka, None, "bad_distortion"
    if not (np.isfinite(radius) and radius > 0):
        return Ka, d, "bad_radius"
    return Ka, d, ""


def _rays(hom: FloatArray, K: FloatArray) -> FloatArray:
    """Unit rays (N, 3) of homogeneous undistorted pixels (N, 3)."""
    (fx, sk, cx), (k10, fy, cy), (_, _, k22) = K.tolist()
    if k10 == 0.0 and k22 == 1.0:
        # The usual upper-triangular K (row 3 is checked on entry): K^-1 in closed form.
        Kinv_T = np.array([[1.0 / fx, 0.0, 0.0], [-sk / (fx * fy), 1.0 / fy, 0.0],
                           [(sk * cy - cx * fy) / (fx * fy), -cy / fy, 1.0]])
    else:
        Kinv_T = np.linalg.inv(K).T
    r = hom @ Kinv_T
    return r / np.sqrt(np.einsum("ij,ij->i", r, r))[:, None]


_DEFAULT_OPTIONS = LupOptions()  # frozen: one instance serves every call without options

# Code -> refinement kind: +1 line+, -1 line-, 0 cap (outliers and back are not used).
_KIND = np.array([0, 1, -1, 0, 0], dtype=np.int8)


def _dist2(a: tuple[float, float] | list[float], b: list[float]) -> float:
    """Distance between two pixels (Python floats)."""
    return math.hypot(a[0] - b[0], a[1] - b[1])


def _ropts(thr: float, o: LupOptions) -> RansacOptions:
    return _ransac_options(float(thr), float(o.ransac_confidence), int(o.max_ransac_iterations))


@functools.lru_cache(maxsize=32)
def _ransac_options(thr: float, confidence: float, max_iterations: int) -> RansacOptions:
    # Frozen and validated on construction: build each distinct one once.
    return RansacOptions(threshold=thr, confidence=confidence, max_iterations=max_iterations)


def estimate_pose_from_contour(points: object, K: object, dist: object | None = None,
                               radius: float = 0.005, rng: np.random.Generator | None = None,
                               options: LupOptions | None = None,
                               on_border: NDArray[np.bool_] | None = None,
                               back_hint_px: object | None = None) -> LupResult:
    """LUP (Algorithm 2 lines 2-11) from unclassified contour points.

    Args:
        points: (N, 2) contour pixels (u, v) of the distorted image, ordered or not.
        K: (3, 3) intrinsics. dist: OpenCV distortion coefficients or None.
        radius: spherocylinder radius, metres.
        rng: generator for RANSAC; default `np.random.default_rng(options.seed)`.
        options: LupOptions.
        on_border: optional (N,) True for points on the image border (never silhouette).
        back_hint_px: optional (2,) distorted pixel on the articulation side (e.g. the centroid
            of the shaft mask). Given it, both ends of the strip are fitted and the cap farther
            from the hint is the tip; without it the cap with the larger consensus set is.

    Returns:
        LupResult; ok=False with a reason for degenerate input, never an exception.
    """
    o = options or _DEFAULT_OPTIONS
    K, d, why = _check_camera(K, dist, float(radius))
    if why:
        return _fail(why)
    try:
        P = np.array(points, dtype=np.float64).reshape(-1, 2)  # a copy: the result's contour
    except (TypeError, ValueError):
        return _fail("bad_points")
    if not np.isfinite(P).all():
        return _fail("bad_points")
    hint, why = _check_hint(back_hint_px)
    if why:
        return _fail(why)
    free = None if on_border is None else ~np.asarray(on_border, bool).reshape(P.shape[0])
    return _estimate(P, K, d, float(radius), rng, o, free, hint)


def _check_hint(back_hint_px: object | None) -> tuple[FloatArray | None, str]:
    if back_hint_px is None:
        return None, ""
    try:
        hint = np.asarray(back_hint_px, dtype=np.float64).reshape(2)
    except (TypeError, ValueError):
        return None, "bad_hint"
    if not np.isfinite(hint).all():
        return None, "bad_hint"
    return hint, ""


def _estimate(P: FloatArray, K: FloatArray, d: FloatArray | None, radius: float,
              rng: np.random.Generator | None, o: LupOptions, free: NDArray[np.bool_] | None,
              hint_px: FloatArray | None) -> LupResult:
    """`estimate_pose_from_contour` after its input checks: P (N, 2) finite distorted pixels
    (owned: it becomes the result's contour), K and d checked, free (N,) the points off the
    image border (None: all), hint_px (2,) finite or None."""
    rng = rng if rng is not None else np.random.default_rng(o.seed)
    if P.shape[0] < 2 * o.min_line_inliers + o.min_cap_inliers:
        return _fail("too_few_points", P)
    if d is not None and np.any(d != 0):
        P = undistort_pixels(P, K, d)
        if not np.isfinite(P).all():
            return _fail("bad_distortion", P)
    n = P.shape[0]
    free = np.ones(n, bool) if free is None else free
    valid = free.copy()
    hom = np.empty((n, 3))
    hom[:, :2] = P
    hom[:, 2] = 1.0
    Kl = K.tolist()

    # Lines 3-6: two RANSAC lines, each consensus set removed before the next. Both are
    # searched in one pool of hypotheses (sequential RANSAC, `ransac_pair`).
    idx = np.flatnonzero(free)
    if idx.size < o.min_line_inliers:
        return _fail("no_cylinder_lines", P)
    sub = (P, hom) if idx.size == n else (P.take(idx, axis=0), hom.take(idx, axis=0))
    pair = ransac_pair(LineEstimator(*sub), _ropts(o.line_threshold_px, o), rng,
                       min_rest=o.min_line_inliers)
    lines, sets = [], []
    for res in pair:
        if res is None or np.count_nonzero(res.inliers) < o.min_line_inliers:
            return _fail("no_cylinder_lines", P)
        members = idx.compress(res.inliers)
        lines.append(res.model)
        sets.append(members)
        free[members] = False
    # Line 7: outward orientation, the other line's points on the inner (negative) side.
    # Signed distances of each line's points to the other line, computed once.
    other = [hom.take(sets[1], axis=0) @ lines[0], hom.take(sets[0], axis=0) @ lines[1]]
    for a in (0, 1):
        if other[a].sum() > 0:
            lines[a], other[a] = -lines[a], -other[a]
    ext = [line_extent(lines[i], P.take(sets[i], axis=0)) for i in range(2)]
    sep = [-float(o_.sum()) / o_.size for o_ in other]
    # Seen end-on the outline is nearly an ellipse: the "lines" are short chords, shorter
    # than the strip is wide.
    if min(ext) < max(o.min_line_length_px, o.min_line_to_width * max(sep)):
        return _fail("end_on_view", P)
    if min(sep) < o.min_line_separation_px:
        return _fail("lines_coincide", P)
    inside = [np.count_nonzero(o_ < 0) / o_.size for o_ in other]
    cosang = abs(float(lines[0][:2] @ lines[1][:2]))
    if min(inside) < 0.9 or cosang < math.cos(math.radians(o.max_line_angle_deg)):
        if looks_end_on(P[valid], o.line_threshold_px):
            return _fail("end_on_view", P)
        return _fail("lines_inconsistent" if min(inside) < 0.9 else "lines_not_a_cylinder", P)
    m1, m2 = interpretation_normal(lines[0], K), interpretation_normal(lines[1], K)
    u0 = cross(m1, m2)
    nu = math.sqrt(u0 @ u0)
    if nu < 1e-9:
        return _fail("lines_coincide", P)
    u0 /= nu

    # Line 8: points outside the strip between the lines cannot be on the cap.
    tol = o.outside_tolerance_px
    cand = free & (hom @ lines[0] <= tol) & (hom @ lines[1] <= tol)
    idx = np.flatnonzero(cand)
    if idx.size < o.min_cap_inliers:
        return _fail("cap_not_visible", P)
    rays = _rays(hom, K)
    focal = math.sqrt(Kl[0][0] * Kl[1][1])

    in_lines = np.concatenate(sets)
    line_px_mean = np.ones(in_lines.size) @ P.take(in_lines, axis=0)
    line_px_mean /= in_lines.size

    # Line 9: RANSAC on Algorithm 1 with the LS refinement of Eq. 3.5. With the hint, both
    # ends are fitted, from one pool of hypotheses.
    caps = []
    if idx.size >= o.min_cap_inliers:
        est = HemisphereEstimator(rays.take(idx, axis=0), m1, m2, radius)
        ropts = _ropts(o.cap_threshold_px / focal, o)
        found = (ransac_pair(est, ropts, rng, min_rest=o.min_cap_inliers)
                 if hint_px is not None else (ransac(est, ropts, rng),))
        for res in found:
            if res is None or np.count_nonzero(res.inliers) < o.min_cap_inliers:
                break
            members = idx.compress(res.inliers)
            side = end_side(P.take(members, axis=0), line_px_mean, res.model, u0, K)
            caps.append((res.model, members, side))
    if not caps:
        return _fail("cap_not_visible", P)
    tip, cap_set, side = caps[0]
    back_set, back_centre = None, None
    hint = None
    if hint_px is not None:
        hint = (hint_px if d is None or not np.any(d != 0) else
                undistort_pixels(hint_px.reshape(1, 2), K, d)[0]).tolist()
    if len(caps) == 2 and caps[1][2] * side < 0 and hint is not None:
        d0 = _dist2(project_py(Kl, caps[0][0].tolist()), hint)
        d1 = _dist2(project_py(Kl, caps[1][0].tolist()), hint)
        if d1 > d0:
            tip, cap_set, side = caps[1]
            back_set, back_centre = caps[0][1], caps[0][0]
        else:
            back_set, back_centre = caps[1][1], caps[1][0]
    if hint is not None:
        # The tip must be the end away from the articulation: a lone cap next to the hint is the
        # back of the head with the tip out of view.
        if _dist2(project_py(Kl, tip.tolist()), hint) <= _dist2(line_px_mean.tolist(), hint):
            return _fail("cap_not_visible", P)
    if abs(side) < 0.5 * o.min_line_length_px:
        return _fail("end_on_view", P)
    axis_try = u0 if side > 0 else -u0
    if not cap_is_seen(P.take(cap_set, axis=0), tip, axis_try, m1, m2, radius, K,
                       o.min_cap_coverage):
        return _fail("cap_not_visible", P)
    # Line 10: the axis is parallel to both tangent planes, oriented towards the cap.
    axis = u0 if side > 0 else -u0
    mp_first = float(m1 @ cross(axis, tip)) > 0
    m_plus, m_minus = (m1, m2) if mp_first else (m2, m1)
    t0, t1, t2 = tip.tolist()
    if not (math.isfinite(t0) and math.isfinite(t1) and math.isfinite(t2) and t2 > 0):
        return _fail("cap_not_visible", P)

    out = None
    if o.reclassify_rounds:
        out = reclassify_codes(P, hom, rays, K, valid, (lines[0], lines[1]), mp_first, tip,
                               axis, back_centre, radius, focal, o)
    if out is not None:
        codes, tip, axis, m_plus, m_minus = out
    else:
        codes = np.zeros(n, np.int8)  # indices into LABEL_NAMES, 0 = 'outlier'
        codes[sets[0]] = CODE_LINE_PLUS if mp_first else CODE_LINE_MINUS
        codes[sets[1]] = CODE_LINE_MINUS if mp_first else CODE_LINE_PLUS
        codes[cap_set] = CODE_CAP
        if back_set is not None:
            codes[back_set] = CODE_BACK

    used = (codes >= CODE_LINE_PLUS) & (codes <= CODE_CAP)
    kind = _KIND.take(codes.compress(used))
    ref = refine_pose(rays.compress(used, axis=0), kind, tip, axis, radius, focal, o.huber_px,
                      o.refine_iterations if o.refine else 0)
    tip_f, axis_f = (ref.tip, ref.axis) if o.refine else (tip, axis)
    if not (np.isfinite(tip_f).all() and tip_f[2] > 0 and np.isfinite(axis_f).all()):
        return _fail("refinement_diverged", P)
    return LupResult(ok=True, reason="", tip=tip_f, axis=axis_f, cov=ref.cov,
                     labels=LABEL_NAMES.take(codes),
                     contour=P, tip_ransac=tip, axis_ransac=axis, m_plus=m_plus,
                     m_minus=m_minus, rms_px=ref.rms_px)


def estimate_pose(mask: object, K: object, dist: object | None = None, radius: float = 0.005,
                  rng: np.random.Generator | None = None, options: LupOptions | None = None,
                  back_hint_px: object | None = None, fov_mask: object | None = None
                  ) -> LupResult:
    """LUP (Algorithm 2) from a probe-head mask.

    Args:
        mask: (H, W) bool, uint8 or float probe-head mask of the distorted image.
        K: (3, 3) intrinsics. dist: OpenCV distortion coefficients or None.
        radius: spherocylinder radius, metres.
        rng: generator for RANSAC; default `np.random.default_rng(options.seed)`.
        options: LupOptions.
        back_hint_px: optional (2,) pixel on the articulation side, see
            `estimate_pose_from_contour`.
        fov_mask: optional (H, W) bool observed region (circular field of view); the mask's
            edge along its boundary is truncation, not silhouette.

    Returns:
        LupResult; `contour` holds the undistorted contour points, border points 'outlier'.
    """
    o = options or _DEFAULT_OPTIONS
    K_, d, why = _check_camera(K, dist, float(radius))
    if why:
        return _fail(why)
    c = extract_contour(mask, mode=o.contour_mode, step=o.contour_step,
                        max_points=o.max_contour_points, min_area_px=o.min_mask_area_px,
                        min_blob_area_px=o.min_blob_area_px,
                        valid=None if fov_mask is None else np.asarray(fov_mask, bool))
    if c.reason is not None:
        return _fail(c.reason)
    hint, why = _check_hint(back_hint_px)
    if why:
        return _fail(why)
    return _estimate(c.points, K_, d, float(radius), rng, o, ~c.on_border, hint)


def pose_from_lines_and_cap(m_plus: FloatArray, m_minus: FloatArray, cap_rays: FloatArray,
                            radius: float) -> tuple[FloatArray, FloatArray] | None:
    """Lines 9-11 of Algorithm 2 without RANSAC: the n-point hemisphere (Eq. 3.4-3.5) and the
    axis from the planes, for inputs known to be inliers (the sensitivity study of 3.4.1).

    Args:
        m_plus, m_minus: (3,) outward unit plane normals, cam frame.
        cap_rays: (n, 3) unit rays of cap pixels, n >= 2.
        radius: metres.

    Returns:
        (tip (3,), axis (3,)) or None when the system is degenerate.
    """
    tip = fit_hemisphere_npt(cap_rays, m_plus, m_minus, radius)
    if tip is None:
        return None
    u0 = cross(m_plus, m_minus)
    u0 /= np.linalg.norm(u0)
    return tip, (u0 if orient_axis(cap_rays, tip, radius, u0) > 0 else -u0)
