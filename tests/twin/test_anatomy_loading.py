"""A user's patient from files: what loads, and the errors for what cannot be used."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from twin.anatomy import Patient, PatientError, default_patient, load_patient_files
from twin.anatomy.primitives import ellipsoid_mesh, random_rotation, tube_mesh
from twin.anatomy.surface import SurfaceMesh, closest_points, signed_distance

LIVER = ellipsoid_mesh(np.zeros(3), np.array([0.10, 0.05, 0.07]), np.eye(3), subdivisions=3)


def _write(mesh: SurfaceMesh, path: Path, scale: float = 1.0) -> Path:
    trimesh.Trimesh(mesh.vertices * scale, mesh.faces, process=False).export(path)
    return path


def _sphere(centre, r: float) -> SurfaceMesh:
    return ellipsoid_mesh(np.asarray(centre, float), np.full(3, r), np.eye(3), subdivisions=2)


@pytest.fixture()
def liver_stl(tmp_path: Path) -> Path:
    return _write(LIVER, tmp_path / "liver.stl")


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply", ".vtk"])
def test_loads_common_formats(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"liver{suffix}"
    if suffix == ".vtk":
        import pyvista as pv

        faces = np.c_[np.full(len(LIVER.faces), 3), LIVER.faces].ravel()
        pv.PolyData(LIVER.vertices, faces).save(path)
    else:
        _write(LIVER, path)
    p = load_patient_files(path)
    assert len(p.liver.faces) == len(LIVER.faces)
    np.testing.assert_allclose(p.liver.volume(), LIVER.volume(), rtol=1e-5)
    assert p.name == "liver"


def test_full_patient_with_tumours_vessels_landmarks(tmp_path: Path, liver_stl: Path) -> None:
    t1 = _write(_sphere([0.03, 0.0, 0.0], 0.01), tmp_path / "t1.stl")
    t2 = _write(_sphere([-0.04, 0.0, 0.01], 0.008), tmp_path / "t2.obj")
    line = np.stack([np.zeros(8), np.full(8, -0.02), np.linspace(-0.04, 0.04, 8)], axis=1)
    vjson = tmp_path / "portal_1.json"
    vjson.write_text(json.dumps({"centerline": line.tolist(), "radius": [0.004] * 8}))
    vmesh = _write(tube_mesh(line + [0.02, 0, 0], np.full(8, 0.003)), tmp_path / "hepatic_1.stl")
    # Landmarks slightly off the surface are projected onto it.
    ang = np.linspace(-1.0, 1.0, 12)
    ridge = np.stack([0.1 * np.sin(ang), 0.05 * np.cos(ang), np.zeros(12)], axis=1) * 1.01
    lm = tmp_path / "landmarks.json"
    lm.write_text(json.dumps({"ridge": ridge.tolist(), "falciform": ridge[::-1].tolist()}))
    p = load_patient_files(liver_stl, [t1, t2], [vjson, vmesh], lm, recentre=False)
    assert len(p.tumours) == 2 and [v.name for v in p.vessels] == ["portal_1", "hepatic_1"]
    np.testing.assert_allclose(p.vessels[1].radius, 0.003, rtol=0.1)
    np.testing.assert_allclose(
        p.vessels[1].centerline[:, :2].mean(axis=0), [0.02, -0.02], atol=1e-3
    )
    for line_ in p.landmarks.values():
        q, _ = closest_points(line_, p.liver)
        assert np.linalg.norm(q - line_, axis=1).max() < 1e-9
    p.save(tmp_path / "p.npz")
    assert Patient.load(tmp_path / "p.npz").content_hash() == p.content_hash()


def test_recentres_on_the_liver_centroid(tmp_path: Path) -> None:
    path = _write(LIVER.transformed(offset=np.array([0.3, -0.2, 0.1])), tmp_path / "l.stl")
    p = load_patient_files(path)
    np.testing.assert_allclose(p.liver.centroid(), 0.0, atol=1e-9)


def test_default_liver_passes_the_checks(tmp_path: Path) -> None:
    d = default_patient()
    p = load_patient_files(
        _write(d.liver, tmp_path / "d.stl"), [_write(d.tumours[0], tmp_path / "t.stl")]
    )
    np.testing.assert_allclose(p.liver.volume(), d.liver.volume(), rtol=1e-6)


def test_millimetres_detected_and_accepted(tmp_path: Path) -> None:
    path = _write(LIVER, tmp_path / "liver_mm.stl", scale=1000.0)
    with pytest.raises(
        PatientError, match=r"liver_mm\.stl.*looks like millimetres; pass units='mm'"
    ):
        load_patient_files(path)
    p = load_patient_files(path, units="mm")
    np.testing.assert_allclose(p.liver.volume(), LIVER.volume(), rtol=1e-5)
    t = _write(_sphere([20.0, 0.0, 0.0], 10.0), tmp_path / "t_mm.stl")
    assert (
        signed_distance(
            load_patient_files(path, [t], units="mm").tumours[0].vertices, p.liver
        ).max()
        < 0
    )


def test_bad_units_string(liver_stl: Path) -> None:
    with pytest.raises(PatientError, match="units must be one of"):
        load_patient_files(liver_stl, units="inch")


def test_empty_mesh(tmp_path: Path) -> None:
    path = tmp_path / "empty.stl"
    path.write_text("solid empty\nendsolid empty\n")
    with pytest.raises(PatientError, match=r"empty\.stl.*(empty|cannot read)"):
        load_patient_files(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(PatientError, match="no such file"):
        load_patient_files(tmp_path / "nope.stl")


def test_not_watertight_counts_boundary_edges(tmp_path: Path) -> None:
    holed = SurfaceMesh(LIVER.vertices, LIVER.faces[1:])
    with pytest.raises(PatientError, match=r"holed\.stl.*not watertight \(3 boundary edges"):
        load_patient_files(_write(holed, tmp_path / "holed.stl"))


def test_self_intersecting(tmp_path: Path) -> None:
    # The second sphere is rotated and offset off-axis: mirror-symmetric copies
    # would meet exactly on each other's edges, a degenerate case.
    a = _sphere([0, 0, 0], 0.05)
    b = ellipsoid_mesh(
        np.array([0.04, 0.01, 0.005]), np.full(3, 0.05), random_rotation(np.random.default_rng(1))
    )
    both = SurfaceMesh(
        np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces + len(a.vertices)])
    )
    with pytest.raises(PatientError, match=r"cross\.stl.*intersects itself.*remesh"):
        load_patient_files(_write(both, tmp_path / "cross.stl"))


def test_inverted_liver_is_reoriented(tmp_path: Path) -> None:
    inverted = SurfaceMesh(LIVER.vertices, LIVER.faces[:, ::-1])
    p = load_patient_files(_write(inverted, tmp_path / "inv.stl"))
    assert p.liver.volume() > 0


def test_tumour_outside_the_liver(tmp_path: Path, liver_stl: Path) -> None:
    ok = _write(_sphere([0.0, 0.0, 0.0], 0.01), tmp_path / "ok.stl")
    out = _write(_sphere([0.09, 0.0, 0.0], 0.02), tmp_path / "out.stl")
    with pytest.raises(
        PatientError, match=r"tumour 2 .*out\.stl.*not fully inside the liver.*up to 1\d\.\d mm"
    ):
        load_patient_files(liver_stl, [ok, out], recentre=False)


def test_landmarks_far_from_the_surface(tmp_path: Path, liver_stl: Path) -> None:
    lm = tmp_path / "lm.npz"
    np.savez(lm, ridge=np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]]))
    with pytest.raises(PatientError, match=r"lm\.npz.*'ridge' lies up to \d+\.\d mm off"):
        load_patient_files(liver_stl, landmarks=lm, recentre=False)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"ridge": [1, 2, 3]}))
    with pytest.raises(PatientError, match="polyline of shape"):
        load_patient_files(liver_stl, landmarks=bad)


def test_unsupported_format(tmp_path: Path) -> None:
    path = tmp_path / "liver.xyz"
    path.write_text("0 0 0\n")
    with pytest.raises(PatientError, match="unsupported mesh format"):
        load_patient_files(path)
