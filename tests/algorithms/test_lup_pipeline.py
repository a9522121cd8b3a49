"""LUP (Algorithm 2) end to end: exact contours, rendered masks, degenerate input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from lup_cases import K_HALF, LENGTH, RADIUS, F, H, W, pose_from_params, visible_poses

from algorithms.lup import (
    ContourMode,
    Label,
    LupOptions,
    estimate_pose,
    estimate_pose_from_contour,
)
from algorithms.lup.refine import silhouette_jacobian
from algorithms.spherocylinder import project_points, silhouette_contour, silhouette_mask

DIST = np.array([-0.2, 0.05, 0.001, -0.001, 0.0])


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b))


@pytest.mark.parametrize("dist", [None, DIST])
@pytest.mark.parametrize("refine", [False, True])
@settings(max_examples=12, deadline=None)
@given(pose=visible_poses(), seed=st.integers(0, 2**16))
def test_exact_contour_gives_the_pose_back(pose, seed, dist, refine):
    tip, axis = pose
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, dist, n_line=40, n_cap=40)
    pts = np.r_[c.line_plus, c.cap, c.line_minus]
    perm = np.random.default_rng(seed).permutation(len(pts))  # order must not matter
    res = estimate_pose_from_contour(pts[perm], K_HALF, dist, RADIUS,
                                     rng=np.random.default_rng(seed),
                                     options=LupOptions(refine=refine))
    assert res.ok, res.reason
    np.testing.assert_allclose(res.tip, tip, atol=1e-9)
    assert _angle(res.axis, axis) < 1e-8
    labels = np.empty(len(pts), dtype="<U7")
    labels[perm] = res.labels
    # Away from the two joints every point keeps its part.
    assert np.all(labels[3:37] == Label.LINE_PLUS)
    assert np.all(labels[43:77] == Label.CAP)
    assert np.all(labels[83:117] == Label.LINE_MINUS)
    assert np.all(np.isfinite(res.cov)) and np.all(np.linalg.eigvalsh(res.cov) >= -1e-30)


@settings(max_examples=10, deadline=None)
@given(pose=visible_poses(), seed=st.integers(0, 2**16))
def test_back_cap_and_outliers_are_classified_with_a_back_hint(pose, seed):
    tip, axis = pose
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, None, n_line=40, n_cap=40)
    rng = np.random.default_rng(seed)
    junk = rng.uniform([0, 0], [W, H], size=(80, 2))
    poly = c.outline.astype(np.float32).reshape(-1, 1, 2)
    # Outliers, by construction: off the outline and off the lines' infinite extensions.
    rays = np.c_[junk, np.ones(len(junk))] @ np.linalg.inv(K_HALF).T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    off_lines = np.minimum(np.abs(rays @ c.m_plus), np.abs(rays @ c.m_minus)) * F > 5
    far = [abs(cv2.pointPolygonTest(poly, (float(x), float(y)), True)) > 5 for x, y in junk]
    junk = junk[np.asarray(far) & off_lines][:30]
    pts = np.r_[c.outline, junk]
    hint = project_points((tip - 1.2 * LENGTH * axis)[None], K_HALF)[0]
    res = estimate_pose_from_contour(pts, K_HALF, None, RADIUS, rng=rng, back_hint_px=hint)
    assert res.ok, res.reason
    np.testing.assert_allclose(res.tip, tip, atol=1e-9)
    assert _angle(res.axis, axis) < 1e-8
    n_out = len(c.outline)
    assert np.mean(res.labels[n_out:] == Label.OUTLIER) > 0.6
    assert np.sum(res.labels[:n_out] == Label.BACK) >= 30
    # The silhouette's points: the contour without the back's and the outliers.
    other = np.isin(res.labels, [Label.BACK, Label.OUTLIER])
    np.testing.assert_array_equal(res.silhouette_points, res.contour[~other])


def _quantisation_bound(res, tip, axis, delta_px: float = 0.5) -> np.ndarray:
    """First-order worst case of the least-squares silhouette fit when every contour point
    moves by at most delta_px along the outline normal: |dx_k| <= delta * sum_i |J^+_ki|."""
    used = np.isin(res.labels, [Label.LINE_PLUS, Label.LINE_MINUS, Label.CAP])
    kind = np.zeros(used.sum(), np.int8)
    lab = res.labels[used]
    kind[lab == Label.LINE_PLUS] = 1
    kind[lab == Label.LINE_MINUS] = -1
    rays = np.c_[res.contour[used], np.ones(used.sum())] @ np.linalg.inv(K_HALF).T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    J, m, v = silhouette_jacobian(tip, axis, rays, kind, RADIUS)
    return delta_px * np.abs(np.linalg.pinv(J * F)).sum(axis=1), m, v


@pytest.mark.parametrize("dist", [None, DIST])
@settings(max_examples=10, deadline=None)
@given(pose=visible_poses(), seed=st.integers(0, 2**16))
def test_rendered_mask_is_within_the_quantisation_bound(pose, seed, dist):
    tip, axis = pose
    mask = silhouette_mask(tip, axis, RADIUS, LENGTH, K_HALF, dist, (W, H))
    hint = project_points((tip - 1.2 * LENGTH * axis)[None], K_HALF, dist)[0]
    res = estimate_pose(mask, K_HALF, dist, RADIUS, rng=np.random.default_rng(seed),
                        back_hint_px=hint)
    assert res.ok, res.reason
    bound, m, v = _quantisation_bound(res, tip, axis)
    err = np.r_[res.tip - tip, -(res.axis - axis) @ v, (res.axis - axis) @ m]
    # 1.5x for the second-order terms and the contour normals' own error on the caps.
    assert np.all(np.abs(err) <= 1.5 * bound + 1e-6), (err, bound)


@pytest.mark.slow
@pytest.mark.parametrize("mode", list(ContourMode))
@settings(max_examples=60, deadline=None)
@given(pose=visible_poses(), seed=st.integers(0, 2**16))
def test_rendered_mask_bound_many_poses(pose, seed, mode):
    tip, axis = pose
    mask = silhouette_mask(tip, axis, RADIUS, LENGTH, K_HALF, None, (W, H))
    hint = project_points((tip - 1.2 * LENGTH * axis)[None], K_HALF)[0]
    res = estimate_pose(mask, K_HALF, None, RADIUS, rng=np.random.default_rng(seed),
                        options=LupOptions(contour_mode=mode), back_hint_px=hint)
    assert res.ok, res.reason
    bound, m, v = _quantisation_bound(res, tip, axis)
    err = np.r_[res.tip - tip, -(res.axis - axis) @ v, (res.axis - axis) @ m]
    assert np.all(np.abs(err) <= 1.5 * bound + 1e-6), (err, bound)


def test_long_head_without_hint_uses_the_visible_cap():
    tip, axis = pose_from_params(500, 260, 0.1, 2.6, 0.3)
    mask = silhouette_mask(tip, axis, RADIUS, 0.4, K_HALF, None, (W, H))
    res = estimate_pose(mask, K_HALF, None, RADIUS)
    assert res.ok, res.reason
    assert np.linalg.norm(res.tip - tip) < 1e-3 and _angle(res.axis, axis) < np.deg2rad(1)
    u, v = res.contour.T
    border = (u < 0.6) | (v < 0.6) | (u > W - 1.6) | (v > H - 1.6)
    assert border.sum() > 10  # the head leaves the image ...
    assert np.all(res.labels[border] == Label.OUTLIER)  # ... and truncation is no silhouette


def test_circular_field_of_view_truncation_is_not_silhouette():
    tip, axis = pose_from_params(560, 270, 0.1, np.pi, 0.0)
    mask = silhouette_mask(tip, axis, RADIUS, 0.4, K_HALF, None, (W, H))
    vv, uu = np.mgrid[0:H, 0:W]
    fov = (uu - 479.5) ** 2 + (vv - 269.5) ** 2 < 300**2
    res = estimate_pose(mask & fov, K_HALF, fov_mask=fov)
    assert res.ok, res.reason
    assert np.linalg.norm(res.tip - tip) < 5e-4 and _angle(res.axis, axis) < np.deg2rad(1)
    near_edge = np.abs(np.hypot(*(res.contour - [479.5, 269.5]).T) - 300) < 1.5
    assert near_edge.sum() > 5 and np.all(res.labels[near_edge] == Label.OUTLIER)


@settings(max_examples=6, deadline=None)
@given(pose=visible_poses(), seed=st.integers(0, 2**16))
def test_soft_masks_with_subpixel_edges(pose, seed):
    # An area-coverage mask (4x4 samples per pixel) lets SUBPIXEL find the 0.5 crossing. The
    # 4x4 samples of pixel (u, v) are the pixels (4u + i, 4v + j) of a 4x finer image, whose
    # centres lie at u + (i + 0.5) / 4 - 0.5: the camera 4 K shifted by 1.5 px.
    tip, axis = pose
    K4 = K_HALF * [[4.0], [4.0], [1.0]]
    K4[:2, 2] += 1.5
    fine = silhouette_mask(tip, axis, RADIUS, LENGTH, K4, None, (4 * W, 4 * H))
    soft = fine.reshape(H, 4, W, 4).mean(axis=(1, 3))
    hint = project_points((tip - 1.2 * LENGTH * axis)[None], K_HALF)[0]
    res = estimate_pose(soft, K_HALF, None, RADIUS, rng=np.random.default_rng(seed),
                        options=LupOptions(contour_mode=ContourMode.SUBPIXEL), back_hint_px=hint)
    assert res.ok, res.reason
    bound, m, v = _quantisation_bound(res, tip, axis, delta_px=0.15)
    err = np.r_[res.tip - tip, -(res.axis - axis) @ v, (res.axis - axis) @ m]
    assert np.all(np.abs(err) <= bound + 1e-6), (err, bound)


# --- degenerate input: ok=False with the case named, never an exception ---------------------

def test_empty_and_tiny_masks():
    assert estimate_pose(np.zeros((H, W), bool), K_HALF).reason == "empty_mask"
    tiny = np.zeros((H, W), bool)
    tiny[100:105, 100:110] = True
    assert estimate_pose(tiny, K_HALF).reason == "mask_too_small"
    assert estimate_pose(np.zeros((2, 2), bool), K_HALF).reason == "bad_mask_shape"


def test_several_blobs():
    a = silhouette_mask(*pose_from_params(300, 200, 0.1, 0.3, 0.0), RADIUS, LENGTH, K_HALF,
                        None, (W, H))
    b = silhouette_mask(*pose_from_params(700, 350, 0.1, 2.0, 0.0), RADIUS, LENGTH, K_HALF,
                        None, (W, H))
    res = estimate_pose(a | b, K_HALF)
    assert not res.ok and res.reason == "several_blobs"


def test_end_on_view():
    tip, axis = pose_from_params(480, 270, 0.1, 0.0, np.deg2rad(-88))
    mask = silhouette_mask(tip, axis, RADIUS, LENGTH, K_HALF, None, (W, H))
    res = estimate_pose(mask, K_HALF)
    assert not res.ok and res.reason in {"end_on_view", "no_cylinder_lines", "lines_coincide"}


def test_cap_outside_the_image():
    # Tip beyond the right border, back beyond the left: only the two lines are visible.
    tip, axis = np.array([(1100 - K_HALF[0, 2]) / F * 0.1, 0.0, 0.1]), np.array([1.0, 0, 0])
    mask = silhouette_mask(tip, axis, RADIUS, 0.5, K_HALF, None, (W, H))
    assert mask.any()
    res = estimate_pose(mask, K_HALF)
    assert not res.ok and res.reason == "cap_not_visible"
    # Tip out of view, back cap in view: the hint says the visible cap is the back.
    tip = np.array([(1000 - K_HALF[0, 2]) / F * 0.1, 0.0, 0.1])
    mask = silhouette_mask(tip, axis, RADIUS, 0.06, K_HALF, None, (W, H))
    hint = project_points((tip - 0.08 * axis)[None], K_HALF)[0]
    res = estimate_pose(mask, K_HALF, back_hint_px=hint)
    assert not res.ok and res.reason == "cap_not_visible"


@pytest.mark.parametrize("bad", [np.full((3, 3), np.nan), np.eye(2), "K",
                                 np.array([[600, 0, 480], [0, np.nan, 270], [0, 0, 1]])])
def test_bad_intrinsics(bad):
    mask = silhouette_mask(*pose_from_params(480, 270, 0.1, 0.3, 0.0), RADIUS, LENGTH, K_HALF,
                           None, (W, H))
    assert estimate_pose(mask, bad).reason == "bad_intrinsics"
    assert estimate_pose_from_contour(np.zeros((40, 2)), bad).reason == "bad_intrinsics"


def test_bad_distortion_radius_points_and_hint():
    mask = silhouette_mask(*pose_from_params(480, 270, 0.1, 0.3, 0.0), RADIUS, LENGTH, K_HALF,
                           None, (W, H))
    assert estimate_pose(mask, K_HALF, dist=[np.nan] * 5).reason == "bad_distortion"
    assert estimate_pose(mask, K_HALF, radius=0.0).reason == "bad_radius"
    pts = np.full((40, 2), np.nan)
    assert estimate_pose_from_contour(pts, K_HALF).reason == "bad_points"
    assert estimate_pose_from_contour(np.zeros((3, 2)), K_HALF).reason == "too_few_points"
    assert estimate_pose(mask, K_HALF, back_hint_px=[np.nan, 1]).reason == "bad_hint"


def test_collinear_points_have_no_cylinder():
    t = np.linspace(0, 300, 200)
    pts = np.c_[100 + t, 100 + 0.5 * t]
    res = estimate_pose_from_contour(pts, K_HALF)
    assert not res.ok and res.reason in {"no_cylinder_lines", "lines_coincide", "end_on_view"}


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(0, 400))
def test_random_contours_never_raise(seed, n):
    rng = np.random.default_rng(seed)
    pts = rng.uniform([0, 0], [W, H], size=(n, 2))
    res = estimate_pose_from_contour(pts, K_HALF, None, RADIUS, rng=rng)
    if res.ok:
        assert np.isfinite(res.tip).all() and res.tip[2] > 0
        assert abs(np.linalg.norm(res.axis) - 1) < 1e-9
    else:
        assert res.reason and res.labels.shape == (res.contour.shape[0],)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_random_masks_never_raise(seed):
    rng = np.random.default_rng(seed)
    mask = np.zeros((120, 160), np.uint8)
    for _ in range(rng.integers(1, 4)):
        x, y = rng.integers(0, 150), rng.integers(0, 110)
        mask[y:y + rng.integers(1, 60), x:x + rng.integers(1, 80)] = 255
    K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
    res = estimate_pose(mask, K, None, RADIUS, rng=rng)
    assert res.ok or res.reason


def test_covariance_matches_the_monte_carlo_spread():
    # Gaussian noise along the outline normals: the reported covariance (scaled by the observed
    # residuals) must predict the spread of the estimates over trials.
    tip, axis = pose_from_params(420, 250, 0.09, 0.7, 0.25)
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, None, n_line=60, n_cap=60)
    pts = np.r_[c.line_plus, c.cap, c.line_minus]
    tang = np.gradient(pts, axis=0)
    nrm = np.c_[tang[:, 1], -tang[:, 0]] / np.linalg.norm(tang, axis=1, keepdims=True)
    rng = np.random.default_rng(7)
    m = np.cross(tip, axis)
    m /= np.linalg.norm(m)
    v = np.cross(axis, m)
    est, covs = [], []
    for _ in range(150):
        noisy = pts + rng.normal(0, 0.5, size=len(pts))[:, None] * nrm
        res = estimate_pose_from_contour(noisy, K_HALF, None, RADIUS, rng=rng)
        assert res.ok, res.reason
        est.append(np.r_[res.tip, -(res.axis - axis) @ v, (res.axis - axis) @ m])
        covs.append(res.cov)
    sd_mc = np.std(est, axis=0)
    sd_pred = np.sqrt(np.diag(np.mean(covs, axis=0)))
    np.testing.assert_array_less(sd_mc / sd_pred, 1.6)
    np.testing.assert_array_less(0.6, sd_mc / sd_pred)
