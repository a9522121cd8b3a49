"""A user's own patient from mesh and landmark files, with clear errors.

Meshes: STL, OBJ, PLY, OFF, GLB (trimesh) and VTK/VTP/VTU (pyvista). Vessels:
a tube mesh (its centerline is estimated by slicing along its main axis) or a
``.json``/``.npz`` with ``centerline`` (K, 3) and ``radius`` (K,) (a tube is built).
Landmarks: ``.json`` ``{"falciform": [[x, y, z], ...], "ridge": [...]}`` or ``.npz``
with the same keys. Coordinates must already follow the ``preop`` axes
(+x patient's right, +y anterior, +z cranial); by default the patient is
translated so the liver's centroid is the origin.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from enum import StrEnum
from os import PathLike
from pathlib import Path

import numpy as np

from twin.anatomy.patient import Patient, PatientError, Vessel
from twin.anatomy.primitives import tube_mesh
from twin.anatomy.surface import (
    SurfaceMesh,
    closest_points,
    edge_use_counts,
    is_consistently_oriented,
    self_intersections,
    signed_distance,
)

PathType = str | PathLike[str]
# A liver is 15-30 cm across; a bounding-box diagonal beyond 1 m is millimetres.
MAX_LIVER_DIAGONAL_M = 1.0
# Landmarks farther than this from the liver surface are rejected, not projected.
MAX_LANDMARK_OFFSET_M = 0.005
MESH_SUFFIXES = {".stl", ".obj", ".ply", ".off", ".glb", ".gltf", ".vtk", ".vtp", ".vtu"}


class Units(StrEnum):
    """Length units of the input files."""

    AUTO = "auto"  # metres, with an error if the liver is evidently in millimetres
    M = "m"
    MM = "mm"


def _read_mesh(path: Path, what: str) -> SurfaceMesh:
    """Read a triangle surface, merging duplicate vertices (STL stores none shared)."""
    if not path.exists():
        raise PatientError(f"{what} {path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise PatientError(
            f"{what} {path}: unsupported mesh format {suffix!r}; use one of {sorted(MESH_SUFFIXES)}"
        )
    try:
        if suffix in {".vtk", ".vtp", ".vtu"}:
            import pyvista as pv

            data = pv.read(path)
            surf = data.extract_surface(algorithm="dataset_surface").triangulate().clean()
            v = np.asarray(surf.points, dtype=np.float64)
            f = surf.faces.reshape(-1, 4)[:, 1:] if surf.n_cells else np.zeros((0, 3), int)
        else:
            import trimesh

            tm = trimesh.load(path, force="mesh", process=True)
            v = np.asarray(tm.vertices, dtype=np.float64)
            f = np.asarray(tm.faces, dtype=np.int64)
    except PatientError:
        raise
    except Exception as err:  # the readers raise many unrelated types for bad files
        raise PatientError(
            f"{what} {path}: cannot read the mesh ({type(err).__name__}: {err})"
        ) from err
    if len(v) == 0 or len(f) == 0:
        raise PatientError(f"{what} {path}: the mesh is empty (no triangles)")
    return _merge_vertices(SurfaceMesh(v.reshape(-1, 3), np.asarray(f, dtype=np.int64)))


def _merge_vertices(mesh: SurfaceMesh) -> SurfaceMesh:
    """Merge coincident vertices and drop degenerate faces and unused vertices."""
    v, f = mesh.vertices, mesh.faces
    scale = max(float(np.ptp(v, axis=0).max()), 1e-12)
    key = np.round(v / (scale * 1e-9)).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    f = inv.ravel()[f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    used, f2 = np.unique(f, return_inverse=True)
    return SurfaceMesh(v[first][used], f2.reshape(-1, 3))


def _check_closed(mesh: SurfaceMesh, what: str, path: Path) -> SurfaceMesh:
    """Watertight, manifold, consistently oriented, outward, not self-intersecting."""
    _, counts = edge_use_counts(mesh.faces)
    n_open = int((counts == 1).sum())
    n_nonmanifold = int((counts > 2).sum())
    if n_open:
        raise PatientError(
            f"{what} {path}: the surface is not watertight ({n_open} boundary edges, i.e. holes); "
            "close the holes (e.g. pymeshfix, MeshLab 'Close Holes') and export again"
        )
    if n_nonmanifold:
        raise PatientError(
            f"{what} {path}: the surface is not manifold ({n_nonmanifold} edges shared by more "
            "than two triangles); export a single closed surface"
        )
    if not is_consistently_oriented(mesh.faces):
        mesh = _fix_winding(mesh)
        if not is_consistently_oriented(mesh.faces):
            raise PatientError(
                f"{what} {path}: the surface is not orientable (a Moebius-like band); re-export it"
            )
    if mesh.volume() < 0:
        mesh = SurfaceMesh(mesh.vertices, mesh.faces[:, ::-1])
    hits = self_intersections(mesh)
    if len(hits):
        faces = np.unique(hits)
        raise PatientError(
            f"{what} {path}: the surface intersects itself ({len(faces)} triangles involved, e.g. "
            f"triangles {faces[:2].tolist()}); remesh it or repair it (e.g. MeshLab 'Remove "
            "self-intersecting faces' then 'Close Holes', or pymeshfix) and export again"
        )
    return mesh


def _fix_winding(mesh: SurfaceMesh) -> SurfaceMesh:
    """Make neighbouring faces agree on winding by a breadth-first walk (per component)."""
    f = mesh.faces.copy()
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.ravel().reshape(-1, 3)
    edge_faces: dict[int, list[int]] = {}
    for fi, row in enumerate(inv):
        for ei in row:
            edge_faces.setdefault(int(ei), []).append(fi)
    done = np.zeros(len(f), dtype=bool)
    for seed in range(len(f)):
        if done[seed]:
            continue
        done[seed] = True
        stack = [seed]
        while stack:
            a = stack.pop()
            da = {(f[a, i], f[a, (i + 1) % 3]) for i in range(3)}
            for ei in inv[a]:
                for b in edge_faces[int(ei)]:
                    if done[b]:
                        continue
                    db = {(f[b, i], f[b, (i + 1) % 3]) for i in range(3)}
                    if da & db:  # same directed edge: b is flipped relative to a
                        f[b] = f[b, ::-1]
                    done[b] = True
                    stack.append(b)
    return SurfaceMesh(mesh.vertices, f)


def _unit_scale(liver: SurfaceMesh, units: Units, path: Path) -> float:
    diag = float(np.linalg.norm(np.ptp(liver.vertices, axis=0)))
    if units is Units.MM:
        return 1e-3
    if units is Units.M:
        return 1.0
    if diag > MAX_LIVER_DIAGONAL_M:
        raise PatientError(
            f"liver {path}: bounding-box diagonal is {diag:.4g} units, far larger than a liver in "
            f"metres; it looks like millimetres; pass units='mm' or scale by 0.001"
        )
    return 1.0


def _centerline_from_mesh(mesh: SurfaceMesh, n: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Estimate a tube's axis and radius by slicing its vertices along the main axis."""
    v = mesh.vertices
    c = v.mean(axis=0)
    _, _, vt = np.linalg.svd(v - c, full_matrices=False)
    axis = vt[0]
    s = (v - c) @ axis
    edges = np.linspace(s.min(), s.max(), n + 1)
    idx = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, n - 1)
    line, radius = [], []
    for k in range(n):
        sel = v[idx == k]
        if len(sel) < 3:
            continue
        centre = sel.mean(axis=0)
        off = sel - centre
        off -= np.outer(off @ axis, axis)
        line.append(centre)
        radius.append(float(np.linalg.norm(off, axis=1).mean()))
    return np.array(line), np.array(radius)


def _read_vessel(path: Path, scale: float, offset: np.ndarray) -> Vessel:
    name = path.stem
    suffix = path.suffix.lower()
    if suffix in {".json", ".npz"}:
        data = _read_arrays(path, "vessel")
        if "centerline" not in data or "radius" not in data:
            raise PatientError(f"vessel {path}: needs 'centerline' (K, 3) and 'radius' (K,)")
        line = np.asarray(data["centerline"], dtype=np.float64)
        rad = np.asarray(data["radius"], dtype=np.float64).reshape(-1)
        if line.ndim != 2 or line.shape[1] != 3 or len(line) < 2 or rad.shape != (len(line),):
            raise PatientError(
                f"vessel {path}: centerline must be (K>=2, 3) and radius (K,), got "
                f"{line.shape} and {rad.shape}"
            )
        if np.any(rad <= 0):
            raise PatientError(f"vessel {path}: radius must be positive")
        line, rad = line * scale + offset, rad * scale
        return Vessel(name, line, rad, tube_mesh(line, rad))
    mesh = _check_closed(_read_mesh(path, "vessel"), "vessel", path).transformed(scale, offset)
    line, rad = _centerline_from_mesh(mesh)
    if len(line) < 2:
        raise PatientError(f"vessel {path}: too few vertices to estimate its centerline")
    return Vessel(name, line, rad, mesh)


def _read_arrays(path: Path, what: str) -> dict[str, np.ndarray]:
    if not path.exists():
        raise PatientError(f"{what} {path}: no such file")
    try:
        if path.suffix.lower() == ".json":
            raw = json.loads(path.read_text())
            if not isinstance(raw, dict):
                raise PatientError(f"{what} {path}: expected a JSON object of named arrays")
            return {str(k): np.asarray(v, dtype=np.float64) for k, v in raw.items()}
        if path.suffix.lower() == ".npz":
            with np.load(path, allow_pickle=False) as d:
                return {k: np.asarray(d[k], dtype=np.float64) for k in d.files}
    except PatientError:
        raise
    except (OSError, ValueError, TypeError) as err:
        raise PatientError(f"{what} {path}: cannot read ({err})") from err
    raise PatientError(f"{what} {path}: use .json or .npz")


def _read_landmarks(
    path: Path, scale: float, offset: np.ndarray, liver: SurfaceMesh
) -> dict[str, np.ndarray]:
    raw = _read_arrays(path, "landmarks")
    out = {}
    for key, line in raw.items():
        if line.ndim != 2 or line.shape[1] != 3 or len(line) < 2:
            raise PatientError(
                f"landmarks {path}: {key!r} must be a polyline of shape (K>=2, 3), got {line.shape}"
            )
        line = line * scale + offset
        q, _ = closest_points(line, liver)
        far = np.linalg.norm(q - line, axis=1)
        if far.max() > MAX_LANDMARK_OFFSET_M:
            raise PatientError(
                f"landmarks {path}: {key!r} lies up to {far.max() * 1e3:.1f} mm off the liver "
                f"surface (at most {MAX_LANDMARK_OFFSET_M * 1e3:.0f} mm allowed); check its units "
                "and frame"
            )
        out[key] = q  # projected exactly onto the surface
    return out


def load_patient_files(
    liver: PathType,
    tumours: Sequence[PathType] = (),
    vessels: Sequence[PathType] = (),
    landmarks: PathType | None = None,
    units: str | Units = Units.AUTO,
    name: str | None = None,
    recentre: bool = True,
) -> Patient:
    """Build a patient from a user's files, checking that the twin can use them.

    Args:
        liver: closed liver surface (STL/OBJ/PLY/OFF/VTK/VTP/VTU).
        tumours: closed tumour surfaces, each fully inside the liver.
        vessels: vessel tube meshes, or .json/.npz with ``centerline`` and ``radius``.
        landmarks: .json or .npz of named polylines (``falciform``, ``ridge``), (K, 3) each.
        units: ``"m"``, ``"mm"`` or ``"auto"`` (metres, rejecting evident millimetres).
        name: patient label; defaults to the liver file's stem.
        recentre: translate everything so the liver's volume centroid is the origin.

    Returns:
        The patient in metres in the ``preop`` frame.

    Raises:
        PatientError: naming the file and the problem (missing or unreadable file,
            empty mesh, holes, self-intersections, millimetre units, a tumour
            outside the liver, landmarks off the surface).
    """
    try:
        units = Units(units)
    except ValueError as err:
        raise PatientError(
            f"units must be one of {[u.value for u in Units]}, got {units!r}"
        ) from err
    lpath = Path(liver)
    raw = _check_closed(_read_mesh(lpath, "liver"), "liver", lpath)
    scale = _unit_scale(raw, units, lpath)
    offset = -raw.centroid() * scale if recentre else np.zeros(3)
    liver_mesh = raw.transformed(scale, offset)
    tumour_meshes = []
    for i, t in enumerate(tumours, start=1):
        tpath = Path(t)
        what = f"tumour {i}"
        mesh = _check_closed(_read_mesh(tpath, what), what, tpath).transformed(scale, offset)
        d = signed_distance(mesh.vertices, liver_mesh)
        if d.max() > 0:
            raise PatientError(
                f"{what} {tpath}: not fully inside the liver: {int((d > 0).sum())} of {len(d)} "
                f"vertices lie outside, up to {d.max() * 1e3:.1f} mm; move or shrink it, or check "
                "that it shares the liver's units and frame"
            )
        tumour_meshes.append(mesh)
    vessel_list = [_read_vessel(Path(v), scale, offset) for v in vessels]
    marks = _read_landmarks(Path(landmarks), scale, offset, liver_mesh) if landmarks else {}
    return Patient(
        name=name if name is not None else lpath.stem,
        liver=liver_mesh,
        tumours=tuple(tumour_meshes),
        vessels=tuple(vessel_list),
        landmarks=marks,
    )
