# Geometry shared by the cost terms: pinhole projection with its Jacobian, closest points and
# signed distances to a triangle surface, plane sections of a mesh, probe samples, the Euler
# pose R = Rx(alpha) Ry(beta) Rz(theta) of thesis 5.3.1. Frames as in DESIGN.md (cam: OpenCV).
"""Geometric primitives of the registration cost terms."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def project(X_cam: FloatArray, K: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Pinhole projection Pi(X, Y, Z) = (fx X/Z + x0, fy Y/Z + y0) and its Jacobian.

    Args:
        X_cam: (N, 3) points, cam frame, m (Z > 0).
        K: (3, 3) intrinsics of the undistorted image.

    Returns:
        (N, 2) pixels and (N, 2, 3) d(u, v)/dX.
    """
    X = np.asarray(X_cam, dtype=np.float64).reshape(-1, 3)
    z = np.where(np.abs(X[:, 2]) < 1e-9, 1e-9, X[:, 2])
    fx, fy = K[0, 0], K[1, 1]
    uv = np.column_stack([fx * X[:, 0] / z + K[0, 2], fy * X[:, 1] / z + K[1, 2]])
    J = np.zeros((len(X), 2, 3))
    J[:, 0, 0] = fx / z
    J[:, 0, 2] = -fx * X[:, 0] / z**2
    J[:, 1, 1] = fy / z
    J[:, 1, 2] = -fy * X[:, 1] / z**2
    return uv, J


def rot_x(a: float) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(a: float) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def head_pose(xi: FloatArray, theta: float) -> FloatArray:
    """(4, 4) T_cam_head of xi = (alpha, beta, Tx, Ty, Tz) and theta (thesis 5.3.1)."""
    x = np.asarray(xi, dtype=np.float64).reshape(5)
    T = np.eye(4)
    T[:3, :3] = rot_x(x[0]) @ rot_y(x[1]) @ rot_z(theta)
    T[:3, 3] = x[2:]
    return T


def xi_theta_from_pose(T_cam_head: FloatArray) -> tuple[FloatArray, float]:
    """Inverse of `head_pose`: (alpha, beta, T) and theta of a rotation Rx Ry Rz."""
    R = np.asarray(T_cam_head, dtype=np.float64)[:3, :3]
    beta = float(np.arcsin(np.clip(R[0, 2], -1.0, 1.0)))
    alpha = float(np.arctan2(-R[1, 2], R[2, 2]))
    theta = float(np.arctan2(-R[0, 1], R[0, 0]))
    return np.array([alpha, beta, *np.asarray(T_cam_head)[:3, 3]]), theta


def xi_from_axis(tip: FloatArray, axis: FloatArray) -> FloatArray:
    """xi = (alpha, beta, T) with Rx(alpha) Ry(beta) e_z = axis and T = tip."""
    h = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    beta = float(np.arcsin(np.clip(h[0], -1.0, 1.0)))
    alpha = float(np.arctan2(-h[1], h[2]))
    return np.array([alpha, beta, *np.asarray(tip, dtype=np.float64)])


# ------------------------------------------------------------------------ probe samples


def probe_samples(radius: float, head_length: float, n: int = 520) -> FloatArray:
    """(n, 3) points spread uniformly over the probe-head surface, head frame, m.

    The head is a cylinder of `radius` from z = -head_length (articulation) to z = 0 and a
    hemisphere cap at the tip (z >= 0); points are shared out by area and laid on golden
    spirals, so the density is uniform.
    """
    a_cyl = 2 * np.pi * radius * head_length
    a_cap = 2 * np.pi * radius**2
    n_cap = int(round(n * a_cap / (a_cyl + a_cap)))
    n_cyl = n - n_cap
    golden = np.pi * (3.0 - np.sqrt(5.0))
    k = np.arange(n_cyl)
    phi = k * golden
    z = -head_length * (k + 0.5) / n_cyl
    cyl = np.column_stack([radius * np.cos(phi), radius * np.sin(phi), z])
    k = np.arange(n_cap)
    cz = 1.0 - (k + 0.5) / n_cap  # uniform in z on the hemisphere = uniform in area
    rr = np.sqrt(1.0 - cz**2)
    cap = radius * np.column_stack([rr * np.cos(k * golden), rr * np.sin(k * golden), cz])
    return np.vstack([cyl, cap])


def transducer_samples(radius: float, start: float, length: float, n: int = 32) -> FloatArray:
    """(n, 3) points along the linear transducer (head x = radius), head frame, m.

    Args:
        radius: head radius. start: distance behind the tip centre of the first element
            (tip offset + e). length: transducer length.
    """
    z = -(start + length * (np.arange(n) + 0.5) / n)
    return np.column_stack([np.full(n, radius), np.zeros(n), z])


# ------------------------------------------------------------------ closest points on a mesh


def enclosed_volume(vertices: FloatArray, faces: IntArray) -> float:
    """Volume (m^3) enclosed by a closed, consistently oriented triangle mesh (divergence
    theorem; the absolute value, so either orientation)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return abs(float(np.einsum("ij,ij->", a, np.cross(b, c)))) / 6.0


def rigid_fit(A: FloatArray, B: FloatArray) -> tuple[FloatArray, FloatArray]:
    """R, t minimising sum |R a + t - b|^2 over corresponding points (Kabsch)."""
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def vertex_normals(vertices: FloatArray, faces: IntArray) -> FloatArray:
    """(V, 3) unit area-weighted vertex normals of an outward-oriented surface."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    idx = faces.ravel()
    w = np.repeat(fn, 3, axis=0)  # each face's normal to its three vertices
    vn = np.stack([np.bincount(idx, w[:, j], len(vertices)) for j in range(3)], axis=1)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-30)


def _closest_on_triangles(p: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray
                          ) -> FloatArray:
    """(..., 3) barycentric coordinates of the closest point to p on triangles (a, b, c)
    (Ericson, Real-Time Collision Detection 5.1.5), vectorised over the leading axes."""
    ab, ac, ap = b - a, c - a, p - a

    def dot(x: FloatArray, y: FloatArray) -> FloatArray:
        return (x * y).sum(axis=-1)

    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp, cp = p - b, p - c
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    eps = 1e-300
    den = np.maximum(va + vb + vc, eps)
    v, w = vb / den, vc / den
    bary = np.stack([1 - v - w, v, w], axis=-1)

    def put(mask: NDArray[np.bool_], val: FloatArray) -> None:
        bary[mask] = val[mask]

    t = d1 / np.where(np.abs(d1 - d3) > eps, d1 - d3, 1.0)
    put((vc <= 0) & (d1 >= 0) & (d3 <= 0), np.stack([1 - t, t, 0 * t], -1))
    t = d2 / np.where(np.abs(d2 - d6) > eps, d2 - d6, 1.0)
    put((vb <= 0) & (d2 >= 0) & (d6 <= 0), np.stack([1 - t, 0 * t, t], -1))
    dd = (d4 - d3) + (d5 - d6)
    t = (d4 - d3) / np.where(np.abs(dd) > eps, dd, 1.0)
    put((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), np.stack([0 * t, 1 - t, t], -1))
    one = np.ones_like(d1)
    zero = np.zeros_like(d1)
    put((d1 <= 0) & (d2 <= 0), np.stack([one, zero, zero], -1))
    put((d3 >= 0) & (d4 <= d3), np.stack([zero, one, zero], -1))
    put((d6 >= 0) & (d5 <= d6), np.stack([zero, zero, one], -1))
    return bary


@dataclass(frozen=True)
class SurfaceQuery:
    """Closest points of query points on a surface.

    Attributes:
        face: (P,) face index of the closest point.
        bary: (P, 3) its barycentric coordinates in that face.
        point: (P, 3) the closest point.
        normal: (P, 3) unit outward normal there (barycentric blend of vertex normals).
        signed: (P,) signed distance, m: > 0 outside, < 0 inside (sign of normal . (p - q)).
        direction: (P, 3) d(signed)/dp: the unit vector from q to p, times the sign (the
            normal where p is on the surface).
    """

    face: IntArray
    bary: FloatArray
    point: FloatArray
    normal: FloatArray
    signed: FloatArray
    direction: FloatArray


class SurfaceIndex:
    """A closed surface prepared for repeated closest-point queries (`query_surface`): its
    triangles, the tree of their centroids and the vertex normals, computed once."""

    def __init__(self, vertices: FloatArray, faces: IntArray) -> None:
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.tri = self.vertices[self.faces]
        self.tree = cKDTree(self.tri.mean(axis=1))
        self.vn = vertex_normals(self.vertices, self.faces)

    def query(self, points: FloatArray, k: int = 16) -> SurfaceQuery:
        """As `query_surface(points, vertices, faces, k)`."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        k = min(k, len(self.faces))
        _, cand = self.tree.query(p, k=k)
        cand = cand.reshape(len(p), k)
        t = self.tri[cand]  # (P, k, 3, 3)
        bary = _closest_on_triangles(p[:, None, :], t[..., 0, :], t[..., 1, :], t[..., 2, :])
        q = np.einsum("pki,pkij->pkj", bary, t)
        best = np.argmin(((q - p[:, None, :]) ** 2).sum(axis=2), axis=1)
        rows = np.arange(len(p))
        face = cand[rows, best]
        b = bary[rows, best]
        qq = q[rows, best]
        n = np.einsum("pi,pij->pj", b, self.vn[self.faces[face]])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        d = np.linalg.norm(p - qq, axis=1)
        sign = np.where(np.einsum("pi,pi->p", n, p - qq) < 0, -1.0, 1.0)
        ok = d > 1e-12
        direction = np.where(ok[:, None], sign[:, None] * (p - qq) / np.where(ok, d, 1.0)[:, None],
                             n)
        return SurfaceQuery(face, b, qq, n, sign * d, direction)


def query_surface(points: FloatArray, vertices: FloatArray, faces: IntArray, k: int = 16
                  ) -> SurfaceQuery:
    """Closest points, normals and signed distances of `points` (P, 3) to a closed surface.

    Candidates are the `k` faces with the nearest centroids; on the well-shaped meshes of
    the liver this finds the true closest face. The sign uses the interpolated vertex normal
    at the closest point, which is exact near a smooth surface (the probe is within cm).
    For many queries of one surface, build its `SurfaceIndex` once.
    """
    return SurfaceIndex(vertices, faces).query(points, k)


# ------------------------------------------------------------------------- plane sections


@dataclass(frozen=True)
class PlaneSection:
    """Section of a triangle mesh by a plane, as unordered segments.

    Each segment end is the crossing of a mesh edge (i, j): x = (1 - t) v_i + t v_j.

    Attributes:
        edges: (S, 2, 2) vertex indices of the two crossed edges of each segment.
        t: (S, 2) edge parameters of the two ends.
        ends: (S, 2, 3) the segment ends, m.
    """

    edges: IntArray
    t: FloatArray
    ends: FloatArray

    @property
    def empty(self) -> bool:
        return len(self.t) == 0

    def length(self) -> float:
        return float(np.linalg.norm(self.ends[:, 1] - self.ends[:, 0], axis=1).sum())


def section(vertices: FloatArray, faces: IntArray, origin: FloatArray, normal: FloatArray
            ) -> PlaneSection:
    """Plane section of a closed mesh (vertices (V, 3), faces (F, 3)) by n . (x - o) = 0."""
    n = np.asarray(normal, dtype=np.float64)
    d = (vertices - np.asarray(origin, dtype=np.float64)) @ n
    d = np.where(d == 0.0, 1e-15, d)  # a vertex on the plane counts as just above it
    s = d[faces] > 0  # (F, 3)
    cut = s.any(axis=1) & ~s.all(axis=1)
    f = faces[cut]
    sf = s[cut]
    # The lone vertex (the one whose side differs from the other two) starts both edges.
    lone = np.where(sf.sum(axis=1) == 1, np.argmax(sf, axis=1), np.argmin(sf, axis=1))
    i0 = f[np.arange(len(f)), lone]
    i1 = f[np.arange(len(f)), (lone + 1) % 3]
    i2 = f[np.arange(len(f)), (lone + 2) % 3]
    edges = np.stack([np.stack([i0, i1], 1), np.stack([i0, i2], 1)], axis=1)  # (S, 2, 2)
    da, db = d[edges[..., 0]], d[edges[..., 1]]
    t = da / (da - db)
    va, vb = vertices[edges[..., 0]], vertices[edges[..., 1]]
    ends = va + t[..., None] * (vb - va)
    return PlaneSection(edges.astype(np.int64), t, ends)


def resample_segments(ends: FloatArray, spacing: float) -> tuple[FloatArray, FloatArray]:
    """Points every `spacing` m along the union of segments `ends` (S, 2, D).

    Returns:
        (K, D) points and (K,) int index of the segment each lies on (as float array).
    """
    if len(ends) == 0:
        return np.zeros((0, ends.shape[-1])), np.zeros(0)
    seg = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    n = max(1, int(np.floor(total / spacing)))
    s = (np.arange(n) + 0.5) * total / n
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    u = (s - cum[k]) / np.maximum(seg[k], 1e-30)
    pts = ends[k, 0] + u[:, None] * (ends[k, 1] - ends[k, 0])
    return pts, k.astype(np.float64)


def point_polyline_distance(q: FloatArray, line: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Distances from points q (P, D) to a polyline (L, D), and the closest points (P, D)."""
    q = np.asarray(q, dtype=np.float64)
    line = np.asarray(line, dtype=np.float64)
    if len(line) == 1:
        c = np.broadcast_to(line[0], q.shape)
        return np.linalg.norm(q - c, axis=1), np.array(c)
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.einsum("pld,ld->pl", q[:, None, :] - a[None], ab) / np.maximum(
        np.einsum("ld,ld->l", ab, ab), 1e-30)
    t = np.clip(t, 0.0, 1.0)
    c = a[None] + t[..., None] * ab[None]
    d2 = ((q[:, None, :] - c) ** 2).sum(axis=2)
    j = np.argmin(d2, axis=1)
    rows = np.arange(len(q))
    return np.sqrt(d2[rows, j]), c[rows, j]
