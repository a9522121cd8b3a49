"""The transform helpers of `twin.transforms`."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from twin.transforms import apply_T, inv_T, make_T, mat_to_quat, quat_to_mat


def test_quaternion_round_trip():
    """mat_to_quat and quat_to_mat (the one wxyz boundary) invert each other."""
    for R in Rotation.random(50, random_state=3).as_matrix():
        q = mat_to_quat(R)
        assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
        np.testing.assert_allclose(quat_to_mat(q), R, atol=1e-12)


def test_inverse_transform_undoes_the_transform():
    rng = np.random.default_rng(0)
    T = make_T(Rotation.random(random_state=4).as_matrix(), rng.normal(size=3))
    p = rng.normal(size=(10, 3))
    np.testing.assert_allclose(apply_T(inv_T(T), apply_T(T, p)), p, atol=1e-12)
    np.testing.assert_allclose(T @ inv_T(T), np.eye(4), atol=1e-12)
