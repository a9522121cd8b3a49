"""Image -> pose: LUP on a segmentation, from its refined head outline when there is one.

The consistency guard: a candidate pose (LUP on the refined outline, then on
the head mask) is kept only if (1) LUP's own covariance puts the tip's distance along its
viewing ray within `max_depth_sd_ratio` of that distance (a wrong outline that fakes a cap
or a line gives an ill-conditioned fit: 14-25 mm sd, 270-370 mm off on training frames),
and (2) where the first pass's head mask gives a LUP pose, their distances agree within
`max_first_pass_depth_ratio` (a consistently widened or narrowed outline is a fine cylinder
to LUP, only an independent estimate sees it). The axis is not compared: the first pass's
axis is off by up to 40 deg on good frames. Thresholds: docs/segmentation.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from algorithms.lup import LupOptions, LupResult, estimate_pose, estimate_pose_from_contour
from algorithms.segmentation.model import ProbeMasks

__all__ = ["GuardOptions", "HeadPose", "PoseSource", "depth_sd_ratio", "head_pose",
           "shaft_hint"]


class PoseSource(Enum):
    """Where a `HeadPose` came from."""

    OUTLINE = "outline"  # LUP on the refinement pass's sub-pixel outline
    MASK = "mask"  # LUP on the head mask (the outline filled inside the crop)
    NONE = "none"  # no candidate gave an acceptable pose


@dataclass(frozen=True, slots=True)
class GuardOptions:
    """Consistency guard of `head_pose` (chosen on training-patient frames).

    Attributes:
        max_depth_sd_ratio: largest sd of the tip's distance along its viewing ray (from
            LUP's covariance) relative to that distance; inf disables the check.
        max_first_pass_depth_ratio: largest |d - d1| / d1 between the tip distance d of a
            candidate and d1 of LUP on the first pass's head mask; inf disables the check
            (and the extra LUP run).
    """

    max_depth_sd_ratio: float = 0.008
    max_first_pass_depth_ratio: float = 0.25

    def __post_init__(self) -> None:
        if not (self.max_depth_sd_ratio > 0 and self.max_first_pass_depth_ratio > 0):
            raise ValueError("guard thresholds must be positive")


@dataclass(frozen=True, slots=True)
class HeadPose:
    """5-DoF head pose of a segmentation, with where it came from and what was rejected.

    Attributes:
        source: the candidate used (`PoseSource.NONE`: no pose).
        reason: '' when ok; else why not: 'depth_uncertain', 'disagrees_with_first_pass'
            (the guard rejected the last candidate) or LUP's failure reason.
        lup: the LupResult used (None when no pose): labels, contour, RANSAC pose etc.
        rejected: (source, why) of each candidate tried and not used, in order; why is a
            guard reason above or LUP's failure reason.
        depth_sd_ratio: of the pose used (NaN when none).
        first_pass_depth_ratio: (d - d1) / d1 of the pose used against LUP on the first pass's
            mask (NaN when either is missing).
        outline: LUP's result on the outline, kept even when rejected (None: no outline).
    """

    source: PoseSource
    reason: str
    lup: LupResult | None = None
    rejected: tuple[tuple[PoseSource, str], ...] = ()
    depth_sd_ratio: float = float("nan")
    first_pass_depth_ratio: float = float("nan")
    outline: LupResult | None = None

    def __post_init__(self) -> None:
        if (self.source is PoseSource.NONE) != (self.lup is None):
            raise ValueError("lup must be given exactly when source is not NONE")
        if (self.reason == "") != (self.lup is not None):
            raise ValueError("reason must be '' exactly when a pose is given")

    @property
    def ok(self) -> bool:
        """Whether a pose is given."""
        return self.lup is not None

    @property
    def tip(self) -> np.ndarray:
        """(3,) hemisphere centre, cam frame, metres (NaN when no pose)."""
        return self.lup.tip if self.lup is not None else np.full(3, np.nan)

    @property
    def axis(self) -> np.ndarray:
        """(3,) unit head axis, articulation -> tip, cam frame (NaN when no pose)."""
        return self.lup.axis if self.lup is not None else np.full(3, np.nan)

    @property
    def cov(self) -> np.ndarray:
        """(5, 5) LUP covariance of the pose used (see `LupResult.cov`)."""
        return self.lup.cov if self.lup is not None else np.full((5, 5), np.nan)

    @property
    def rms_px(self) -> float:
        """RMS silhouette residual of the pose used, pixels (NaN when no pose)."""
        return self.lup.rms_px if self.lup is not None else float("nan")


def shaft_hint(shaft: np.ndarray, min_px: int = 20) -> np.ndarray | None:
    """(2,) centroid (u, v) of a shaft mask, LUP's articulation-side hint; None if smaller
    than `min_px` pixels."""
    ys, xs = np.nonzero(shaft)
    return np.array([xs.mean(), ys.mean()]) if len(xs) >= min_px else None


def depth_sd_ratio(r: LupResult) -> float:
    """sd of the tip's distance along its viewing ray (LUP covariance) over that distance;
    NaN when `r` has no pose or no finite covariance."""
    if not r.ok:
        return float("nan")
    d = float(np.linalg.norm(r.tip))
    ray = r.tip / d
    var = float(ray @ r.cov[:3, :3] @ ray)
    return float(np.sqrt(var)) / d if np.isfinite(var) and var >= 0 else float("nan")


def head_pose(masks: ProbeMasks, K: np.ndarray, dist: np.ndarray | None = None,
              radius: float = 0.005, rng: np.random.Generator | None = None,
              options: LupOptions | None = None, guard: GuardOptions | None = None
              ) -> HeadPose:
    """LUP 5-DoF head pose of a segmentation (cam frame, metres), consistency-checked.

    Candidates in order: LUP on `masks.head_contour` (the refinement pass's sub-pixel
    outline), then on the head mask; the shaft's centroid is the back hint. The first one
    LUP gives a pose on and the guard accepts is used (see the module comment). A candidate
    the guard rejects for disagreeing with the first pass ends the search: the mask is mostly
    that outline filled. A candidate without a finite covariance is not depth-checked.

    Args:
        masks: `Segmenter.segment` output for a distorted image. The first pass's head mask
            rides on `masks.head_contour.first_pass_head` (a `RefinedHeadContour`).
        K: (3, 3) intrinsics. dist: OpenCV distortion or None.
        radius: head radius, metres.
        rng: RANSAC generator (each LUP call gets a child when given).
        options: LupOptions.
        guard: GuardOptions; the defaults when None.

    Returns:
        HeadPose: `ok`, `tip`, `axis` as a LupResult's, plus `source`, `reason`, `rejected`.
    """
    g = guard or GuardOptions()
    hint = shaft_hint(masks.shaft)
    c = masks.head_contour
    rngs = rng.spawn(3) if rng is not None else [None, None, None]
    first_head = getattr(c, "first_pass_head", None)
    first: list[LupResult | None] = []  # LUP on the first pass's mask, run once when needed

    def first_pass_distance() -> float:
        if not first:
            first.append(estimate_pose(first_head, K, dist, radius, rng=rngs[2],
                                       options=options, back_hint_px=hint)
                         if first_head is not None and np.isfinite(
                             g.max_first_pass_depth_ratio) else None)
        r1 = first[0]
        return float(np.linalg.norm(r1.tip)) if r1 is not None and r1.ok else float("nan")

    rejected: list[tuple[PoseSource, str]] = []
    outline = None
    last_reason = "empty_mask"
    for source in (PoseSource.OUTLINE, PoseSource.MASK):
        if source is PoseSource.OUTLINE:
            if c is None:
                continue
            r = outline = estimate_pose_from_contour(
                c.points, K, dist, radius, rng=rngs[0], options=options,
                on_border=c.on_border, back_hint_px=hint)
        else:
            r = estimate_pose(masks.head, K, dist, radius, rng=rngs[1], options=options,
                              back_hint_px=hint)
        if not r.ok:
            rejected.append((source, r.reason))
            last_reason = r.reason
            continue
        sd = depth_sd_ratio(r)
        if sd > g.max_depth_sd_ratio:  # NaN (no covariance) passes
            rejected.append((source, "depth_uncertain"))
            last_reason = "depth_uncertain"
            continue
        d1 = first_pass_distance()
        agree = (float(np.linalg.norm(r.tip)) - d1) / d1
        if abs(agree) > g.max_first_pass_depth_ratio:
            rejected.append((source, "disagrees_with_first_pass"))
            last_reason = "disagrees_with_first_pass"
            break
        return HeadPose(source, "", r, tuple(rejected), sd, agree, outline)
    return HeadPose(PoseSource.NONE, last_reason, None, tuple(rejected), outline=outline)
