# Per-frame 6-DoF tracking (thesis Algorithms 3 and 4): LUP 5-DoF -> sixth DoF from the shaft
# (LUP*) when it is visible, else from the trajectory plane (MSPDR) -> quadruplet UKFs -> gate the
# overlay on norm(Sigma) < tau (Sigma in mm^2 / deg^2, see frames.covariance_norm_mm_deg).
"""`ProbeTracker`: one `update(mask_head, mask_shaft, timestamp)` call per laparoscope frame."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import cv2
import numpy as np
from numpy.typing import NDArray

from algorithms.lup import LupOptions, LupResult, estimate_pose
from algorithms.spherocylinder import project_points
from algorithms.tracking.frames import covariance_norm_mm_deg, pose_matrix
from algorithms.tracking.isam2 import GraphOptions, MspdrGraphFilter
from algorithms.tracking.larlus import LarlusOptions, larlus_pose
from algorithms.tracking.mspdr import MotionSixthDof, MspdrOptions
from algorithms.tracking.shaft import ShaftOptions, fit_shaft_lines
from algorithms.tracking.ukf import QuadrupletFilter, UkfOptions

__all__ = ["Method", "MspdrFilter", "ProbeTracker", "TrackedPose", "TrackerOptions",
           "mask_centroid"]

FloatArray = NDArray[np.float64]

SHAFT_HINT = "shaft not visible: bring the shaft into view"


class Method(Enum):
    """Which estimate a TrackedPose holds."""

    NONE = "none"      # no pose (head not found)
    LUP = "lup"        # 5 DoF only: the self-rotation is unknown
    LARLUS = "larlus"  # sixth DoF from the shaft (LUP*), filtered
    MSPDR = "mspdr"    # sixth DoF from the trajectory plane, filtered


class MspdrFilter(Enum):
    """How MSPDR poses are filtered (thesis 4.3.2)."""

    UKF = "ukf"      # the quadruplet UKFs, as LARLUS
    ISAM2 = "isam2"  # the factor graph of Eq. 4.1-4.7 over W poses, by iSAM2 (gtsam)


@dataclass(frozen=True, slots=True)
class TrackerOptions:
    """Settings of the tracker.

    Attributes:
        radius: probe radius, m. lup: LupOptions. shaft: ShaftOptions. larlus: LarlusOptions
        (its head_length is the articulation-to-tip distance). mspdr: MspdrOptions.
        ukf: UkfOptions. filter: filter the 6-DoF poses (False: raw per-frame estimates).
        mspdr_filter: MspdrFilter (or its value, 'ukf' | 'isam2') for MSPDR frames.
        graph: GraphOptions of the iSAM2 factor graph.
        use_mspdr: fall back to MSPDR when the shaft is not usable.
        tau: overlay gate, spectral norm of the pose covariance in mm^2 / deg^2.
    """

    radius: float = 0.005
    lup: LupOptions = field(default_factory=LupOptions)
    shaft: ShaftOptions = field(default_factory=ShaftOptions)
    larlus: LarlusOptions = field(default_factory=LarlusOptions)
    mspdr: MspdrOptions = field(default_factory=MspdrOptions)
    ukf: UkfOptions = field(default_factory=UkfOptions)
    filter: bool = True
    use_mspdr: bool = True
    tau: float = 9.0
    mspdr_filter: MspdrFilter = MspdrFilter.UKF
    graph: GraphOptions = field(default_factory=GraphOptions)

    def __post_init__(self) -> None:
        object.__setattr__(self, "mspdr_filter", MspdrFilter(self.mspdr_filter))
        if not (self.radius > 0 and self.tau > 0):
            raise ValueError("radius and tau must be positive")


@dataclass(frozen=True, slots=True)
class TrackedPose:
    """Result of one frame.

    Attributes:
        T_cam_head: (4, 4) head pose, or None when the head was not found. For a 5-DoF result
            (num_dof 5) the self-rotation is the last 6-DoF one carried over (or arbitrary).
        cov: (6, 6) covariance of [tip (m, cam frame), w_m, w_v, w_h (rad)]; w_h is inf for
            5 DoF; NaN without a pose.
        num_dof: 0, 5 or 6. method: Method. overlay_visible: norm gate passed (6 DoF only).
        cov_norm: the gated norm (mm^2 / deg^2). reason: '' for a 6-DoF pose, else what failed
            and what to do. timestamp: s. lup: the frame's LupResult.
    """

    T_cam_head: FloatArray | None
    cov: FloatArray
    num_dof: int
    method: Method
    overlay_visible: bool
    cov_norm: float
    reason: str
    timestamp: float
    lup: LupResult | None = None

    def __post_init__(self) -> None:
        if self.T_cam_head is not None and self.T_cam_head.shape != (4, 4):
            raise ValueError("T_cam_head must be (4, 4)")
        if self.cov.shape != (6, 6):
            raise ValueError("cov must be (6, 6)")
        if self.num_dof not in (0, 5, 6):
            raise ValueError("num_dof must be 0, 5 or 6")


def mask_centroid(mask: NDArray | None, step: int = 4) -> FloatArray | None:
    """(u, v) centroid (px) of a mask's nonzero pixels, from every `step`-th row and column.

    It is only a hint (which end of the head is the back), so a subsampled mask does: ~50x
    cheaper than averaging np.nonzero's indices of a 960x540 mask. Masks that vanish when
    subsampled are taken in full. None for an empty or missing mask.
    """
    if mask is None:
        return None
    m = np.asarray(mask)
    for k in (step, 1):
        sub = m[::k, ::k]
        sub = sub.view(np.uint8) if sub.dtype == np.bool_ else (sub != 0).view(np.uint8)
        mo = cv2.moments(np.ascontiguousarray(sub), binaryImage=True)
        if mo["m00"] > 0:
            return k * np.array([mo["m10"] / mo["m00"], mo["m01"] / mo["m00"]])
    return None


_centroid = mask_centroid


class ProbeTracker:
    """LARLUS when the shaft is visible and bent away from the head, MSPDR otherwise."""

    def __init__(self, K: FloatArray, dist: FloatArray | None = None,
                 options: TrackerOptions | None = None,
                 rng: np.random.Generator | None = None) -> None:
        """Args: K: (3, 3) intrinsics; dist: OpenCV distortion or None; options:
        TrackerOptions; rng: generator for every RANSAC stage (default seeded with 0)."""
        self.K = np.asarray(K, np.float64)
        if self.K.shape != (3, 3):
            raise ValueError("K must be (3, 3)")
        self.dist = None if dist is None else np.asarray(dist, np.float64)
        self.options = options or TrackerOptions()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.filter = QuadrupletFilter(self.options.ukf)
        self.motion = MotionSixthDof(self.options.mspdr, self.rng)
        self.graph = MspdrGraphFilter(self.options.graph)
        self._last6: tuple[float, FloatArray] | None = None
        self._last_tip: tuple[float, FloatArray, FloatArray] | None = None

    def reset(self) -> None:
        """Forget filters and the MSPDR window (e.g. after the laparoscope moved)."""
        self.filter.reset()
        self.motion.reset()
        self.graph.reset()
        self._last6 = None
        self._last_tip = None

    def _prev_normal(self, timestamp: float) -> FloatArray | None:
        if self._last6 is None or timestamp - self._last6[0] > self.options.ukf.max_gap_s:
            return None
        return self._last6[1][:, 1]

    def _five_dof(self, lup: LupResult, timestamp: float, reason: str) -> TrackedPose:
        h = lup.axis
        if self._last6 is not None:
            # Carry the last self-rotation over: the x axis transported to the new axis.
            x = self._last6[1][:, 0]
            x = x - (x @ h) * h
        else:
            x = np.cross(h, [0.0, 0.0, 1.0]) if abs(h[2]) < 0.9 else np.cross(h, [1.0, 0, 0])
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(h, x), h])
        cov = np.zeros((6, 6))
        cov[:5, :5] = lup.cov
        cov[5, 5] = math.inf
        self.filter.predict(timestamp)
        return TrackedPose(pose_matrix(R, lup.tip), cov, 5, Method.LUP, False, math.inf,
                           reason, timestamp, lup)

    def update(self, mask_head: NDArray, mask_shaft: NDArray | None,
               timestamp: float) -> TrackedPose:
        """Track one frame.

        Args:
            mask_head: (H, W) probe-head mask (bool, uint8 or float) of the distorted image.
            mask_shaft: (H, W) shaft mask or None (hidden shaft).
            timestamp: frame time, s, increasing.

        Returns:
            TrackedPose; never raises for a bad frame (the reason says what failed).
        """
        o = self.options
        hint = _centroid(mask_shaft)
        if hint is None and self._last_tip is not None and (
                timestamp - self._last_tip[0] <= o.ukf.max_gap_s):
            # No shaft to say which end is the tip: the previous frame's articulation does.
            _, tip0, h0 = self._last_tip
            hint = project_points((tip0 - o.larlus.head_length * h0)[None], self.K, self.dist)[0]
        lup = estimate_pose(mask_head, self.K, self.dist, o.radius, self.rng, o.lup,
                            back_hint_px=hint)
        if not lup.ok:
            self.filter.predict(timestamp)
            return TrackedPose(None, np.full((6, 6), np.nan), 0, Method.NONE, False, math.inf,
                               f"head not found ({lup.reason})", timestamp, lup)
        self.motion.push(lup.tip)
        self._last_tip = (timestamp, lup.tip, lup.axis)
        shaft = fit_shaft_lines(mask_shaft, self.K, self.dist, self.rng, o.shaft,
                                occluder=mask_head)
        est = larlus_pose(lup, shaft, self.K, o.larlus, self._prev_normal(timestamp))
        method = Method.LARLUS
        if not est.ok:
            why = (f"shaft straight: bend lever l1 ({math.degrees(est.bend):.1f} deg)"
                   if est.reason == "shaft_straight" else f"{SHAFT_HINT} ({est.reason})")
            if not o.use_mspdr:
                return self._five_dof(lup, timestamp, why)
            est = self.motion.estimate(lup.tip, lup.axis, lup.cov)
            if not est.ok:
                n = self.motion.num_poses
                return self._five_dof(lup, timestamp,
                                      f"{why}; MSPDR: {est.reason} ({n}/{o.mspdr.window} poses)")
            method = Method.MSPDR
            prev = self._prev_normal(timestamp)
            if prev is not None and float(est.R[:, 1] @ prev) < 0:
                # The camera-side rule disagrees with the previous plane by more than 90 deg:
                # it decides, and the self-rotation filter restarts rather than slew through pi.
                self.filter.theta.initialised = False
        if o.filter and method is Method.MSPDR and o.mspdr_filter is MspdrFilter.ISAM2:
            assert self.motion.plane is not None
            est = self.graph.update(est, self.motion.plane, timestamp)
            # The UKFs did not see this frame: they restart when LARLUS takes over again.
            self.filter.reset()
        elif o.filter:
            if method is Method.LARLUS:
                self.graph.reset()
            est = self.filter.update(est, timestamp)
        T = pose_matrix(est.R, est.tip)
        self._last6 = (timestamp, est.R.copy())
        nrm = covariance_norm_mm_deg(est.cov)
        return TrackedPose(T, est.cov, 6, method, nrm < o.tau, nrm, "", timestamp, lup)
