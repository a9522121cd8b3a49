"""The base method reg_prp_to_lap on synthetic cases made from the default patient."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.registration.base import BaseOptions, ImageAnnotations, reg_prp_to_lap
from algorithms.registration.model import DeformableModel, PreopModel
from twin.anatomy import default_patient, tetrahedralize
from twin.annotations import liver_silhouette, visible_polyline

K = np.array([[617.5, 0.0, 479.5], [0.0, 617.5, 269.5], [0.0, 0.0, 1.0]])
SIZE = (960, 540)
# The liver seen from the front at 25 cm (preop +y anterior faces the camera's -z).
T_NOMINAL = np.eye(4)
T_NOMINAL[:3, :3] = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # proper: det +1
T_NOMINAL[:3, 3] = [0.0, 0.0, 0.25]


@pytest.fixture(scope="module")
def model() -> DeformableModel:
    p = default_patient()
    vol = tetrahedralize(p.liver, target_nodes=1600)
    pre = PreopModel(p.liver.vertices, p.liver.faces, vol.nodes, vol.tets,
                     p.tumours[0].vertices, p.tumours[0].faces, dict(p.landmarks))
    return DeformableModel(pre, n_controls=200)


def _annotations(model: DeformableModel, T: np.ndarray) -> ImageAnnotations:
    pre = model.preop
    V = pre.liver_vertices @ T[:3, :3].T + T[:3, 3]
    marks = {k: v @ T[:3, :3].T + T[:3, 3] for k, v in pre.landmarks.items()}
    return ImageAnnotations(
        liver_silhouette(V, pre.liver_faces, K, SIZE),
        visible_polyline(marks["falciform"], V, pre.liver_faces, K, SIZE),
        visible_polyline(marks["ridge"], V, pre.liver_faces, K, SIZE))


def _surface_error_mm(model: DeformableModel, pose, T_gt: np.ndarray) -> float:
    gt = model.preop.liver_vertices @ T_gt[:3, :3].T + T_gt[:3, 3]
    return float(np.linalg.norm(model.surface(pose) - gt, axis=1).mean() * 1e3)


def test_undeformed_case_returns_the_identity_deformation(model: DeformableModel) -> None:
    ann = _annotations(model, T_NOMINAL)
    assert len(ann.points("silhouette")) > 100 and len(ann.points("falciform")) > 10
    res = reg_prp_to_lap(model, ann, K, T_NOMINAL, BaseOptions(rigid_iterations=5,
                                                               deform_iterations=5))
    assert res.ok and res.reason == ""
    assert res.c2_px < 1.0
    # The floor is the annotation's own pixel quantisation (~0.3 px at 25 cm: 0.15 mm).
    assert _surface_error_mm(model, res.pose, T_NOMINAL) < 0.5
    assert np.abs(res.pose.U).max() < 1e-3
    assert model.c1(res.pose) < 1e-5


def test_known_rigid_shift_is_recovered(model: DeformableModel) -> None:
    T_gt = T_NOMINAL.copy()
    T_gt[:3, 3] += [0.006, -0.004, 0.008]
    ann = _annotations(model, T_gt)
    start = _surface_error_mm(model, model.rest_pose(T_NOMINAL), T_gt)
    res = reg_prp_to_lap(model, ann, K, T_NOMINAL, BaseOptions(deform_iterations=8))
    assert res.ok
    err = _surface_error_mm(model, res.pose, T_gt)
    assert start > 10.0 and err < 1.0, (start, err)
    np.testing.assert_allclose(res.pose.t, T_gt[:3, 3], atol=1e-3)
    assert res.c2_px < 1.0
    costs = [c["total"] for c in res.history.costs]
    assert costs[-1] < 0.05 * costs[0]


def test_empty_silhouette_gives_a_clear_report(model: DeformableModel) -> None:
    ann = _annotations(model, T_NOMINAL)
    res = reg_prp_to_lap(model, ImageAnnotations([], ann.falciform, ann.ridge), K, T_NOMINAL)
    assert not res.ok and res.reason == "no_silhouette"
    np.testing.assert_array_equal(res.pose.T(), T_NOMINAL)
    res = reg_prp_to_lap(model, ImageAnnotations([np.zeros((5, 2))]), K, T_NOMINAL)
    assert not res.ok and res.reason == "silhouette_too_short"
