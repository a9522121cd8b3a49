"""AR overlay (thesis 4.3.3, 4.4.4): homography corners against the GT projection, the modes."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from algorithms.ar import (
    OverlayMode,
    UltrasoundPlane,
    homography_error_px,
    render_overlay,
    render_tumour_overlay,
    us_homography,
    us_points_cam,
)
from algorithms.spherocylinder import project_points
from algorithms.tracking.synthetic import look_at_head, probe_masks

K = np.array([[617.5, 0.0, 480.0], [0.0, 617.5, 270.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.08, 0.02, 0.0, 0.0, 0.0])
R_HEAD_US = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])


def _plane() -> UltrasoundPlane:
    T = np.eye(4)
    T[:3, :3] = R_HEAD_US
    T[:3, 3] = (0.005, 0.0, -0.002)
    return UltrasoundPlane(T_head_us=T, scale=np.array([0.028 / 127, 0.05 / 199]),
                           size_wh=(128, 200))


def _pose(rng: np.random.Generator) -> np.ndarray:
    tip = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.09, 0.13)])
    # Head roughly across the view with the image plane facing the camera (readable overlay).
    h = np.array([1.0, rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2)])
    return look_at_head(tip, h, np.array([0.0, rng.uniform(-0.3, 0.3), -1.0]))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), distorted=st.booleans())
def test_homography_corners_land_on_the_gt_projection(seed: int, distorted: bool) -> None:
    rng = np.random.default_rng(seed)
    T, plane = _pose(rng), _plane()
    dist = DIST if distorted else None
    H, corners = us_homography(T, plane, K, dist)
    gt = project_points(us_points_cam(T, plane, plane.corners_px()), K, dist)
    mapped = cv2.perspectiveTransform(plane.corners_px()[None], H)[0]
    np.testing.assert_allclose(mapped, gt, atol=1e-3)
    np.testing.assert_allclose(corners, gt, atol=1e-9)
    err = homography_error_px(T, plane, K, dist)
    if distorted:
        assert 0 < err < 5.0  # the approximation the docs quantify
    else:
        assert err < 1e-3  # a pinhole maps a plane by a homography: every point is exact


def test_plane_behind_the_camera_gives_no_homography() -> None:
    T = look_at_head([0.0, 0.0, -0.05], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0])
    assert us_homography(T, _plane(), K) is None
    lap = np.full((540, 960, 3), 40, np.uint8)
    out = render_overlay(lap, np.zeros((200, 128), np.uint8), T, _plane(), K, None,
                         OverlayMode.BLENDED)
    np.testing.assert_array_equal(out, lap)


@pytest.fixture(scope="module")
def scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    T = _pose(rng)
    head, shaft = probe_masks(T, -0.5, K, None, (960, 540))
    lap = np.full((540, 960, 3), 90, np.uint8)
    lap[head | shaft] = (200, 30, 30)
    us = np.full((200, 128), 255, np.uint8)
    return T, lap, us, head | shaft


def _centre_px(T: np.ndarray) -> np.ndarray:
    c = us_points_cam(T, _plane(), [[63.5, 99.5]])
    return np.round(project_points(c, K)[0]).astype(int)


def test_blended_mode_is_green_faded_and_under_the_probe(scene) -> None:
    T, lap, us, probe = scene
    out = render_overlay(lap, us, T, _plane(), K, None, OverlayMode.BLENDED, probe)
    u, v = _centre_px(T)
    assert not probe[v, u]
    assert out[v, u, 1] > lap[v, u, 1] + 80 and out[v, u, 0] < lap[v, u, 0]
    np.testing.assert_array_equal(out[probe], lap[probe])  # the probe occludes the overlay
    # Opacity fades towards the border: a point near a corner changes less than the centre.
    near = us_points_cam(T, _plane(), [[3.0, 4.0]])
    uc, vc = np.round(project_points(near, K)[0]).astype(int)
    assert abs(int(out[vc, uc, 1]) - 90) < abs(int(out[v, u, 1]) - 90)
    assert out[5, 5].tolist() == lap[5, 5].tolist()  # far from the plane: untouched


def test_outline_mode_draws_only_the_outline(scene) -> None:
    T, lap, us, probe = scene
    out = render_overlay(lap, us, T, _plane(), K, None, OverlayMode.PLANE_OUTLINE, probe)
    u, v = _centre_px(T)
    assert out[v, u].tolist() == lap[v, u].tolist()
    changed = np.any(out != lap, axis=2)
    corners = project_points(us_points_cam(T, _plane(), _plane().corners_px()), K)
    inside = corners[(corners[:, 0] > 2) & (corners[:, 0] < 957) & (corners[:, 1] > 2)
                     & (corners[:, 1] < 537)]
    assert len(inside) >= 2
    ys, xs = np.nonzero(changed)
    for c in inside:  # the outline passes through every visible corner
        assert np.min(np.hypot(xs - c[0], ys - c[1])) < 2.0
    assert changed.mean() < 0.02


def test_inset_mode_shows_the_original_image(scene) -> None:
    T, lap, _, probe = scene
    us = np.tile(np.linspace(0, 255, 128).astype(np.uint8), (200, 1))
    out = render_overlay(lap, us, T, _plane(), K, None, OverlayMode.BLENDED_WITH_INSET, probe)
    iw = int(0.3 * 960)
    ih = int(iw * 200 / 128)
    inset = out[2:2 + ih, 960 - 2 - iw:958]
    assert inset.shape[:2] == (ih, iw)
    assert np.all(inset[..., 0] == inset[..., 1])  # grey, not green
    assert inset[ih // 2, 2, 0] < 20 and inset[ih // 2, -3, 0] > 235
    blended = render_overlay(lap, us, T, _plane(), K, None, OverlayMode.BLENDED, probe)
    rest = np.ones(out.shape[:2], bool)
    rest[:ih + 4, 960 - 4 - iw:] = False
    np.testing.assert_array_equal(out[rest], blended[rest])
    assert math.isfinite(float(out.mean()))


@settings(max_examples=10, deadline=None)
@given(x=st.floats(-0.02, 0.02), y=st.floats(-0.01, 0.01), z=st.floats(0.08, 0.15),
       r=st.floats(0.004, 0.012))
def test_tumour_overlay_fills_the_projected_sphere(x, y, z, r):
    import trimesh

    ball = trimesh.creation.icosphere(subdivisions=3, radius=r)
    c = np.array([x, y, z])
    lap = np.zeros((540, 960, 3), np.uint8)
    img = render_tumour_overlay(lap, ball.vertices + c, ball.faces, K, None, (0, 200, 0),
                                alpha=1.0, outline_of=ball.vertices + c + [0.01, 0, 0])
    filled = img[..., 1] == 200
    # The image of a sphere: a disc (ellipse near the centre) of radius f r / sqrt(z^2 - r^2)
    # about the projection of its centre; its area and centroid match.
    rad = K[0, 0] * r / math.sqrt(z * z - r * r)
    centre = project_points(c[None], K)[0]
    v, u = np.nonzero(filled)
    assert abs(filled.sum() / (math.pi * rad * rad) - 1) < 0.08
    assert np.hypot(u.mean() - centre[0], v.mean() - centre[1]) < 0.1 * rad + 1.0
    # The outline of the shifted placement is white, to the right of the fill.
    white = img.min(axis=2) > 150
    assert white.any() and np.nonzero(white)[1].mean() > u.mean()
    assert not np.any(lap)  # the input is not modified
