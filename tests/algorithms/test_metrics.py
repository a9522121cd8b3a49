"""Pose errors of thesis Sec. 2.4.1 and silhouette IoU."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from lup_cases import K_HALF, LENGTH, RADIUS, H, W, visible_poses

from algorithms.metrics import pose_errors, reprojected_iou, rotation_vector, silhouette_iou


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def _frame(tip, axis):
    t_hat = tip / np.linalg.norm(tip)
    m = np.cross(tip, axis)
    m /= np.linalg.norm(m)
    return np.cross(t_hat, m), t_hat, m, np.cross(axis, m)


@settings(max_examples=30, deadline=None)
@given(pose=visible_poses(), d=st.lists(st.floats(-0.01, 0.01), min_size=3, max_size=3))
def test_translation_components_are_the_frame_coordinates(pose, d):
    tip, axis = pose
    w, t_hat, m, _ = _frame(tip, axis)
    e = pose_errors(tip + d[0] * m + d[1] * w + d[2] * t_hat, axis, tip, axis)
    np.testing.assert_allclose([e.out_of_plane, e.in_plane_lateral, e.in_plane_depth], d,
                               atol=1e-12)
    assert e.in_plane_rot == 0 and e.out_of_plane_rot == 0 and e.self_rot == 0


@settings(max_examples=30, deadline=None)
@given(pose=visible_poses(), a=st.floats(-0.5, 0.5), which=st.sampled_from(["m", "v", "h"]))
def test_rotation_about_each_frame_axis_lands_in_its_component(pose, a, which):
    tip, axis = pose
    _, _, m, v = _frame(tip, axis)
    ax = {"m": m, "v": v, "h": axis}[which]
    R = _rot(ax, a)
    # Any head frame whose +z is the axis.
    x0 = np.cross(axis, [0.3, 0.5, 0.8])
    x0 /= np.linalg.norm(x0)
    R_gt = np.stack([x0, np.cross(axis, x0), axis], axis=1)
    R_est = R @ R_gt
    e = pose_errors(tip, R_est[:, 2], tip, axis, R_est=R_est, R_gt=R_gt)
    got = {"m": e.in_plane_rot, "v": e.out_of_plane_rot, "h": e.self_rot}
    np.testing.assert_allclose(got[which], a, atol=1e-9)
    assert all(abs(val) < 1e-9 for k, val in got.items() if k != which)
    if which != "h":  # the 5-DoF form (shortest rotation of the axis) agrees
        e5 = pose_errors(tip, R_est[:, 2], tip, axis)
        np.testing.assert_allclose(e5.in_plane_rot if which == "m" else e5.out_of_plane_rot, a,
                                   atol=1e-9)


def test_batched_errors_and_summary():
    rng = np.random.default_rng(3)
    tip = np.array([0.01, 0.0, 0.1])
    axis = np.array([1.0, 0.0, 0.0])
    est = tip + rng.normal(0, 1e-3, size=(500, 3))
    e = pose_errors(est, np.tile(axis, (500, 1)), tip, axis)
    assert e.in_plane_depth.shape == (500,)
    s = e.summary_mm_deg()
    assert abs(s["in_plane_depth_mm"]["mae"] - np.sqrt(2 / np.pi)) < 0.1
    assert abs(s["in_plane_depth_mm"]["sd"] - 1.0) < 0.1 and abs(s["out_of_plane_mm"]["mean"]) < 0.2
    assert s["self_rot_deg"]["mae"] == 0.0


@settings(max_examples=20, deadline=None)
@given(v=st.lists(st.floats(-3, 3), min_size=3, max_size=3))
def test_rotation_vector_inverts_rodrigues(v):
    v = np.asarray(v)
    ang = np.linalg.norm(v)
    if ang < 1e-9 or ang > np.pi - 1e-3:
        return
    np.testing.assert_allclose(rotation_vector(_rot(v, ang)), v, atol=1e-7)


def test_rotation_vector_at_pi():
    a = np.array([0.0, 0.6, 0.8])
    rv = rotation_vector(_rot(a, np.pi))
    assert abs(np.linalg.norm(rv) - np.pi) < 1e-9 and abs(abs(rv @ a) - np.pi) < 1e-9


def test_iou():
    a = np.zeros((10, 10), bool)
    b = np.zeros((10, 10), bool)
    a[:5] = True
    b[:, :5] = True
    assert silhouette_iou(a, b) == 25 / 75
    assert silhouette_iou(a, a) == 1.0
    assert silhouette_iou(np.zeros((3, 3)), np.zeros((3, 3))) == 1.0


def test_reprojected_iou_is_one_at_gt_and_drops_with_depth_error():
    from lup_cases import pose_from_params

    from algorithms.spherocylinder import silhouette_mask

    tip, axis = pose_from_params(480, 270, 0.1, 0.4, 0.2)
    mask = silhouette_mask(tip, axis, RADIUS, LENGTH, K_HALF, None, (W, H))
    assert reprojected_iou(mask, tip, axis, RADIUS, LENGTH, K_HALF) == 1.0
    assert reprojected_iou(mask, tip * 1.1, axis, RADIUS, LENGTH, K_HALF) < 0.9
