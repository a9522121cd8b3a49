# The cost terms C2-C8 of thesis 5.3.2 and our C9 (C1 is `deformation.NeoHookean.energy`).
# Everything is in the cam (Lap) frame, metres, undistorted pixels; the probe pose is
# xi = (alpha, beta, T) and theta with R = Rx(alpha) Ry(beta) Rz(theta); the US image frame
# is T_head_us(e), the e = 0 frame shifted by e towards the articulation (head -z), as in
# DESIGN.md.
"""Cost terms C2-C8 of the multimodal registration (thesis 5.3.2), and C9 (not in the thesis).

Each `c*` function returns the thesis value of the term exactly as defined; the smooth
terms also have a `*_residuals` form (r, dr/dX) for Gauss-Newton, whose squared sum is the
least-squares version of the term, with the Jacobian w.r.t. the 3D points it depends on (a
scipy sparse matrix on the flattened points). Which form a solver uses, and the unit
scalings, are documented in `docs/registration.md`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from algorithms.registration.geometry import (
    SurfaceIndex,
    SurfaceQuery,
    head_pose,
    point_polyline_distance,
    project,
    query_surface,
    resample_segments,
    section,
)
from algorithms.spherocylinder import silhouette_contour

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def _sparse_points(rows: IntArray, pts: IntArray, blocks: FloatArray, n_res: int,
                   n_pts: int) -> sp.csr_matrix:
    """Sparse (n_res, 3 n_pts) from blocks (B, d, 3) at residual rows rows (B, d) and points."""
    d = blocks.shape[1]
    r = np.repeat(rows.reshape(-1, d, 1), 3, axis=2)
    c = np.repeat((3 * pts)[:, None, None], d, axis=1) + np.arange(3)[None, None, :]
    return sp.csr_matrix((blocks.ravel(), (r.ravel(), c.ravel())), shape=(n_res, 3 * n_pts))


# ------------------------------------------------------------------- C2: image landmarks


def polyline_residuals(X_cam: FloatArray, annotated_px: FloatArray, K: FloatArray
                       ) -> tuple[FloatArray, sp.csr_matrix]:
    """Residuals of annotated image points to the projected model polyline.

    For each annotated point q the closest point of the projected polyline Pi(X) is found
    (segment j, parameter s) and the residual is q - ((1 - s) Pi(X_j) + s Pi(X_{j+1})), pixels.
    s minimises |r|, so the Jacobian with s held fixed is the exact gradient of |r|^2
    (envelope theorem). Gaps in the annotation cost nothing: only annotated points pull.

    Args:
        X_cam: (L, 3) ordered model polyline, cam frame. annotated_px: (Q, 2) pixels.
        K: (3, 3) intrinsics.

    Returns:
        (2Q,) residuals, px, and (2Q, 3L) sparse Jacobian d r / d X.
    """
    X = np.asarray(X_cam, dtype=np.float64)
    q = np.asarray(annotated_px, dtype=np.float64).reshape(-1, 2)
    if len(q) == 0 or len(X) < 2:
        return np.zeros(2 * len(q)), sp.csr_matrix((2 * len(q), 3 * len(X)))
    uv, Juv = project(X, K)
    a, b = uv[:-1], uv[1:]
    ab = b - a
    s = np.einsum("qld,ld->ql", q[:, None] - a[None], ab) / np.maximum((ab**2).sum(1), 1e-12)
    s = np.clip(s, 0.0, 1.0)
    c = a[None] + s[..., None] * ab[None]
    j = np.argmin(((q[:, None] - c) ** 2).sum(2), axis=1)
    rows_q = np.arange(len(q))
    sj = s[rows_q, j]
    r = (q - c[rows_q, j]).ravel()
    rows = np.arange(2 * len(q)).reshape(-1, 2)
    blocks = np.concatenate([-(1 - sj)[:, None, None] * Juv[j], -sj[:, None, None] * Juv[j + 1]])
    Jm = _sparse_points(np.concatenate([rows, rows]), np.concatenate([j, j + 1]), blocks,
                        2 * len(q), len(X))
    return r, Jm


def contour_vertices(vertices_cam: FloatArray, faces: IntArray) -> IntArray:
    """Indices of the contour-generator vertices seen from the optical centre.

    A vertex is on the contour when its faces include both front-facing and back-facing
    ones (n_f . c_f < 0 faces the camera).
    """
    tri = vertices_cam[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    front = np.einsum("fi,fi->f", fn, tri.mean(1)) < 0
    nv = len(vertices_cam)
    n_front = np.zeros(nv, dtype=np.int64)
    n_all = np.zeros(nv, dtype=np.int64)
    for i in range(3):
        n_front += np.bincount(faces[:, i], front, minlength=nv).astype(np.int64)
        n_all += np.bincount(faces[:, i], minlength=nv)
    return np.nonzero((n_front > 0) & (n_front < n_all))[0]


def outline_vertices(vertices_cam: FloatArray, faces: IntArray, K: FloatArray,
                     band_px: float = 1.5) -> tuple[IntArray, FloatArray]:
    """Vertices whose image lies on the outline of the model's image, and the outline's
    outward unit normal (image) at each.

    The projected mesh is rasterised (1 px) over its bounding box; a vertex is kept when its
    image lies within `band_px` of the outside of that mask (every vertex the outline passes
    through, none of the inner folds). The normal is minus the gradient of the mask blurred
    with a 2 px Gaussian.
    """
    import cv2

    uv, _ = project(vertices_cam, K)
    none = (np.zeros(0, np.int64), np.zeros((0, 2)))
    if not np.all(vertices_cam[:, 2] > 1e-3):
        return none
    lo = np.floor(uv.min(0)) - 8
    hi = np.ceil(uv.max(0)) + 8
    w, h = (hi - lo).astype(int) + 1
    if w * h > 4e7:  # nearly at the camera
        return none
    mask = np.zeros((h, w), np.uint8)
    # One convex fill per front-facing triangle (their union is the image of the model);
    # a single fillPoly of all would apply the even-odd rule where triangles overlap.
    tri = vertices_cam[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    front = np.einsum("fi,fi->f", fn, tri.mean(1)) < 0
    for t in np.round((uv[faces[front]] - lo) * 16).astype(np.int32):
        cv2.fillConvexPoly(mask, t, 1, lineType=cv2.LINE_8, shift=4)
    inside = cv2.distanceTransform(mask, cv2.DIST_L2, 3)
    ij = np.clip(np.round(uv - lo).astype(int), 0, [w - 1, h - 1])
    keep = np.nonzero(inside[ij[:, 1], ij[:, 0]] <= band_px)[0]
    soft = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 2.0)
    gy, gx = np.gradient(soft)
    g = -np.column_stack([gx[ij[keep, 1], ij[keep, 0]], gy[ij[keep, 1], ij[keep, 0]]])
    norm = np.linalg.norm(g, axis=1)
    ok = norm > 1e-6
    return keep[ok], g[ok] / norm[ok, None]


def silhouette_residuals(vertices_cam: FloatArray, faces: IntArray, silhouette_px: FloatArray,
                         K: FloatArray, match: tuple[IntArray, FloatArray] | None = None
                         ) -> tuple[FloatArray, sp.csr_matrix]:
    """Point-to-tangent residuals of annotated silhouette points to the model's outline.

    Each annotated point q is matched to the nearest outline vertex v of the deformed
    surface (`outline_vertices`, chosen at the current shape); the residual is
    nu . (q - Pi(X_v)) with nu the outline's outward normal there, px (one per point); the
    match and nu are held fixed in the Jacobian (ICP point-to-line).

    `match` = (vertex (Q,), nu (Q, 2)) reuses the matches of `silhouette_match` instead (an
    ICP inner loop: the residual is then a smooth function of the vertices).

    Returns:
        (Q,) residuals, px, and (Q, 3V) sparse Jacobian w.r.t. the surface vertices.
    """
    q = np.asarray(silhouette_px, dtype=np.float64).reshape(-1, 2)
    V = np.asarray(vertices_cam, dtype=np.float64)
    v, nu = match if match is not None else silhouette_match(V, faces, q, K)
    if len(q) == 0 or len(v) == 0:
        return np.zeros(len(q)), sp.csr_matrix((len(q), 3 * len(V)))
    uv, J = project(V[v], K)
    r = np.einsum("ki,ki->k", nu, q - uv)
    blocks = -np.einsum("ki,kij->kj", nu, J)[:, None, :]
    return r, _sparse_points(np.arange(len(q))[:, None], v, blocks, len(q), len(V))


def silhouette_match(vertices_cam: FloatArray, faces: IntArray, silhouette_px: FloatArray,
                     K: FloatArray) -> tuple[IntArray, FloatArray]:
    """For each annotated silhouette point: the nearest outline vertex and the outline's
    outward normal there, (Q,) and (Q, 2); empty when the model has no outline."""
    q = np.asarray(silhouette_px, dtype=np.float64).reshape(-1, 2)
    ov, nus = outline_vertices(np.asarray(vertices_cam, dtype=np.float64), faces, K)
    if len(q) == 0 or len(ov) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    uv, _ = project(vertices_cam[ov], K)
    from scipy.spatial import cKDTree

    _, k = cKDTree(uv).query(q)
    return ov[k], nus[k]


def c2_landmarks(residual_blocks: list[FloatArray], n_points: int) -> float:
    """C2: mean squared reprojection distance (px^2) over the `n_points` annotated points of
    the falciform, ridge (2 residuals per point) and silhouette (1 per point) blocks."""
    r = np.concatenate([np.asarray(b).ravel() for b in residual_blocks])
    return float((r**2).sum() / max(n_points, 1))


# ---------------------------------------------------------------- C3: probe reprojection


def c3_probe_reprojection(xi: FloatArray, contour_px: FloatArray, K: FloatArray, radius: float,
                          head_length: float) -> float:
    """C3(xi) = sum_q d(q, Pi(xi)): distance (px) of each probe contour point to the outline
    of the spherocylinder head projected at xi (undistorted pixels).

    Returns inf when the head cannot be imaged (behind the camera or around it).
    """
    x = np.asarray(xi, dtype=np.float64)
    axis = head_pose(x, 0.0)[:3, 2]
    try:
        sil = silhouette_contour(x[2:], axis, radius, head_length, K, None, n_line=40, n_cap=40)
    except ValueError:
        return float("inf")
    outline = np.vstack([sil.outline, sil.outline[:1]])
    d, _ = point_polyline_distance(np.asarray(contour_px, dtype=np.float64), outline)
    return float(d.sum())


# ----------------------------------------------------------------- C4-C6: probe contact


def probe_points_cam(xi: FloatArray, theta: float, samples_head: FloatArray) -> FloatArray:
    """(P, 3) probe samples (head frame) in cam at the pose (xi, theta)."""
    T = head_pose(xi, theta)
    return samples_head @ T[:3, :3].T + T[:3, 3]


def surface_jacobian(q: SurfaceQuery, faces: IntArray, n_vertices: int, n_rows: int | None = None,
                     row_offset: int = 0) -> sp.csr_matrix:
    """d(signed distance)/d(surface vertices): -b_k g per face corner k, g = `q.direction`
    (exact: the closest point's barycentrics b are stationary, envelope theorem)."""
    P = len(q.face)
    rows = np.repeat(np.arange(P) + row_offset, 3)
    pts = faces[q.face].ravel()
    blocks = (-q.bary[:, :, None] * q.direction[:, None, :]).reshape(-1, 1, 3)
    return _sparse_points(rows.reshape(-1, 1), pts, blocks, n_rows or P, n_vertices)


def c4_non_collision(probe_cam: FloatArray, vertices_cam: FloatArray, faces: IntArray) -> float:
    """C4 (Eq. 5.1) = sum_p H(-d+-(p, surf(D))): the number of probe samples inside the liver."""
    q = query_surface(probe_cam, vertices_cam, faces)
    return float(np.sum(q.signed < 0))


def c5_contact_position(probe_cam: FloatArray, vertices_cam: FloatArray, faces: IntArray
                        ) -> float:
    """C5 (Eq. 5.2) = sum_p d(p, surf(D)), metres."""
    q = query_surface(probe_cam, vertices_cam, faces)
    return float(np.abs(q.signed).sum())


def contact_residuals(probe_cam: FloatArray, vertices_cam: FloatArray, faces: IntArray
                      ) -> tuple[FloatArray, FloatArray, sp.csr_matrix, sp.csr_matrix, FloatArray]:
    """Least-squares forms of C4 and C5 with their Jacobians w.r.t. the surface vertices.

    r4_p = max(0, -d+-(p)) (the penetration depth: zero outside, the smooth surrogate of the
    Heaviside count C4) and r5_p = |d(p)|, metres.

    Returns:
        r4 (P,), r5 (P,), J4 (P, 3V), J5 (P, 3V), and (P, 3) g = d(signed distance)/dp
        (so d r5 / d p = sign(d) g and d r4 / d p = -g where penetrating).
    """
    q = query_surface(probe_cam, vertices_cam, faces)
    Jd = surface_jacobian(q, faces, len(vertices_cam))
    inside = q.signed < 0
    r4 = np.where(inside, -q.signed, 0.0)
    r5 = np.abs(q.signed)
    J4 = sp.diags(np.where(inside, -1.0, 0.0)) @ Jd
    J5 = sp.diags(np.where(inside, -1.0, 1.0)) @ Jd
    return r4, r5, sp.csr_matrix(J4), sp.csr_matrix(J5), q.direction


def transducer_direction(xi: FloatArray, theta: float) -> FloatArray:
    """U(xi, theta): unit vector from the tissue to the transducer face (head -x), cam frame.

    At a good contact the liver's outward normal under the transducer equals U.
    """
    return -head_pose(xi, theta)[:3, 0]


def c6_transducer_orientation(xi: FloatArray, theta: float, transducer_head: FloatArray,
                              vertices_cam: FloatArray, faces: IntArray) -> float:
    """C6 (Eq. 5.3) = sum_p ang(N(p, surf(D)), U(xi, theta)) over the transducer samples, rad."""
    p = probe_points_cam(xi, theta, transducer_head)
    q = query_surface(p, vertices_cam, faces)
    u = transducer_direction(xi, theta)
    return float(np.arccos(np.clip(q.normal @ u, -1.0, 1.0)).sum())


# ----------------------------------------------------------------- C7, C8: tumour profile


def T_cam_us(xi: FloatArray, theta: float, e: float, T_head_us0: FloatArray) -> FloatArray:
    """(4, 4) E: US image frame (metric) -> cam, with the extrinsic e along head -z."""
    shift = np.eye(4)
    shift[2, 3] = -float(e)
    return head_pose(xi, theta) @ shift @ np.asarray(T_head_us0, dtype=np.float64)


def profile_metric(profile_px: FloatArray, scale: FloatArray) -> FloatArray:
    """(P, 2) US tumour profile pixels (u, v) -> metric US-plane coordinates S p, m."""
    return np.asarray(profile_px, dtype=np.float64).reshape(-1, 2) * np.asarray(scale)[None]


def resample_closed(poly: FloatArray, spacing: float) -> FloatArray:
    """Points every `spacing` along a closed polygon (K, D)."""
    p = np.asarray(poly, dtype=np.float64)
    ends = np.stack([p, np.roll(p, -1, axis=0)], axis=1)
    return resample_segments(ends, spacing)[0]


def thin_polyline(points: FloatArray, spacing: float) -> FloatArray:
    """The points (K, D) of a dense polyline, one per `spacing` of its length (the first of
    each): a pixel outline with gaps thinned to about `spacing` apart."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return p
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    _, first = np.unique(np.floor(s / spacing), return_index=True)
    return p[first]


@dataclass(frozen=True)
class TumourSlice:
    """The deformed tumour cut by the US plane, in US-plane metric coordinates.

    Attributes:
        points: (N, 2) samples every `spacing` along the section, m (empty: plane misses).
        centroid: (2,) length-weighted centroid of the section (the limit of mean(U)).
        miss: distance from the plane to the tumour when the plane misses it, else 0, m.
    """

    points: FloatArray
    centroid: FloatArray
    miss: float


@dataclass(frozen=True)
class FieldOfView:
    """The part of the US plane an image shows, in US-plane metres: [0, width] x [0, depth]
    (pixel centres end to end), and of it only the columns whose transducer element is
    coupled (`columns`, (n_u,) bool; None: all). An uncoupled element images nothing: its
    column is dark, as the image's border is."""

    width: float
    depth: float
    columns: NDArray[np.bool_] | None = None

    def contains(self, xy: FloatArray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: points (N, 2) inside, `margin` (m) from the border and from any
        uncoupled column."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        x, y = xy[:, 0], xy[:, 1]
        ok = (x >= margin) & (x <= self.width - margin) & (y >= margin) & (y <= self.depth - margin)
        if self.columns is not None:
            n = len(self.columns)
            pitch = self.width / max(n - 1, 1)
            lo, hi = (np.clip(np.rint((x + dx) / pitch).astype(int), 0, n - 1)
                      for dx in (-margin, margin))
            # No uncoupled column from lo to hi: count them with a cumulative sum.
            off = np.concatenate([[0], np.cumsum(~np.asarray(self.columns, bool))])
            ok &= off[hi + 1] == off[lo]
        return ok


def as_fov(fov: FieldOfView | FloatArray | None) -> FieldOfView | None:
    """A `FieldOfView` from one, from its (width, depth), or None."""
    if fov is None or isinstance(fov, FieldOfView):
        return fov
    w, d = np.asarray(fov, dtype=np.float64)
    return FieldOfView(float(w), float(d))


def in_fov(xy: FloatArray, fov: FieldOfView | FloatArray | None, margin: float = 0.0
           ) -> np.ndarray:
    """(N,) bool: US-plane points (N, 2) inside the image's field of view shrunk by `margin`
    (`FieldOfView.contains`; all True without a field of view)."""
    f = as_fov(fov)
    if f is None:
        return np.ones(len(np.asarray(xy).reshape(-1, 2)), dtype=bool)
    return f.contains(xy, margin)


def profile_in_fov(profile_m: FloatArray, fov: FieldOfView | FloatArray | None,
                   margin: float = 3e-4) -> FloatArray:
    """The US profile points (P, 2) off the image border (and off uncoupled columns): where
    the tumour leaves the image its mask outline runs along the border, which is the
    image's edge, not the tumour's."""
    p = np.asarray(profile_m, dtype=np.float64).reshape(-1, 2)
    return p[in_fov(p, fov, margin)]


def slice_tumour(tumour_cam: FloatArray, faces: IntArray, T_cam_us_: FloatArray,
                 spacing: float = 1e-3, fov: FieldOfView | FloatArray | None = None
                 ) -> TumourSlice:
    """U(D, xi, theta, e): the tumour section by the US plane (z_us = 0), sampled at 1 mm.

    With `fov` = (width, depth) m, only the section segments inside the image's field of
    view are kept (the part of the tumour the image can show); a section wholly outside it
    counts as a miss at its distance from the field of view.
    """
    T = np.asarray(T_cam_us_, dtype=np.float64)
    local = (np.asarray(tumour_cam) - T[:3, 3]) @ T[:3, :3]  # cam -> us
    sec = section(local, faces, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    if sec.empty:
        return TumourSlice(np.zeros((0, 2)), np.full(2, np.nan), float(np.abs(local[:, 2]).min()))
    ends = sec.ends[..., :2]
    f = as_fov(fov)
    if f is not None:
        keep = f.contains(ends[:, 0]) & f.contains(ends[:, 1])
        if not keep.any():
            w, d = f.width, f.depth
            q = ends.reshape(-1, 2)
            out = np.hypot(np.maximum(np.maximum(-q[:, 0], q[:, 0] - w), 0.0),
                           np.maximum(np.maximum(-q[:, 1], q[:, 1] - d), 0.0))
            return TumourSlice(np.zeros((0, 2)), np.full(2, np.nan), float(out.min()))
        ends = ends[keep]
    pts, _ = resample_segments(ends, spacing)
    L = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1)
    c = (L[:, None] * ends.mean(axis=1)).sum(0) / max(L.sum(), 1e-30)
    return TumourSlice(pts, c, 0.0)


def c7_profile_shape(profile_m: FloatArray, sl: TumourSlice, miss_penalty: float = 0.05
                     ) -> float:
    """C7 (Eq. 5.4) = 1/N_prof sum_p min_i |(p - p_bar) - (U_i - u_bar)|, metres.

    `profile_m` (P, 2) is the US tumour profile in US-plane metric coordinates (S p),
    sampled every 1 mm. When the plane misses the model tumour, C7 is `miss_penalty` plus
    the plane-tumour distance, so a search is still drawn towards the tumour.
    """
    p = np.asarray(profile_m, dtype=np.float64)
    if len(sl.points) == 0:
        return float(miss_penalty + sl.miss)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(sl.points - sl.points.mean(0)).query(p - p.mean(0))
    return float(d.mean())


def c8_profile_position(profile_m: FloatArray, sl: TumourSlice, miss_penalty: float = 0.05
                        ) -> float:
    """C8 = |S E^-1 p_bar - u_bar|: distance of the profile centroid to the section centroid, m."""
    if len(sl.points) == 0:
        return float(miss_penalty + sl.miss)
    return float(np.linalg.norm(np.asarray(profile_m).mean(0) - sl.centroid))


def c8_residuals(profile_m: FloatArray, tumour_cam: FloatArray, faces: IntArray,
                 T_cam_us_: FloatArray, fov: FieldOfView | FloatArray | None = None
                 ) -> tuple[FloatArray, sp.csr_matrix]:
    """Least-squares C8: r = E (S p_bar) - u_bar (3,), cam frame, with d r / d(tumour vertices).

    u_bar is the length-weighted centroid of the section polyline; each section end is the
    crossing x = a + t (b - a), t = d_a / (d_a - d_b), of a mesh edge (a, b) whose signed plane
    distances are d_a, d_b, and moves with both vertices (exact derivative). When the plane
    misses the tumour, u_bar is the tumour's vertex centroid instead, so that a solver is
    drawn back to the plane rather than rewarded for leaving it. With `fov` (width, depth,
    m) only the section segments inside the image's field of view count (as `slice_tumour`).
    """
    X = np.asarray(tumour_cam, dtype=np.float64)
    T = np.asarray(T_cam_us_, dtype=np.float64)
    n, o = T[:3, 2], T[:3, 3]
    sec = section(X, faces, o, n)
    p_bar = T[:3, :3] @ np.array([*np.asarray(profile_m).mean(0), 0.0]) + o
    if not sec.empty and fov is not None:
        xy = (sec.ends - o) @ T[:3, :2]  # (S, 2, 2) us-plane coordinates
        keep = in_fov(xy[:, 0], fov) & in_fov(xy[:, 1], fov)
        sec = type(sec)(sec.edges[keep], sec.t[keep], sec.ends[keep])
    if sec.empty:
        M = len(X)
        rows = np.tile(np.arange(3), (M, 1))
        blocks = np.broadcast_to(-np.eye(3) / M, (M, 3, 3))
        return p_bar - X.mean(0), _sparse_points(rows, np.arange(M), blocks, 3, M)
    e0, e1 = sec.ends[:, 0], sec.ends[:, 1]
    L = np.linalg.norm(e1 - e0, axis=1)
    Ltot = max(L.sum(), 1e-30)
    m = 0.5 * (e0 + e1)
    u_bar = (L[:, None] * m).sum(0) / Ltot
    ell = (e1 - e0) / np.maximum(L, 1e-30)[:, None]
    eye = np.eye(3)
    outer = np.einsum("si,sj->sij", m - u_bar, ell) / Ltot
    half = (L / (2 * Ltot))[:, None, None] * eye
    dU_de = [half - outer, half + outer]  # d u_bar / d e0, d e1: (S, 3, 3)
    blocks, pts = [], []
    for k in range(2):
        a, b = sec.edges[:, k, 0], sec.edges[:, k, 1]
        t = sec.t[:, k]
        da, db = (X[a] - o) @ n, (X[b] - o) @ n
        den = (da - db) ** 2
        ba = X[b] - X[a]
        ban = np.einsum("si,j->sij", ba, n)
        de_da = (1 - t)[:, None, None] * eye + ban * (-db / den)[:, None, None]
        de_db = t[:, None, None] * eye + ban * (da / den)[:, None, None]
        blocks += [-dU_de[k] @ de_da, -dU_de[k] @ de_db]
        pts += [a, b]
    B = np.concatenate(blocks)
    P = np.concatenate(pts)
    rows = np.tile(np.arange(3), (len(P), 1))
    return p_bar - u_bar, _sparse_points(rows, P, B, 3, len(X))


def us_points_cam(profile_m: FloatArray, T_cam_us_: FloatArray) -> FloatArray:
    """(P, 3) cam-frame positions of US-plane points (P, 2), m (E S p of thesis 5.3.2)."""
    T = np.asarray(T_cam_us_, dtype=np.float64)
    p = np.asarray(profile_m, dtype=np.float64).reshape(-1, 2)
    return p @ T[:3, :2].T + T[:3, 3]


def c9_profile_surface(profile_cam: FloatArray, tumour: SurfaceIndex) -> float:
    """C9 (not in the thesis) = 1/P sum_p |d+-(E S p, surf(tumour(D)))|, metres: the mean
    distance of the US tumour profile points, placed in 3D by the probe pose, to the model
    tumour's surface (`tumour`: `SurfaceIndex(tumour_cam, faces)`). C10 is the same distance
    for the vessel sections' walls and the model vessels.

    Unlike C7 and C8, which compare the profile with the section inside the plane, C9 also
    sees how far the plane is from the tumour's centre: a model tumour farther from the
    plane than the true one is cut in a smaller section than the profile, whose points then
    lie outside its surface (nearer: inside). One plane does not tell on which side of it
    the centre lies.
    """
    if len(profile_cam) == 0:
        return 0.0
    return float(np.abs(tumour.query(profile_cam).signed).mean())


def c9_residuals(profile_cam: FloatArray, tumour_cam: FloatArray, faces: IntArray
                 ) -> tuple[FloatArray, sp.csr_matrix]:
    """Least-squares C9: r_p = d+-(E S p, surf(tumour(D))) (P,), m, and dr/d(tumour vertices)."""
    X = np.asarray(tumour_cam, dtype=np.float64)
    q = query_surface(profile_cam, X, faces)
    return q.signed, surface_jacobian(q, faces, len(X))
