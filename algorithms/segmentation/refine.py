# Second pass of the probe segmentation: the full-frame network sees the image shrunk 3x, so
# its head edges are off by a pixel or two of the full image, millimetres of LUP depth. Here a
# small network segments a head-aligned crop of the full-resolution image (the head's width
# brought to ~32 crop pixels, never magnified), and the 0.5 crossing of its head probability
# (LUP's sub-pixel contour rule) is mapped back to image pixels.
"""Head refinement: sub-pixel head outline from a crop-and-refine network pass."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from algorithms.lup.contour import ContourMode, extract_contour
from algorithms.segmentation.crop import HeadCrop, head_crop, warp_to_crop
from algorithms.segmentation.model import HeadContour, OnnxSegModel

__all__ = ["HeadRefiner", "RefinedHeadContour"]


@dataclass(frozen=True, slots=True)
class RefinedHeadContour(HeadContour):
    """The refinement pass's outline, with the first pass's head mask that placed its crop
    (an independent estimate: `head_pose` checks the outline's pose against LUP on it).

    Attributes:
        first_pass_head: (H, W) bool head mask of the first pass, or None.
    """

    first_pass_head: np.ndarray | None = None


class HeadRefiner:
    """Runs a head-refinement ONNX model (same interface as the full-frame one, input the
    crop size) on head-aligned crops.

    The model's JSON `training.crop` gives the crop geometry it was trained with
    (`target_width_px`, `margin_px`; defaults 32 and 10) and the `level` (logits, default 0)
    subtracted from the head margin before the 0.5 crossing (a calibrated edge offset).

    Args:
        model_path: the .onnx file (its .json beside it).
        threads: onnxruntime intra-op threads.
    """

    def __init__(self, model_path: str | Path, threads: int = 1) -> None:
        self._net = OnnxSegModel(model_path, threads)
        d = self._net.description
        crop = d.meta.get("crop", {}) if isinstance(d.meta, dict) else {}
        self.wh = (d.width, d.height)
        self.target_width_px = float(crop.get("target_width_px", 32.0))
        self.margin_px = float(crop.get("margin_px", 10.0))
        self.level = float(crop.get("level", 0.0))

    @property
    def path(self) -> Path:
        return self._net.path

    def head_probability(self, image: np.ndarray, head_mask: np.ndarray
                         ) -> tuple[np.ndarray, HeadCrop] | None:
        """(h, w) float32 head probability (after the calibrated level) of the crop around
        `head_mask`, and the crop; None when the crop shows no head."""
        crop = head_crop(head_mask, self.wh, self.target_width_px, self.margin_px)
        if crop is None:
            return None
        bg, hd, sh = self._net.run(warp_to_crop(image, crop))
        margin = hd - np.maximum(bg, sh) - self.level
        # One head: pixels outside the largest positive blob (grown by 2 px, so that its
        # edge's crossing stays intact) are pushed below the 0.5 level.
        pos = (margin > 0).view(np.uint8)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(pos, connectivity=8)
        if n < 2:
            return None
        if n > 2:
            keep = (lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))).view(np.uint8)
            keep = cv2.dilate(keep, np.ones((5, 5), np.uint8))
            margin = np.where(keep > 0, margin, np.minimum(margin, -1.0))
        prob = 1.0 / (1.0 + np.exp(-margin))
        return prob.astype(np.float32), crop

    def refine(self, image: np.ndarray, head_mask: np.ndarray
               ) -> tuple[HeadContour | None, np.ndarray | None]:
        """Sub-pixel head outline of an (H, W, 3) uint8 RGB image.

        Args:
            image: the full-size image.
            head_mask: (H, W) bool head mask of the first pass (places the crop).

        Returns:
            (RefinedHeadContour in image pixels, carrying `head_mask`; (4, 2) image corners
            of the crop's interior), or
            (None, None) when the crop shows no usable single head.
        """
        out = self.head_probability(image, head_mask)
        if out is None:
            return None, None
        prob, crop = out
        # One contour point per crop pixel of outline (about 1/scale image pixels apart).
        c = extract_contour(prob, ContourMode.SUBPIXEL, step=1,
                            min_area_px=150.0 * crop.scale**2,
                            min_blob_area_px=30.0 * crop.scale**2)
        if c.reason is not None:
            return None, None
        w, h = crop.wh
        q = c.points
        at_crop_edge = (q[:, 0] < 1.5) | (q[:, 1] < 1.5) | (q[:, 0] > w - 2.5) | (
            q[:, 1] > h - 2.5)
        p = crop.to_image(q)
        H, W = image.shape[:2]
        at_image_edge = (p[:, 0] < 1.0) | (p[:, 1] < 1.0) | (p[:, 0] > W - 2.0) | (
            p[:, 1] > H - 2.0)
        corners = crop.to_image(np.array([[1.5, 1.5], [w - 2.5, 1.5], [w - 2.5, h - 2.5],
                                          [1.5, h - 2.5]]))
        return RefinedHeadContour(p, c.on_border | at_crop_edge | at_image_edge,
                                  head_mask), corners
