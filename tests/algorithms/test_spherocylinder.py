"""Tests of the analytic spherocylinder projection against independent computations."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from lup_cases import K_HALF, LENGTH, RADIUS, H, W, visible_poses

from algorithms.spherocylinder import (
    pixel_rays,
    project_points,
    silhouette_contour,
    silhouette_mask,
    tangent_plane_normals,
)

DIST = np.array([-0.25, 0.08, 0.001, -0.0015, -0.01])


def _ray_segment_distance(rays: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # Brute force over a fine sampling of the segment: independent of the closed form.
    s = np.linspace(0.0, 1.0, 4001)
    pts = a[None, :] + s[:, None] * (b - a)[None, :]
    tt = np.clip(rays @ pts.T, 0.0, None)
    d2 = (pts**2).sum(1)[None, :] - 2 * tt * (rays @ pts.T) + tt**2
    return np.sqrt(np.maximum(d2.min(axis=1), 0.0))


@settings(max_examples=15, deadline=None)
@given(pose=visible_poses())
def test_outline_rays_touch_the_capsule(pose):
    tip, axis = pose
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, None, n_line=20, n_cap=20)
    rays = np.c_[c.outline, np.ones(len(c.outline))] @ np.linalg.inv(K_HALF).T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    d = _ray_segment_distance(rays, tip - LENGTH * axis, tip)
    np.testing.assert_allclose(d, RADIUS, atol=2e-7)


@settings(max_examples=15, deadline=None)
@given(pose=visible_poses())
def test_tangent_planes_satisfy_eq_3_2(pose):
    tip, axis = pose
    m_plus, m_minus = tangent_plane_normals(tip, axis, RADIUS)
    back = tip - LENGTH * axis
    for m in (m_plus, m_minus):
        assert abs(np.linalg.norm(m) - 1.0) < 1e-12
        assert abs(m @ tip + RADIUS) < 1e-12
        assert abs(m @ back + RADIUS) < 1e-12
    assert m_plus @ np.cross(axis, tip) > 0 > m_minus @ np.cross(axis, tip)


@pytest.mark.parametrize("dist", [None, DIST])
@settings(max_examples=8, deadline=None)
@given(pose=visible_poses())
def test_mask_matches_the_exact_outline(pose, dist):
    tip, axis = pose
    mask = silhouette_mask(tip, axis, RADIUS, LENGTH, K_HALF, dist, (W, H))
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, dist, n_line=300, n_cap=600)
    poly = c.outline.astype(np.float32).reshape(-1, 1, 2)
    # Pixels whose centres are more than 0.05 px (chord error bound) from the outline must agree
    # with the polygon's inside test; check a band around the boundary and the bounding box.
    x0, y0, bw, bh = cv2.boundingRect(poly)
    vs, us = np.mgrid[max(y0 - 3, 0):min(y0 + bh + 3, H), max(x0 - 3, 0):min(x0 + bw + 3, W)]
    sd = np.array([cv2.pointPolygonTest(poly, (float(x), float(y)), True)
                   for x, y in zip(us.ravel()[::3], vs.ravel()[::3], strict=True)])
    inside = mask[vs.ravel()[::3], us.ravel()[::3]]
    sure = np.abs(sd) > 0.05
    assert np.all(inside[sure] == (sd[sure] > 0))
    box = mask[max(y0 - 3, 0):y0 + bh + 3, max(x0 - 3, 0):x0 + bw + 3]
    assert mask.sum() == np.count_nonzero(box)  # nothing outside the outline's box


@settings(max_examples=10, deadline=None)
@given(pose=visible_poses())
def test_distorted_outline_undistorts_to_the_pinhole_outline(pose):
    tip, axis = pose
    c0 = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, None)
    c1 = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, DIST)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    und = cv2.undistortPoints(c1.outline.reshape(-1, 1, 2), K_HALF, DIST, P=K_HALF,
                              criteria=crit).reshape(-1, 2)
    np.testing.assert_allclose(und, c0.outline, atol=1e-6)


def test_pixel_rays_are_unit_and_match_projection():
    rays = pixel_rays(K_HALF, DIST, (W, H))
    assert rays.shape == (W * H, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    idx = np.array([0, 12345, W * H - 1, W * (H // 2) + W // 2])
    uv = project_points(rays[idx], K_HALF, DIST)
    np.testing.assert_allclose(uv, np.c_[idx % W, idx // W], atol=1e-6)


def test_end_on_view_gives_a_full_rim_and_no_lines():
    tip = np.array([0.0, 0.0, 0.1])
    axis = np.array([0.0, 0.0, -1.0])  # tip nearer than the back, seen along the axis
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF)
    assert c.line_plus.shape == (0, 2) and c.back_cap.shape == (0, 2)
    rad_px = np.linalg.norm(c.cap - K_HALF[:2, 2], axis=1)
    np.testing.assert_allclose(rad_px, F_R := K_HALF[0, 0] * np.tan(np.arcsin(RADIUS / 0.1)),
                               rtol=1e-9)
    mask = silhouette_mask(tip, axis, RADIUS, LENGTH, K_HALF, None, (W, H))
    assert abs(mask.sum() - np.pi * F_R**2) < 2 * np.pi * F_R


def test_bad_geometry_raises():
    with pytest.raises(ValueError):
        silhouette_contour([0, 0, -0.1], [1, 0, 0], RADIUS, LENGTH, K_HALF)
    with pytest.raises(ValueError):
        silhouette_mask([0, 0], [1, 0, 0], RADIUS, LENGTH, K_HALF, None, (W, H))
