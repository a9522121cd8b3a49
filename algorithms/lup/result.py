"""Options, labels and result of LUP (thesis Algorithm 2)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from algorithms.lup.contour import ContourMode

__all__ = ["Label", "LupOptions", "LupResult"]

FloatArray = NDArray[np.float64]


class Label(StrEnum):
    """Class of a contour point; members compare equal to their strings."""

    LINE_PLUS = "line+"
    LINE_MINUS = "line-"
    CAP = "cap"
    BACK = "back"
    OUTLIER = "outlier"


@dataclass(frozen=True, slots=True)
class LupOptions:
    """Settings of LUP. Thresholds are in pixels of the undistorted image.

    Attributes:
        contour_mode: contour point placement (EDGE_CORRECTED de-biases binary masks).
        contour_step: keep every n-th border point of the mask.
        max_contour_points: most contour points kept (raises the step on large masks).
        min_mask_area_px: smallest blob accepted as a probe head.
        min_blob_area_px: blobs smaller than this are ignored as specks.
        line_threshold_px: RANSAC inlier distance of the cylinder silhouette lines.
        cap_threshold_px: RANSAC inlier distance of the hemisphere silhouette (angular distance
            times the focal length).
        outside_tolerance_px: points farther than this outside either line are dropped before
            the hemisphere stage (Algorithm 2 line 8).
        min_line_inliers: fewest points per silhouette line.
        min_line_length_px: shortest extent of each line's inliers (shorter: end-on view).
        min_line_separation_px: smallest mean distance between the two lines.
        min_line_to_width: shortest line extent relative to the distance between the lines
            (shorter: end-on view).
        max_line_angle_deg: largest image angle between the two lines.
        min_cap_inliers: fewest hemisphere inliers.
        min_cap_coverage: smallest span of the cap inliers across the strip, relative to the
            distance between the lines' tangency points (smaller: cap outside the image).
        reclassify_rounds: rounds of splitting line and cap points at the tangency points and
            refitting (0: the thesis' classification by consensus sets only).
        ransac_confidence: adaptive-stop confidence of every RANSAC stage.
        max_ransac_iterations: most minimal samples per RANSAC stage.
        refine: run the nonlinear full-silhouette refinement after the thesis pipeline.
        refine_iterations: most Gauss-Newton iterations of the refinement.
        huber_px: Huber scale of the refinement's robust loss.
        seed: seed of the RANSAC generator when no `rng` is passed.
    """

    contour_mode: ContourMode = ContourMode.EDGE_CORRECTED
    contour_step: int = 2
    max_contour_points: int = 600
    min_mask_area_px: float = 150.0
    min_blob_area_px: float = 30.0
    line_threshold_px: float = 1.5
    cap_threshold_px: float = 1.5
    outside_tolerance_px: float = 2.0
    min_line_inliers: int = 8
    min_line_length_px: float = 15.0
    min_line_separation_px: float = 4.0
    min_line_to_width: float = 0.5
    max_line_angle_deg: float = 45.0
    min_cap_inliers: int = 5
    min_cap_coverage: float = 0.5
    reclassify_rounds: int = 1
    ransac_confidence: float = 0.999
    max_ransac_iterations: int = 1000
    refine: bool = True
    refine_iterations: int = 6
    huber_px: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        positive = ("line_threshold_px", "cap_threshold_px", "min_line_length_px", "huber_px")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        if self.contour_step < 1 or self.min_line_inliers < 2 or self.min_cap_inliers < 2:
            raise ValueError("contour_step >= 1, min_line_inliers >= 2, min_cap_inliers >= 2")
        if not 0.0 < self.ransac_confidence < 1.0:
            raise ValueError("ransac_confidence must be in (0, 1)")


def _nan3() -> FloatArray:
    return np.full(3, np.nan)


@dataclass(frozen=True, slots=True)
class LupResult:
    """5-DoF probe-head pose from one image.

    Attributes:
        ok: whether a pose is given.
        reason: '' when ok, else the failure case. Input: 'bad_intrinsics',
            'bad_distortion', 'bad_radius', 'bad_points', 'bad_hint', 'too_few_points',
            'bad_mask_shape'. Mask: 'empty_mask', 'mask_too_small', 'several_blobs'. Geometry:
            'no_cylinder_lines', 'end_on_view', 'lines_coincide', 'lines_inconsistent',
            'lines_not_a_cylinder', 'cap_not_visible', 'refinement_diverged'.
        tip: (3,) hemisphere centre in the cam frame, metres (NaN if not ok).
        axis: (3,) unit head axis, from the articulation towards the tip, cam frame.
        cov: (5, 5) covariance of [tip_x, tip_y, tip_z (m, cam frame), w_m, w_v (rad)], where
            w_m, w_v rotate the axis h about m = unit(tip x h) (in-plane) and v = h x m
            (out-of-plane), the frame of thesis Sec. 2.4.1; NaN if not ok.
        labels: (N,) str, per contour point: 'line+', 'line-', 'cap', 'back', 'outlier'.
            'line+' is the line whose outward plane normal m has m . (axis x tip) > 0.
        contour: (N, 2) the contour points used, undistorted pixels.
        tip_ransac: (3,) tip of the thesis pipeline before refinement (equals tip if refine off).
        axis_ransac: (3,) axis of the thesis pipeline before refinement.
        m_plus, m_minus: (3,) outward interpretation-plane normals of the final pose's lines.
        rms_px: RMS silhouette residual of the classified points at the final pose, pixels.
    """

    ok: bool
    reason: str
    tip: FloatArray = field(default_factory=_nan3)
    axis: FloatArray = field(default_factory=_nan3)
    cov: FloatArray = field(default_factory=lambda: np.full((5, 5), np.nan))
    labels: NDArray[np.str_] = field(default_factory=lambda: np.zeros(0, dtype="<U7"))
    contour: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    tip_ransac: FloatArray = field(default_factory=_nan3)
    axis_ransac: FloatArray = field(default_factory=_nan3)
    m_plus: FloatArray = field(default_factory=_nan3)
    m_minus: FloatArray = field(default_factory=_nan3)
    rms_px: float = float("nan")

    def __post_init__(self) -> None:
        for name in ("tip", "axis", "tip_ransac", "axis_ransac", "m_plus", "m_minus"):
            if getattr(self, name).shape != (3,):
                raise ValueError(f"{name} must have shape (3,)")
        if self.cov.shape != (5, 5):
            raise ValueError("cov must have shape (5, 5)")
        if self.contour.ndim != 2 or self.contour.shape[1] != 2:
            raise ValueError("contour must have shape (N, 2)")
        if self.labels.shape != (self.contour.shape[0],):
            raise ValueError("labels must have shape (N,) matching contour")
        if self.ok != (self.reason == ""):
            raise ValueError("reason must be '' exactly when ok")

    @property
    def silhouette_points(self) -> FloatArray:
        """(M, 2) the contour points on the head's silhouette: the lines' and the cap's
        (not the back's, nor the outliers)."""
        return self.contour[np.isin(self.labels, [Label.LINE_PLUS, Label.LINE_MINUS,
                                                  Label.CAP])]
