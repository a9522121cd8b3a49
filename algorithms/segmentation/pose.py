"""Image -> pose: LUP on a segmentation, from its refined head outline when there is one."""

from __future__ import annotations

import numpy as np

from algorithms.lup import LupOptions, LupResult, estimate_pose, estimate_pose_from_contour
from algorithms.segmentation.model import ProbeMasks

__all__ = ["head_pose", "shaft_hint"]


def shaft_hint(shaft: np.ndarray, min_px: int = 20) -> np.ndarray | None:
    """(2,) centroid (u, v) of a shaft mask, LUP's articulation-side hint; None if smaller
    than `min_px` pixels."""
    ys, xs = np.nonzero(shaft)
    return np.array([xs.mean(), ys.mean()]) if len(xs) >= min_px else None


def head_pose(masks: ProbeMasks, K: np.ndarray, dist: np.ndarray | None = None,
              radius: float = 0.005, rng: np.random.Generator | None = None,
              options: LupOptions | None = None) -> LupResult:
    """LUP 5-DoF head pose of a segmentation (cam frame, metres).

    Uses `masks.head_contour` (the sub-pixel outline of the refinement pass) when present
    and LUP finds a pose on it, else the head mask; the shaft's centroid is the back hint.

    Args:
        masks: `Segmenter.segment` output for a distorted image.
        K: (3, 3) intrinsics. dist: OpenCV distortion or None.
        radius: head radius, metres.
        rng: RANSAC generator (each LUP call gets a child when given).
        options: LupOptions.
    """
    hint = shaft_hint(masks.shaft)
    c = masks.head_contour
    rngs = rng.spawn(2) if rng is not None else [None, None]
    if c is not None:
        r = estimate_pose_from_contour(c.points, K, dist, radius, rng=rngs[0], options=options,
                                       on_border=c.on_border, back_hint_px=hint)
        if r.ok:
            return r
    return estimate_pose(masks.head, K, dist, radius, rng=rngs[1], options=options,
                         back_hint_px=hint)
