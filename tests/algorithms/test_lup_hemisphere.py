"""Algorithm 1 and Eq. 3.4-3.5: the minimal and n-point hemisphere solvers."""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from lup_cases import K_HALF, LENGTH, RADIUS, unit_rays, visible_poses

from algorithms.lup import pose_from_lines_and_cap
from algorithms.lup.hemisphere import (
    cap_residuals,
    fit_hemisphere_2pt,
    fit_hemisphere_2pt_batch,
    fit_hemisphere_npt,
)
from algorithms.spherocylinder import silhouette_contour


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


@settings(max_examples=40, deadline=None)
@given(pose=visible_poses(), i=st.integers(0, 49), j=st.integers(0, 49))
def test_minimal_solver_recovers_the_tip_and_satisfies_eq_3_1_to_3_3(pose, i, j):
    tip, axis = pose
    # Pairs mirrored across the plane through the axis and the optical centre are degenerate
    # (see test_mirror_pairs_are_degenerate); keep clear of them.
    assume(abs(i - j) >= 5 and abs(i + j - 49) >= 6)
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, None, n_cap=50)
    s = unit_rays(c.cap)
    est = fit_hemisphere_2pt(s[i], s[j], c.m_plus, c.m_minus, RADIUS)
    assert est is not None
    np.testing.assert_allclose(est, tip, atol=1e-10)
    t_hat = _unit(est)
    alpha = np.arcsin(RADIUS / np.linalg.norm(est))
    for sk in (s[i], s[j]):  # Eq. 3.1
        assert abs(sk @ t_hat - np.cos(alpha)) < 1e-12
    for m in (c.m_plus, c.m_minus):  # Eq. 3.2
        assert abs(m @ t_hat - np.cos(np.pi / 2 + alpha)) < 1e-12
    Q = np.stack([s[i] + c.m_plus, s[i] + c.m_minus, s[j] + c.m_plus], axis=1)
    lam = np.cos(alpha) + np.cos(np.pi / 2 + alpha)  # Eq. 3.3
    np.testing.assert_allclose(Q.T @ t_hat, lam * np.ones(3), atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(v=st.lists(st.floats(-1, 1), min_size=12, max_size=12))
def test_minimal_solver_output_solves_eq_3_3_for_any_input(v):
    a = np.asarray(v).reshape(4, 3) + np.array([0.0, 0.0, 2.0])
    s1, s2, mp, mm = (_unit(x) for x in a)
    mp, mm = mp - np.array([0, 0, 2.0]), mm - np.array([0, 0, 2.0])
    assume(np.linalg.norm(mp) > 0.1 and np.linalg.norm(mm) > 0.1)
    mp, mm = _unit(mp), _unit(mm)
    Q = np.stack([s1 + mp, s1 + mm, s2 + mp], axis=1)
    assume(abs(np.linalg.det(Q)) > 1e-3)
    est = fit_hemisphere_2pt(s1, s2, mp, mm, RADIUS)
    t = np.linalg.solve(Q.T, np.ones(3))
    if np.linalg.norm(t) <= 1.0 or t[2] <= 0:
        assert est is None  # no cone with lambda = 1/|t| < 1 in front of the camera
        return
    assert est is not None
    alpha = np.arcsin(RADIUS / np.linalg.norm(est))
    np.testing.assert_allclose(Q.T @ _unit(est), (np.cos(alpha) - np.sin(alpha)) * np.ones(3),
                               atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(pose=visible_poses())
def test_n_point_least_squares_is_exact_on_exact_data(pose):
    tip, axis = pose
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, None, n_cap=30)
    s = unit_rays(c.cap)
    np.testing.assert_allclose(fit_hemisphere_npt(s, c.m_plus, c.m_minus, RADIUS), tip,
                               atol=1e-10)
    assert np.abs(cap_residuals(s, tip[None], RADIUS)).max() < 1e-12


def test_batch_marks_singular_samples_nan():
    s = _unit(np.array([0.01, 0.0, 1.0]))
    mp, mm = np.array([1.0, 0, 0]), np.array([-1.0, 0, 0])
    out = fit_hemisphere_2pt_batch(np.stack([s, s]), np.stack([s, s]), mp, mm, RADIUS)
    assert np.isnan(out).all()
    assert fit_hemisphere_npt(s[None], mp, mm, RADIUS) is None


def test_mirror_pairs_are_degenerate():
    # A pair symmetric about the plane through the axis and the optical centre leaves the centre
    # free in that plane: Q is singular and the solver declines rather than guess.
    tip = np.array([0.0, 0.0, 0.1])
    c = silhouette_contour(tip, np.array([1.0, 0.0, 0.0]), RADIUS, LENGTH, K_HALF, n_cap=50)
    s = unit_rays(c.cap)
    for i in (2, 10, 20):
        assert fit_hemisphere_2pt(s[i], s[49 - i], c.m_plus, c.m_minus, RADIUS) is None
    assert fit_hemisphere_2pt(s[2], s[30], c.m_plus, c.m_minus, RADIUS) is not None


@settings(max_examples=25, deadline=None)
@given(pose=visible_poses(), n=st.integers(2, 30))
def test_lines_and_cap_give_tip_and_oriented_axis(pose, n):
    tip, axis = pose
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, None, n_cap=32)
    out = pose_from_lines_and_cap(c.m_plus, c.m_minus, unit_rays(c.cap[1:1 + n]), RADIUS)
    assert out is not None
    np.testing.assert_allclose(out[0], tip, atol=1e-9)
    np.testing.assert_allclose(out[1], axis, atol=1e-9)
