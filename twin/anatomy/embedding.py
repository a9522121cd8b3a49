"""Barycentric embedding of points (tumours, vessels, the surface) in a tet mesh.

A point with barycentric coordinates ``b`` in tet ``(n0, n1, n2, n3)`` is
``x = sum_i b_i n_i``: linear in the nodes, so it follows any deformation of
them exactly, and exactly reproduces any affine map of the nodes. Points
outside the mesh take the tet of the nearest boundary face, with extrapolated
(partly negative) coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from twin.anatomy.patient import Patient
from twin.anatomy.surface import SurfaceMesh, closest_points
from twin.anatomy.volume import VolumeMesh

# Barycentric tolerance for "inside a tet": points on shared faces pick either tet.
INSIDE_TOL = 1e-9


@dataclass(frozen=True, slots=True)
class Embedding:
    """Points expressed in tets of a volume mesh.

    Attributes:
        tet: (P,) int64 index of the containing (or, outside the mesh, nearest) tet.
        bary: (P, 4) float64 barycentric coordinates, each row summing to 1.
    """

    tet: np.ndarray
    bary: np.ndarray

    def __post_init__(self) -> None:
        t = np.ascontiguousarray(self.tet, dtype=np.int64)
        b = np.ascontiguousarray(self.bary, dtype=np.float64)
        if t.ndim != 1:
            raise ValueError(f"tet must have shape (P,), got {t.shape}")
        if b.shape != (len(t), 4):
            raise ValueError(f"bary must have shape ({len(t)}, 4), got {b.shape}")
        t.flags.writeable = False
        b.flags.writeable = False
        object.__setattr__(self, "tet", t)
        object.__setattr__(self, "bary", b)

    def __len__(self) -> int:
        return len(self.tet)

    def apply(self, nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
        """Embedded points for (deformed) node positions.

        Args:
            nodes: (N, 3) node positions, any frame (the result is in the same frame).
            tets: (T, 4) the tets the embedding was made in.

        Returns:
            (P, 3) points.
        """
        corners = np.asarray(nodes)[np.asarray(tets)[self.tet]]  # (P, 4, 3)
        return np.einsum("pi,pij->pj", self.bary, corners)


def barycentric(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of points (..., 3) in tets (..., 4, 3); shape (..., 4)."""
    a = corners[..., 0, :]
    m = np.stack([corners[..., 1, :] - a, corners[..., 2, :] - a, corners[..., 3, :] - a], axis=-1)
    lam = np.linalg.solve(m, (points - a)[..., None])[..., 0]
    return np.concatenate([1.0 - lam.sum(axis=-1, keepdims=True), lam], axis=-1)


def _owner_of_boundary_faces(vol: VolumeMesh) -> np.ndarray:
    """(B,) the tet that owns each boundary face."""
    t = vol.tets
    f = np.concatenate([t[:, [1, 2, 3]], t[:, [0, 3, 2]], t[:, [0, 1, 3]], t[:, [0, 2, 1]]])
    owner = np.tile(np.arange(len(t)), 4)
    n = len(vol.nodes)

    # One int64 code per sorted triple (n^3 < 2^63 for any mesh we simulate).
    def code(x: np.ndarray) -> np.ndarray:
        x = np.sort(x, axis=1)
        return (x[:, 0] * n + x[:, 1]) * n + x[:, 2]

    keys = code(f)
    order = np.argsort(keys, kind="stable")
    pos = np.searchsorted(keys[order], code(vol.boundary_faces))
    return owner[order[pos]]


def embed(points: np.ndarray, vol: VolumeMesh, k: int = 24) -> Embedding:
    """Embed points in a tet mesh.

    Candidates are the ``k`` tets with the nearest centroids. Points none of
    them contains take the tet behind their nearest boundary face when they lie
    outside it (extrapolated coordinates), and are otherwise tried against every tet.

    Args:
        points: (P, 3) points, metres, in the frame of ``vol.nodes``.
        vol: the (undeformed) volume mesh.
        k: candidate tets per point.

    Returns:
        The embedding, with ``apply(vol.nodes, vol.tets)`` reproducing ``points``.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    corners = vol.nodes[vol.tets]
    k = min(k, len(vol.tets))
    _, cand = cKDTree(corners.mean(axis=1)).query(p, k=k)
    cand = cand.reshape(len(p), k)
    b = barycentric(p[:, None, :], corners[cand])
    score = b.min(axis=2)
    best = np.argmax(score, axis=1)
    rows = np.arange(len(p))
    tet = cand[rows, best]
    found = score[rows, best] >= -INSIDE_TOL
    todo = np.flatnonzero(~found)
    if len(todo):
        # Points the k-d tree missed: those on the outer side of their nearest
        # boundary face are outside the mesh and take that face's tet; the rest
        # (rare: inside, near badly shaped tets) are searched exhaustively.
        surf = SurfaceMesh(vol.nodes, vol.boundary_faces)
        q, face = closest_points(p[todo], surf)
        owner = _owner_of_boundary_faces(vol)[face]
        out_side = ((p[todo] - q) * surf.face_normals()[face]).sum(axis=1) > 0
        tet[todo] = owner
        found[todo[out_side]] = True
        hard = todo[~out_side]
        chunk = max(1, 4_000_000 // max(len(vol.tets), 1))
        for s in range(0, len(hard), chunk):
            idx = hard[s : s + chunk]
            sc = barycentric(p[idx, None, :], corners[None]).min(axis=2)
            j = np.argmax(sc, axis=1)
            inside = sc[np.arange(len(idx)), j] >= -INSIDE_TOL
            tet[idx[inside]] = j[inside]
    bary = barycentric(p, corners[tet])
    return Embedding(tet, bary)


def _polyline_distance(p: np.ndarray, line: np.ndarray) -> np.ndarray:
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(((p[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0.0, 1.0)
    return np.linalg.norm(p[:, None] - (a + t[..., None] * ab), axis=-1).min(axis=1)


def pinned_nodes(
    vol: VolumeMesh,
    patient: Patient,
    cava_margin: float = 0.008,
    band_halfwidth: float = 0.045,
) -> np.ndarray:
    """Nodes held fixed in the simulation: the vena cava region and the bare area.

    The liver hangs from the vena cava (hepatic veins drain into it) and is
    fused to the diaphragm over the bare area, the posterior-superior surface
    around the cava; both are modelled as fixed nodes.

    Args:
        vol: the tet mesh, ``preop`` frame.
        patient: the patient (its ``"vena_cava"`` vessel, if present, centres the band).
        cava_margin: nodes within (cava radius + this) of the cava axis are pinned, m.
        band_halfwidth: half-width in x of the posterior band around the cava, m.

    Returns:
        Sorted unique int64 node indices; never empty for a liver-shaped mesh.
    """
    nodes = vol.nodes
    surf = vol.surface()
    normals = surf.vertex_normals()
    on_boundary = np.zeros(len(nodes), dtype=bool)
    on_boundary[vol.boundary_nodes()] = True
    cava = next((v for v in patient.vessels if v.name == "vena_cava"), None)
    pin = np.zeros(len(nodes), dtype=bool)
    if cava is not None:
        d = _polyline_distance(nodes, cava.centerline)
        pin |= d < cava.radius.max() + cava_margin
        x0 = float(np.median(cava.centerline[:, 0]))
    else:
        x0 = float(nodes[:, 0].mean())
    # Bare area: posterior-facing boundary nodes of the upper liver around the cava.
    z_mid = float(np.median(nodes[:, 2]))
    bare = (
        on_boundary
        & (normals[:, 1] < -0.5)
        & (np.abs(nodes[:, 0] - x0) < band_halfwidth)
        & (nodes[:, 2] > z_mid)
    )
    pin |= bare
    if not pin.any():
        # A shape without a clear posterior face: pin the most posterior boundary nodes.
        y = np.where(on_boundary, nodes[:, 1], np.inf)
        pin[np.argsort(y)[: max(4, len(nodes) // 50)]] = True
    return np.flatnonzero(pin).astype(np.int64)
