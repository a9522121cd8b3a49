"""The fast paths of LUP equal their plain forms: the batched RANSAC estimators, the Python-float
3x3 algebra, the refinement's residuals and Jacobian; and RANSAC over a mock estimator."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from lup_cases import K_HALF, LENGTH, RADIUS, visible_poses

from algorithms.lup import estimate_pose_from_contour
from algorithms.lup.hemisphere import (
    HemisphereEstimator,
    _solve3,
    _sym3_eigenvalues,
    fit_hemisphere_2pt,
    fit_hemisphere_npt,
)
from algorithms.lup.lines import LineEstimator, fit_line_tls
from algorithms.lup.ransac import RansacOptions, draw_samples, ransac
from algorithms.lup.refine import (
    _STEPS,
    axis_frame,
    cross,
    silhouette_jacobian,
    silhouette_residuals,
    tangent_planes_batch,
)
from algorithms.spherocylinder import silhouette_contour


def _rays(px: np.ndarray) -> np.ndarray:
    r = np.c_[px, np.ones(len(px))] @ np.linalg.inv(K_HALF).T
    return r / np.linalg.norm(r, axis=1, keepdims=True)


@settings(max_examples=20, deadline=None)
@given(pose=visible_poses())
def test_batched_hemisphere_generate_equals_the_scalar_solver(pose):
    tip, axis = pose
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, None, n_cap=30)
    s = _rays(c.cap)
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
    s = _rays(c.cap)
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
    rays = _rays(np.r_[c.cap, c.line_minus, c.line_plus])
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
