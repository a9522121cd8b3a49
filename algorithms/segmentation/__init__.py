"""Probe segmentation: laparoscope image -> probe head, shaft and background masks.

`segment(image)` runs the shipped network (scenes/models/probe_seg.onnx); `Segmenter(path)`
runs a user's own ONNX model of the same interface (see `algorithms.segmentation.model`
and docs/segmentation.md). Inference goes through onnxruntime only.
"""

from algorithms.segmentation.model import (
    CLASSES,
    DEFAULT_MODEL,
    DEFAULT_REFINE_MODEL,
    HeadContour,
    ModelDescription,
    ModelError,
    ProbeMasks,
    Segmenter,
    segment,
)
from algorithms.segmentation.pose import (
    GuardOptions,
    HeadPose,
    PoseSource,
    depth_sd_ratio,
    head_pose,
    shaft_hint,
)
from algorithms.segmentation.refine import RefinedHeadContour

__all__ = [
    "CLASSES",
    "DEFAULT_MODEL",
    "DEFAULT_REFINE_MODEL",
    "GuardOptions",
    "HeadContour",
    "HeadPose",
    "ModelDescription",
    "ModelError",
    "PoseSource",
    "ProbeMasks",
    "RefinedHeadContour",
    "Segmenter",
    "depth_sd_ratio",
    "head_pose",
    "segment",
    "shaft_hint",
]
