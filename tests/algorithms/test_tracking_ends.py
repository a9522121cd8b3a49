"""Which end of the head is the tip when the shaft is hidden (tracking/ends.py, the tracker)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from algorithms.lup import estimate_pose
from algorithms.spherocylinder import silhouette_mask
from algorithms.tracking import EndPrior, Method, ProbeTracker, TrackerOptions, depth_tilt
from algorithms.tracking.frames import rotate_about
from algorithms.tracking.synthetic import look_at_head, probe_masks

# The regress suite's twin camera (480x270, with distortion) and probe (r = 5 mm, L = 30 mm).
K = np.array([[308.75, 0.0, 239.5], [0.0, 308.75, 134.5], [0.0, 0.0, 1.0]])
DIST = np.array([-0.08, 0.02, 0.0, 0.0, 0.0])
SIZE = (480, 270)
R, L = 0.005, 0.030
# Frame 0 of `sweep_shaft_hidden` (GT T_cam_head): the tip 41 deg deeper than the articulation.
TIP0 = np.array([0.0016, -0.0431, 0.1199])
H0 = np.array([0.6980, -0.4009, 0.5934])
N0 = np.array([-0.6807, -0.1142, 0.7236])


def _head_mask(T: np.ndarray) -> np.ndarray:
    return silhouette_mask(T[:3, 3], T[:3, 2], R, L, K, DIST, SIZE)


def _axis_err_deg(T_est: np.ndarray | None, T_gt: np.ndarray) -> float:
    assert T_est is not None
    return math.degrees(math.acos(float(np.clip(T_est[:3, 2] @ T_gt[:3, 2], -1.0, 1.0))))


def _flipped(T: np.ndarray) -> np.ndarray:
    """The other end as the tip: (tip - L h, -h)."""
    return look_at_head(T[:3, 3] - L * T[:3, 2], -T[:3, 2], T[:3, 1])


def test_the_head_alone_is_symmetric_so_one_mask_cannot_tell_the_ends() -> None:
    # The twin's head is a full capsule (both ends hemispheres): both ends give one mask.
    T = look_at_head(TIP0, H0, N0)
    assert np.array_equal(_head_mask(T), _head_mask(_flipped(T)))
    assert depth_tilt(TIP0, H0, L) == pytest.approx(
        -depth_tilt(TIP0 - L * H0, -H0, L), abs=1e-12)
    assert math.degrees(depth_tilt(TIP0, H0, L)) == pytest.approx(41.0, abs=2.0)


def test_lup_without_a_hint_takes_the_nearer_end_on_the_twin_pose() -> None:
    # The cause of the regress figures (169 deg): the nearer end's cap is larger in the image,
    # so it has the larger consensus set and wins without a hint.
    T = look_at_head(TIP0, H0, N0)
    res = estimate_pose(_head_mask(T), K, DIST, R, np.random.default_rng(0))
    assert res.ok, res.reason
    assert math.degrees(math.acos(float(np.clip(res.axis @ H0, -1.0, 1.0)))) > 150.0


@pytest.mark.parametrize("prior", [EndPrior.AWAY_FROM_CAMERA, EndPrior.NONE])
def test_first_shaftless_frame_takes_the_end_away_from_the_camera(prior: EndPrior) -> None:
    T = look_at_head(TIP0, H0, N0)
    tr = ProbeTracker(K, DIST, TrackerOptions(end_prior=prior), rng=np.random.default_rng(0))
    r = tr.update(_head_mask(T), None, 0.0)
    assert r.method is Method.LUP and r.num_dof == 5
    err = _axis_err_deg(r.T_cam_head, T)
    if prior is EndPrior.AWAY_FROM_CAMERA:
        assert err < 10.0
    else:  # LUP's own rule, the behaviour before the prior: the back end is taken
        assert err > 150.0


def _tilted_sequence(tilts_deg: np.ndarray) -> list[np.ndarray]:
    """Head poses whose axis tilts in depth about the line-of-sight normal m through the head's
    centre, which stays fixed: tilt > 0 puts the tip farther away."""
    centre = np.array([0.0, 0.0, 0.11])
    side = np.array([1.0, 0.0, 0.0])  # axis side-on at tilt 0, along +u
    m = np.cross(centre, side)
    m /= np.linalg.norm(m)
    out = []
    for a in np.radians(tilts_deg):
        h = rotate_about(side, m, -a)
        h /= np.linalg.norm(h)
        out.append(look_at_head(centre + 0.5 * L * h, h, m))
    return out


def test_axis_does_not_jump_while_the_tilt_crosses_zero_and_a_decisive_frame_settles() -> None:
    # Side-on with the tip 4 deg nearer the camera: the prior's sign alone takes the wrong end
    # (it cannot know better). While the tilt is small the previous frames keep that end (no
    # frame-to-frame jumps); the first decisive frame (tip 10+ deg deeper) flips it once, and
    # from then on the end stays put even where the tip comes nearer again.
    tilts = np.r_[np.linspace(-4.0, 25.0, 16), np.linspace(25.0, -20.0, 10)]
    poses = _tilted_sequence(tilts)
    assert [math.degrees(depth_tilt(T[:3, 3], T[:3, 2], L)) for T in poses] == pytest.approx(
        list(tilts), abs=1e-9)
    tr = ProbeTracker(K, DIST, rng=np.random.default_rng(1))
    axes, errs = [], []
    for i, T in enumerate(poses):
        r = tr.update(_head_mask(T), None, 0.04 * i)
        assert r.T_cam_head is not None, r.reason
        axes.append(r.T_cam_head[:3, 2])
        errs.append(_axis_err_deg(r.T_cam_head, T))
    jumps = [i for i in range(1, len(axes)) if float(axes[i] @ axes[i - 1]) < 0]
    assert len(jumps) == 1, (jumps, np.round(errs, 1))
    assert tilts[jumps[0]] >= 10.0 and errs[0] > 150.0
    assert max(errs[jumps[0]:]) < 15.0, np.round(errs, 1)


def test_the_shaft_settles_the_end_and_the_prior_does_not_overrule_it() -> None:
    # The tip 30 deg nearer the camera than the articulation (against the prior), shaft in
    # view for the first frames, then hidden: the shaft's end is kept.
    poses = _tilted_sequence(np.full(8, -30.0))
    tr = ProbeTracker(K, DIST, rng=np.random.default_rng(2))
    errs = []
    for i, T in enumerate(poses):
        head, shaft = probe_masks(T, -0.5, K, DIST, SIZE)
        r = tr.update(head, shaft if i < 3 else None, 0.04 * i)
        errs.append(_axis_err_deg(r.T_cam_head, T))
    assert max(errs) < 10.0, np.round(errs, 1)


def test_a_gap_starts_a_new_track_that_the_prior_decides_again() -> None:
    # The tip nearer the camera, shaft hidden from the start: the prior takes the wrong end
    # (the documented limit of the assumption) and keeps it over the track ...
    T = _tilted_sequence(np.array([-30.0]))[0]
    tr = ProbeTracker(K, DIST, rng=np.random.default_rng(3))
    assert _axis_err_deg(tr.update(_head_mask(T), None, 0.0).T_cam_head, T) > 150.0
    # ... but a frame with the shaft settles it, and after a gap the prior decides anew.
    head, shaft = probe_masks(T, -0.5, K, DIST, SIZE)
    assert _axis_err_deg(tr.update(head, shaft, 0.04).T_cam_head, T) < 10.0
    assert _axis_err_deg(tr.update(_head_mask(T), None, 0.08).T_cam_head, T) < 10.0
    assert _axis_err_deg(tr.update(_head_mask(T), None, 5.0).T_cam_head, T) > 150.0


def test_options_check_the_end_prior() -> None:
    assert TrackerOptions(end_prior="none").end_prior is EndPrior.NONE
    with pytest.raises(ValueError):
        TrackerOptions(end_min_tilt_deg=95.0)
    with pytest.raises(ValueError):
        TrackerOptions(end_prior="nearest")
