"""Tet meshing, its cache, the barycentric embedding and the pinned nodes."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import twin.anatomy.volume as volume
from twin.anatomy import (
    Embedding,
    Patient,
    VolumeMesh,
    default_patient,
    embed,
    pinned_nodes,
    tetrahedralize,
)
from twin.anatomy.primitives import ellipsoid_mesh
from twin.anatomy.surface import closest_points, edge_use_counts


def _no_meshing(*args, **kwargs):
    raise AssertionError("pytetwild was called although the mesh should come from a cache")


@pytest.fixture(scope="module")
def patient() -> Patient:
    return default_patient()


@pytest.fixture(scope="module")
def vol(patient: Patient) -> VolumeMesh:
    return tetrahedralize(patient.liver)


@pytest.fixture(scope="module")
def inner_points(patient: Patient) -> np.ndarray:
    return np.vstack([t.vertices for t in patient.tumours])


@pytest.fixture(scope="module")
def embedding(inner_points: np.ndarray, vol: VolumeMesh) -> Embedding:
    return embed(inner_points, vol)


def test_default_patient_needs_no_meshing(patient: Patient, monkeypatch, tmp_path) -> None:
    import pytetwild

    monkeypatch.setattr(pytetwild, "tetrahedralize", _no_meshing)
    t0 = time.perf_counter()
    v = tetrahedralize(patient.liver, cache_dir=tmp_path)
    assert time.perf_counter() - t0 < 1.0
    assert 1500 <= len(v.nodes) <= 2000
    assert not list(tmp_path.iterdir())  # served from scenes/, nothing written


def test_tet_mesh_quality(vol: VolumeMesh) -> None:
    assert np.all(vol.volumes() > 0)
    assert vol.min_dihedral_deg().min() > 5.0
    assert np.percentile(vol.min_dihedral_deg(), 5) > 20.0
    assert len(np.unique(vol.tets)) == len(vol.nodes)  # no unused nodes
    _, counts = edge_use_counts(vol.boundary_faces)
    assert np.all(counts == 2)
    assert vol.surface().volume() > 0  # boundary faces point outwards
    np.testing.assert_allclose(vol.surface().volume(), vol.volumes().sum(), rtol=1e-9)


def test_tet_boundary_follows_the_liver(patient: Patient, vol: VolumeMesh) -> None:
    b = vol.nodes[vol.boundary_nodes()]
    q, _ = closest_points(b, patient.liver)
    assert np.linalg.norm(q - b, axis=1).max() < 0.002
    q, _ = closest_points(patient.liver.vertices, vol.surface())
    assert np.linalg.norm(q - patient.liver.vertices, axis=1).max() < 0.004
    np.testing.assert_allclose(vol.volumes().sum(), patient.liver.volume(), rtol=0.03)


def test_cache_hit_on_second_call(tmp_path, monkeypatch) -> None:
    import pytetwild

    small = ellipsoid_mesh(np.zeros(3), np.array([0.05, 0.03, 0.04]), np.eye(3), subdivisions=2)
    first = tetrahedralize(small, target_nodes=200, cache_dir=tmp_path)
    files = list(tmp_path.glob("tets-*.npz"))
    assert len(files) == 1
    assert np.all(first.volumes() > 0)
    monkeypatch.setattr(pytetwild, "tetrahedralize", _no_meshing)
    t0 = time.perf_counter()
    second = tetrahedralize(small, target_nodes=200, cache_dir=tmp_path)
    assert time.perf_counter() - t0 < 0.5
    np.testing.assert_array_equal(first.nodes, second.nodes)
    np.testing.assert_array_equal(first.tets, second.tets)
    # Another parameter is another key, so it must mesh (and here it cannot).
    with pytest.raises(AssertionError, match="pytetwild was called"):
        tetrahedralize(small, target_nodes=201, cache_dir=tmp_path)


def test_cache_dir_from_environment(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("LUSTWIN_CACHE", str(tmp_path / "c"))
    assert volume.default_cache_dir() == tmp_path / "c"


def test_embedding_reproduces_points(
    embedding: Embedding, inner_points: np.ndarray, vol: VolumeMesh
) -> None:
    np.testing.assert_allclose(embedding.bary.sum(axis=1), 1.0, atol=1e-12)
    assert embedding.bary.min() >= -1e-9  # tumours are inside: true barycentric coordinates
    np.testing.assert_allclose(
        embedding.apply(vol.nodes, vol.tets), inner_points, rtol=0, atol=1e-12
    )


def test_points_outside_get_extrapolated_coordinates(patient: Patient, vol: VolumeMesh) -> None:
    surface = patient.liver.vertices[::3]
    cava = patient.vessel("vena_cava").mesh.vertices  # reaches 2 cm beyond the liver
    e = embed(np.vstack([surface, cava]), vol)
    np.testing.assert_allclose(
        e.apply(vol.nodes, vol.tets), np.vstack([surface, cava]), rtol=0, atol=1e-12
    )
    # A surface vertex just outside the tets is extrapolated from a nearby tet, not a far one.
    centre = vol.nodes[vol.tets[e.tet[: len(surface)]]].mean(axis=1)
    assert np.linalg.norm(centre - surface, axis=1).max() < 0.02


@settings(max_examples=30, deadline=None)
@given(
    a=st.lists(st.floats(-0.5, 0.5), min_size=9, max_size=9),
    t=st.lists(st.floats(-0.2, 0.2), min_size=3, max_size=3),
)
def test_embedded_points_follow_affine_deformations(
    a: list[float], t: list[float], embedding: Embedding, inner_points: np.ndarray, vol: VolumeMesh
) -> None:
    A = np.eye(3) + np.array(a).reshape(3, 3)
    shift = np.array(t)
    moved = embedding.apply(vol.nodes @ A.T + shift, vol.tets)
    np.testing.assert_allclose(moved, inner_points @ A.T + shift, rtol=0, atol=1e-12)


def test_pinned_nodes_are_posterior_and_around_the_cava(patient: Patient, vol: VolumeMesh) -> None:
    pin = pinned_nodes(vol, patient)
    assert pin.dtype == np.int64 and len(pin) > 20
    assert len(np.unique(pin)) == len(pin) and pin.max() < len(vol.nodes)
    assert len(pin) < 0.25 * len(vol.nodes)
    p = vol.nodes[pin]
    assert p[:, 1].mean() < vol.nodes[:, 1].mean() - 0.02  # posterior
    cava = patient.vessel("vena_cava")
    near = np.abs(p[:, 0] - cava.centerline[:, 0].mean()) < 0.06
    assert near.mean() > 0.9


def test_embedding_shapes_are_checked() -> None:
    with pytest.raises(ValueError, match="bary"):
        Embedding(np.zeros(3, dtype=np.int64), np.zeros((3, 3)))
