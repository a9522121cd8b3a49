"""Reduced deformation model and neo-Hookean energy C1."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from algorithms.registration.deformation import (
    NeoHookean,
    ReducedDeformation,
    expand3,
    farthest_point_sampling,
)


def _block_mesh(n: int = 4, size: float = 0.06) -> tuple[np.ndarray, np.ndarray]:
    """A cube of n^3 cells, each split into 6 tets."""
    g = np.linspace(0.0, size, n + 1)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    nodes = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])

    def vid(i, j, k):
        return (i * (n + 1) + j) * (n + 1) + k

    cube = [(0, 1, 3, 7), (0, 3, 2, 7), (0, 2, 6, 7), (0, 6, 4, 7), (0, 4, 5, 7), (0, 5, 1, 7)]
    tets = []
    for i in range(n):
        for j in range(n):
            for k in range(n):
                c = [vid(i + a, j + b, k + d) for a in (0, 1) for b in (0, 1) for d in (0, 1)]
                tets += [[c[q] for q in t] for t in cube]
    return nodes, np.array(tets)


NODES, TETS = _block_mesh()
MODEL = NeoHookean(NODES, TETS)


def test_rest_energy_and_gradient_are_zero() -> None:
    assert MODEL.energy(NODES) == pytest.approx(0.0, abs=1e-12)
    assert np.abs(MODEL.gradient(NODES)).max() < 1e-9
    assert MODEL.volumes.sum() == pytest.approx(0.06**3)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_rigid_motion_costs_nothing(seed: int) -> None:
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    x = NODES @ R.T + rng.normal(0, 0.05, 3)
    assert MODEL.energy(x) == pytest.approx(0.0, abs=1e-9)
    assert np.abs(MODEL.gradient(x)).max() < 1e-7
    # And the energy of a deformation does not change when it is moved rigidly.
    y = NODES + rng.normal(0, 1e-3, NODES.shape)
    assert MODEL.energy(y @ R.T + 0.1) == pytest.approx(MODEL.energy(y), rel=1e-8)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(1e-4, 1.5e-3))
def test_gradient_matches_finite_differences(seed: int, amp: float) -> None:
    rng = np.random.default_rng(seed)
    x = NODES + rng.normal(0, amp, NODES.shape)
    g = MODEL.gradient(x)
    d = rng.normal(size=x.shape)
    h = 1e-7
    fd = (MODEL.energy(x + h * d) - MODEL.energy(x - h * d)) / (2 * h)
    assert np.sum(g * d) == pytest.approx(fd, rel=1e-5, abs=1e-10)


def test_inverted_tet_is_infinite() -> None:
    x = NODES.copy()
    x[:, 2] *= -1.0  # a reflection inverts every tet
    assert MODEL.energy(x) == np.inf
    assert np.isnan(MODEL.gradient(x)).all()


def test_rest_stiffness_is_the_hessian_at_rest() -> None:
    rng = np.random.default_rng(3)
    K = MODEL.rest_stiffness()
    d = rng.normal(size=NODES.shape).ravel()
    h = 1e-6
    dd = d.reshape(-1, 3)
    fd = MODEL.gradient(NODES + h * dd) - MODEL.gradient(NODES - h * dd)
    np.testing.assert_allclose(K @ d, fd.ravel() / (2 * h), rtol=1e-5, atol=1e-6)
    assert abs(K - K.T).max() < 1e-9
    # PSD with the six rigid modes in its null space.
    ev = np.linalg.eigvalsh(K.toarray())
    assert ev.min() > -1e-9 * ev.max()
    assert np.sum(ev < 1e-9 * ev.max()) == 6


def test_fps_spreads_and_weights_are_a_partition_of_unity() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, (2000, 3))
    idx = farthest_point_sampling(pts, 50)
    assert len(np.unique(idx)) == 50
    red = ReducedDeformation.from_nodes(pts, 50)
    W = red.weights(pts)
    np.testing.assert_allclose(np.asarray(W.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    assert W.min() >= 0.0
    assert np.diff(W.indptr).min() >= 2  # several controls per point
    # A uniform control displacement translates every point; the map is linear.
    U = np.tile([0.01, -0.02, 0.005], (50, 1))
    np.testing.assert_allclose(W @ U, np.broadcast_to(U[0], pts.shape), atol=1e-12)
    V = rng.normal(size=(50, 3))
    J = expand3(W)
    np.testing.assert_allclose(J @ V.ravel(), (W @ V).ravel(), atol=1e-12)
    # A far point follows its nearest control.
    Wf = red.weights(np.array([[1.0, 1.0, 1.0]]))
    assert Wf.nnz == 1 and Wf.data[0] == pytest.approx(1.0)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_reduced_energy_gradient_chain_rule(seed: int) -> None:
    rng = np.random.default_rng(seed)
    red = ReducedDeformation.from_nodes(NODES, 30)
    W = red.weights(NODES)
    U = rng.normal(0, 1e-3, (30, 3))
    g = W.T @ MODEL.gradient(NODES + W @ U)
    d = rng.normal(size=U.shape)
    h = 1e-7
    fd = (MODEL.energy(NODES + W @ (U + h * d)) - MODEL.energy(NODES + W @ (U - h * d))) / (2 * h)
    assert np.sum(g * d) == pytest.approx(fd, rel=1e-5, abs=1e-10)
