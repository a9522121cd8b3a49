"""Full 6-DoF LUS probe tracking (thesis chapter 4): LUP*/LARLUS, MSPDR, UKFs and iSAM2."""

from algorithms.tracking.ends import EndPrior, depth_tilt
from algorithms.tracking.frames import covariance_norm_mm_deg, rotation_from_axis_normal
from algorithms.tracking.isam2 import GraphOptions, MspdrGraphFilter
from algorithms.tracking.larlus import (
    LarlusOptions,
    SixDofEstimate,
    TransducerSide,
    larlus_pose,
    plane_normal_from_shaft,
)
from algorithms.tracking.mspdr import (
    MotionSixthDof,
    MspdrOptions,
    TrajectoryPlane,
    fit_trajectory_plane,
)
from algorithms.tracking.shaft import ShaftLines, ShaftOptions, fit_shaft_lines
from algorithms.tracking.tracker import (
    Method,
    MspdrFilter,
    ProbeTracker,
    TrackedPose,
    TrackerOptions,
)
from algorithms.tracking.ukf import QuadrupletFilter, UkfOptions

__all__ = [
    "EndPrior",
    "GraphOptions",
    "LarlusOptions",
    "Method",
    "MotionSixthDof",
    "MspdrFilter",
    "MspdrGraphFilter",
    "MspdrOptions",
    "ProbeTracker",
    "QuadrupletFilter",
    "ShaftLines",
    "ShaftOptions",
    "SixDofEstimate",
    "TrackedPose",
    "TrackerOptions",
    "TrajectoryPlane",
    "TransducerSide",
    "UkfOptions",
    "covariance_norm_mm_deg",
    "depth_tilt",
    "fit_shaft_lines",
    "fit_trajectory_plane",
    "larlus_pose",
    "plane_normal_from_shaft",
    "rotation_from_axis_normal",
]
