"""Procedural patients: determinism, anatomy plausibility, storage."""

from __future__ import annotations

import numpy as np
import pytest

from twin.anatomy import Patient, PatientError, default_patient, generate_patient
from twin.anatomy.surface import (
    closest_points,
    edge_use_counts,
    is_consistently_oriented,
    self_intersections,
    signed_distance,
)


@pytest.fixture(scope="module")
def default() -> Patient:
    return default_patient()


@pytest.fixture(scope="module")
def seeded() -> Patient:
    return generate_patient(5)


@pytest.fixture(scope="module", params=["default", "seeded"])
def patient(request: pytest.FixtureRequest, default: Patient, seeded: Patient) -> Patient:
    return default if request.param == "default" else seeded


def _arrays(p: Patient) -> dict[str, np.ndarray]:
    return p._arrays()


def test_same_seed_gives_identical_arrays(seeded: Patient) -> None:
    again = generate_patient(np.random.default_rng(5), name=seeded.name)
    a, b = _arrays(seeded), _arrays(again)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert again.content_hash() == seeded.content_hash()


def test_different_seeds_differ_visibly(default: Patient, seeded: Patient) -> None:
    assert default.content_hash() != seeded.content_hash()
    # Visibly: the liver outlines differ by millimetres, not by rounding.
    q, _ = closest_points(seeded.liver.vertices, default.liver)
    assert np.linalg.norm(q - seeded.liver.vertices, axis=1).max() > 0.005


def test_default_is_seed_zero(default: Patient) -> None:
    regenerated = generate_patient(0, name=default.name)
    assert regenerated.content_hash() == default.content_hash()


def test_liver_is_closed_oriented_and_adult_sized(patient: Patient) -> None:
    liver = patient.liver
    _, counts = edge_use_counts(liver.faces)
    assert np.all(counts == 2)
    assert is_consistently_oriented(liver.faces)
    assert liver.volume() > 0
    assert 3000 <= len(liver.vertices) <= 6000
    extent = np.ptp(liver.vertices, axis=0)
    assert 0.17 < extent[0] < 0.24  # left-right
    assert 0.08 < extent[1] < 0.13  # antero-posterior
    assert 0.12 < extent[2] < 0.18  # cranio-caudal
    assert 0.9e-3 < liver.volume() < 1.8e-3  # 0.9-1.8 litres
    np.testing.assert_allclose(liver.centroid(), 0.0, atol=1e-4)
    # Outward: vertex normals point away from the centroid on average.
    n = liver.vertex_normals()
    assert (np.einsum("ij,ij->i", n, liver.vertices) > 0).mean() > 0.8


def test_liver_does_not_intersect_itself(default: Patient) -> None:
    assert len(self_intersections(default.liver)) == 0


def test_right_lobe_is_larger_than_left(patient: Patient) -> None:
    v = patient.liver.vertices
    # +x is the patient's right: the thick right lobe there, the thin left lobe at -x.
    right = v[v[:, 0] > 0.5 * v[:, 0].max()]
    left = v[v[:, 0] < 0.5 * v[:, 0].min()]
    assert np.ptp(right[:, 1]) > 1.3 * np.ptp(left[:, 1])
    assert np.ptp(right[:, 2]) > 1.3 * np.ptp(left[:, 2])


def test_tumours_inside_with_margin_and_in_size_range(patient: Patient) -> None:
    assert 1 <= len(patient.tumours) <= 3
    for t in patient.tumours:
        assert t.volume() > 0
        d = signed_distance(t.vertices, patient.liver)
        assert d.max() < -0.002
        c = t.vertices - t.vertices.mean(axis=0)
        # Extents along the principal axes of the vertex cloud: diameters 10-40 mm.
        r = np.abs(c @ np.linalg.svd(c, full_matrices=False)[2].T).max(axis=0)
        assert np.all(2 * r >= 0.0099) and np.all(2 * r <= 0.0401), 2 * r


def test_tumour_count_can_be_chosen() -> None:
    p = generate_patient(11, n_tumours=1)
    assert len(p.tumours) == 1
    with pytest.raises(ValueError, match="n_tumours"):
        generate_patient(11, n_tumours=4)


def test_vessels(patient: Patient) -> None:
    names = [v.name for v in patient.vessels]
    assert names[0] == "vena_cava"
    branches = [n for n in names if n.startswith(("portal_", "hepatic_"))]
    assert 3 <= len(branches) <= 5
    cava = patient.vessel("vena_cava")
    # Runs cranio-caudally behind the liver, partly embedded in its posterior face.
    axis = cava.centerline[-1] - cava.centerline[0]
    assert abs(axis[2]) / np.linalg.norm(axis) > 0.95
    assert cava.centerline[:, 1].mean() < patient.liver.vertices[:, 1].min() + 0.03
    d = signed_distance(cava.mesh.vertices, patient.liver)
    assert (d < 0).any() or np.abs(d).min() < 0.002
    for v in patient.vessels:
        _, counts = edge_use_counts(v.mesh.faces)
        assert np.all(counts == 2) and v.mesh.volume() > 0
        assert np.all(v.radius > 0.001) and np.all(v.radius < 0.015)
        if v.name != "vena_cava":
            assert signed_distance(v.mesh.vertices, patient.liver).max() < 0


def test_landmarks_lie_on_the_surface(patient: Patient) -> None:
    assert set(patient.landmarks) == {"falciform", "ridge"}
    for line in patient.landmarks.values():
        assert len(line) >= 10
        q, _ = closest_points(line, patient.liver)
        assert np.linalg.norm(q - line, axis=1).max() < 1e-3
    ridge, falciform = patient.landmarks["ridge"], patient.landmarks["falciform"]
    # The ridge spans both lobes along x at the bottom front; the falciform
    # ligament runs up the anterior face.
    assert np.ptp(ridge[:, 0]) > 0.12
    assert ridge[:, 2].mean() < -0.02
    assert np.median(ridge[:, 1]) > patient.vessel("vena_cava").centerline[:, 1].mean() + 0.03
    assert np.ptp(falciform[:, 2]) > 0.06 and np.ptp(falciform[:, 0]) < 0.04
    assert falciform[:, 1].max() > 0.03


def test_save_load_round_trip(tmp_path, seeded: Patient) -> None:
    path = tmp_path / "p.npz"
    seeded.save(path)
    back = Patient.load(path)
    assert back.name == seeded.name
    a, b = _arrays(seeded), _arrays(back)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert back.content_hash() == seeded.content_hash()
    with np.load(path, allow_pickle=False) as d:
        assert all(d[k].dtype != object for k in d.files)


def test_default_file_is_small() -> None:
    from twin.anatomy import DEFAULT_PATIENT_PATH, DEFAULT_TETS_PATH

    assert DEFAULT_PATIENT_PATH.stat().st_size < 400_000
    assert DEFAULT_TETS_PATH.stat().st_size < 400_000


def test_load_rejects_non_patient_files(tmp_path) -> None:
    bad = tmp_path / "x.npz"
    np.savez(bad, a=np.zeros(3))
    with pytest.raises(PatientError, match="not a lustwin patient"):
        Patient.load(bad)
    with pytest.raises(PatientError, match="cannot read"):
        Patient.load(tmp_path / "missing.npz")


def test_arrays_are_read_only(default: Patient) -> None:
    with pytest.raises(ValueError):
        default.liver.vertices[0, 0] = 1.0
