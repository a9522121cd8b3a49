# Trims the occluded back of a silhouette line: with the points of one side ordered from the cap
# backwards, splits them where two TLS lines fit best and drops the back part when it bends
# inwards by more than `tol_px` (undistorted pixels; a line's positive side is outwards).
"""Detection of a silhouette line's back part that is an occlusion edge, not silhouette."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["trim_occluded_back"]

FloatArray = NDArray[np.float64]

_TAIL = 3  # points averaged at the side's back end, so that one noisy point does not cut
_SIGMA_FLOOR_PX = 0.29  # sd of a binary mask's edge quantisation, 1/sqrt(12) px
_SIGNIFICANCE = 5.0  # a cut needs the tail this many standard deviations inside the run's line
_GAIN = 3.0  # and two lines that leave at most a third of the residual of one


def _across(m: FloatArray) -> FloatArray:
    """(M,) TLS residual sums of squares of point sets given by their (M, 6) summed moments
    [1, x, y, x^2, xy, y^2]: the smaller eigenvalue of each scatter matrix."""
    cnt = np.maximum(m[:, 0], 1.0)
    sx, sy = m[:, 1], m[:, 2]
    sxx = m[:, 3] - sx * sx / cnt
    sxy = m[:, 4] - sx * sy / cnt
    syy = m[:, 5] - sy * sy / cnt
    half = 0.5 * (sxx - syy)
    return np.maximum(0.5 * (sxx + syy) - np.sqrt(half * half + sxy * sxy), 0.0)


def _line_of(m: list[float]) -> tuple[float, float, float, float, float, float]:
    """(mx, my, nx, ny, across, along) of one point set from its summed moments (Python
    floats): centroid, unit normal, and the sums of squares across and along its TLS line."""
    cnt, sx, sy, qxx, qxy, qyy = m
    mx, my = sx / cnt, sy / cnt
    sxx, sxy, syy = qxx - sx * mx, qxy - sx * my, qyy - sy * my
    mid, rad = 0.5 * (sxx + syy), math.hypot(0.5 * (sxx - syy), sxy)
    phi = 0.5 * math.atan2(2.0 * sxy, sxx - syy)  # principal direction
    return mx, my, -math.sin(phi), math.cos(phi), max(mid - rad, 0.0), mid + rad


def trim_occluded_back(P: FloatArray, side: NDArray[np.bool_], line: FloatArray,
                       ahead: FloatArray, tol_px: float, min_points: int
                       ) -> NDArray[np.bool_]:
    """The points of one silhouette line that are silhouette, not an occlusion edge behind it.

    An occluder in front of the head (tissue it presses on, the shaft) only removes mask: where
    it hides the back part of a side, the contour there runs inside the silhouette line, and
    the line fitted to the whole side (within the RANSAC threshold) tilts, which tilts the axis
    out of the image plane. The part next to the cap, whose tip LUP has found, is silhouette.
    With the side's points ordered from the cap backwards, the side is split into a cap-side
    run and the rest where two TLS lines fit best. The rest is dropped when it bends inwards:
    its last points lie more than `tol_px` and more than `_SIGNIFICANCE` prediction standard
    deviations inside the run's line, and the two lines leave at most 1/`_GAIN` of one line's
    residual. The run is tested again, until no split is accepted.

    Args:
        P: (N, 2) contour points, undistorted pixels.
        side: (N,) the points of the line.
        line: (3,) the line, outward (points of the head on its negative side).
        ahead: (2,) image direction of the head axis, towards the tip.
        tol_px: smallest mean depth (px) of the last points inside the run's line for a cut.
        min_points: fewest points of a run.

    Returns:
        (N,) the kept points: `side` without its occluded back part.
    """
    idx = np.flatnonzero(side)
    if idx.size < min_points + _TAIL:
        return side
    Q = P.take(idx, axis=0)
    order = np.argsort(-(Q @ ahead), kind="stable")  # from the cap backwards
    idx, Q = idx.take(order), Q.take(order, axis=0)
    M = np.empty((Q.shape[0], 6))
    M[:, 0] = 1.0
    # Relative to the first point: the moments stay well conditioned.
    np.subtract(Q, Q[0], out=M[:, 1:3])
    x, y = M[:, 1], M[:, 2]
    np.multiply(x, x, out=M[:, 3])
    np.multiply(x, y, out=M[:, 4])
    np.multiply(y, y, out=M[:, 5])
    # Moments of every cap-side run: those of the first k points, whatever the side's length.
    cs = np.cumsum(M, axis=0)
    n = Q.shape[0]
    while n >= min_points + _TAIL:
        k = np.arange(min_points, n - _TAIL + 1)
        head = cs[k - 1]
        # Each run and the rest of the first n points after it, in one batch.
        rss = _across(np.concatenate([head, cs[n - 1] - head]))
        rss2 = rss[:k.size] + rss[k.size:]
        j = int(np.argmin(rss2))
        kj = int(k[j])
        mx, my, nx, ny, across, spread = _line_of(head[j].tolist())
        sign = 1.0 if nx * line[0] + ny * line[1] >= 0 else -1.0  # outwards like `line`
        t0, t1 = (np.ones(_TAIL) @ M[n - _TAIL:n, 1:3] / _TAIL).tolist()
        t0, t1 = t0 - mx, t1 - my
        depth = -sign * (t0 * nx + t1 * ny)
        along = t0 * ny - t1 * nx
        # Standard deviation of the tail's mean about the run's line, extrapolated.
        var = max(across / max(kj - 2, 1), _SIGMA_FLOOR_PX ** 2)
        sd = math.sqrt(var * (1.0 / _TAIL + 1.0 / kj + along * along / max(spread, 1e-12)))
        if not (depth > max(tol_px, _SIGNIFICANCE * sd)
                and _line_of(cs[n - 1].tolist())[4] > _GAIN * float(rss2[j])):
            break
        n = kj
    if n == idx.size:
        return side
    out = np.zeros_like(side)
    out[idx[:n]] = True
    return out
