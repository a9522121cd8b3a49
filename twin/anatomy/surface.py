"""Closed triangle surfaces: the data type and the geometry queries the anatomy needs.

All coordinates are metres in the ``preop`` frame unless a caller says otherwise.
Queries are vectorised over points; candidate triangles come from a k-d tree so
that a mesh of a few thousand triangles answers thousands of queries in milliseconds.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True, slots=True)
class SurfaceMesh:
    """A closed triangle surface.

    Attributes:
        vertices: (N, 3) float64 vertex positions, metres, ``preop`` frame.
        faces: (F, 3) int64 vertex indices, counter-clockwise seen from outside
            (right-hand normals point out of the enclosed volume).
    """

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices, dtype=np.float64)
        f = np.ascontiguousarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must have shape (N, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError("faces index vertices out of range")
        # Read-only copies: a frozen mesh whose arrays can be edited in place
        # would silently invalidate content hashes and caches keyed on them.
        v.flags.writeable = False
        f.flags.writeable = False
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @property
    def triangles(self) -> np.ndarray:
        """(F, 3, 3) corner coordinates of every face, metres."""
        return self.vertices[self.faces]

    def volume(self) -> float:
        """Signed enclosed volume in m^3 (positive for outward orientation)."""
        t = self.triangles
        return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)

    def centroid(self) -> np.ndarray:
        """(3,) centroid of the enclosed volume, metres."""
        t = self.triangles
        w = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2]))
        return (w[:, None] * t.sum(axis=1)).sum(axis=0) / (4.0 * w.sum())

    def face_normals(self) -> np.ndarray:
        """(F, 3) unit outward face normals."""
        t = self.triangles
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def vertex_normals(self) -> np.ndarray:
        """(N, 3) unit area-weighted vertex normals."""
        t = self.triangles
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        acc = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(acc, self.faces[:, k], n)
        return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-300)

    def content_hash(self) -> str:
        """sha256 hex digest of the vertex and face arrays (dtype, shape and bytes)."""
        h = hashlib.sha256()
        for a in (self.vertices, self.faces):
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()

    def transformed(self, scale: float = 1.0, offset: np.ndarray | None = None) -> SurfaceMesh:
        """A copy with vertices mapped to ``scale * v + offset``."""
        v = self.vertices * scale
        if offset is not None:
            v = v + np.asarray(offset, dtype=np.float64)
        return SurfaceMesh(v, self.faces)


def edge_use_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges of a triangle list and how many faces use each.

    Args:
        faces: (F, 3) vertex indices.

    Returns:
        (E, 2) sorted vertex pairs and (E,) use counts; a closed 2-manifold uses
        every edge exactly twice.
    """
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    edges, counts = np.unique(e, axis=0, return_counts=True)
    return edges, counts


def is_consistently_oriented(faces: np.ndarray) -> bool:
    """True when every directed edge appears once (neighbours agree on winding)."""
    d = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    _, counts = np.unique(d, axis=0, return_counts=True)
    return bool(np.all(counts == 1))


def is_watertight(mesh: SurfaceMesh) -> bool:
    """True when every edge is shared by exactly two faces."""
    if len(mesh.faces) == 0:
        return False
    _, counts = edge_use_counts(mesh.faces)
    return bool(np.all(counts == 2))


def closest_points(
    points: np.ndarray, mesh: SurfaceMesh, k: int = 12
) -> tuple[np.ndarray, np.ndarray]:
    """Closest points on a triangle surface.

    Candidates are the ``k`` faces with the nearest centroids plus the faces
    around the nearest vertex; on meshes with reasonably shaped triangles this
    finds the true closest face, and the returned point always lies on the surface.

    Args:
        points: (P, 3) query points, metres.
        mesh: the surface.
        k: number of centroid neighbours tested per point.

    Returns:
        (P, 3) closest points and (P,) int64 indices of their faces.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tri = mesh.triangles
    k = min(k, len(tri))
    _, cand = cKDTree(tri.mean(axis=1)).query(p, k=k)
    cand = cand.reshape(len(p), k)
    # Faces around the nearest vertex catch long thin triangles whose centroid is far.
    _, nv = cKDTree(mesh.vertices).query(p)
    vf_order = np.argsort(mesh.faces.ravel(), kind="stable")
    vf_face = vf_order // 3
    starts = np.searchsorted(mesh.faces.ravel()[vf_order], np.arange(len(mesh.vertices) + 1))
    ring_len = starts[nv + 1] - starts[nv]
    width = int(ring_len.max()) if len(p) else 0
    ring = np.full((len(p), width), -1, dtype=np.int64)
    for j in range(width):
        has = ring_len > j
        ring[has, j] = vf_face[starts[nv[has]] + j]
    ring = np.where(ring < 0, cand[:, :1], ring)
    cand = np.concatenate([cand, ring], axis=1)
    q = _closest_on_triangles(p[:, None, :], tri[cand])
    d2 = ((q - p[:, None, :]) ** 2).sum(axis=2)
    best = np.argmin(d2, axis=1)
    rows = np.arange(len(p))
    return q[rows, best], cand[rows, best]


def _closest_on_triangles(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Closest point to ``p`` (..., 3) on triangles ``tri`` (..., 3, 3) (Ericson, RTCD 5.1.5)."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    ab, ac, ap = b - a, c - a, p - a

    def dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (x * y).sum(axis=-1)

    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp = p - b
    d3, d4 = dot(ab, bp), dot(ac, bp)
    cp = p - c
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    eps = 1e-300
    # Face interior by default, then overwrite with the Voronoi regions of edges and corners.
    denom = np.maximum(va + vb + vc, eps)
    v = vb / denom
    w = vc / denom
    out = a + ab * v[..., None] + ac * w[..., None]
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t = d1 / np.where(np.abs(d1 - d3) > eps, d1 - d3, 1.0)
    out = np.where(m[..., None], a + ab * t[..., None], out)
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t = d2 / np.where(np.abs(d2 - d6) > eps, d2 - d6, 1.0)
    out = np.where(m[..., None], a + ac * t[..., None], out)
    m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    den = (d4 - d3) + (d5 - d6)
    t = (d4 - d3) / np.where(np.abs(den) > eps, den, 1.0)
    out = np.where(m[..., None], b + (c - b) * t[..., None], out)
    out = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, out)
    out = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, out)
    return out


def winding_numbers(points: np.ndarray, mesh: SurfaceMesh, chunk: int = 2_000_000) -> np.ndarray:
    """Generalised winding numbers (1 inside, 0 outside a closed outward surface).

    Uses the solid-angle formula of Van Oosterom and Strackee, exact for closed
    meshes and robust to small holes.

    Args:
        points: (P, 3) query points, metres.
        mesh: the surface.
        chunk: maximum point-face pairs evaluated at once (memory bound).

    Returns:
        (P,) float winding numbers.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tri = mesh.triangles
    out = np.empty(len(p))
    step = max(1, chunk // max(len(tri), 1))
    for s in range(0, len(p), step):
        r = tri[None, :, :, :] - p[s : s + step, None, None, :]
        n = np.linalg.norm(r, axis=3)
        a, b, c = r[:, :, 0], r[:, :, 1], r[:, :, 2]
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        na, nb, nc = n[:, :, 0], n[:, :, 1], n[:, :, 2]
        den = (
            na * nb * nc
            + np.einsum("pfi,pfi->pf", a, b) * nc
            + np.einsum("pfi,pfi->pf", b, c) * na
            + np.einsum("pfi,pfi->pf", c, a) * nb
        )
        out[s : s + step] = np.arctan2(det, den).sum(axis=1) / (2.0 * np.pi)
    return out


def signed_distance(points: np.ndarray, mesh: SurfaceMesh) -> np.ndarray:
    """Signed distance to a closed surface, metres: negative inside, positive outside.

    Args:
        points: (P, 3) query points, metres.
        mesh: a closed, outward-oriented surface.

    Returns:
        (P,) signed distances.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    q, _ = closest_points(p, mesh)
    d = np.linalg.norm(q - p, axis=1)
    inside = winding_numbers(p, mesh) > 0.5
    return np.where(inside, -d, d)


def self_intersections(mesh: SurfaceMesh) -> np.ndarray:
    """Pairs (edge face, crossed face) where a mesh edge pierces a non-adjacent face.

    Two triangles that intersect transversally always have an edge of one
    crossing the other, so testing edges against nearby faces finds every
    non-coplanar self-intersection; coplanar overlaps are not detected.

    Args:
        mesh: the surface.

    Returns:
        (M, 2) int64 array of (index of a face owning the edge, pierced face);
        empty when none is found.
    """
    v, f = mesh.vertices, mesh.faces
    if len(f) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    edges_dir = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    owner = np.repeat(np.arange(len(f)), 3)
    key = np.sort(edges_dir, axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    e, owner = key[first], owner[first]
    tri = v[f]
    centre = tri.mean(axis=1)
    tri_r = np.linalg.norm(tri - centre[:, None], axis=2).max(axis=1)
    mid = v[e].mean(axis=1)
    half = 0.5 * np.linalg.norm(v[e[:, 1]] - v[e[:, 0]], axis=1)
    # Every face whose bounding sphere can reach the edge's bounding sphere. Most
    # faces are searched from the edges with a typical face radius; the few large
    # faces search for their edges themselves, so no pair is missed.
    r_typ = float(np.percentile(tri_r, 95))
    lists = cKDTree(centre).query_ball_point(mid, r=half + r_typ)
    lens = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
    ei = np.repeat(np.arange(len(e)), lens)
    fi = np.fromiter((j for x in lists for j in x), dtype=np.int64, count=int(lens.sum()))
    big = np.flatnonzero(tri_r > r_typ)
    if len(big):
        blists = cKDTree(mid).query_ball_point(centre[big], r=tri_r[big] + half.max())
        blens = np.fromiter((len(x) for x in blists), dtype=np.int64, count=len(blists))
        fi = np.concatenate([fi, np.repeat(big, blens)])
        ei = np.concatenate(
            [
                ei,
                np.fromiter((j for x in blists for j in x), dtype=np.int64, count=int(blens.sum())),
            ]
        )
    # Exact bounding-sphere overlap prunes the candidates before the costly tests.
    near = np.linalg.norm(mid[ei] - centre[fi], axis=1) <= half[ei] + tri_r[fi]
    ei, fi = ei[near], fi[near]
    pair = np.unique(ei * len(f) + fi)
    ei, fi = pair // len(f), pair % len(f)
    shares = (f[fi] == e[ei, 0:1]).any(axis=1) | (f[fi] == e[ei, 1:2]).any(axis=1)
    ei, fi = ei[~shares], fi[~shares]
    p0, p1 = v[e[ei, 0]], v[e[ei, 1]]
    a, b, c = tri[fi, 0], tri[fi, 1], tri[fi, 2]

    # Segment-triangle test via signed tetra volumes (strict: touching does not count).
    def orient(x: np.ndarray, y: np.ndarray, z: np.ndarray, w: np.ndarray) -> np.ndarray:
        return np.einsum("ij,ij->i", y - x, np.cross(z - x, w - x))

    s0, s1 = orient(a, b, c, p0), orient(a, b, c, p1)
    scale = (tri_r[fi] + half[ei]) ** 3
    tol = 1e-12 * scale
    crosses = ((s0 > tol) & (s1 < -tol)) | ((s0 < -tol) & (s1 > tol))
    t1, t2, t3 = orient(p0, p1, a, b), orient(p0, p1, b, c), orient(p0, p1, c, a)
    inside = ((t1 > tol) & (t2 > tol) & (t3 > tol)) | ((t1 < -tol) & (t2 < -tol) & (t3 < -tol))
    hit = crosses & inside
    return np.stack([owner[ei[hit]], fi[hit]], axis=1).astype(np.int64)
