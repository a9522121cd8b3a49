"""Sphere baselines: ellipse + cone (Fitzgibbon, Wong) and the 3-point linear method."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from lup_cases import K_HALF, LENGTH, RADIUS, unit_rays, visible_poses

from algorithms.lup.baselines import (
    sphere_from_ellipse,
    sphere_from_rays,
    sphere_from_rays_batch,
    sphere_ransac,
)
from algorithms.spherocylinder import silhouette_contour


@settings(max_examples=25, deadline=None)
@given(pose=visible_poses())
def test_baselines_are_exact_on_exact_cap_points(pose):
    tip, axis = pose
    cap = silhouette_contour(tip, axis, RADIUS, LENGTH, K_HALF, n_cap=30).cap
    np.testing.assert_allclose(sphere_from_rays(unit_rays(cap), RADIUS), tip, atol=1e-10)
    np.testing.assert_allclose(sphere_from_rays(unit_rays(cap[[2, 14, 27]]), RADIUS), tip,
                               atol=1e-10)
    # fitEllipseDirect works in float32 internally: exact to its precision only.
    np.testing.assert_allclose(sphere_from_ellipse(cap, K_HALF, RADIUS), tip, atol=2e-5)


def test_too_few_or_degenerate_points():
    assert sphere_from_rays(unit_rays(np.array([[1.0, 2.0], [3.0, 4.0]])), RADIUS) is None
    assert sphere_from_ellipse(np.zeros((4, 2)), K_HALF, RADIUS) is None
    same = unit_rays(np.array([[100.0, 100.0]] * 3))
    assert np.isnan(sphere_from_rays_batch(same[None], RADIUS)).all()


def test_sphere_ransac_rejects_outliers():
    rng = np.random.default_rng(0)
    tip = np.array([0.01, -0.005, 0.09])
    cap = silhouette_contour(tip, np.array([0.8, 0.5, 0.2]), RADIUS, LENGTH, K_HALF,
                             n_cap=40).cap
    pts = np.r_[cap, rng.uniform(100, 800, size=(20, 2))]
    c, inl = sphere_ransac(unit_rays(pts), RADIUS, 1.0 / K_HALF[0, 0], rng)
    np.testing.assert_allclose(c, tip, atol=1e-9)
    assert inl[:40].all() and inl[40:].mean() < 0.2
