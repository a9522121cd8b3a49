"""Registration metrics: the ICP TRE variant of thesis 2.4.3, true TRE, landmark error."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from algorithms.registration.metrics import landmark_error_px, tre_us_contour_mm, true_tre_mm

_S = trimesh.creation.icosphere(subdivisions=4)
V = np.asarray(_S.vertices) * 0.012 + [0.0, 0.0, 0.2]
F = np.asarray(_S.faces, dtype=np.int64)
K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])


def _ellipse_contour(shift: np.ndarray) -> np.ndarray:
    """An off-centre plane section (x = 4 mm) of a 12 mm sphere, moved by `shift`."""
    a = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    r = np.sqrt(0.012**2 - 0.004**2)
    return np.column_stack([np.full(60, 0.004), r * np.cos(a), 0.2 + r * np.sin(a)]) + shift


def test_icp_tre_removes_the_rigid_part() -> None:
    exact = tre_us_contour_mm(_ellipse_contour(np.zeros(3)), V, F)
    assert exact["tre_mm"] < 0.1 and exact["before_mm"] < 0.1
    moved = tre_us_contour_mm(_ellipse_contour(np.array([0.0, 0.003, 0.0])), V, F)
    assert moved["before_mm"] > 1.0
    assert moved["tre_mm"] < 0.1  # a rigid offset of a contour on the sphere is removed
    assert 1.5 < moved["rigid_mm"] < 3.5  # the contour may also slide over the sphere
    # A contour twice as large cannot be aligned rigidly: a residual remains.
    big = tre_us_contour_mm((_ellipse_contour(np.zeros(3)) - [0, 0, 0.2]) * 1.5 + [0, 0, 0.2],
                            V, F)
    assert big["tre_mm"] > 2.0
    assert np.isnan(tre_us_contour_mm(np.zeros((0, 3)), V, F)["tre_mm"])


def test_true_tre() -> None:
    assert true_tre_mm(V, V) == {"centroid_mm": 0.0, "surface_mm": 0.0}
    t = true_tre_mm(V + [0.002, 0.0, 0.0], V)
    assert t["centroid_mm"] == pytest.approx(2.0)
    assert 0.5 < t["surface_mm"] < 2.0  # nearest-vertex distance of a shifted sphere


def test_landmark_error() -> None:
    X = np.column_stack([np.linspace(-0.02, 0.02, 10), np.zeros(10), np.full(10, 0.2)])
    uv = X[:, :2] / X[:, 2:] * 600 + [320, 240]
    assert landmark_error_px({"ridge": X}, {"ridge": uv}, K) == pytest.approx(0.0, abs=1e-9)
    assert landmark_error_px({"ridge": X}, {"ridge": uv + [0, 3]}, K) == pytest.approx(3.0)
    assert np.isnan(landmark_error_px({"ridge": X}, {}, K))
