"""Exact plane sections of closed triangle meshes and tet meshes on a pixel grid.

Inputs are in *pixel* coordinates of the image plane: a point is (u, v, z) with u,
v in pixels (column, row) and z the signed distance to the plane in metres. A
pixel (i, j) is the point (u=i, v=j, z=0), so "exact" means exact point-in-region
tests at the pixel centres (no approximation beyond the image grid).

`section_mask`: point-in-polygon by scanline parity over the polygon that the
plane cuts from a closed mesh. Every edge's crossing point is computed once from
its two vertices (canonical order), so adjacent faces share bit-identical
endpoints and the loops close; rows count a segment on the half-open interval
[v_min, v_max) and columns toggle at ceil(u), so no pixel is counted twice.

`tet_section`: every tet the plane crosses, with its barycentric coordinates
restricted to the plane (affine in u, v); each row's span inside the tet is the
intersection of four half-lines, so filling is one `np.repeat`, and the preop
point of each pixel is the same barycentric combination of the preop nodes
(the deformation is linear per tet, so this inverse map is exact).
"""

from __future__ import annotations

import cv2
import numpy as np

# Barycentric slack so that pixels on a face shared by two tets are never lost to rounding.
_BARY_EPS = 1e-9


def _edge_crossings(
    pts: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plane crossings of the faces that straddle z = 0.

    Returns:
        (S, 2, 2) segment endpoints (u, v), (S, 2) int64 keys of the edges they lie on,
        and (S,) int64 face indices.
    """
    # z == 0 counts as above: consistent for shared vertices.
    side = (pts[:, 2] >= 0.0).view(np.uint8)
    s = side[faces]
    n_above = s[:, 0] + s[:, 1] + s[:, 2]
    cross = np.flatnonzero((n_above != 0) & (n_above != 3))
    if len(cross) == 0:
        return np.zeros((0, 2, 2)), np.zeros((0, 2), np.int64), cross
    f = faces[cross]
    sf = s[cross].view(bool)
    # Each straddling triangle has exactly two edges whose ends differ in side.
    e = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1)  # (S, 3, 2)
    es = np.stack([sf[:, 0] != sf[:, 1], sf[:, 1] != sf[:, 2], sf[:, 2] != sf[:, 0]], axis=1)
    e = e[es].reshape(-1, 2, 2)
    a = np.minimum(e[..., 0], e[..., 1])
    b = np.maximum(e[..., 0], e[..., 1])
    pa, pb = pts[a], pts[b]
    t = pa[..., 2] / (pa[..., 2] - pb[..., 2])
    p = pa[..., :2] + t[..., None] * (pb[..., :2] - pa[..., :2])
    keys = a * (len(pts) + 1) + b
    return p, keys, cross


def section_band(
    pts: np.ndarray, faces: np.ndarray, shape: tuple[int, int]
) -> tuple[int, np.ndarray]:
    """`section_mask` restricted to the rows the section spans.

    Returns:
        r0 and a (n, w) bool mask of image rows [r0, r0 + n) (n = 0 if the section
        covers no pixel row); the rest of the image is outside.
    """
    h, w = shape
    seg, _, _ = _edge_crossings(pts, faces)
    empty = (0, np.zeros((0, w), bool))
    if len(seg) == 0:
        return empty
    p, q = seg[:, 0], seg[:, 1]
    lo = np.minimum(p[:, 1], q[:, 1])
    hi = np.maximum(p[:, 1], q[:, 1])
    r0 = np.clip(np.ceil(lo), 0, h).astype(np.int64)
    r1 = np.clip(np.ceil(hi), 0, h).astype(np.int64)  # rows r0 <= j < r1 satisfy lo <= j < hi
    n = r1 - r0
    keep = n > 0
    if not keep.any():
        return empty
    p, q, r0, r1, n = p[keep], q[keep], r0[keep], r1[keep], n[keep]
    b0, b1 = int(r0.min()), int(r1.max())
    sid = np.repeat(np.arange(len(n)), n)
    rows = r0[sid] + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
    dv = q[sid, 1] - p[sid, 1]
    u = p[sid, 0] + (rows - p[sid, 1]) * (q[sid, 0] - p[sid, 0]) / dv
    col = np.clip(np.ceil(u), 0, w).astype(np.int64)
    toggles = np.bincount((rows - b0) * (w + 1) + col, minlength=(b1 - b0) * (w + 1))
    # Parity of each row's running toggle count: uint8 keeps it (mod 256), and the row
    # prefix sums are differences of OpenCV's 2-D integral image (much faster than cumsum).
    s = cv2.integral(toggles.astype(np.uint8).reshape(b1 - b0, w + 1))
    inside = s[1:, 1 : w + 1] - s[:-1, 1 : w + 1]
    inside &= 1
    return b0, inside.astype(bool)


def section_mask(pts: np.ndarray, faces: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Pixels inside the plane section of a closed triangle mesh.

    Args:
        pts: (V, 3) mesh vertices as (u px, v px, z m) in the image-plane frame.
        faces: (F, 3) int64 faces of a closed mesh.
        shape: (h, w) of the image.

    Returns:
        (h, w) bool mask of the pixel centres inside the section.
    """
    r0, band = section_band(pts, faces, shape)
    mask = np.zeros(shape, bool)
    mask[r0 : r0 + len(band)] = band
    return mask


def section_contours(pts: np.ndarray, faces: np.ndarray) -> list[np.ndarray]:
    """Closed polygons (loops) of the plane section of a closed mesh.

    Args:
        pts: (V, 3) vertices as (u px, v px, z m).
        faces: (F, 3) faces of a closed mesh.

    Returns:
        One (K, 2) float array of (u, v) pixel coordinates per loop (not repeated at the end).
    """
    seg, keys, _ = _edge_crossings(pts, faces)
    if len(seg) == 0:
        return []
    # Each crossing edge is shared by exactly two straddling faces: chain through it.
    point_of: dict[int, np.ndarray] = {}
    nbr: dict[int, list[int]] = {}
    for (k0, k1), (p0, p1) in zip(keys.tolist(), seg, strict=True):
        point_of[k0], point_of[k1] = p0, p1
        nbr.setdefault(k0, []).append(k1)
        nbr.setdefault(k1, []).append(k0)
    seen: set[int] = set()
    loops = []
    for start in nbr:
        if start in seen:
            continue
        loop, prev, cur = [start], None, start
        seen.add(start)
        while True:
            nxt = [k for k in nbr[cur] if k != prev]
            if not nxt or nxt[0] == start or nxt[0] in seen:
                break
            prev, cur = cur, nxt[0]
            seen.add(cur)
            loop.append(cur)
        if len(loop) >= 3:
            loops.append(np.array([point_of[k] for k in loop]))
    return loops


def _max4(x: np.ndarray) -> np.ndarray:
    """Max over axis 1 of length 4 (numpy's reduction over a short axis is slow)."""
    return np.maximum(np.maximum(x[:, 0], x[:, 1]), np.maximum(x[:, 2], x[:, 3]))


def _min4(x: np.ndarray) -> np.ndarray:
    """Min over axis 1 of length 4."""
    return np.minimum(np.minimum(x[:, 0], x[:, 1]), np.minimum(x[:, 2], x[:, 3]))


def tet_section(
    nodes_px: np.ndarray,
    tets: np.ndarray,
    shape: tuple[int, int],
    stride: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels of a sub-grid that lie in a tet, with their tet and barycentric map.

    Args:
        nodes_px: (N, 3) deformed nodes as (u px, v px, z m).
        tets: (T, 4) int64 tets.
        shape: (h, w) of the full image.
        stride: sample every `stride`-th row and column (pixel (i, j) of the sub-grid
            is full-image pixel (stride * i, stride * j)).

    Returns:
        flat (P,) int64 indices into the (ceil(h/stride), ceil(w/stride)) sub-grid,
        tet (P,) int64 containing tet, bary (P, 4) barycentric coordinates.
    """
    h, w = shape
    hs, ws = -(-h // stride), -(-w // stride)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4)))
    # A tet crosses z = 0 iff some node has z <= 0 and some z >= 0: one byte per node
    # (bit 0: below, bit 1: above), gathered per tet and or-ed as one uint32 per tet.
    z = nodes_px[:, 2]
    side = (z <= 0).view(np.uint8) | ((z >= 0).view(np.uint8) << 1)
    st = np.ascontiguousarray(side[tets]).view(np.uint32).ravel()
    sel = np.flatnonzero((st & 0x01010101 != 0) & (st & 0x02020202 != 0))
    uv = nodes_px[tets[sel], :2]
    lo, hi = _min4(uv), _max4(uv)
    inside = (hi[:, 0] >= 0) & (lo[:, 0] <= w - 1) & (hi[:, 1] >= 0) & (lo[:, 1] <= h - 1)
    sel, lo, hi = sel[inside], lo[inside], hi[inside]
    if len(sel) == 0:
        return empty
    c = nodes_px[tets[sel]]  # (n, 4, 3)
    M = np.ones((len(sel), 4, 4))
    M[:, :3, :] = np.transpose(c, (0, 2, 1))
    ok = np.abs(np.linalg.det(M)) > 1e-18
    sel, M, lo, hi = sel[ok], M[ok], lo[ok], hi[ok]
    Minv = np.linalg.inv(M)
    # lambda_k(u, v) = A_k u + B_k v + C_k on z = 0, u and v in sub-grid units.
    A = Minv[:, :, 0] * stride
    B = Minv[:, :, 1] * stride
    C = Minv[:, :, 3]
    r0 = np.clip(np.ceil(lo[:, 1] / stride), 0, hs).astype(np.int64)
    r1 = np.clip(np.floor(hi[:, 1] / stride) + 1, 0, hs).astype(np.int64)
    n = np.maximum(r1 - r0, 0)
    pid = np.repeat(np.arange(len(sel)), n)
    rows = r0[pid] + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
    a = A[pid]
    rest = B[pid] * rows[:, None] + C[pid] + _BARY_EPS  # (R, 4): lambda = a u + rest >= 0
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = -rest / a
    lower = _max4(np.where(a > 0, bound, -np.inf))
    upper = _min4(np.where(a < 0, bound, np.inf))
    never = ((a == 0) & (rest < 0)).any(axis=1)
    c0 = np.clip(np.ceil(lower), 0, ws).astype(np.int64)
    c1 = np.clip(np.floor(upper) + 1, 0, ws).astype(np.int64)
    m = np.where(never, 0, np.maximum(c1 - c0, 0))
    rid = np.repeat(np.arange(len(rows)), m)
    cols = c0[rid] + (np.arange(m.sum()) - np.repeat(np.cumsum(m) - m, m))
    tet_local = pid[rid]
    abc = np.stack([A, B, C], axis=1)[tet_local]  # one gather of (P, 3, 4), not three
    bary = abc[:, 0] * cols[:, None] + abc[:, 1] * rows[rid, None] + abc[:, 2]
    return rows[rid] * ws + cols, sel[tet_local], bary
