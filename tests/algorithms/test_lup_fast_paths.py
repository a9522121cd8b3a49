"""The fast paths of LUP equal their plain forms: the batched RANSAC estimators, the Python-float
3x3 algebra, the refinement's residuals and Jacobian; and RANSAC over a mock estimator."""

from __future__ import annotations

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from lup_cases import K_HALF, LENGTH, RADIUS, unit_rays, visible_poses

from algorithms.lup import estimate_pose_from_contour
from algorithms.lup.contour import _outward_normals
from algorithms.lup.hemisphere import (
    HemisphereEstimator,
    _solve3,
    _sym3_eigenvalues,
    cap_residuals,
    fit_hemisphere_2pt,
    fit_hemisphere_npt,
)
from algorithms.lup.lines import LineEstimator, fit_line_tls, interpretation_normal
from algorithms.lup.ransac import RansacOptions, draw_samples, ransac, ransac_pair
from algorithms.lup.refine import (
    _STEPS,
    _inv_spd,
    _Problem,
    _solve_spd,
    axis_frame,
    cross,
    silhouette_jacobian,
    silhouette_residuals,
    tangent_planes_batch,
)
from algorithms.spherocylinder import silhouette_contour, silhouette_mask


@settings(max_examples=20, deadline=None)
@given(pose=visible_poses())
def test_batched_hemisphere_generate_equals_the_scalar_solver(pose):
    tip, axis = pose
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, None, n_cap=30)
    s = unit_rays(c.cap)
    est = HemisphereEstimator(s, c.m_plus, c.m_minus, RADIUS)
    samples = draw_samples(len(s), 2, 200, np.random.default_rng(0))
    scalar = [fit_hemisphere_2pt(s[i], s[j], c.m_plus, c.m_minus, RADIUS) for i, j in samples]
    expected = np.array([x for x in scalar if x is not None]).reshape(-1, 3)
    got = est.generate(samples)
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(pose=visible_poses())
def test_npt_normal_equations_equal_lstsq(pose):
    tip, axis = pose
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, None, n_cap=30)
    s = unit_rays(c.cap)
    w = np.random.default_rng(1).uniform(0.2, 1.0, len(s))
    for weights in (None, w):
        QT = np.r_[s + c.m_plus, s + c.m_minus]
        rhs = np.ones(len(QT))
        if weights is not None:
            sw = np.sqrt(np.r_[weights, weights])
            QT, rhs = QT * sw[:, None], rhs * sw
        t = np.linalg.lstsq(QT, rhs, rcond=None)[0]
        lam = 1.0 / np.linalg.norm(t)
        d = RADIUS / np.sin(0.5 * np.arcsin(1.0 - lam * lam))
        np.testing.assert_allclose(fit_hemisphere_npt(s, c.m_plus, c.m_minus, RADIUS, weights),
                                   d * t * lam, rtol=1e-9, atol=1e-12)  # atol: zero components


def test_python_3x3_algebra_equals_numpy():
    rng = np.random.default_rng(2)
    for _ in range(200):
        M = rng.normal(size=(3, 3))
        A = M @ M.T * 10.0 ** rng.uniform(-3, 3)
        np.testing.assert_allclose(_sym3_eigenvalues(A.tolist()), np.linalg.eigvalsh(A),
                                   rtol=1e-8, atol=1e-12 * np.abs(A).max())
        b = rng.normal(size=3)
        np.testing.assert_allclose(_solve3(A.tolist(), b.tolist()), np.linalg.solve(A, b),
                                   rtol=1e-6)
    assert _solve3([[1.0, 2, 3], [2, 4, 6], [0, 0, 1]], [1.0, 1, 1]) is None


def test_line_fast_paths():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(50, 2)) * [30.0, 1.0] + [400.0, 200.0]
    d = pts - pts.mean(0)
    n = np.linalg.eigh(d.T @ d)[1][:, 0]
    line = fit_line_tls(pts)
    assert abs(abs(line[:2] @ n) - 1.0) < 1e-12
    assert abs(line @ np.r_[pts.mean(0), 1.0]) < 1e-9
    hom = np.c_[pts, np.ones(len(pts))]
    models = LineEstimator(pts).generate(draw_samples(50, 2, 16, rng))
    np.testing.assert_array_equal(LineEstimator(pts, hom).residuals(models),
                                  np.abs(models @ hom.T))
    a, b = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(cross(a, b), np.cross(a, b), rtol=1e-15)


@settings(max_examples=15, deadline=None)
@given(pose=visible_poses())
def test_refinement_jacobian_is_the_forward_difference_of_the_residuals(pose):
    tip, axis = pose
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, None, n_line=20, n_cap=20)
    rays = unit_rays(np.r_[c.cap, c.line_minus, c.line_plus])
    kind = np.r_[np.zeros(20), -np.ones(20), np.ones(20)].astype(np.int8)
    m, v = axis_frame(tip, axis)
    x0 = np.r_[tip, 0.0, 0.0]
    probes = x0 + np.vstack([np.zeros(5), np.diag(_STEPS)])
    R = silhouette_residuals(probes, rays, kind, RADIUS, (axis, m, v))
    J_ref = ((R[1:] - R[0]) / _STEPS[:, None]).T
    J, m2, v2 = silhouette_jacobian(tip, axis, rays, kind, RADIUS)
    np.testing.assert_allclose(m2, m)
    np.testing.assert_allclose(v2, v)
    np.testing.assert_allclose(J, J_ref, rtol=1e-6, atol=1e-6 * np.abs(J_ref).max())
    mp, mm, ok = tangent_planes_batch(tip[None], axis[None], RADIUS)
    assert ok.all()
    np.testing.assert_allclose(mp[0], c.m_plus, atol=1e-12)
    np.testing.assert_allclose(mm[0], c.m_minus, atol=1e-12)


class _MeanEstimator:
    """Mock: 1-D data, the model is one value, the residual its distance; refine = mean."""

    sample_size = 1

    def __init__(self, data: np.ndarray) -> None:
        self.data = data

    @property
    def num_data(self) -> int:
        return self.data.shape[0]

    def generate(self, samples: np.ndarray) -> np.ndarray:
        return self.data[samples[:, 0]][:, None]

    def residuals(self, models: np.ndarray) -> np.ndarray:
        return np.abs(models[:, :1] - self.data[None, :])

    def refine(self, model: np.ndarray, inliers: np.ndarray) -> np.ndarray | None:
        return np.array([self.data[inliers].mean()])


def test_ransac_with_a_mock_estimator_is_seeded_and_robust():
    rng = np.random.default_rng(4)
    data = np.r_[rng.normal(3.0, 0.01, 60), rng.uniform(-50, 50, 40)]
    opts = RansacOptions(threshold=0.05, batch_size=8)
    a = ransac(_MeanEstimator(data), opts, np.random.default_rng(9))
    b = ransac(_MeanEstimator(data), opts, np.random.default_rng(9))
    assert a is not None and b is not None
    assert a.model[0] == b.model[0] and np.array_equal(a.inliers, b.inliers)
    assert a.num_samples == b.num_samples
    assert abs(a.model[0] - 3.0) < 0.01 and a.refined
    assert a.inliers[:60].mean() > 0.95 and a.inliers[60:].sum() <= 2
    assert ransac(_MeanEstimator(data[:0]), opts, np.random.default_rng(0)) is None


@settings(max_examples=10, deadline=None)
@given(pose=visible_poses())
def test_same_seed_same_pose(pose):
    tip, axis = pose
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, None)
    pts = np.r_[c.line_plus, c.cap, c.line_minus]
    pts = pts + np.random.default_rng(5).normal(0, 0.3, pts.shape)
    r1 = estimate_pose_from_contour(pts, K_HALF, None, RADIUS, rng=np.random.default_rng(11))
    r2 = estimate_pose_from_contour(pts, K_HALF, None, RADIUS, rng=np.random.default_rng(11))
    assert r1.ok == r2.ok and r1.reason == r2.reason
    np.testing.assert_array_equal(r1.tip, r2.tip)
    np.testing.assert_array_equal(r1.cov, r2.cov)
    np.testing.assert_array_equal(r1.labels, r2.labels)


def test_rays_closed_form_inverse_equals_inv():
    from algorithms.lup.pipeline import _rays

    px = np.random.default_rng(6).uniform(0, 960, (30, 2))
    hom = np.c_[px, np.ones(len(px))]
    for K in (K_HALF, np.array([[600.0, 0.3, 480], [0, 610, 270], [0, 0, 1]]),
              np.array([[600.0, 0.0, 480], [0.5, 610, 270], [0, 0, 1]])):
        ref = hom @ np.linalg.inv(K).T
        np.testing.assert_allclose(_rays(hom, K),
                                   ref / np.linalg.norm(ref, axis=1, keepdims=True), atol=1e-15)


def test_pair_samples_are_distinct_in_range_and_uniform():
    rng = np.random.default_rng(12)
    for n in (2, 3, 7, 50):
        s = draw_samples(n, 2, 4000, rng)
        assert s.dtype == np.int64 and s.shape == (4000, 2)
        assert (s >= 0).all() and (s < n).all() and (s[:, 0] != s[:, 1]).all()
    s = draw_samples(5, 2, 40000, rng)
    freq = np.bincount(s[:, 0] * 5 + s[:, 1], minlength=25).reshape(5, 5)
    off = freq[~np.eye(5, dtype=bool)]  # 20 ordered pairs, 2000 expected each
    assert np.abs(off - 2000).max() < 5 * np.sqrt(2000)
    assert (draw_samples(9, 1, 500, rng) < 9).all()
    a = draw_samples(30, 2, 64, np.random.default_rng(3))
    np.testing.assert_array_equal(a, draw_samples(30, 2, 64, np.random.default_rng(3)))


def test_ransac_pair_finds_both_models_of_a_mock_problem():
    rng = np.random.default_rng(13)
    data = np.r_[rng.normal(3.0, 0.01, 50), rng.normal(-7.0, 0.01, 30), rng.uniform(-50, 50, 20)]
    opts = RansacOptions(threshold=0.05, batch_size=8)
    first, second = ransac_pair(_MeanEstimator(data), opts, np.random.default_rng(9))
    assert first is not None and second is not None
    assert abs(first.model[0] - 3.0) < 0.01 and abs(second.model[0] + 7.0) < 0.01
    assert not (first.inliers & second.inliers).any()
    assert second.inliers[50:80].mean() > 0.95 and second.inliers[:50].sum() == 0
    # The first model is exactly the plain RANSAC's (same generator, same draws).
    plain = ransac(_MeanEstimator(data), opts, np.random.default_rng(9))
    assert plain is not None and plain.model[0] == first.model[0]
    np.testing.assert_array_equal(plain.inliers, first.inliers)
    again = ransac_pair(_MeanEstimator(data), opts, np.random.default_rng(9))
    assert again[1] is not None and again[1].model[0] == second.model[0]
    # Too few data left for a second model.
    only, none = ransac_pair(_MeanEstimator(data[:50]), opts, np.random.default_rng(1),
                             min_rest=5)
    assert only is not None and none is None


@settings(max_examples=15, deadline=None)
@given(pose=visible_poses())
def test_ransac_pair_gives_the_two_lines_of_a_silhouette(pose):
    tip, axis = pose
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, None, n_line=40, n_cap=20)
    pts = np.r_[c.line_plus, c.cap, c.line_minus]
    pts = pts + np.random.default_rng(5).normal(0, 0.2, pts.shape)
    first, second = ransac_pair(LineEstimator(pts), RansacOptions(threshold=1.5),
                                np.random.default_rng(2), min_rest=8)
    assert first is not None and second is not None
    near = []
    for res in (first, second):
        # Each is one of the two true lines, not a mix of both: the true line's points lie on it.
        d = [np.median(np.abs(np.c_[q, np.ones(len(q))] @ res.model))
             for q in (c.line_plus, c.line_minus)]
        assert min(d) < 1.0
        near.append(int(np.argmin(d)))
        assert res.inliers.sum() >= 30
    assert sorted(near) == [0, 1]


def test_single_centre_cap_residuals_equal_the_batched_form():
    rng = np.random.default_rng(14)
    rays = rng.normal(size=(80, 3)) + [0.0, 0.0, 8.0]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    centres = rng.normal(size=(5, 3)) * 0.01 + [0.0, 0.0, 0.1]
    both = cap_residuals(rays, centres, RADIUS)
    for i in range(5):
        np.testing.assert_allclose(cap_residuals(rays, centres[i:i + 1], RADIUS)[0], both[i],
                                   rtol=0, atol=1e-13)


def test_lapack_solves_equal_numpy_and_fall_back():
    rng = np.random.default_rng(15)
    M = rng.normal(size=(5, 5))
    A = M @ M.T + 0.1 * np.eye(5)
    b = rng.normal(size=5)
    np.testing.assert_allclose(_solve_spd(A, b), np.linalg.solve(A, b), rtol=1e-10)
    np.testing.assert_allclose(_inv_spd(A), np.linalg.inv(A), rtol=1e-10, atol=1e-12)
    S = np.ones((5, 5))  # singular: Cholesky fails, numpy too
    assert _solve_spd(S, b) is None
    assert np.isnan(_inv_spd(S)).all()
    N = -A  # not positive definite but regular: numpy's general solver answers
    np.testing.assert_allclose(_solve_spd(N, b), np.linalg.solve(N, b), rtol=1e-10)
    np.testing.assert_allclose(_inv_spd(N), np.linalg.inv(N), rtol=1e-10, atol=1e-12)


def test_python_interpretation_normal_equals_the_matrix_form():
    rng = np.random.default_rng(16)
    for _ in range(20):
        line = rng.normal(size=3)
        line /= np.linalg.norm(line[:2])
        m = K_HALF.T @ line
        np.testing.assert_allclose(interpretation_normal(line, K_HALF), m / np.linalg.norm(m),
                                   rtol=1e-14, atol=1e-15)


@settings(max_examples=20, deadline=None)
@given(pose=visible_poses(), step=st.integers(1, 4))
def test_normals_oriented_by_the_signed_area_equal_the_centroid_test(pose, step):
    tip, axis = pose
    mask = silhouette_mask(tip, axis, RADIUS, LENGTH, K_HALF, None, (960, 540))
    cs, _ = cv2.findContours(mask.view(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    c = max(cs, key=len)
    full = c[:, 0, :].astype(np.float64)
    idx = np.arange(0, len(full), step)
    for contour in (full, full[::-1].copy()):  # both orientations of the border
        area = cv2.contourArea(contour.astype(np.float32), True)
        np.testing.assert_array_equal(_outward_normals(contour, idx, 3, area),
                                      _outward_normals(contour, idx, 3))


def test_refinement_residuals_where_a_probe_has_no_tangent_planes():
    # A tip whose distance from the optical axis line through the head axis is just the radius:
    # some forward-difference probes have no tangent planes; their line residuals are _BIG.
    axis = np.array([0.0, 0.0, 1.0])
    tip = np.array([RADIUS * (1 + 5e-6), 0.0, 0.1])
    rays = np.random.default_rng(17).normal(size=(12, 3)) * 0.01 + [0.0, 0.0, 1.0]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    kind = np.array([1, 1, 1, 1, -1, -1, -1, -1, 0, 0, 0, 0], np.int8)
    m, v = axis_frame(np.array([0.0, 0.05, 0.1]), axis)  # any frame perpendicular to the axis
    x0 = np.r_[tip, 0.0, 0.0]
    probes = x0 + np.vstack([np.zeros(5), np.diag(_STEPS) * [-1e3, 1, 1, 1, 1]])
    prob = _Problem(rays, kind, RADIUS, (axis, m, v))
    order = prob.order(kind)
    for x in probes:
        r, JT = prob.evaluate(x)
        R = silhouette_residuals(x + np.vstack([np.zeros(5), np.diag(_STEPS)]), rays, kind,
                                 RADIUS, (axis, m, v))
        np.testing.assert_allclose(r, R[0][order], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(JT, ((R[1:] - R[0]) / _STEPS[:, None])[:, order],
                                   rtol=1e-6, atol=1e-6 * np.abs(JT).max())
