# AR rendering of thesis 4.3.3: the ultrasound pixel (u, v) lies at
# X_cam = T_cam_head @ T_head_us @ [u s_x, v s_y, 0, 1] (DESIGN.md), so the image plane maps to
# the laparoscope image by the homography H ~ K [r1 s_x, r2 s_y, t] (R, t of T_cam_us), here
# fitted to the four corners projected with OpenCV distortion (cv2.getPerspectiveTransform).
"""Ultrasound-plane overlay on laparoscope frames: homography and the three modes of 4.4.4.

With distortion the plane's image is not a homography; fitting H to the distorted corners keeps
the corners exact and bends nothing in between. `homography_error_px` measures the
resulting offset at the edge midpoints (below a pixel for the twin's mild distortion).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np
from numpy.typing import NDArray

from algorithms.spherocylinder import project_points

__all__ = ["OverlayMode", "OverlayOptions", "UltrasoundPlane", "homography_error_px",
           "render_overlay", "us_homography", "us_points_cam"]

FloatArray = NDArray[np.float64]


class OverlayMode(Enum):
    """Visualisation modes of thesis 4.4.4 (Figs. 4.13-4.15)."""

    PLANE_OUTLINE = "plane_outline"    # plane outline with mm scales only
    BLENDED = "blended"                # US image in green, faded, under the probe
    BLENDED_WITH_INSET = "blended_with_inset"  # BLENDED plus the original US image in a corner


@dataclass(frozen=True, slots=True)
class UltrasoundPlane:
    """Geometry of the ultrasound image (DESIGN.md `us` frame).

    Attributes:
        T_head_us: (4, 4) us -> head. scale: (2,) (s_x, s_y), m/px.
        size_wh: (width, height) of the US image, px; pixel centres 0..w-1 and 0..h-1 span it.
    """

    T_head_us: FloatArray
    scale: FloatArray
    size_wh: tuple[int, int]

    def __post_init__(self) -> None:
        if np.shape(self.T_head_us) != (4, 4) or np.shape(self.scale) != (2,):
            raise ValueError("T_head_us must be (4, 4) and scale (2,)")
        if min(self.size_wh) < 2 or not np.all(np.asarray(self.scale) > 0):
            raise ValueError("size_wh >= 2 px and positive scales")

    def corners_px(self) -> FloatArray:
        """(4, 2) US pixels of the corners: (0,0), (w-1,0), (w-1,h-1), (0,h-1)."""
        w, h = self.size_wh
        return np.array([[0.0, 0.0], [w - 1.0, 0.0], [w - 1.0, h - 1.0], [0.0, h - 1.0]])


@dataclass(frozen=True, slots=True)
class OverlayOptions:
    """Appearance of the overlay.

    Attributes:
        alpha: peak opacity of the blended US image. fade: width of the linear opacity ramp at
        each border, as a fraction of the image size. outline_bgr: outline colour (also RGB for
        green). tick_mm / major_tick_mm: scale tick spacing, mm. inset_fraction: inset width
        relative to the laparoscope image. draw_outline: outline in the blended modes too.
    """

    alpha: float = 0.7
    fade: float = 0.2
    outline_bgr: tuple[int, int, int] = (0, 255, 0)
    tick_mm: float = 1.0
    major_tick_mm: float = 5.0
    inset_fraction: float = 0.3
    draw_outline: bool = True

    def __post_init__(self) -> None:
        if not (0 < self.alpha <= 1 and 0 < self.fade <= 0.5 and 0 < self.inset_fraction < 1):
            raise ValueError("alpha in (0, 1], fade in (0, 0.5], inset_fraction in (0, 1)")
        if not 0 < self.tick_mm <= self.major_tick_mm:
            raise ValueError("0 < tick_mm <= major_tick_mm")


def us_points_cam(T_cam_head: FloatArray, plane: UltrasoundPlane, uv: FloatArray) -> FloatArray:
    """(N, 3) cam-frame points (m) of (N, 2) US pixels (u, v)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    P = np.column_stack([uv * np.asarray(plane.scale), np.zeros(len(uv)), np.ones(len(uv))])
    return (np.asarray(T_cam_head) @ plane.T_head_us @ P.T).T[:, :3]


def us_homography(T_cam_head: FloatArray, plane: UltrasoundPlane, K: FloatArray,
                  dist: FloatArray | None = None) -> tuple[FloatArray, FloatArray] | None:
    """Homography US pixels -> laparoscope pixels from the four projected corners.

    Args:
        T_cam_head: (4, 4) head pose. plane: UltrasoundPlane. K: (3, 3). dist: OpenCV or None.

    Returns:
        ((3, 3) H, (4, 2) projected corners in distorted laparoscope pixels), or None when a
        corner is behind the camera (no valid image of the plane).
    """
    X = us_points_cam(T_cam_head, plane, plane.corners_px())
    if not np.all(X[:, 2] > 1e-4):
        return None
    dst = project_points(X, K, dist)
    H = cv2.getPerspectiveTransform(plane.corners_px().astype(np.float32),
                                    dst.astype(np.float32))
    return H, dst


def homography_error_px(T_cam_head: FloatArray, plane: UltrasoundPlane, K: FloatArray,
                        dist: FloatArray | None, samples: int = 9) -> float:
    """Largest pixel distance between H-mapped and exactly projected points of the US border."""
    out = us_homography(T_cam_head, plane, K, dist)
    if out is None:
        return float("inf")
    H, _ = out
    w, h = plane.size_wh
    t = np.linspace(0.0, 1.0, samples)
    uv = np.concatenate([np.column_stack([t * (w - 1), np.zeros_like(t)]),
                         np.column_stack([t * (w - 1), np.full_like(t, h - 1.0)]),
                         np.column_stack([np.zeros_like(t), t * (h - 1)]),
                         np.column_stack([np.full_like(t, w - 1.0), t * (h - 1)]),
                         [[0.5 * (w - 1), 0.5 * (h - 1)]]])
    exact = project_points(us_points_cam(T_cam_head, plane, uv), K, dist)
    mapped = cv2.perspectiveTransform(uv[None].astype(np.float64), H)[0]
    return float(np.linalg.norm(exact - mapped, axis=1).max())


def _fade_alpha(size_wh: tuple[int, int], o: OverlayOptions) -> NDArray[np.float32]:
    w, h = size_wh
    u = np.minimum(np.arange(w), np.arange(w)[::-1]) / max(o.fade * (w - 1), 1e-9)
    v = np.minimum(np.arange(h), np.arange(h)[::-1]) / max(o.fade * (h - 1), 1e-9)
    return (o.alpha * np.minimum(np.clip(v, 0, 1)[:, None], np.clip(u, 0, 1)[None, :])
            ).astype(np.float32)


def _draw_outline(img: NDArray[np.uint8], T_cam_head: FloatArray, plane: UltrasoundPlane,
                  K: FloatArray, dist: FloatArray | None, o: OverlayOptions) -> None:
    w, h = plane.size_wh
    sx, sy = (float(s) for s in plane.scale)
    n = 32
    t = np.linspace(0, 1, n)
    # The border sampled densely and projected exactly: with distortion the edges are curves.
    border = np.concatenate([np.column_stack([t * (w - 1), np.zeros(n)]),
                             np.column_stack([np.full(n, w - 1.0), t * (h - 1)]),
                             np.column_stack([(1 - t) * (w - 1), np.full(n, h - 1.0)]),
                             np.column_stack([np.zeros(n), (1 - t) * (h - 1)])])
    polys = [project_points(us_points_cam(T_cam_head, plane, border), K, dist)]
    # Scale ticks along the transducer (v = 0) and the depth edge (u = 0), pointing outwards.
    step = o.tick_mm * 1e-3
    tu = np.arange(0.0, (w - 1) * sx + 1e-12, step)
    tv = np.arange(0.0, (h - 1) * sy + 1e-12, step)
    major_u = np.isclose(np.mod(tu * 1e3 + 1e-6, o.major_tick_mm), 0, atol=1e-3)
    major_v = np.isclose(np.mod(tv * 1e3 + 1e-6, o.major_tick_mm), 0, atol=1e-3)
    lu = np.where(major_u, 2.0e-3, 1.0e-3)
    lv = np.where(major_v, 2.0e-3, 1.0e-3)
    a = np.concatenate([np.column_stack([tu / sx, np.zeros_like(tu)]),
                        np.column_stack([np.zeros_like(tv), tv / sy])])
    b = np.concatenate([np.column_stack([tu / sx, -lu / sy]),
                        np.column_stack([-lv / sx, tv / sy])])
    ends = project_points(us_points_cam(T_cam_head, plane, np.concatenate([a, b])), K, dist)
    k = len(a)
    polys += [np.stack([ends[i], ends[k + i]]) for i in range(k)]
    cv2.polylines(img, [np.round(p).astype(np.int32) for p in polys], False, o.outline_bgr, 1,
                  cv2.LINE_AA)


def render_overlay(lap: NDArray[np.uint8], us_image: NDArray, T_cam_head: FloatArray,
                   plane: UltrasoundPlane, K: FloatArray, dist: FloatArray | None,
                   mode: OverlayMode, probe_mask: NDArray | None = None,
                   options: OverlayOptions | None = None) -> NDArray[np.uint8]:
    """The laparoscope frame augmented with the ultrasound plane (thesis 4.3.3, 4.4.4).

    Args:
        lap: (H, W, 3) uint8 laparoscope image (RGB or BGR: green is channel 1 in both).
        us_image: (h, w) grayscale (uint8, or float in [0, 1]) ultrasound image, (h, w) =
            plane.size_wh reversed.
        T_cam_head: (4, 4) 6-DoF head pose (the tracker's, gated by the caller).
        plane: UltrasoundPlane. K: (3, 3). dist: OpenCV distortion or None.
        mode: OverlayMode, switchable per frame.
        probe_mask: optional (H, W) mask of the probe (head | shaft), drawn on top of the
            blended image so the probe occludes the overlay.
        options: OverlayOptions.

    Returns:
        (H, W, 3) uint8 new image; the input is returned unchanged (a copy) when the plane is
        behind the camera.
    """
    o = options or OverlayOptions()
    lap = np.asarray(lap)
    if lap.ndim != 3 or lap.shape[2] != 3 or lap.dtype != np.uint8:
        raise ValueError("lap must be (H, W, 3) uint8")
    us = np.asarray(us_image)
    if us.shape != (plane.size_wh[1], plane.size_wh[0]):
        raise ValueError(f"us_image must be {(plane.size_wh[1], plane.size_wh[0])}, got {us.shape}")
    us8 = us if us.dtype == np.uint8 else np.clip(np.asarray(us, np.float32) * 255, 0, 255
                                                 ).astype(np.uint8)
    out = lap.copy()
    hom = us_homography(T_cam_head, plane, K, dist)
    if hom is None:
        return out
    H, _ = hom
    Hh, Ww = lap.shape[:2]
    if mode is not OverlayMode.PLANE_OUTLINE:
        green = np.zeros((*us8.shape, 3), np.uint8)
        green[..., 1] = us8
        warped = cv2.warpPerspective(green, H, (Ww, Hh), flags=cv2.INTER_LINEAR)
        a = cv2.warpPerspective(_fade_alpha(plane.size_wh, o), H, (Ww, Hh),
                                flags=cv2.INTER_LINEAR)[..., None]
        out = (out.astype(np.float32) * (1 - a) + warped.astype(np.float32) * a + 0.5
               ).astype(np.uint8)
        if probe_mask is not None:
            pm = np.asarray(probe_mask, bool)
            out[pm] = lap[pm]
    if mode is OverlayMode.PLANE_OUTLINE or o.draw_outline:
        _draw_outline(out, T_cam_head, plane, K, dist, o)
        if probe_mask is not None and mode is not OverlayMode.PLANE_OUTLINE:
            out[pm] = lap[pm]
    if mode is OverlayMode.BLENDED_WITH_INSET:
        iw = max(int(o.inset_fraction * Ww), 8)
        ih = max(int(iw * us8.shape[0] / us8.shape[1]), 8)
        ih, iw = min(ih, Hh - 4), min(iw, Ww - 4)
        inset = cv2.resize(us8, (iw, ih), interpolation=cv2.INTER_AREA)
        out[2:2 + ih, Ww - 2 - iw:Ww - 2] = inset[..., None]
        cv2.rectangle(out, (Ww - 3 - iw, 1), (Ww - 2, 2 + ih), o.outline_bgr, 1)
    return out


def render_tumour_overlay(lap: NDArray[np.uint8], vertices_cam: FloatArray,
                          faces: NDArray[np.int64], K: FloatArray, dist: FloatArray | None,
                          colour: tuple[int, int, int] = (60, 220, 60), alpha: float = 0.55,
                          outline_of: FloatArray | None = None) -> NDArray[np.uint8]:
    """Full-tumour AR: a tumour mesh in the camera frame filled into the laparoscope image.

    Args:
        lap: (H, W, 3) uint8 RGB image (not modified).
        vertices_cam: (N, 3) tumour vertices in the camera frame, metres (z > 0).
        faces: (M, 3) triangles. K, dist: the laparoscope's intrinsics (OpenCV).
        colour: fill colour; alpha: its opacity.
        outline_of: optional (N, 3) vertices of another placement of the same mesh (e.g. the
            GT tumour) whose silhouette is drawn in white.

    Returns:
        A new (H, W, 3) uint8 image.
    """
    def project(X: FloatArray) -> NDArray[np.int32]:
        d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
        uv, _ = cv2.projectPoints(np.asarray(X, np.float64), np.zeros(3), np.zeros(3), K, d)
        return np.round(uv.reshape(-1, 2) * 16).astype(np.int32)

    over = lap.copy()
    for tri in project(vertices_cam)[faces]:
        cv2.fillConvexPoly(over, tri, colour, lineType=cv2.LINE_AA, shift=4)
    img = cv2.addWeighted(over, alpha, lap, 1.0 - alpha, 0.0)
    if outline_of is not None:
        sil = np.zeros(img.shape[:2], np.uint8)
        for tri in project(outline_of)[faces]:
            cv2.fillConvexPoly(sil, tri, 1, shift=4)
        contours, _ = cv2.findContours(sil, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, (255, 255, 255), 1, cv2.LINE_AA)
    return img
