"""LUP*/LARLUS, the quadruplet UKFs, gating and MSPDR against synthetic GT (thesis chapter 4)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from algorithms.lup import estimate_pose
from algorithms.metrics import pose_errors
from algorithms.spherocylinder import (
    ray_segment_distance,
    silhouette_contour,
    silhouette_mask,
    tangent_plane_normals,
)
from algorithms.tracking import (
    LarlusOptions,
    Method,
    MspdrOptions,
    ProbeTracker,
    QuadrupletFilter,
    ShaftLines,
    SixDofEstimate,
    TrackerOptions,
    TransducerSide,
    covariance_norm_mm_deg,
    fit_shaft_lines,
    fit_trajectory_plane,
    larlus_pose,
    plane_normal_from_shaft,
)
from algorithms.tracking.frames import rotate_about
from algorithms.tracking.larlus import fit_head_on_contour, refine_pose_with_shaft
from algorithms.tracking.mspdr import MotionSixthDof
from algorithms.tracking.shaft import shaft_axis_from_lines
from algorithms.tracking.synthetic import (
    look_at_head,
    probe_masks,
    shaft_axis_cam,
    sweep_trajectory,
)

K = np.array([[617.5, 0.0, 480.0], [0.0, 617.5, 270.0], [0.0, 0.0, 1.0]])
SIZE = (960, 540)


def _random_head(rng: np.random.Generator) -> np.ndarray:
    tip = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.015, 0.015), rng.uniform(0.08, 0.13)])
    h = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-0.3, 0.5)])
    return look_at_head(tip, h / np.linalg.norm(h), rng.normal(size=3))


def _self_rot_deg(T: np.ndarray, T_gt: np.ndarray) -> float:
    e = pose_errors(T[:3, 3], T[:3, 2], T_gt[:3, 3], T_gt[:3, 2], T[:3, :3], T_gt[:3, :3])
    return float(np.degrees(e.self_rot))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), l1=st.floats(0.1, 1.1), convex=st.booleans())
def test_exact_shaft_lines_give_the_gt_plane_normal(seed: int, l1: float, convex: bool) -> None:
    rng = np.random.default_rng(seed)
    T = _random_head(rng)
    lever = -l1 if convex else l1  # the twin's l1 < 0 puts the transducer on the convex side
    s_gt = shaft_axis_cam(T, lever)
    A = T[:3, 3] - 0.03 * T[:3, 2]
    normals = tangent_plane_normals(A, s_gt, 0.005)
    assume(normals is not None)  # none: optical centre within r of the axis line
    # Exact image lines l ~ K^-T n of the shaft's tangent planes.
    lines = np.stack([np.linalg.inv(K).T @ n for n in normals])
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    s = shaft_axis_from_lines(lines, K)[2]
    side = TransducerSide.CONVEX if convex else TransducerSide.CONCAVE
    n, bend = plane_normal_from_shaft(T[:3, 2], s, side)
    np.testing.assert_allclose(n, T[:3, 1], atol=1e-8)
    assert bend == pytest.approx(l1, abs=1e-8)
    # The other convention gives the opposite normal; the previous normal overrides both.
    other = TransducerSide.CONCAVE if convex else TransducerSide.CONVEX
    np.testing.assert_allclose(plane_normal_from_shaft(T[:3, 2], s, other)[0], -T[:3, 1],
                               atol=1e-8)
    np.testing.assert_allclose(plane_normal_from_shaft(T[:3, 2], -s, other, T[:3, 1])[0],
                               T[:3, 1], atol=1e-8)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_shaft_refinement_corrects_lups_depth_and_tilt(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T = _random_head(rng)
    tip, h = T[:3, 3], T[:3, 2]
    s_gt = shaft_axis_cam(T, -rng.uniform(0.3, 0.9))
    normals = tangent_plane_normals(tip - 0.03 * h, s_gt, 0.005)
    assume(normals is not None)  # none: optical centre within r of the axis line
    lines = np.stack([np.linalg.inv(K).T @ n for n in normals])
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    A_px = (K @ (tip - 0.03 * h))[:2] / (tip - 0.03 * h)[2]
    shaft = ShaftLines(True, "", lines=lines, n_plus=normals[0], n_minus=normals[1],
                       axis=shaft_axis_from_lines(lines, K)[2],
                       line_params_cov=np.diag([1e-8, 1e-4, 1e-8, 1e-4]),
                       centroids=np.stack([A_px, A_px]))
    # LUP's weak directions: depth along the ray and the tilt of h in depth (about m).
    m = np.cross(tip, h) / np.linalg.norm(np.cross(tip, h))
    ray = tip / np.linalg.norm(tip)
    cov5 = np.diag([1e-10] * 3 + [math.radians(3.0) ** 2, math.radians(0.2) ** 2])
    cov5[:3, :3] += 3e-3 ** 2 * np.outer(ray, ray)
    tip_n = tip + 2e-3 * ray
    h_n = rotate_about(h, m, math.radians(2.0))
    # The planes see the start's error only through the articulation's move off them; where
    # the depth and the tilt move it along both planes (a shaft seen nearly end-on), there is
    # nothing to correct (0.3 mm: three times the planes' sd floor; at 0.2 mm seed 444975
    # kept 41 % of the depth error, 1 in 1500 seeds).
    dA = (tip_n - 0.03 * h_n) - (tip - 0.03 * h)
    assume(np.abs(np.stack(normals) @ dA).max() > 3e-4)
    tip_r, h_r, cov_r = refine_pose_with_shaft(tip_n, h_n, cov5, shaft, K, 0.005, 0.03)
    # The planes fix A across the shaft well and along the ray weakly (through the shaft's
    # apparent width, 2r/Z): depth and tilt are both pulled most of the way to GT.
    assert np.linalg.norm(tip_r - tip) < 0.4 * np.linalg.norm(tip_n - tip)
    assert math.degrees(math.acos(min(1.0, h_r @ h))) < 0.7 * 2.0
    assert np.all(np.linalg.eigvalsh(cov_r) > 0) and cov_r[3, 3] < cov5[3, 3]
    # The exact pose is a fixed point.
    tip_f, h_f, _ = refine_pose_with_shaft(tip, h, cov5, shaft, K, 0.005, 0.03)
    np.testing.assert_allclose(tip_f, tip, atol=1e-9)
    np.testing.assert_allclose(h_f, h, atol=1e-9)

@pytest.mark.parametrize("fit_contour", [False, True])
def test_larlus_from_exact_masks_recovers_the_self_rotation(fit_contour: bool) -> None:
    # With the contour fit too: LUP is already exact on these masks (the study's rendered
    # images are where the fit gains: docs/tracking.md), and the fit must keep it so.
    rng = np.random.default_rng(7)
    errs, sds, tips = [], [], []
    while len(errs) < 8:
        T = _random_head(rng)
        head, shaft = probe_masks(T, -rng.uniform(0.35, 0.9), K, None, SIZE)
        if head.sum() < 500 or shaft.sum() < 3000:
            continue
        ys, xs = np.nonzero(shaft)
        lup = estimate_pose(head, K, None, 0.005, back_hint_px=(xs.mean(), ys.mean()))
        sh = fit_shaft_lines(shaft, K, occluder=head)
        est = larlus_pose(lup, sh, K, LarlusOptions(fit_contour=fit_contour))
        if not est.ok:
            continue
        np.testing.assert_allclose(est.R.T @ est.R, np.eye(3), atol=1e-12)
        tips.append(np.linalg.norm(est.tip - T[:3, 3]))
        errs.append(_self_rot_deg(np.block([[est.R, est.tip[:, None]], [0, 0, 0, 1]]), T))
        sds.append(math.degrees(math.sqrt(est.cov[5, 5])))
    assert np.median(np.abs(errs)) < 3.0  # the LARLUS target
    assert np.median(tips) < 1e-4
    assert np.all(np.isfinite(sds)) and np.all(np.asarray(sds) > 0)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_ray_segment_distance_is_the_closest_approach(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rays = rng.normal(size=(20, 3)) + [0.0, 0.0, 2.0]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    A = rng.normal(size=(3, 3)) * 0.05 + [0.0, 0.0, 0.1]
    e = rng.normal(size=(3, 3)) * 0.03
    d, t = ray_segment_distance(rays, A, e)
    # Brute force over the segment's points and the ray's (t >= 0) parameter.
    S = A[:, None, :] + np.linspace(0, 1, 2001)[None, :, None] * e[:, None, :]  # (3, 2001, 3)
    proj = np.maximum(np.einsum("csk,nk->cns", S, rays), 0.0)  # (3, 20, 2001)
    gap = np.linalg.norm(S[:, None, :, :] - proj[..., None] * rays[None, :, None, :], axis=-1)
    k = gap.argmin(axis=2)
    np.testing.assert_allclose(d, gap.min(axis=2), atol=2e-5)
    np.testing.assert_allclose(t, np.take_along_axis(proj, k[..., None], 2)[..., 0], atol=1e-3)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_the_contour_fit_recovers_the_head_from_its_exact_outline(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T = _random_head(rng)
    tip, h = T[:3, 3], T[:3, 2]
    try:
        sil = silhouette_contour(tip, h, 0.005, 0.030, K, None, n_line=40, n_cap=20)
    except ValueError:
        assume(False)
    pts = np.vstack([sil.line_plus, sil.cap, sil.line_minus])
    # A start off in LUP's weak directions: 1.5 mm in depth, the axis tilted 2 deg.
    m = np.cross(tip, h) / np.linalg.norm(np.cross(tip, h))
    tip0 = tip + 1.5e-3 * tip / np.linalg.norm(tip)
    h0 = rotate_about(h, m, math.radians(2.0))
    tip_f, h_f, cov = fit_head_on_contour(tip0, h0, pts, None, K, 0.005, 0.030)
    assert np.linalg.norm(tip_f - tip) < 1e-5
    assert math.degrees(math.acos(min(1.0, h_f @ h))) < 0.01
    assert np.all(np.linalg.eigvalsh(cov) >= 0)
    # Too few points: the start back, without a covariance.
    tip_n, h_n, cov_n = fit_head_on_contour(tip0, h0, pts[:5], None, K, 0.005, 0.030)
    np.testing.assert_array_equal(tip_n, tip0)
    assert np.isnan(cov_n).all()


def test_shaft_failures_are_named() -> None:
    assert fit_shaft_lines(None, K).reason == "no_shaft_mask"
    tiny = np.zeros((540, 960), bool)
    tiny[10:14, 10:14] = True
    assert fit_shaft_lines(tiny, K).reason == "shaft_mask_too_small"
    T = _random_head(np.random.default_rng(1))
    lup = estimate_pose(probe_masks(T, -0.5, K, None, SIZE)[0], K)
    assert larlus_pose(lup, fit_shaft_lines(None, K), K).reason == "shaft: no_shaft_mask"


def test_a_bend_beyond_the_lever_is_refused() -> None:
    T = _random_head(np.random.default_rng(3))
    head, shaft = probe_masks(T, -0.6, K, None, SIZE)  # l1 = -0.6 rad: a 34 deg bend
    lup = estimate_pose(head, K, None, 0.005)
    sh = fit_shaft_lines(shaft, K, occluder=head)
    est = larlus_pose(lup, sh, K, LarlusOptions(max_bend_deg=63.0))
    assert est.ok and 20.0 < math.degrees(est.bend) < 50.0
    est = larlus_pose(lup, sh, K, LarlusOptions(max_bend_deg=20.0))
    assert not est.ok and est.reason == "bend_beyond_lever" and est.bend > math.radians(20.0)
    with pytest.raises(ValueError, match="max_bend_deg"):
        LarlusOptions(min_bend_deg=10.0, max_bend_deg=10.0)


@pytest.mark.parametrize("seed", [3, 5])
def test_the_head_is_found_on_the_shaft_when_its_underside_is_hidden(seed: int) -> None:
    from algorithms.tracking.larlus import head_on_shaft, pose_on_shaft
    from algorithms.tracking.tracker import mask_centroid

    rng = np.random.default_rng(seed)
    while True:
        T = _random_head(rng)
        head, shaft = probe_masks(T, -0.6, K, None, SIZE)
        if head.sum() > 1500 and shaft.sum() > 3000:
            break
    # Hide a 6 px band along one silhouette line over the back 60 % of the head (the liver
    # covering a pressed head's underside, as on the study's p0_strong): that line's back
    # part is then an occlusion edge inside the true outline.
    import cv2

    ends = K @ np.stack([T[:3, 3], T[:3, 3] - 0.03 * T[:3, 2]]).T
    (u0, u1), (v0, v1) = ends[0] / ends[2], ends[1] / ends[2]
    vv, uu = np.mgrid[0:SIZE[1], 0:SIZE[0]]
    side = (uu - u0) * (v1 - v0) - (vv - v0) * (u1 - u0) > 0
    along = ((uu - u0) * (u1 - u0) + (vv - v0) * (v1 - v0)) / ((u1 - u0) ** 2 + (v1 - v0) ** 2)
    band = head & ~cv2.erode(head.astype(np.uint8), np.ones((13, 13), np.uint8)).astype(bool)
    hidden = band & side & (along > 0.4)
    sh = fit_shaft_lines(shaft, K, occluder=head)
    for mask, deg, mm in ((head, 1.0, 0.3), (head & ~hidden, 4.0, 1.5)):
        tip, h, iou = head_on_shaft(mask, sh, K, None, 0.005, 0.030, (5.0, 63.0))
        assert math.degrees(math.acos(min(1.0, h @ T[:3, 2]))) < deg
        assert np.linalg.norm(tip - T[:3, 3]) < 1e-3 * mm and 0.5 < iou <= 1.0
    # Its sixth DoF is LARLUS's from the same shaft lines (whose own error it shares).
    est = pose_on_shaft(head, sh, K, None, LarlusOptions(max_bend_deg=63.0))
    ref = larlus_pose(estimate_pose(head, K, None, 0.005, back_hint_px=mask_centroid(shaft)),
                      sh, K, LarlusOptions())

    def self_rot(e: SixDofEstimate) -> float:
        return _self_rot_deg(np.block([[e.R, e.tip[:, None]], [0, 0, 0, 1]]), T)

    assert est.ok and ref.ok and self_rot(est) < self_rot(ref) + 1.0
    assert head_on_shaft(np.zeros_like(head), sh, K, None, 0.005, 0.030) is None
    assert pose_on_shaft(head, fit_shaft_lines(None, K), K, None).reason == "shaft: no_shaft_mask"


def _noisy_sequence(rng: np.random.Generator, num: int, sd_depth: float, sd_alpha: float,
                    sd_theta: float) -> tuple[np.ndarray, list[SixDofEstimate], np.ndarray]:
    T, ts = sweep_trajectory(num, rng)
    ests = []
    for Ti in T:
        tip, R = Ti[:3, 3], Ti[:3, :3]
        h = R[:, 2]
        m = np.cross(tip, h)
        m /= np.linalg.norm(m)
        # Noise in the three depth-sensitive components: depth, tilt of h about m, theta.
        a, th = rng.normal(0, sd_alpha), rng.normal(0, sd_theta)
        Rn = np.column_stack([rotate_about(R[:, i], m, a) for i in range(3)])
        Rn = Rn @ np.array([[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0],
                            [0, 0, 1]])
        tipn = tip * (1 + rng.normal(0, sd_depth) / np.linalg.norm(tip))
        cov = np.diag([1e-8, 1e-8, 1e-8, 1e-6, 1e-6, 1e-6])
        t_hat = tip / np.linalg.norm(tip)
        cov[:3, :3] += sd_depth**2 * np.outer(t_hat, t_hat)
        cov[3, 3], cov[5, 5] = sd_alpha**2, sd_theta**2
        ests.append(SixDofEstimate(True, "", R=Rn, tip=tipn, cov=cov, aux_axis=np.full(3, 0.0)
                                   + [0, 0, 1], bend=1.0))
    return T, ests, ts


def test_ukf_reduces_the_error_of_a_noisy_trajectory() -> None:
    rng = np.random.default_rng(11)
    T, ests, ts = _noisy_sequence(rng, 250, 1e-3, math.radians(1.0), math.radians(3.0))
    filt = QuadrupletFilter()
    raw, out = [], []
    for Ti, e, t in zip(T, ests, ts, strict=True):
        f = filt.update(e, float(t))
        for store, x in ((raw, e), (out, f)):
            pe = pose_errors(x.tip, x.R[:, 2], Ti[:3, 3], Ti[:3, 2], x.R, Ti[:3, :3])
            store.append([pe.in_plane_depth, pe.in_plane_rot, pe.self_rot])
        assert f.cov[1, 1] >= 0 and np.all(np.linalg.eigvalsh(f.cov) > -1e-12)
    raw_mae = np.abs(np.array(raw)[25:]).mean(0)
    out_mae = np.abs(np.array(out)[25:]).mean(0)
    assert np.all(out_mae < 0.6 * raw_mae), (raw_mae, out_mae)
    # The filtered variance is below the measured one once the filter has converged.
    assert filt.depth.variance < 1e-6 and filt.theta.variance < math.radians(3.0) ** 2


def test_gate_hides_the_overlay_when_the_covariance_is_too_large() -> None:
    cov = np.diag([1e-8] * 3 + [1e-6] * 3)
    assert covariance_norm_mm_deg(cov) == pytest.approx(max(1e-2, math.degrees(1e-3) ** 2))
    cov[5, 5] = math.inf
    assert covariance_norm_mm_deg(cov) == math.inf
    T = sweep_trajectory(101, np.random.default_rng(3))[0][100]
    head, shaft = probe_masks(T, -0.5, K, None, SIZE)
    loose = ProbeTracker(K, None, TrackerOptions(tau=1e6))
    tight = ProbeTracker(K, None, TrackerOptions(tau=1e-9))
    a, b = loose.update(head, shaft, 0.0), tight.update(head, shaft, 0.0)
    assert a.method is Method.LARLUS and b.method is Method.LARLUS
    assert a.num_dof == 6 and a.overlay_visible and not b.overlay_visible
    assert a.cov_norm == pytest.approx(b.cov_norm)
    # Shaft hidden, no MSPDR window yet: 5 DoF, infinite self-rotation variance, no overlay.
    c = loose.update(head, None, 0.04)
    assert c.num_dof == 5 and c.method is Method.LUP and not c.overlay_visible
    assert "bring the shaft into view" in c.reason and c.cov[5, 5] == math.inf
    assert c.T_cam_head is not None
    d = loose.update(np.zeros_like(head), None, 0.08)
    assert d.T_cam_head is None and d.num_dof == 0 and "head not found" in d.reason


def test_plane_fit_recovers_a_planar_sweep() -> None:
    rng = np.random.default_rng(2)
    g_gt = np.array([0.2, -0.6, -1.0]) / np.linalg.norm([0.2, -0.6, -1.0])
    T, _ = sweep_trajectory(200, rng, surface_normal=g_gt)
    tips = T[:, :3, 3] + rng.normal(0, 3e-4, (200, 3))
    tips[::10] += rng.normal(0, 0.01, (20, 3))  # 10 % gross outliers
    plane = fit_trajectory_plane(tips, rng)
    assert not isinstance(plane, str)
    assert math.degrees(math.acos(min(1.0, plane.normal @ g_gt))) < 1.5
    assert plane.num_inliers >= 170
    # A trajectory along a line breaks the Motion assumption.
    line = np.outer(np.linspace(0, 0.02, 200), [1.0, 0, 0]) + [0, 0, 0.1]
    assert fit_trajectory_plane(line, rng) in ("motion_too_small", "no_plane")


def test_mspdr_sixth_dof_gives_the_gt_normal() -> None:
    rng = np.random.default_rng(4)
    T, _ = sweep_trajectory(200, rng)
    motion = MotionSixthDof(MspdrOptions(), rng)
    for Ti in T:
        motion.push(Ti[:3, 3])
    cov5 = np.diag([1e-8] * 3 + [1e-6] * 2)
    est = motion.estimate(T[-1][:3, 3], T[-1][:3, 2], cov5)
    assert est.ok, est.reason
    np.testing.assert_allclose(est.R, T[-1][:3, :3], atol=1e-6)
    assert 0 < est.cov[5, 5] < math.radians(1.0) ** 2


def test_tracker_uses_mspdr_when_the_shaft_is_hidden() -> None:
    rng = np.random.default_rng(3)
    # 45 frames at 5 fps cover 9 s of sweep: the window of 40 spans the whole surface patch.
    T, ts = sweep_trajectory(45, rng, fps=5.0)
    tr = ProbeTracker(K, None, TrackerOptions(mspdr=MspdrOptions(window=40, min_poses=40)))
    methods, errs, reasons = [], [], []
    for Ti, t in zip(T, ts, strict=True):
        # The shaft is hidden: only the head mask (~3x cheaper than probe_masks).
        head = silhouette_mask(Ti[:3, 3], Ti[:3, 2], 0.005, 0.030, K, None, SIZE)
        r = tr.update(head, None, float(t))
        methods.append(r.method)
        reasons.append(r.reason)
        if r.num_dof == 6:
            errs.append(_self_rot_deg(r.T_cam_head, Ti))
    assert methods[:39] == [Method.LUP] * 39 and set(methods[39:]) == {Method.MSPDR}, reasons
    assert np.median(np.abs(errs)) < 6.0  # the MSPDR target


@pytest.mark.slow
def test_tracker_larlus_sequence_meets_the_self_rotation_target() -> None:
    rng = np.random.default_rng(3)
    T, ts = sweep_trajectory(150, rng)
    tr = ProbeTracker(K, None, TrackerOptions())
    errs = []
    for Ti, t in zip(T, ts, strict=True):
        head, shaft = probe_masks(Ti, -0.5, K, None, SIZE)
        r = tr.update(head, shaft, float(t))
        if r.method is Method.LARLUS:
            errs.append(_self_rot_deg(r.T_cam_head, Ti))
    assert len(errs) > 50 and np.median(np.abs(errs)) < 3.0
