"""The example overlays of docs/segmentation.md: `python -m scenarios.seg.figures OUT.png`.

Held-out frames (scenarios.bench.seg) with the predicted head (green) and shaft (blue)
filled, and the GT head contour in white, downscaled into one small grid image.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np


def overlay(rgb: np.ndarray, head: np.ndarray, shaft: np.ndarray, gt_head: np.ndarray
            ) -> np.ndarray:
    """(H, W, 3) uint8: prediction tinted onto the image, GT head contour drawn on top."""
    out = rgb.astype(np.float32)
    out[head] = 0.45 * out[head] + 0.55 * np.array([40, 220, 60])
    out[shaft] = 0.45 * out[shaft] + 0.55 * np.array([60, 90, 230])
    out = out.astype(np.uint8)
    cs, _ = cv2.findContours(gt_head.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, cs, -1, (255, 255, 255), 1)
    return out


def write_overlays(path: Path, n: int = 4, cols: int = 4, width: int = 240) -> Path:
    from algorithms.segmentation import Segmenter
    from scenarios.bench.seg import held_out_frames

    frames = held_out_frames(n, patients=(-1,), seed=8001)
    seg = Segmenter()
    tiles = []
    for f in frames:
        m = seg.segment(f["rgb"])
        ov = overlay(f["rgb"], m.head, m.shaft, f["mask_head"])
        h = round(ov.shape[0] * width / ov.shape[1])
        tiles.append(cv2.resize(ov, (width, h), interpolation=cv2.INTER_AREA))
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    grid = np.concatenate([np.concatenate(tiles[i:i + cols], 1)
                           for i in range(0, len(tiles), cols)], 0)
    path = Path(path)
    if not cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR),
                       [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"could not write {path}")
    return path


if __name__ == "__main__":
    print(write_overlays(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/seg_overlays.png")))
