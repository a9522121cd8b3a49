"""Closed primitive surfaces: ellipsoids (tumours) and capped tubes (vessels).

Metres, ``preop`` frame; every surface is closed and outward-oriented.
"""

from __future__ import annotations

import numpy as np

from twin.anatomy.surface import SurfaceMesh


def icosphere(subdivisions: int = 2) -> SurfaceMesh:
    """Unit sphere from a subdivided icosahedron (12, 42, 162, 642 ... vertices).

    Args:
        subdivisions: number of 1-to-4 subdivisions.

    Returns:
        An outward-oriented unit sphere.
    """
    t = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [
            [-1, t, 0],
            [1, t, 0],
            [-1, -t, 0],
            [1, -t, 0],
            [0, -1, t],
            [0, 1, t],
            [0, -1, -t],
            [0, 1, -t],
            [t, 0, -1],
            [t, 0, 1],
            [-t, 0, -1],
            [-t, 0, 1],
        ],
        dtype=np.float64,
    )
    f = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ],
        dtype=np.int64,
    )
    for _ in range(subdivisions):
        e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        uniq, inv = np.unique(e, axis=0, return_inverse=True)
        mid = len(v) + inv.reshape(-1, 3)
        v = np.vstack([v, 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])])
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        ab, bc, ca = mid[:, 0], mid[:, 1], mid[:, 2]
        f = np.concatenate(
            [np.stack(x, axis=1) for x in ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))]
        )
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return SurfaceMesh(v, f)


def ellipsoid_mesh(
    centre: np.ndarray, semi_axes: np.ndarray, rotation: np.ndarray, subdivisions: int = 2
) -> SurfaceMesh:
    """An ellipsoid surface ``centre + R @ diag(semi_axes) @ unit_sphere``.

    Args:
        centre: (3,) metres.
        semi_axes: (3,) metres.
        rotation: (3, 3) rotation matrix (orientation of the principal axes).
        subdivisions: icosphere refinement (2 gives 162 vertices).

    Returns:
        The outward-oriented ellipsoid.
    """
    s = icosphere(subdivisions)
    v = (s.vertices * np.asarray(semi_axes)) @ np.asarray(rotation).T + np.asarray(centre)
    return SurfaceMesh(v, s.faces)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random 3x3 rotation (QR of a Gaussian matrix with sign fix)."""
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def tube_mesh(centerline: np.ndarray, radius: np.ndarray, sides: int = 12) -> SurfaceMesh:
    """A capped tube around a polyline, with rotation-minimising ring frames.

    Args:
        centerline: (K, 3) points, metres, K >= 2.
        radius: (K,) radius at each point, metres.
        sides: vertices per ring.

    Returns:
        A closed, outward-oriented tube (K * sides + 2 vertices).
    """
    c = np.asarray(centerline, dtype=np.float64)
    r = np.asarray(radius, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3 or len(c) < 2:
        raise ValueError(f"centerline must have shape (K>=2, 3), got {c.shape}")
    if r.shape != (len(c),):
        raise ValueError(f"radius must have shape ({len(c)},), got {r.shape}")
    k = len(c)
    tangent = np.gradient(c, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    # Parallel transport keeps the rings from twisting along the tube.
    seed = np.eye(3)[np.argmin(np.abs(tangent[0]))]
    normal = np.empty_like(c)
    normal[0] = np.cross(tangent[0], seed)
    normal[0] /= np.linalg.norm(normal[0])
    for i in range(1, k):
        n = normal[i - 1] - tangent[i] * (normal[i - 1] @ tangent[i])
        normal[i] = n / np.linalg.norm(n)
    binormal = np.cross(tangent, normal)
    ang = 2.0 * np.pi * np.arange(sides) / sides
    ring = (
        np.cos(ang)[None, :, None] * normal[:, None]
        + np.sin(ang)[None, :, None] * binormal[:, None]
    )
    v = (c[:, None] + r[:, None, None] * ring).reshape(-1, 3)
    v = np.vstack([v, c[0], c[-1]])
    i = np.arange(k - 1)[:, None] * sides
    j = np.arange(sides)[None, :]
    a, b = i + j, i + (j + 1) % sides
    side = np.concatenate(
        [
            np.stack([a, b, b + sides], -1).reshape(-1, 3),
            np.stack([a, b + sides, a + sides], -1).reshape(-1, 3),
        ]
    )
    start, end = k * sides, k * sides + 1
    jj = np.arange(sides)
    cap0 = np.stack([np.full(sides, start), (jj + 1) % sides, jj], axis=1)
    last = (k - 1) * sides
    cap1 = np.stack([np.full(sides, end), last + jj, last + (jj + 1) % sides], axis=1)
    mesh = SurfaceMesh(v, np.concatenate([side, cap0, cap1]))
    if mesh.volume() < 0:
        mesh = SurfaceMesh(mesh.vertices, mesh.faces[:, ::-1])
    return mesh
