"""Probe segmentation: laparoscope image -> probe head, shaft and background masks.

`segment(image)` runs the shipped network (scenes/models/probe_seg.onnx); `Segmenter(path)`
runs a user's own ONNX model of the same interface (see `algorithms.segmentation.model`
and docs/segmentation.md). Inference goes through onnxruntime only.
"""

from algorithms.segmentation.model import (
    CLASSES,
    DEFAULT_MODEL,
    ModelDescription,
    ModelError,
    ProbeMasks,
    Segmenter,
    segment,
)

__all__ = [
    "CLASSES",
    "DEFAULT_MODEL",
    "ModelDescription",
    "ModelError",
    "ProbeMasks",
    "Segmenter",
    "segment",
]
