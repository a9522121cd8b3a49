"""The lustwin-seg dataset format: constants, manifest reader, frame reader (light imports).

See `scenarios.seg.generate` for the layout and docs/segmentation.md for the fields.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

FORMAT = "lustwin-seg"
FORMAT_VERSION = 1
LABELS = ("background", "head", "shaft")


def label_map(mask_head: np.ndarray, mask_shaft: np.ndarray) -> np.ndarray:
    """(H, W) uint8: 0 background, 1 head, 2 shaft (the head wins where both are set)."""
    lab = np.zeros(mask_head.shape, np.uint8)
    lab[mask_shaft] = 2
    lab[mask_head] = 1
    return lab


def load_manifest(root: Path) -> dict:
    """The manifest of a `lustwin-seg` dataset, checked for format and version."""
    path = Path(root) / "manifest.json"
    try:
        man = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable lustwin-seg manifest ({e})") from e
    if man.get("format") != FORMAT or man.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format {man.get('format')!r} v{man.get('version')}, "
                         f"expected {FORMAT!r} v{FORMAT_VERSION}")
    return man


def read_frame(root: Path, entry: dict) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 RGB and (H, W) uint8 labels of one manifest entry."""
    root = Path(root)
    bgr = cv2.imread(str(root / entry["image"]), cv2.IMREAD_COLOR)
    lab = cv2.imread(str(root / entry["mask"]), cv2.IMREAD_UNCHANGED)
    if bgr is None or lab is None:
        raise OSError(f"{root}: cannot read {entry['image']} or {entry['mask']}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), lab
