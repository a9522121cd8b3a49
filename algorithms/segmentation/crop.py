# Head-aligned crop for the refinement pass. A crop pixel q (pixel centres at integers) and a
# full-image pixel p are related by q = s * R (p - c) + q0, R rotating the head's image axis
# onto +x, s <= 1 the scale (the head's width mapped to about `target_width_px`), c the centre
# of the head's extent and q0 the crop centre.
"""Head-aligned image crops: geometry from a head mask, warping, and mapping points back."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["HeadCrop", "head_crop", "warp_labels", "warp_to_crop"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class HeadCrop:
    """A similarity transform from the full image to a (h, w) crop around the probe head.

    Attributes:
        A: (2, 3) affine map of full-image pixels (u, v) to crop pixels.
        wh: crop (width, height) in pixels.
        scale: crop pixels per image pixel (<= 1: the crop never magnifies).
    """

    A: FloatArray
    wh: tuple[int, int]
    scale: float

    def __post_init__(self) -> None:
        if np.shape(self.A) != (2, 3):
            raise ValueError(f"A must be (2, 3), got {np.shape(self.A)}")

    def to_image(self, q: FloatArray) -> FloatArray:
        """(N, 2) crop pixels -> (N, 2) full-image pixels."""
        M = self.A[:, :2]
        return (np.asarray(q, np.float64) - self.A[:, 2]) @ np.linalg.inv(M).T

    def to_crop(self, p: FloatArray) -> FloatArray:
        """(N, 2) full-image pixels -> (N, 2) crop pixels."""
        return np.asarray(p, np.float64) @ self.A[:, :2].T + self.A[:, 2]


def head_crop(mask_head: NDArray, wh: tuple[int, int] = (224, 80),
              target_width_px: float = 32.0, margin_px: float = 10.0,
              jitter: tuple[float, float, float, float] | None = None) -> HeadCrop | None:
    """Crop geometry around the head blob of a mask.

    The head's pixels give its image axis (principal direction), its extent along the axis
    (length L) and across it (width W); the scale is min(1, target_width_px / W,
    (w - 2 margin) / L), so that the whole head fits and is shown at most at full resolution.

    Args:
        mask_head: (H, W) bool head mask (a first segmentation pass).
        wh: crop (width, height).
        target_width_px: head width wanted in the crop, crop pixels.
        margin_px: crop pixels kept free at both ends of the head.
        jitter: optional training-time perturbation (dx, dy, dtheta, dlog_scale): added to
            the centre (in head widths), the axis angle (rad) and the log of the scale.

    Returns:
        HeadCrop, or None when the mask has fewer than 10 pixels.
    """
    ys, xs = np.nonzero(mask_head)
    if xs.size < 10:
        return None
    P = np.stack([xs, ys], 1).astype(np.float64)
    mu = P.mean(0)
    C = np.cov((P - mu).T)
    _, evec = np.linalg.eigh(C)
    a = evec[:, 1]
    proj_a = (P - mu) @ a
    proj_b = (P - mu) @ np.array([-a[1], a[0]])
    lo_a, hi_a = np.percentile(proj_a, [0.5, 99.5])
    lo_b, hi_b = np.percentile(proj_b, [0.5, 99.5])
    L, W = hi_a - lo_a + 1.0, hi_b - lo_b + 1.0
    c = mu + a * 0.5 * (lo_a + hi_a) + np.array([-a[1], a[0]]) * 0.5 * (lo_b + hi_b)
    w, h = wh
    s = min(1.0, target_width_px / max(W, 1.0), (w - 2 * margin_px) / max(L, 1.0),
            (h - 2 * margin_px) / max(W, 1.0))
    theta = np.arctan2(a[1], a[0])
    if jitter is not None:
        c = c + np.asarray(jitter[:2]) * W
        theta += jitter[2]
        s = min(1.0, s * float(np.exp(jitter[3])))
    ct, st = np.cos(theta), np.sin(theta)
    R = np.array([[ct, st], [-st, ct]])
    M = s * R
    q0 = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    A = np.concatenate([M, (q0 - M @ c)[:, None]], 1)
    return HeadCrop(A, (int(w), int(h)), float(s))


def _window(crop: HeadCrop, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """Image window (x0, y0, x1, y1) under the crop, clipped to the image."""
    H, W = shape
    w, h = crop.wh
    corners = crop.to_image(np.array([[-1, -1], [w, -1], [w, h], [-1, h]], np.float64))
    x0 = int(np.clip(np.floor(corners[:, 0].min()) - 2, 0, W - 1))
    y0 = int(np.clip(np.floor(corners[:, 1].min()) - 2, 0, H - 1))
    x1 = int(np.clip(np.ceil(corners[:, 0].max()) + 3, x0 + 1, W))
    y1 = int(np.clip(np.ceil(corners[:, 1].max()) + 3, y0 + 1, H))
    return x0, y0, x1, y1


def warp_to_crop(image: NDArray, crop: HeadCrop) -> NDArray:
    """The crop of an (H, W, C) or (H, W) image: the window under it area-averaged to the
    crop's scale, then rotated (bilinear); beyond the image it is black."""
    x0, y0, x1, y1 = _window(crop, image.shape[:2])
    win = image[y0:y1, x0:x1]
    sx = sy = 1.0
    if crop.scale < 1.0:
        sw = max(1, int(round((x1 - x0) * crop.scale)))
        sh = max(1, int(round((y1 - y0) * crop.scale)))
        sx, sy = sw / (x1 - x0), sh / (y1 - y0)
        win = cv2.resize(win, (sw, sh), interpolation=cv2.INTER_AREA)
    # The shrink maps window pixel x to r = (x + 0.5) sx - 0.5; a full pixel p = (r + 0.5) /
    # sx - 0.5 + x0, and the crop pixel is A p.
    M, t = crop.A[:, :2], crop.A[:, 2]
    B = np.empty((2, 3))
    B[:, :2] = M / np.array([sx, sy])
    B[:, 2] = M @ np.array([0.5 / sx - 0.5 + x0, 0.5 / sy - 0.5 + y0]) + t
    return cv2.warpAffine(win, B, crop.wh, flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def warp_labels(labels: NDArray, crop: HeadCrop, n_classes: int = 3) -> NDArray:
    """(H, W) uint8 labels -> crop labels: each class's indicator warped like the image
    (area then bilinear) and the argmax taken, so edges keep sub-pixel positions."""
    onehot = np.stack([labels == k for k in range(n_classes)], -1).astype(np.float32)
    return warp_to_crop(onehot, crop).argmax(-1).astype(np.uint8)
