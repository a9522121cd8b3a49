# Contour of a binary mask (Suzuki-Abe border following, OpenCV), de-biased and downsampled
# (Algorithm 2 lines 1-2). Border pixels of a mask sampled at pixel centres lie inside the true
# edge by a distance uniform on (0, max(|n_u|, |n_v|)] for an edge of outward normal n.
"""Contour extraction from a probe-head mask, edge de-biasing, downsampling and undistortion."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["ContourMode", "MaskContour", "extract_contour", "undistort_pixels"]

FloatArray = NDArray[np.float64]


class ContourMode(Enum):
    """Where contour points are placed."""

    PIXEL_CENTRES = "pixel_centres"
    """Centres of the mask's border pixels, as returned by border following (thesis)."""
    EDGE_CORRECTED = "edge_corrected"
    """Border pixel centres moved outwards by max(|n_u|, |n_v|)/2, the mean quantisation offset
    of a straight edge of normal n; removes the half-pixel shrink that biases depth."""
    SUBPIXEL = "subpixel"
    """For soft masks (float in [0, 1] or uint8 0..255): the 0.5 crossing of the bilinearly
    interpolated mask along the local normal. Binary masks fall back to EDGE_CORRECTED."""


@dataclass(frozen=True, slots=True)
class MaskContour:
    """Outer contour of the largest blob of a mask.

    Attributes:
        points: (N, 2) ordered contour points, distorted pixels (u, v).
        on_border: (N,) True for points on the image border (truncation, not silhouette).
        num_blobs: blobs of at least the minimum blob area.
        area_px: pixel area of the largest blob (approximate for the contour).
        reason: None, or why no usable contour exists ('empty_mask', 'mask_too_small',
            'several_blobs').
    """

    points: FloatArray
    on_border: NDArray[np.bool_]
    num_blobs: int
    area_px: float
    reason: str | None

    def __post_init__(self) -> None:
        if self.points.ndim != 2 or self.points.shape[1] != 2:
            raise ValueError(f"points must be (N, 2), got {self.points.shape}")
        if self.on_border.shape != (self.points.shape[0],):
            raise ValueError("on_border must be (N,)")


def _empty(reason: str, num_blobs: int = 0, area: float = 0.0) -> MaskContour:
    return MaskContour(np.zeros((0, 2)), np.zeros(0, bool), num_blobs, area, reason)


_ROT = np.array([1.0, -1.0])


def _outward_normals(P: FloatArray, idx: NDArray[np.int64], k: int,
                     signed_area: float | None = None) -> FloatArray:
    """Unit outward normals at P[idx] of the closed polygon P, by central differences.

    `signed_area` (the shoelace area of P, as `cv2.contourArea(P, oriented=True)` gives it),
    when known, orients them: (T_v, -T_u) points outwards on a polygon of positive area.
    """
    T = P.take(idx + k, axis=0, mode="wrap")
    T -= P.take(idx - k, axis=0, mode="wrap")
    nrm = np.hypot(T[:, 0], T[:, 1])
    nrm[nrm == 0] = 1.0
    n = np.empty_like(T)
    np.divide(T[:, 1], nrm, out=n[:, 0])
    np.divide(T[:, 0], nrm, out=n[:, 1])
    np.negative(n[:, 1], out=n[:, 1])  # (T_v, -T_u) / |T|
    if signed_area is None or signed_area == 0:
        # A simple closed curve's rotated tangents point all outwards or all inwards.
        c = P.take(idx, axis=0)
        flip = np.vdot(n, c - np.ones(c.shape[0]) @ c / c.shape[0]) < 0
    else:
        flip = signed_area < 0
    if flip:
        np.negative(n, out=n)
    return n


def _subpixel_shift(P: FloatArray, n: FloatArray, soft: NDArray[np.float32]) -> FloatArray:
    offs = np.linspace(-1.5, 1.5, 13).astype(np.float32)
    xs = (P[:, None, 0] + offs[None, :] * n[:, None, 0]).astype(np.float32)
    ys = (P[:, None, 1] + offs[None, :] * n[:, None, 1]).astype(np.float32)
    prof = cv2.remap(soft, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    # First crossing of 0.5 going outwards, linearly interpolated between samples.
    above = prof >= 0.5
    cross = above[:, :-1] & ~above[:, 1:]
    has = cross.any(axis=1)
    j = np.argmax(cross, axis=1)
    rows = np.arange(P.shape[0])
    a, b = prof[rows, j], prof[rows, j + 1]
    den = a - b
    frac = np.divide(a - 0.5, den, out=np.full_like(den, 0.5), where=np.abs(den) > 1e-6)
    off = offs[j] + frac * (offs[1] - offs[0])
    return P + np.where(has, off, 0.0)[:, None] * n


def extract_contour(mask: NDArray, mode: ContourMode = ContourMode.EDGE_CORRECTED,
                    step: int = 2, max_points: int = 600, min_area_px: float = 150.0,
                    min_blob_area_px: float = 30.0, normal_span: int = 3,
                    valid: NDArray[np.bool_] | None = None) -> MaskContour:
    """Ordered outer contour of the single blob of a probe-head mask.

    Args:
        mask: (H, W) bool, uint8 (0/1 or 0..255) or float in [0, 1]; > 0.5 (or > 127 for uint8
            with values above 1) is foreground.
        mode: contour point placement.
        step: keep every `step`-th border point (raised so that at most `max_points` remain).
        max_points: most points returned.
        min_area_px: smallest blob accepted as a probe head.
        min_blob_area_px: blobs smaller than this are ignored as specks.
        normal_span: half-width (border points) of the finite difference for normals.
        valid: optional (H, W) bool image region that was observed (e.g. the laparoscope's
            circular field of view); contour points within 2 px of its edge are flagged like
            points on the image border.

    Returns:
        MaskContour, with `reason` set when the mask has no usable single blob.
    """
    m = np.asarray(mask)
    if m.ndim != 2 or m.shape[0] < 3 or m.shape[1] < 3:
        return _empty("bad_mask_shape")
    if m.dtype == np.bool_:
        binary, soft = np.ascontiguousarray(m).view(np.uint8), None
    elif np.issubdtype(m.dtype, np.integer):
        hi = 127 if m.max(initial=0) > 1 else 0
        binary = (m > hi).astype(np.uint8)
        soft = (m.astype(np.float32) / 255.0) if hi else None
    else:
        mf = np.nan_to_num(m.astype(np.float32), nan=0.0)
        binary = (mf > 0.5).astype(np.uint8)
        soft = mf
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return _empty("empty_mask")
    # Pixel area of a blob ~ polygon area through border centres + half its border length. The
    # signed (shoelace) area also gives the orientation of the border.
    signed = [cv2.contourArea(c, True) for c in contours]
    areas = [abs(a) + 0.5 * len(c) + 1.0 for a, c in zip(signed, contours, strict=True)]
    nb = sum(a >= min_blob_area_px for a in areas)
    i = max(range(len(areas)), key=areas.__getitem__)
    if areas[i] < min_area_px:
        return _empty("mask_too_small", nb, float(areas[i]))
    if nb > 1:
        return _empty("several_blobs", nb, float(areas[i]))
    ci = contours[i][:, 0, :]
    full = ci.astype(np.float64)
    stride = max(int(step), -(-full.shape[0] // max_points), 1)
    h, w = binary.shape
    x0, y0, bw, bh = cv2.boundingRect(ci)
    if x0 > 0 and y0 > 0 and x0 + bw < w and y0 + bh < h:
        on_border = np.zeros(-(-full.shape[0] // stride), bool)  # the blob is off the border
    else:
        cs = ci[::stride]
        on_border = (cs[:, 0] <= 0) | (cs[:, 1] <= 0) | (cs[:, 0] >= w - 1) | (cs[:, 1] >= h - 1)
    P = full[::stride]
    if valid is not None:
        v = np.asarray(valid, dtype=np.uint8)
        if v.shape == binary.shape:
            inner = cv2.erode(v, np.ones((3, 3), np.uint8), iterations=2)
            on_border |= inner[P[:, 1].astype(np.intp), P[:, 0].astype(np.intp)] == 0
    if mode is not ContourMode.PIXEL_CENTRES and full.shape[0] > 2 * normal_span:
        idx = np.arange(0, full.shape[0], stride)
        n = _outward_normals(full, idx, normal_span, signed[i])
        if mode is ContourMode.SUBPIXEL and soft is not None:
            P = _subpixel_shift(P, n, soft)
        else:
            a = np.abs(n)
            shift = np.maximum(a[:, 0], a[:, 1])
            shift *= 0.5
            P = P + shift[:, None] * n
    else:
        P = np.ascontiguousarray(P)
    return MaskContour(P, on_border, nb, float(areas[i]), None)


def undistort_pixels(points: FloatArray, K: FloatArray, dist: FloatArray | None) -> FloatArray:
    """(N, 2) distorted pixels -> (N, 2) pixels of the ideal pinhole camera K."""
    if dist is None or points.shape[0] == 0 or not np.any(np.asarray(dist) != 0):
        return points.astype(np.float64, copy=True)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
    out = cv2.undistortPoints(points.reshape(-1, 1, 2).astype(np.float64), K,
                              np.asarray(dist, dtype=np.float64), P=K, criteria=crit)
    return out.reshape(-1, 2)
