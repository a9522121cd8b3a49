"""Rendered laparoscope frames agree with the GT poses, K and the distortion."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from algorithms.metrics import silhouette_iou
from algorithms.spherocylinder import silhouette_mask
from twin.gt import ground_truth
from twin.sim import ProbeCommand, Twin
from twin.transforms import apply_T, inv_T, make_T


def _head_in_cam(twin: Twin) -> tuple[np.ndarray, np.ndarray]:
    T = twin.T_cam_head()
    return T[:3, 3], T[:3, 2]


def _analytic_head_mask(twin: Twin) -> np.ndarray:
    intr, probe = twin.config.intrinsics, twin.config.probe
    tip, axis = _head_in_cam(twin)
    return silhouette_mask(tip, axis, probe.radius, probe.head_length, intr.K, intr.dist,
                           (intr.width, intr.height))


# Probe commands that keep the head in front of the laparoscope, clear of the liver.
probe_poses = st.builds(
    ProbeCommand,
    pivot_x=st.floats(-0.12, 0.12),
    pivot_y=st.floats(0.0, 0.25),
    insertion=st.floats(0.14, 0.175),
    roll=st.floats(-np.pi, np.pi),
    lever_l1=st.floats(-0.9, 0.9),
    lever_l2=st.floats(-0.6, 0.6),
)


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cmd=probe_poses)
def test_rendered_head_mask_matches_analytic_silhouette(twin, head_renderer, cmd):
    twin.set_probe(cmd, teleport=True)
    analytic = _analytic_head_mask(twin)
    rendered = head_renderer.render_masks_depth()[0]
    assume(analytic.sum() >= 300)  # the head is in view
    assert silhouette_iou(rendered, analytic) >= 0.95


def test_head_mask_centroid_is_subpixel_exact(twin, head_renderer):
    twin.set_probe(ProbeCommand(pivot_y=0.15, insertion=0.16, lever_l1=0.3), teleport=True)
    analytic = _analytic_head_mask(twin)
    rendered = head_renderer.render_masks_depth()[0]
    assert analytic.sum() > 2000
    c_a = np.argwhere(analytic).mean(axis=0)
    c_r = np.argwhere(rendered).mean(axis=0)
    assert np.all(np.abs(c_a - c_r) < 0.3)


def test_depth_is_metric_along_optical_axis(twin, head_renderer):
    """Back-projected head pixels lie on the head's capsule surface."""
    twin.set_probe(ProbeCommand(pivot_y=0.15, insertion=0.16), teleport=True)
    mask, _, depth = head_renderer.render_masks_depth()
    intr, probe = twin.config.intrinsics, twin.config.probe
    # Stay off the silhouette edge, where a pixel centre may see the background.
    inner = mask & np.roll(mask, 2, 0) & np.roll(mask, -2, 0) & np.roll(mask, 2, 1) & np.roll(
        mask, -2, 1)
    v, u = np.nonzero(inner)
    import cv2

    pix = np.stack([u, v], axis=1).astype(np.float64).reshape(-1, 1, 2)
    xn = cv2.undistortPoints(pix, intr.K, intr.dist,
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12))
    xn = xn.reshape(-1, 2)
    z = depth[v, u].astype(np.float64)
    X = np.column_stack([xn * z[:, None], z])
    tip, axis = _head_in_cam(twin)
    a = tip - probe.head_length * axis
    s = np.clip((X - a) @ axis, 0.0, probe.head_length)
    dist_to_axis = np.linalg.norm(X - (a + s[:, None] * axis), axis=1)
    assert np.median(np.abs(dist_to_axis - probe.radius)) < 2e-4
    assert np.all(np.isinf(depth[~mask]) | (depth[~mask] > 0))


def _centroid_after_cam_shift(twin, renderer, shift_cam: np.ndarray) -> np.ndarray:
    T0 = twin.T_world_cam()
    # Moving the camera by -d in its own frame moves every point by +d in `cam`.
    twin.set_laparoscope_pose(T0 @ make_T(np.eye(3), -shift_cam))
    c = np.argwhere(renderer.render_masks_depth()[0]).mean(axis=0)
    twin.set_laparoscope_pose(T0)
    return c


def test_cam_axes_follow_opencv_convention(fresh, head_renderer):
    fresh.set_probe(ProbeCommand(pivot_y=0.15, insertion=0.16), teleport=True)
    c0 = np.argwhere(head_renderer.render_masks_depth()[0]).mean(axis=0)  # (row, col)
    cx = _centroid_after_cam_shift(fresh, head_renderer, np.array([0.005, 0.0, 0.0]))
    cy = _centroid_after_cam_shift(fresh, head_renderer, np.array([0.0, 0.005, 0.0]))
    # Lens distortion bends the motion a little; its direction must still be the axis.
    assert cx[1] - c0[1] > 10 and abs(cx[0] - c0[0]) < 0.5 * (cx[1] - c0[1])  # +x: right
    assert cy[0] - c0[0] > 10 and abs(cy[1] - c0[1]) < 0.5 * (cy[0] - c0[0])  # +y: down


def test_head_z_points_from_articulation_to_tip(fresh):
    for l1, l2 in [(0.0, 0.0), (0.8, 0.0), (-0.5, 0.5)]:
        fresh.set_probe(ProbeCommand(insertion=0.12, lever_l1=l1, lever_l2=l2), teleport=True)
        T_h, T_s = fresh.T_world_head(), fresh.T_world_shaft()
        d = T_h[:3, 3] - T_s[:3, 3]
        assert np.isclose(d @ T_h[:3, 2], fresh.config.probe.head_length, atol=1e-9)
        assert np.allclose(np.cross(d, T_h[:3, 2]), 0.0, atol=1e-9)
        np.testing.assert_allclose(fresh.levers(), [l1, l2], atol=1e-9)


def test_image_plane_contains_shaft_axis_with_l2_at_rest(fresh):
    fresh.set_probe(ProbeCommand(insertion=0.12, lever_l1=0.7, roll=0.4), teleport=True)
    n_plane = fresh.T_world_head()[:3, 1]  # normal of the head x-z plane
    s = fresh.T_world_shaft()[:3, 2]
    h = fresh.T_world_head()[:3, 2]
    assert abs(n_plane @ s) < 1e-9
    np.testing.assert_allclose(np.abs(np.cross(h, s) / np.linalg.norm(np.cross(h, s)) @ n_plane),
                               1.0, atol=1e-9)


def test_same_seed_gives_byte_identical_frames():
    from twin.render import LaparoscopeRenderer

    frames = []
    for _ in range(2):
        t = Twin(seed=3)
        t.set_probe(ProbeCommand(insertion=0.19, lever_l1=0.2))
        t.step(30)
        with LaparoscopeRenderer(t) as r:
            frames.append(r.render())
    a, b = frames
    assert a.rgb.tobytes() == b.rgb.tobytes()
    assert a.mask_head.tobytes() == b.mask_head.tobytes()
    assert a.mask_shaft.tobytes() == b.mask_shaft.tobytes()
    assert a.depth.tobytes() == b.depth.tobytes()


def test_gt_record_has_design_fields(fresh, renderer):
    frame = renderer.render()
    gt = ground_truth(fresh, frame)
    intr = fresh.config.intrinsics
    H, W = intr.height, intr.width
    assert gt["K"].shape == (3, 3) and gt["dist"].shape == (5,)
    for k in ("T_cam_head", "T_cam_shaft"):
        T = gt[k]
        assert T.shape == (4, 4)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    assert gt["levers"].shape == (2,)
    assert gt["mask_head"].shape == (H, W) and gt["mask_head"].dtype == bool
    assert gt["mask_shaft"].shape == (H, W) and gt["mask_shaft"].dtype == bool
    assert gt["depth"].shape == (H, W) and gt["depth"].dtype == np.float32
    assert isinstance(gt["contact"], bool) and gt["contact_force"] >= 0.0
    assert gt["liver_vertices_cam"].shape == fresh.patient.liver.vertices.shape
    assert len(gt["tumours_cam"]) == len(fresh.patient.tumours)
    # The camera frame of the record is the renderer's: the liver lies in front of it.
    assert np.median(gt["liver_vertices_cam"][:, 2]) > 0.05
    T_world_cam = gt["T_world_cam"]
    np.testing.assert_allclose(
        apply_T(T_world_cam, gt["liver_vertices_cam"]), fresh.liver_surface_world(), atol=1e-12)
    np.testing.assert_allclose(inv_T(T_world_cam) @ fresh.T_world_head(), gt["T_cam_head"],
                               atol=1e-12)
