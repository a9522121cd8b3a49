# Which end of the head is the tip when no shaft is seen. The twin's head is a full capsule
# (twin/mjcf.py: a capsule from the articulation A = tip - L h to the tip), so without the shaft
# its mask is symmetric: (tip, h) and (tip - L h, -h) have the same silhouette, and LUP cannot
# tell the ends apart. The tracker carries the choice from frame to frame (the previous
# articulation is LUP's back hint) and makes it, where nothing carries it, by a depth prior:
# the tip is the end farther from the camera, i.e. the signed tilt
#   asin(h . unit(c)),  c = tip - (L / 2) h  (the head's centre, the same for both ends)
# is positive. The tilt changes sign with the end, so the prior picks exactly one of the two.
"""Choice of the head's tip end without a shaft: the depth prior of the tracker."""

from __future__ import annotations

import math
from enum import Enum

import numpy as np
from numpy.typing import NDArray

__all__ = ["EndPrior", "depth_tilt", "tilt_is_decisive"]

FloatArray = NDArray[np.float64]


class EndPrior(Enum):
    """How the tracker picks the tip end when neither the shaft nor the previous frames do."""

    AWAY_FROM_CAMERA = "away_from_camera"  # the tip is the end farther from the camera
    NONE = "none"  # LUP's rule without a hint: the cap with the larger consensus set


def depth_tilt(tip: FloatArray, axis: FloatArray, head_length: float) -> float:
    """Signed angle (rad) of the head axis out of the plane normal to the line of sight through
    the head's centre: > 0 when the tip is farther from the camera than the articulation.

    Args:
        tip: (3,) tip centre, m, cam frame. axis: (3,) unit axis (articulation -> tip).
        head_length: articulation-to-tip distance L, m.
    """
    h = [float(v) for v in axis]
    c = [float(t) - 0.5 * head_length * hv for t, hv in zip(tip, h, strict=True)]
    c0, c1, c2 = c
    nc = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    if not nc > 0:
        return 0.0
    return math.asin(max(-1.0, min(1.0, (h[0] * c0 + h[1] * c1 + h[2] * c2) / nc)))


def tilt_is_decisive(tilt: float, cov5: FloatArray | None, min_tilt_deg: float,
                     num_sds: float) -> bool:
    """Whether |tilt| (rad) clears both `min_tilt_deg` and `num_sds` sds of LUP's in-plane
    rotation w_m (cov5 (5, 5) of [tip, w_m, w_v], the tilt's own direction), so that the depth
    prior's verdict does not hang on LUP's weakest direction."""
    sd = 0.0
    if cov5 is not None:
        v = float(np.asarray(cov5)[3, 3])
        sd = math.sqrt(v) if math.isfinite(v) and v > 0 else (0.0 if math.isfinite(v)
                                                               else math.inf)
    return abs(tilt) >= max(math.radians(min_tilt_deg), num_sds * sd)
