"""MSPDR + iSAM2 (thesis Eq. 4.1-4.7): the factor graph against synthetic GT."""

from __future__ import annotations

import math

import numpy as np

from algorithms.metrics import pose_errors
from algorithms.spherocylinder import silhouette_mask
from algorithms.tracking import (
    GraphOptions,
    Method,
    MspdrFilter,
    MspdrGraphFilter,
    MspdrOptions,
    ProbeTracker,
    TrackerOptions,
)
from algorithms.tracking.frames import axis_frame, rotate_about
from algorithms.tracking.isam2 import (
    _numeric_jacobians,
    body_to_param_jacobian,
    cv_residual,
    geometry_residual,
    pose_prior_residual,
)
from algorithms.tracking.mspdr import MotionSixthDof
from algorithms.tracking.synthetic import sweep_trajectory

K = np.array([[617.5, 0.0, 480.0], [0.0, 617.5, 270.0], [0.0, 0.0, 1.0]])
SIZE = (960, 540)


def _errors(R: np.ndarray, tip: np.ndarray, T: np.ndarray) -> list[float]:
    e = pose_errors(tip, R[:, 2], T[:3, 3], T[:3, 2], R, T[:3, :3])
    return [e.in_plane_depth, e.in_plane_rot, e.self_rot]


def test_body_jacobian_maps_our_perturbations_to_pose3_coordinates() -> None:
    import gtsam

    rng = np.random.default_rng(0)
    T, _ = sweep_trajectory(1, rng)
    R, tip = T[0][:3, :3], T[0][:3, 3]
    m, v = axis_frame(tip, R[:, 2])
    p = rng.normal(0, 1e-5, 6)
    R2 = np.column_stack([rotate_about(R[:, i], m, p[3]) for i in range(3)])
    R2 = np.column_stack([rotate_about(R2[:, i], v, p[4]) for i in range(3)])
    R2 = np.column_stack([rotate_about(R2[:, i], R[:, 2], p[5]) for i in range(3)])
    local = gtsam.Pose3(gtsam.Rot3(R), tip).localCoordinates(gtsam.Pose3(gtsam.Rot3(R2),
                                                                         tip + p[:3]))
    np.testing.assert_allclose(local, body_to_param_jacobian(R, tip) @ p, atol=1e-9)


def test_factor_graph_reduces_the_error_of_a_noisy_mspdr_trajectory() -> None:
    rng = np.random.default_rng(5)
    n, window = 280, 200
    T, ts = sweep_trajectory(n, rng)  # 25 frames/s: the window spans 8 s of sweep
    motion = MotionSixthDof(MspdrOptions(window=window, min_poses=window), rng)
    graph = MspdrGraphFilter()
    sd_depth, sd_tilt = 1e-3, math.radians(1.0)
    raw, out, covs = [], [], []
    for i, (Ti, t) in enumerate(zip(T, ts, strict=True)):
        tip, h = Ti[:3, 3], Ti[:3, 2]
        m, _ = axis_frame(tip, h)
        # LUP's noise: depth along the ray and the tilt of h about m.
        tip_n = tip * (1 + rng.normal(0, sd_depth) / np.linalg.norm(tip))
        h_n = rotate_about(h, m, rng.normal(0, sd_tilt))
        cov5 = np.diag([1e-8] * 3 + [sd_tilt ** 2, 1e-6])
        ray = tip / np.linalg.norm(tip)
        cov5[:3, :3] += sd_depth ** 2 * np.outer(ray, ray)
        motion.push(tip_n)
        if i < window - 1:
            continue
        est = motion.estimate(tip_n, h_n, cov5)
        assert est.ok, est.reason
        f = graph.update(est, motion.plane, float(t))
        raw.append(_errors(est.R, est.tip, Ti))
        out.append(_errors(f.R, f.tip, Ti))
        covs.append(f.cov)
    raw_mae = np.abs(np.array(raw)[10:]).mean(0)
    out_mae = np.abs(np.array(out)[10:]).mean(0)
    # Depth and in-plane rotation improve well on the per-frame MSPDR poses; the self-rotation,
    # already smooth (its plane changes slowly), improves a little.
    assert np.all(out_mae[:2] < 0.7 * raw_mae[:2]), (raw_mae, out_mae)
    assert out_mae[2] < raw_mae[2] and math.degrees(out_mae[2]) < 0.5, (raw_mae, out_mae)
    c = covs[-1]
    assert np.all(np.linalg.eigvalsh(0.5 * (c + c.T)) > 0)
    # The smoothed depth variance is below the measured one (the graph pools W frames).
    ray = T[-1][:3, 3] / np.linalg.norm(T[-1][:3, 3])
    assert ray @ c[:3, :3] @ ray < sd_depth ** 2
    assert graph.num_frames == len(out)


def test_graph_restarts_after_a_gap() -> None:
    rng = np.random.default_rng(6)
    T, ts = sweep_trajectory(60, rng, fps=5.0)
    motion = MotionSixthDof(MspdrOptions(window=50, min_poses=50), rng)
    for Ti in T[:50]:
        motion.push(Ti[:3, 3])
    graph = MspdrGraphFilter(GraphOptions(max_gap_s=0.5))
    cov5 = np.diag([1e-8] * 3 + [1e-6] * 2)
    for k, t in ((50, ts[50]), (51, ts[51]), (52, ts[51] + 1.0)):
        est = motion.estimate(T[k][:3, 3], T[k][:3, 2], cov5)
        f = graph.update(est, motion.plane, float(t))
        np.testing.assert_allclose(f.R, T[k][:3, :3], atol=2e-3)
    assert graph.num_frames == 1  # the 1 s gap restarted it


def test_tracker_with_isam2_uses_mspdr_when_the_shaft_is_hidden() -> None:
    rng = np.random.default_rng(3)
    T, ts = sweep_trajectory(24, rng, fps=2.5)  # a window of 20 spans 8 s of sweep
    opts = TrackerOptions(mspdr=MspdrOptions(window=20, min_poses=20), mspdr_filter="isam2")
    assert opts.mspdr_filter is MspdrFilter.ISAM2
    tr = ProbeTracker(K, None, opts)
    methods, errs = [], []
    for Ti, t in zip(T, ts, strict=True):
        # Only the head mask (the shaft is hidden): ~3x cheaper than probe_masks.
        head = silhouette_mask(Ti[:3, 3], Ti[:3, 2], 0.005, 0.030, K, None, SIZE)
        r = tr.update(head, None, float(t))
        methods.append(r.method)
        if r.num_dof == 6:
            errs.append(math.degrees(_errors(r.T_cam_head[:3, :3], r.T_cam_head[:3, 3], Ti)[2]))
            assert np.all(np.isfinite(r.cov))
    assert methods[:19] == [Method.LUP] * 19 and set(methods[19:]) == {Method.MSPDR}
    assert tr.graph.num_frames == 5
    assert np.median(np.abs(errs)) < 6.0



def test_factor_jacobians_match_central_differences() -> None:
    import gtsam

    rng = np.random.default_rng(7)

    def pose() -> gtsam.Pose3:
        return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.5, 3)), rng.normal(0, 0.1, 3))

    a, b, c, T_hat = pose(), pose(), pose(), pose()
    P = gtsam.OrientedPlane3(gtsam.Unit3(rng.normal(size=3)), 0.05)
    cases = [
        (lambda x, j=False: pose_prior_residual(T_hat, x[0], j), [c]),
        (lambda x, j=False: cv_residual(x[0], x[1], x[2], 1.3, j), [a, b, c]),
        (lambda x, j=False: geometry_residual(x[0], x[1], j), [c, P]),
    ]
    for fn, values in cases:
        r, analytic = fn(values, True)
        np.testing.assert_allclose(r, fn(values)[0], atol=1e-12)
        numeric = _numeric_jacobians(lambda x, fn=fn: fn(x)[0], values)
        assert len(analytic) == len(values)
        for J, N in zip(analytic, numeric, strict=True):
            np.testing.assert_allclose(J, N, atol=1e-5)
