# Per-frame 6-DoF tracking (thesis Algorithms 3 and 4): LUP 5-DoF -> sixth DoF from the shaft
# (LUP*) when it is visible, else from the trajectory plane (MSPDR) -> quadruplet UKFs -> gate the
# overlay on norm(Sigma) < tau (Sigma in mm^2 / deg^2, see frames.covariance_norm_mm_deg).
# Without a shaft the head's two ends look alike (ends.py): the previous frame's articulation
# says which is the tip, and a depth prior does where no previous frame does.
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
from algorithms.tracking.ends import EndPrior, depth_tilt, tilt_is_decisive
from algorithms.tracking.frames import covariance_norm_mm_deg, pose_matrix
from algorithms.tracking.isam2 import GraphOptions, MspdrGraphFilter
from algorithms.tracking.larlus import LarlusOptions, larlus_pose
from algorithms.tracking.mspdr import MotionSixthDof, MspdrOptions
from algorithms.tracking.shaft import ShaftOptions, fit_shaft_lines
from algorithms.tracking.ukf import QuadrupletFilter, UkfOptions

__all__ = ["EndPrior", "Method", "MspdrFilter", "ProbeTracker", "TrackedPose",
           "TrackerOptions", "mask_centroid"]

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
        end_prior: EndPrior (or its value) that picks the tip end when neither a shaft mask
            nor a recent frame does (the head alone is symmetric, see ends.py).
        end_min_tilt_deg, end_tilt_sds: the prior settles the end only when the axis' depth
            tilt clears both this angle and this many sds of LUP's in-plane rotation; until
            then the previous frames carry the end and a decisive later frame may flip it.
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
    end_prior: EndPrior = EndPrior.AWAY_FROM_CAMERA
    end_min_tilt_deg: float = 10.0
    end_tilt_sds: float = 3.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mspdr_filter", MspdrFilter(self.mspdr_filter))
        object.__setattr__(self, "end_prior", EndPrior(self.end_prior))
        if not (self.radius > 0 and self.tau > 0):
            raise ValueError("radius and tau must be positive")
        if not (0 <= self.end_min_tilt_deg < 90 and self.end_tilt_sds >= 0):
            raise ValueError("end_min_tilt_deg must be in [0, 90) and end_tilt_sds >= 0")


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
        # Whether the tip end of the current track is settled (by the shaft or a decisive
        # depth prior); an unsettled end may still be flipped once by the prior.
        self._end_settled = False

    def reset(self) -> None:
        """Forget filters and the MSPDR window (e.g. after the laparoscope moved)."""
        self.filter.reset()
        self.motion.reset()
        self.graph.reset()
        self._last6 = None
        self._last_tip = None
        self._end_settled = False

    def _lup(self, mask_head: NDArray, hint: FloatArray | None) -> LupResult:
        o = self.options
        return estimate_pose(mask_head, self.K, self.dist, o.radius, self.rng, o.lup,
                             back_hint_px=hint)

    def _end_from_prior(self, mask_head: NDArray, lup: LupResult, first: bool) -> LupResult:
        """Apply the depth prior to a shaft-less LUP result of a track whose end is unsettled.

        On the first frame of a track the prior's sign decides; later, only a decisive tilt
        overrules the end carried by the previous frames (so the axis does not jump by pi
        while the tilt is near zero). A flip re-runs LUP with the back hint on the current tip,
        which fits the other cap; the frames before it used the other end, so the MSPDR window
        and the filters restart.
        """
        o = self.options
        tilt = depth_tilt(lup.tip, lup.axis, o.larlus.head_length)
        decisive = tilt_is_decisive(tilt, lup.cov, o.end_min_tilt_deg, o.end_tilt_sds)
        if tilt >= 0 or not (first or decisive):
            self._end_settled = decisive and tilt >= 0
            return lup
        flipped = self._lup(mask_head, project_points(lup.tip[None], self.K, self.dist)[0])
        if not flipped.ok or depth_tilt(flipped.tip, flipped.axis, o.larlus.head_length) <= 0:
            return lup  # the other cap cannot be fitted (e.g. out of view): keep, unsettled
        if not first:
            self.filter.reset()
            self.motion.reset()
            self.graph.reset()
            self._last6 = None
        self._end_settled = decisive
        return flipped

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
        hint = shaft_hint = _centroid(mask_shaft)
        recent = self._last_tip is not None and timestamp - self._last_tip[0] <= o.ukf.max_gap_s
        if not recent:
            self._end_settled = False
        if hint is None and recent:
            # No shaft to say which end is the tip: the previous frame's articulation does.
            assert self._last_tip is not None
            _, tip0, h0 = self._last_tip
            hint = project_points((tip0 - o.larlus.head_length * h0)[None], self.K, self.dist)[0]
        lup = self._lup(mask_head, hint)
        if lup.ok and shaft_hint is not None:
            self._end_settled = True
        elif lup.ok and not self._end_settled and o.end_prior is EndPrior.AWAY_FROM_CAMERA:
            lup = self._end_from_prior(mask_head, lup, first=not recent)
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
