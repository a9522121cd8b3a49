"""LUP with the back of a silhouette line hidden by an occluder (tissue the probe presses on)."""

from __future__ import annotations

import numpy as np
import pytest
from lup_cases import K_HALF, LENGTH, RADIUS, H, W, pose_from_params

from algorithms.lup import LupOptions, estimate_pose
from algorithms.lup.occlusion import trim_occluded_back
from algorithms.spherocylinder import project_points, silhouette_contour, silhouette_mask

NO_TRIM = LupOptions(occlusion_tolerance_px=0.0)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)))


def _occluded_mask(tip: np.ndarray, axis: np.ndarray, frac: float, depth_px: float) -> np.ndarray:
    """Head mask with a straight occluder edge that leaves line- at `frac` of its length from
    the cap and meets its back end `depth_px` inside: everything outside that edge and behind
    its start is hidden (the back cap's m- side with it)."""
    mask = silhouette_mask(tip, axis, RADIUS, LENGTH, K_HALF, None, (W, H))
    s = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF)
    front, back = s.line_minus[0], s.line_minus[-1]  # line- runs from the cap to the back
    along = (back - front) / np.linalg.norm(back - front)
    inward = np.array([-along[1], along[0]])
    if inward @ (s.line_plus.mean(0) - s.line_minus.mean(0)) < 0:
        inward = -inward
    a = front + frac * (back - front)
    b = back + depth_px * inward
    edge = (b - a) / np.linalg.norm(b - a)
    out = np.array([-edge[1], edge[0]])
    if out @ inward > 0:
        out = -out
    X = np.stack(np.meshgrid(np.arange(W), np.arange(H)), axis=-1).astype(np.float64)
    hidden = ((X - a) @ out > 0) & ((X - a) @ along > -1.0)
    return mask & ~hidden


@pytest.mark.parametrize(("el_deg", "az", "frac", "depth_px"), [
    (-20.0, 0.3, 0.4, 5.0), (0.0, 2.0, 0.4, 5.0), (20.0, -1.2, 0.6, 4.0), (40.0, 0.3, 0.6, 4.0),
])
def test_occluded_back_of_a_line_does_not_tilt_the_axis(el_deg, az, frac, depth_px):
    tip, axis = pose_from_params(480.0, 270.0, 0.12, az, np.deg2rad(el_deg))
    mask = _occluded_mask(tip, axis, frac, depth_px)
    hint = project_points((tip - 1.3 * LENGTH * axis)[None], K_HALF)[0]
    res = estimate_pose(mask, K_HALF, None, RADIUS, back_hint_px=hint)
    assert res.ok, res.reason
    assert _angle_deg(res.axis, axis) < 2.0
    assert np.linalg.norm(res.tip - tip) < 0.5e-3
    # The occlusion edge fitted as part of the line tilts the axis out of the image plane.
    old = estimate_pose(mask, K_HALF, None, RADIUS, back_hint_px=hint, options=NO_TRIM)
    assert old.ok and _angle_deg(old.axis, axis) > 8.0


def _side(bend_deg: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Points of a side along +u (the cap at large u): 40 px straight from the cap, then 60 px
    turned by `bend_deg` (positive: inwards, towards +v), with 0.3 px edge noise."""
    rng = np.random.default_rng(seed)
    s = np.arange(0.0, 100.0, 2.0)
    t = np.where(s < 40.0, 0.0, (s - 40.0) * np.tan(np.deg2rad(bend_deg)))
    P = np.c_[200.0 - s, 100.0 + t] + rng.uniform(-0.3, 0.3, size=(s.size, 2))
    return P, s


LINE = np.array([0.0, -1.0, 100.0])  # v = 100, outward towards -v (the head lies at v > 100)
AHEAD = np.array([1.0, 0.0])


@pytest.mark.parametrize("seed", range(5))
def test_straight_side_is_kept(seed):
    P, _ = _side(0.0, seed)
    side = np.ones(len(P), bool)
    assert trim_occluded_back(P, side, LINE, AHEAD, 1.0, 8).all()


@pytest.mark.parametrize("seed", range(5))
def test_side_bending_inwards_is_cut_at_the_bend(seed):
    P, s = _side(6.0, seed)
    kept = trim_occluded_back(P, np.ones(len(P), bool), LINE, AHEAD, 1.0, 8)
    # The cap-side run up to the bend stays, with the first points past it that are still
    # within the noise of the line (under 1 px at 50 px).
    assert kept[s < 36.0].all() and not kept[s > 50.0].any()


@pytest.mark.parametrize("seed", range(5))
def test_side_bending_outwards_is_kept(seed):
    # An occluder only removes mask: a contour that leaves the line outwards is not occlusion.
    P, _ = _side(-6.0, seed)
    assert trim_occluded_back(P, np.ones(len(P), bool), LINE, AHEAD, 1.0, 8).all()


def test_only_the_side_points_are_considered():
    P, _ = _side(6.0, 0)
    side = np.zeros(len(P), bool)
    side[:30] = True
    kept = trim_occluded_back(P, side, LINE, AHEAD, 1.0, 8)
    assert not kept[30:].any() and kept.sum() < 30


def test_negative_tolerance_is_rejected():
    with pytest.raises(ValueError, match="occlusion_tolerance_px"):
        LupOptions(occlusion_tolerance_px=-1.0)
