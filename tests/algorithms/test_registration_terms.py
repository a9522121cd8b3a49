"""Cost terms C2-C9 on hand-computable configurations, Jacobians against finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from algorithms.registration import terms
from algorithms.registration.geometry import (
    SurfaceIndex,
    head_pose,
    probe_samples,
    project,
    query_surface,
    section,
    transducer_samples,
    xi_from_axis,
    xi_theta_from_pose,
)
from algorithms.spherocylinder import silhouette_contour

K = np.array([[617.5, 0.0, 479.5], [0.0, 617.5, 269.5], [0.0, 0.0, 1.0]])
SPHERE = trimesh.creation.icosphere(subdivisions=4)
R_LIVER = 0.05
C_LIVER = np.array([0.0, 0.0, 0.20])
V_LIVER = np.asarray(SPHERE.vertices) * R_LIVER + C_LIVER
F_LIVER = np.asarray(SPHERE.faces, dtype=np.int64)
RADIUS, HEAD = 0.005, 0.030


def test_euler_pose_round_trip() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        xi = np.concatenate([rng.uniform(-1.2, 1.2, 2), rng.normal(0, 0.1, 3)])
        th = rng.uniform(-3, 3)
        xi2, th2 = xi_theta_from_pose(head_pose(xi, th))
        np.testing.assert_allclose(xi2, xi, atol=1e-9)
        assert np.isclose(np.angle(np.exp(1j * (th2 - th))), 0.0, atol=1e-9)
        axis = head_pose(xi, th)[:3, 2]
        np.testing.assert_allclose(xi_from_axis(xi[2:], axis), xi, atol=1e-9)


def test_probe_samples_cover_the_head_uniformly() -> None:
    p = probe_samples(RADIUS, HEAD, 520)
    assert p.shape == (520, 3)
    # On the surface: cylinder radius r for z <= 0, distance r to the tip centre for z >= 0.
    rad = np.where(p[:, 2] <= 0, np.hypot(p[:, 0], p[:, 1]), np.linalg.norm(p, axis=1))
    np.testing.assert_allclose(rad, RADIUS, atol=1e-12)
    assert p[:, 2].min() >= -HEAD and p[:, 2].max() <= RADIUS
    t = transducer_samples(RADIUS, 0.001, 0.028, 32)
    assert t.shape == (32, 3) and np.allclose(t[:, 0], RADIUS)


def test_polyline_residuals_zero_on_the_projection_and_offset() -> None:
    X = np.column_stack([np.linspace(-0.03, 0.03, 20), np.zeros(20), np.full(20, 0.2)])
    uv = X[:, :2] / X[:, 2:] * 617.5 + [479.5, 269.5]
    q = uv[2:-2:3] + [0.3, 0.0]  # on the (horizontal) line: only an along-line shift
    r, _ = terms.polyline_residuals(X, q, K)
    assert np.abs(r).max() < 1e-9
    r, _ = terms.polyline_residuals(X, q + [0.0, 5.0], K)
    np.testing.assert_allclose(np.abs(r.reshape(-1, 2)[:, 1]), 5.0, atol=1e-9)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_polyline_jacobian_is_the_gradient_of_the_squared_residual(seed: int) -> None:
    rng = np.random.default_rng(seed)
    X = np.column_stack([np.linspace(-0.03, 0.03, 12), rng.normal(0, 0.005, 12),
                         0.2 + rng.normal(0, 0.01, 12)])
    q = rng.uniform([300, 200], [650, 340], (15, 2))
    r, J = terms.polyline_residuals(X, q, K)
    g = 2 * J.T @ r
    d = rng.normal(size=X.shape)
    h = 1e-8

    def f(Y: np.ndarray) -> float:
        return float((terms.polyline_residuals(Y, q, K)[0] ** 2).sum())

    fd = (f(X + h * d) - f(X - h * d)) / (2 * h)
    assert g @ d.ravel() == pytest.approx(fd, rel=1e-4, abs=1e-3)


def test_silhouette_of_a_sphere() -> None:
    # The sphere's silhouette is a circle of radius f tan(asin(R / |c|)) about the image of c.
    rad = 617.5 * np.tan(np.arcsin(R_LIVER / 0.2))
    a = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    q = np.column_stack([479.5 + rad * np.cos(a), 269.5 + rad * np.sin(a)])
    r, J = terms.silhouette_residuals(V_LIVER, F_LIVER, q, K)
    assert np.abs(r).mean() < 1.0  # point-to-tangent: only the chord error of the mesh
    r2, _ = terms.silhouette_residuals(V_LIVER * 1.05 - 0.05 * C_LIVER, F_LIVER, q, K)
    assert np.abs(r2).mean() > 5.0  # a 5 % larger sphere has a ~7 px wider silhouette
    # Gauss-Newton Jacobian: the derivative with the match and the normal nu held fixed.
    v = J.indices[::3] // 3  # the matched vertex of each point
    uv0, Jp = project(V_LIVER[v], K)
    blocks = J.data.reshape(-1, 3)
    nu = np.array([np.linalg.lstsq(Jp[k].T, -blocks[k], rcond=None)[0] for k in range(len(v))])
    np.testing.assert_allclose(np.linalg.norm(nu, axis=1), 1.0, atol=1e-9)
    # nu is the outward radial direction of the image circle, and r = nu . (q - Pi(X_v)).
    radial = (uv0 - [479.5, 269.5]) / np.linalg.norm(uv0 - [479.5, 269.5], axis=1)[:, None]
    assert np.einsum("ki,ki->k", nu, radial).min() > 0.99
    np.testing.assert_allclose(r, np.einsum("ki,ki->k", nu, q - uv0), atol=1e-9)
    # J has one 1x3 block per point, at the matched contour vertex, all contour vertices.
    cv = set(terms.outline_vertices(V_LIVER, F_LIVER, K)[0].tolist())
    assert set((J.indices // 3).tolist()) <= cv and np.all(np.diff(J.indptr) == 3)
    assert terms.c2_landmarks([r], len(q)) < 1.0


def test_c3_zero_on_the_model_outline_and_grows_with_offset() -> None:
    xi = xi_from_axis(np.array([0.01, 0.0, 0.15]), np.array([0.8, 0.1, 0.3]))
    axis = head_pose(xi, 0.0)[:3, 2]
    sil = silhouette_contour(xi[2:], axis, RADIUS, HEAD, K, None)
    # Only the chord error of the model outline's polygon (40 points per part).
    assert terms.c3_probe_reprojection(xi, sil.outline, K, RADIUS, HEAD) < 0.05 * len(sil.outline)
    moved = xi + np.array([0, 0, 0.002, 0, 0])
    c = terms.c3_probe_reprojection(moved, sil.outline, K, RADIUS, HEAD)
    assert c / len(sil.outline) > 3.0  # 2 mm at 15 cm is ~8 px
    behind = xi.copy()
    behind[4] = -0.1
    assert terms.c3_probe_reprojection(behind, sil.outline, K, RADIUS, HEAD) == np.inf


def _probe_on_sphere(gap: float, theta_extra: float = 0.0) -> tuple[np.ndarray, float]:
    """A probe lying along +y on top of the sphere (towards -z, the camera), transducer down."""
    tip = C_LIVER + np.array([0.0, 0.012, -(R_LIVER + RADIUS + gap)])
    xi = xi_from_axis(tip, np.array([0.0, 1.0, 0.0]))
    # theta: the head +x (towards the transducer) points to +z, into the sphere.
    R0 = head_pose(xi, 0.0)[:3, :3]
    theta = np.arctan2(np.array([0, 0, 1.0]) @ R0[:, 1], np.array([0, 0, 1.0]) @ R0[:, 0])
    return xi, float(theta + theta_extra)


def test_c4_inside_costs_outside_does_not() -> None:
    samples = probe_samples(RADIUS, HEAD)
    xi, th = _probe_on_sphere(0.002)
    out = terms.probe_points_cam(xi, th, samples)
    assert terms.c4_non_collision(out, V_LIVER, F_LIVER) == 0
    xi_in, _ = _probe_on_sphere(-0.004)
    inside = terms.probe_points_cam(xi_in, th, samples)
    n_in = terms.c4_non_collision(inside, V_LIVER, F_LIVER)
    truth = np.sum(np.linalg.norm(inside - C_LIVER, axis=1) < R_LIVER)
    assert n_in > 0 and abs(n_in - truth) <= 3
    r4, r5, _, _, _ = terms.contact_residuals(out, V_LIVER, F_LIVER)
    assert np.all(r4 == 0)
    # C5 against the exact sphere distance (mesh chord error < 0.1 mm).
    exact = np.abs(np.linalg.norm(out - C_LIVER, axis=1) - R_LIVER).sum()
    assert terms.c5_contact_position(out, V_LIVER, F_LIVER) == pytest.approx(exact, rel=0.02)
    assert r5.sum() == pytest.approx(exact, rel=0.02)


def test_signed_distance_sign_and_value() -> None:
    rng = np.random.default_rng(2)
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radii = rng.uniform(0.02, 0.08, 200)
    p = C_LIVER + dirs * radii[:, None]
    q = query_surface(p, V_LIVER, F_LIVER)
    np.testing.assert_allclose(q.signed, radii - R_LIVER, atol=2e-4)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_contact_jacobians_match_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    xi, th = _probe_on_sphere(float(rng.uniform(-0.004, 0.003)))
    p = terms.probe_points_cam(xi, th, probe_samples(RADIUS, HEAD, 60))
    r4, r5, J4, J5, _ = terms.contact_residuals(p, V_LIVER, F_LIVER)
    d = rng.normal(size=V_LIVER.shape) * 1e-8
    a4, a5, _, _, _ = terms.contact_residuals(p, V_LIVER + d, F_LIVER)
    b4, b5, _, _, _ = terms.contact_residuals(p, V_LIVER - d, F_LIVER)
    # Exact except where the closest feature switches (a measure-zero kink): allow one point.
    assert np.sum(~np.isclose((a5 - b5) / 2, J5 @ d.ravel(), rtol=1e-4, atol=1e-13)) <= 1
    assert np.sum(~np.isclose((a4 - b4) / 2, J4 @ d.ravel(), rtol=1e-4, atol=1e-13)) <= 1
    assert np.any(r4 > 0) == bool(np.any(J4.getnnz(axis=1)))


def test_c6_zero_when_the_transducer_faces_the_surface() -> None:
    trans = transducer_samples(RADIUS, 0.001, 0.028)
    xi, th = _probe_on_sphere(0.0)
    c = terms.c6_transducer_orientation(xi, th, trans, V_LIVER, F_LIVER)
    # On a sphere the normals under a straight 28 mm transducer fan out by up to ~16 deg.
    trans_p = terms.probe_points_cam(xi, th, trans)
    exact = np.arccos(np.clip(((trans_p - C_LIVER) / np.linalg.norm(trans_p - C_LIVER, axis=1,
                                keepdims=True)) @ terms.transducer_direction(xi, th), -1, 1)).sum()
    assert c == pytest.approx(exact, abs=0.02 * 32)
    c90 = terms.c6_transducer_orientation(xi, th + np.pi / 2, trans, V_LIVER, F_LIVER)
    assert c90 > c + 32 * 1.2


def _box_tumour() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions=3)
    return np.asarray(m.vertices) * 0.01 + [0.0, 0.0, 0.2], np.asarray(m.faces, dtype=np.int64)


T_HEAD_US0 = np.array([[0.0, 1, 0, RADIUS], [0, 0, -1, 0], [-1, 0, 0, -0.001], [0, 0, 0, 1]])


def test_tumour_profile_matching_costs_zero_and_c8_measures_the_shift() -> None:
    V, F = _box_tumour()
    xi = xi_from_axis(np.array([-0.008, 0.003, 0.2]), np.array([0.0, 1.0, 0.0]))
    T = terms.T_cam_us(xi, 0.0, 0.0, T_HEAD_US0)
    sl = terms.slice_tumour(V, F, T)
    assert len(sl.points) > 30  # a ~6 cm circumference at 1 mm
    prof = sl.points.copy()
    assert terms.c7_profile_shape(prof, sl) == pytest.approx(0.0, abs=1e-12)
    assert terms.c8_profile_position(prof, sl) == pytest.approx(0.0, abs=2e-4)
    shifted = prof + [0.003, -0.004]
    assert terms.c7_profile_shape(shifted, sl) == pytest.approx(0.0, abs=1e-12)
    assert terms.c8_profile_position(shifted, sl) == pytest.approx(0.005, abs=3e-4)
    # The section radius: plane at x_us-depth from the centre.
    r, _ = terms.c8_residuals(shifted, V, F, T)
    assert np.linalg.norm(r) == pytest.approx(terms.c8_profile_position(shifted, sl), abs=1e-9)
    # A profile twice as large does not match.
    big = 2.0 * (prof - prof.mean(0)) + prof.mean(0)
    assert terms.c7_profile_shape(big, sl) > 0.003
    # A plane that misses the tumour: penalty plus the distance.
    far = terms.T_cam_us(xi + np.array([0, 0, 0, 0, 0.05]), 0.0, 0.0, T_HEAD_US0)
    sl_far = terms.slice_tumour(V, F, far)
    assert sl_far.points.shape == (0, 2)
    assert terms.c7_profile_shape(prof, sl_far) > 0.05
    # ... and C8's least-squares form pulls towards the tumour's centroid instead.
    r_far, J_far = terms.c8_residuals(prof, V, F, far)
    p_bar = far[:3, :3] @ [*prof.mean(0), 0.0] + far[:3, 3]
    np.testing.assert_allclose(r_far, p_bar - V.mean(0), atol=1e-12)
    d = np.random.default_rng(0).normal(size=V.shape) * 1e-6
    np.testing.assert_allclose(terms.c8_residuals(prof, V + d, F, far)[0] - r_far,
                               J_far @ d.ravel(), atol=1e-12)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_c8_jacobian_matches_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    V, F = _box_tumour()
    V = V + rng.normal(0, 5e-4, V.shape)
    xi = xi_from_axis(np.array([-0.008, rng.uniform(-0.005, 0.005), 0.2]),
                      np.array([0.0, 1.0, 0.0]))
    T = terms.T_cam_us(xi, float(rng.uniform(-0.5, 0.5)), 0.0, T_HEAD_US0)
    prof = rng.normal(0, 0.005, (40, 2)) + [0.01, 0.02]
    r, J = terms.c8_residuals(prof, V, F, T)
    # C8 is piecewise smooth (the section's edges change where the plane crosses a vertex):
    # a step of 1e-9 m keeps the central difference on one piece (1e-8 m crossed a kink
    # for seed 27837).
    d = rng.normal(size=V.shape) * 1e-9
    rp, _ = terms.c8_residuals(prof, V + d, F, T)
    rm, _ = terms.c8_residuals(prof, V - d, F, T)
    np.testing.assert_allclose((rp - rm) / 2, J @ d.ravel(), atol=1e-14)


def test_section_of_a_sphere_is_a_circle() -> None:
    sec = section(V_LIVER, F_LIVER, C_LIVER + [0, 0, 0.03], np.array([0, 0, 1.0]))
    rad = np.linalg.norm(sec.ends[..., :2] - C_LIVER[:2], axis=-1)
    np.testing.assert_allclose(rad, 0.04, atol=5e-4)
    assert sec.length() == pytest.approx(2 * np.pi * 0.04, rel=0.01)


@pytest.mark.parametrize("cut", ["border", "uncoupled"])
def test_tumour_leaving_the_image_is_compared_inside_the_field_of_view_only(cut: str) -> None:
    # The US image shows only x_us <= w of the section: the image ends there ("border"), or
    # the transducer's elements beyond it are not coupled and image nothing ("uncoupled").
    # The mask's outline then runs along that edge. Without the field of view C7 / C8 see a
    # shift that is not there.
    V, F = _box_tumour()
    V = V + np.random.default_rng(2).normal(0, 5e-4, V.shape)  # no vertex on the plane
    xi = xi_from_axis(np.array([-0.008, 0.003, 0.2]), np.array([0.0, 1.0, 0.0]))
    T = terms.T_cam_us(xi, 0.0, 0.0, T_HEAD_US0)
    full = terms.slice_tumour(V, F, T, spacing=2e-4)
    w = float(full.centroid[0]) + 0.003
    fov = np.array([w, 0.06])
    if cut == "uncoupled":
        width = float(full.points[:, 0].max()) + 0.005
        fov = terms.FieldOfView(width, 0.06, np.linspace(0.0, width, 300) <= w)
    border_y = full.points[full.points[:, 0] > w, 1]
    border = np.column_stack([np.full(20, w), np.linspace(border_y.min(), border_y.max(), 20)])
    seen = np.vstack([full.points[full.points[:, 0] <= w], border])  # what the image shows
    prof = terms.profile_in_fov(seen, fov)
    assert len(prof) < len(seen) and np.all(prof[:, 0] < w - 2e-4)
    assert terms.c8_profile_position(seen, terms.slice_tumour(V, F, T)) > 0.002
    sl = terms.slice_tumour(V, F, T, fov=fov)
    assert np.all(sl.points[:, 0] <= w)
    assert terms.c7_profile_shape(prof, sl) < 5e-4
    assert terms.c8_profile_position(prof, sl) < 5e-4
    r, J = terms.c8_residuals(prof, V, F, T, fov=fov)
    assert np.linalg.norm(r) == pytest.approx(terms.c8_profile_position(prof, sl), abs=1e-9)
    d = np.random.default_rng(1).normal(size=V.shape) * 1e-8
    rp, _ = terms.c8_residuals(prof, V + d, F, T, fov=fov)
    rm, _ = terms.c8_residuals(prof, V - d, F, T, fov=fov)
    np.testing.assert_allclose((rp - rm) / 2, J @ d.ravel(), atol=1e-13)
    # A section wholly outside the image is a miss, at its distance from the image.
    out = terms.slice_tumour(V, F, T, fov=np.array([float(full.points[:, 0].min()) - 0.002,
                                                    0.06]))
    assert out.points.shape == (0, 2) and out.miss >= 0.002 - 1e-4


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 2e-3))
def test_the_field_of_view_shows_the_coupled_columns_only(seed: int, margin: float) -> None:
    rng = np.random.default_rng(seed)
    n, width, depth = 40, 0.02, 0.05
    cols = rng.random(n) < 0.6
    fov = terms.FieldOfView(width, depth, cols)
    xy = rng.uniform([-0.002, -0.002], [width + 0.002, depth + 0.002], (500, 2))
    inside = terms.in_fov(xy, np.array([width, depth]), margin)
    pitch = width / (n - 1)
    # A point is shown when every column within `margin` of it is coupled.
    lo = np.clip(np.rint((xy[:, 0] - margin) / pitch).astype(int), 0, n - 1)
    hi = np.clip(np.rint((xy[:, 0] + margin) / pitch).astype(int), 0, n - 1)
    expected = inside & np.array([cols[a:b + 1].all() for a, b in zip(lo, hi, strict=True)])
    np.testing.assert_array_equal(fov.contains(xy, margin), expected)
    np.testing.assert_array_equal(terms.FieldOfView(width, depth).contains(xy, margin), inside)


def test_c9_is_the_distance_of_the_profile_to_the_tumour_surface() -> None:
    # A 10 mm sphere cut by the US plane at d from its centre: the section is the circle of
    # radius sqrt(R^2 - d^2). A profile of that circle lies on the surface (C9 = 0); the
    # same profile with the tumour moved by s along the plane normal lies sqrt(r^2 + (d -
    # s)^2) - R from it, which C7 and C8 (centred, in-plane) do not see while the plane
    # still cuts the tumour symmetrically.
    V, F = _box_tumour()
    c, R = V.mean(0), 0.01
    xi = xi_from_axis(np.array([-0.008, 0.003, 0.2]), np.array([0.0, 1.0, 0.0]))
    T = terms.T_cam_us(xi, 0.0, 0.0, T_HEAD_US0)
    d = float(T[:3, 2] @ (c - T[:3, 3]))
    prof = terms.slice_tumour(V, F, T).points
    Q = terms.us_points_cam(prof, T)
    np.testing.assert_allclose((Q - T[:3, 3]) @ T[:3, 2], 0.0, atol=1e-12)  # in the plane
    assert terms.c9_profile_surface(Q, SurfaceIndex(V, F)) == pytest.approx(0.0, abs=2e-4)
    r = np.sqrt(R**2 - d**2)
    for s in (0.002, -0.003):
        moved = V + s * T[:3, 2]
        expected = np.sqrt(r**2 + (d - s) ** 2) - R
        c9 = terms.c9_profile_surface(Q, SurfaceIndex(moved, F))
        assert c9 == pytest.approx(abs(expected), abs=3e-4)
        r9, _ = terms.c9_residuals(Q, moved, F)
        assert np.median(r9) == pytest.approx(expected, abs=3e-4)  # signed: > 0 outside
    assert terms.c9_profile_surface(np.zeros((0, 3)), SurfaceIndex(V, F)) == 0.0


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_c9_jacobian_matches_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    V, F = _box_tumour()
    V = V + rng.normal(0, 5e-4, V.shape)
    Q = V.mean(0) + rng.normal(0, 0.008, (50, 3))
    r, J = terms.c9_residuals(Q, V, F)
    d = rng.normal(size=V.shape) * 1e-9
    rp, _ = terms.c9_residuals(Q, V + d, F)
    rm, _ = terms.c9_residuals(Q, V - d, F)
    # Exact except where the closest feature switches (a measure-zero kink): allow one point.
    assert np.sum(~np.isclose((rp - rm) / 2, J @ d.ravel(), rtol=1e-4, atol=1e-14)) <= 1


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(2e-4, 2e-3))
def test_thin_polyline_keeps_one_point_per_spacing_of_length(seed: int, spacing: float) -> None:
    rng = np.random.default_rng(seed)
    # A dense random walk (0.1 mm steps), with a gap: a pixel outline partly left out.
    p = np.cumsum(rng.normal(0, 1e-4, (400, 2)), axis=0)
    p[200:] += rng.normal(0, 3e-3, 2)
    kept = terms.thin_polyline(p, spacing)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    # The kept points are the first of the polyline's points in each `spacing` of its length
    # (the gap's length holds none), in order.
    idx = [int(np.flatnonzero((p == k).all(axis=1))[0]) for k in kept]
    bins = np.floor(s / spacing)
    np.testing.assert_array_equal(bins[idx], np.unique(bins))
    assert all(bins[i - 1] < bins[i] for i in idx if i > 0)
    assert terms.thin_polyline(np.zeros((0, 2)), spacing).shape == (0, 2)


def test_enclosed_volume_of_a_sphere() -> None:
    from algorithms.registration.geometry import enclosed_volume

    v = enclosed_volume(V_LIVER, F_LIVER)
    assert v == pytest.approx(4 / 3 * np.pi * R_LIVER**3, rel=0.01)
    assert enclosed_volume(V_LIVER, F_LIVER[:, ::-1]) == pytest.approx(v, rel=1e-12)
