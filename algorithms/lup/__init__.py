"""LUP: single-shot 5-DoF laparoscopic ultrasound probe-head pose (thesis chapter 3)."""

from algorithms.lup.contour import ContourMode
from algorithms.lup.pipeline import (
    estimate_pose,
    estimate_pose_from_contour,
    pose_from_lines_and_cap,
)
from algorithms.lup.result import Label, LupOptions, LupResult

__all__ = [
    "ContourMode",
    "Label",
    "LupOptions",
    "LupResult",
    "estimate_pose",
    "estimate_pose_from_contour",
    "pose_from_lines_and_cap",
]
