"""2D annotations a real system would have, made from the twin's ground truth.

A registration (thesis chapter 5) is given, besides the preoperative model, the liver
silhouette, the falciform ligament and the lower ridge as polylines of the laparoscopic
image (thesis 5.3.1: from an automatic segmentor), the probe-head mask, and the tumour
mask of one ultrasound image. Here they come from the GT deformed meshes, with
configurable pixel noise and gaps (seeded), the US outlines from the GT labels with a
configurable smooth offset (`OutlineNoise`), and `registration_case` gathers one case with
the GT that the metrics need.

Image annotations are in undistorted pixel coordinates of the pinhole `K` (thesis 5.3.1:
images are undistorted before annotation); the probe mask stays in the rendered
(distorted) image, with `dist`, as LUP takes it. The silhouette is the outline of the
liver's projection, without the image border; occlusion of the liver by the probe is
not cut out of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from twin.anatomy.surface import SurfaceMesh
from twin.render import LaparoscopeFrame
from twin.sim import Twin
from twin.transforms import apply_T, inv_T
from twin.ultrasound.geometry import UltrasoundGeometry
from twin.ultrasound.labels import Label
from twin.ultrasound.probe import UltrasoundFrame


@dataclass(frozen=True, slots=True)
class AnnotationNoise:
    """How the image annotations depart from the GT.

    Attributes:
        sigma_px: standard deviation of the Gaussian pixel noise on every point, px.
        gap_fraction: fraction of each polyline removed, in `n_gaps` contiguous runs.
        n_gaps: number of gaps per polyline.
        spacing_px: spacing of the annotated points along each polyline, px.
    """

    sigma_px: float = 0.0
    gap_fraction: float = 0.0
    n_gaps: int = 2
    spacing_px: float = 4.0

    def __post_init__(self) -> None:
        if self.sigma_px < 0 or not 0 <= self.gap_fraction < 1 or self.n_gaps < 0:
            raise ValueError("sigma_px >= 0, gap_fraction in [0, 1), n_gaps >= 0")
        if not self.spacing_px > 0:
            raise ValueError("spacing_px must be > 0")


@dataclass(frozen=True, slots=True)
class OutlineNoise:
    """How a US outline (the tumour profile, a vessel's wall) departs from the GT label's: a
    smooth offset along the outline's normal, as a tracing (a sonographer's or a network's)
    drawn a little inside or outside the boundary over a stretch of it.

    Attributes:
        sigma_px: RMS of the offset, px (0: the exact label outline).
        correlation_px: the offset's correlation length along the outline (the sd of the
            Gaussian that smooths white noise), px.
    """

    sigma_px: float = 0.0
    correlation_px: float = 20.0

    def __post_init__(self) -> None:
        if self.sigma_px < 0 or not self.correlation_px > 0:
            raise ValueError("sigma_px >= 0 and correlation_px > 0")


def offset_outline(outline: np.ndarray, noise: OutlineNoise, rng: np.random.Generator,
                   fixed: np.ndarray | None = None) -> np.ndarray:
    """`outline`, a closed pixel outline (P, 2) in order and ~1 px apart as
    `cv2.findContours` gives it, moved along its normals by a smooth random offset of RMS
    `noise.sigma_px`; the points `fixed` ((P,) bool) stay where they are."""
    from scipy.ndimage import gaussian_filter1d

    p = np.asarray(outline, dtype=np.float64).reshape(-1, 2)
    if noise.sigma_px == 0 or len(p) < 5:
        return p.copy()
    t = np.roll(p, -2, axis=0) - np.roll(p, 2, axis=0)  # tangent over 4 px: pixel steps are jagged
    n = np.stack([t[:, 1], -t[:, 0]], axis=1) / np.maximum(np.linalg.norm(t, axis=1), 1e-9)[:, None]
    d = gaussian_filter1d(rng.normal(size=len(p)), noise.correlation_px, mode="wrap")
    d *= noise.sigma_px / max(float(np.sqrt(np.mean(d**2))), 1e-12)
    if fixed is not None:
        d[np.asarray(fixed, bool)] = 0.0
    return p + d[:, None] * n


def project_pinhole(X_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 2) undistorted pixels of (N, 3) points in `cam`."""
    X = np.asarray(X_cam, dtype=np.float64).reshape(-1, 3)
    return (X[:, :2] / X[:, 2:3]) * np.diag(K)[:2] + K[:2, 2]


def _resample(line: np.ndarray, spacing: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] < spacing:
        return line[[0, -1]] if len(line) > 1 else line
    t = np.arange(0.0, s[-1] + 1e-9, spacing)
    return np.column_stack([np.interp(t, s, line[:, i]) for i in range(line.shape[1])])


def _runs(keep: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index runs where `keep` is True."""
    k = np.concatenate([[False], keep, [False]]).astype(np.int8)
    d = np.diff(k)
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0], strict=True))


def liver_silhouette(vertices_cam: np.ndarray, faces: np.ndarray, K: np.ndarray,
                     size_wh: tuple[int, int], spacing_px: float = 4.0) -> list[np.ndarray]:
    """Outline of the liver's projection, as polylines without the image-border parts.

    Args:
        vertices_cam: (V, 3) deformed surface, cam frame. faces: (F, 3).
        K: (3, 3). size_wh: image (width, height).
        spacing_px: point spacing along the outline.

    Returns:
        Polylines (N, 2) in undistorted pixels; empty when the liver is out of view.
    """
    w, h = size_wh
    V = np.asarray(vertices_cam, dtype=np.float64)
    front = V[:, 2] > 1e-3
    tri_ok = front[faces].all(axis=1)
    uv = project_pinhole(np.where(front[:, None], V, 1.0), K)
    # Rasterised at 4x: the outline of boundary pixel centres is then within 1/8 px of the
    # true edge (at 1x it would sit half a pixel inside it).
    ss = 4
    mask = np.zeros((h * ss, w * ss), np.uint8)
    shift = 4
    pts = np.round((uv[faces[tri_ok]] * ss + (ss - 1) / 2) * (1 << shift))
    pts = np.clip(pts, -(1 << 28), 1 << 28).astype(np.int32)
    # One convex fill per triangle: a single fillPoly of all of them would apply the
    # even-odd rule where triangles overlap.
    for t in pts:
        cv2.fillConvexPoly(mask, t, 1, lineType=cv2.LINE_8, shift=shift)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for c in contours:
        c = (c[:, 0, :].astype(np.float64) - (ss - 1) / 2) / ss
        c = np.vstack([c, c[:1]])
        # The image border is truncation, not silhouette: drop a 3 px margin, and the short
        # runs that the outline makes where it grazes the margin.
        inner = (c[:, 0] > 3) & (c[:, 0] < w - 4) & (c[:, 1] > 3) & (c[:, 1] < h - 4)
        for a, b in _runs(inner):
            if b - a >= max(3, 3 * spacing_px):
                out.append(_resample(c[a:b], spacing_px))
    return out


def _first_hits(origins_dir: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(P,) distance along unit rays from the optical centre to the nearest triangle hit."""
    d = origins_dir[:, None, :]
    e1, e2 = tri[None, :, 1] - tri[None, :, 0], tri[None, :, 2] - tri[None, :, 0]
    p = np.cross(d, e2)
    det = np.einsum("pfi,pfi->pf", e1, p)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = -tri[None, :, 0]
    u = np.einsum("pfi,pfi->pf", s, p) * inv
    q = np.cross(s, e1)
    v = np.einsum("pfi,pfi->pf", d, q) * inv
    t = np.einsum("pfi,pfi->pf", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return np.where(hit, t, np.inf).min(axis=1)


def visible_polyline(points_cam: np.ndarray, vertices_cam: np.ndarray, faces: np.ndarray,
                     K: np.ndarray, size_wh: tuple[int, int], spacing_px: float = 4.0,
                     tol: float = 1.5e-3) -> list[np.ndarray]:
    """The visible, in-image runs of a surface polyline, projected and resampled.

    A point is visible when no part of the surface lies more than `tol` (m) in front of it
    along its viewing ray.

    Returns:
        Polylines (N, 2) in undistorted pixels.
    """
    X = np.asarray(points_cam, dtype=np.float64)
    w, h = size_wh
    dist = np.linalg.norm(X, axis=1)
    hits = _first_hits(X / dist[:, None], np.asarray(vertices_cam)[faces])
    uv = project_pinhole(X, K)
    seen = (hits >= dist - tol) & (X[:, 2] > 0)
    seen &= (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    return [_resample(uv[a:b], spacing_px) for a, b in _runs(seen) if b - a >= 2]


def perturb(polylines: list[np.ndarray], noise: AnnotationNoise, rng: np.random.Generator
            ) -> list[np.ndarray]:
    """Noisy, gappy copies of `polylines`: Gaussian pixel noise and `n_gaps` cut-out runs."""
    out = []
    for line in polylines:
        n = len(line)
        keep = np.ones(n, bool)
        if noise.gap_fraction > 0 and noise.n_gaps > 0 and n > 4:
            gap = max(1, int(round(noise.gap_fraction * n / noise.n_gaps)))
            for start in rng.integers(0, max(1, n - gap), noise.n_gaps):
                keep[start:start + gap] = False
        noisy = line + rng.normal(0.0, noise.sigma_px, line.shape) if noise.sigma_px else line
        out += [noisy[a:b].copy() for a, b in _runs(keep) if b - a >= 2]
    return out


@dataclass(frozen=True)
class RegistrationCase:
    """One registration problem from the twin: inputs a real system has, and the GT.

    Inputs (preop frame, metres; pixels undistorted unless said):
        liver_vertices, liver_faces: preop liver surface. tet_nodes, tets: its volume mesh.
        tumour_vertices, tumour_faces: the preop model of the imaged tumour.
        landmarks: {"falciform", "ridge"}: (L, 3) preop polylines.
        K (3, 3), dist (5,), image_size (w, h).
        silhouette, falciform, ridge: annotated image polylines, lists of (N, 2).
        mask_head: (H, W) bool probe-head mask of the rendered (distorted) image.
        mask_shaft: (H, W) bool probe-shaft mask of the same image (its sixth DoF, LUP*).
        us_profile_px: (P, 2) tumour contour of the US tumour mask in the coupled columns,
            (u, v) px; empty when the US image shows no tumour. us_scale: (2,) m/px.
        us_vessel_walls_px: (vessel index, its wall (K, 2) (u, v) px) of each vessel section
            in the US image (`vessel_walls`); () when it shows none.
        us_coupled_columns: (n_u,) bool the US image's columns whose element is coupled; the
            others image nothing, so the profile and the walls come from the coupled ones.
        vessel_vertices, vessel_faces, vessel_of_face: the preop vessels' tube surfaces as
            one mesh, and the index of the vessel (in `Patient.vessels`) of each face.
        T_head_us0: (4, 4) nominal us -> head with e = 0.
        probe_radius, head_length, transducer_length, us_start: probe geometry, m
            (us_start: distance behind the tip centre of US column 0 at e = 0).
        T_cam_preop_nominal: (4, 4) the preop -> cam placement before any deformation
            (what a rigid set-up would know; registration starts from it).
    GT (cam frame):
        gt_liver_vertices: (V, 3) deformed liver surface. gt_tumour_vertices: (M, 3) the imaged
        (intraoperative, possibly evolved) tumour. gt_T_cam_head: (4, 4). gt_e: the extrinsic.
        gt_landmarks: {"falciform", "ridge"}: (L, 3) deformed landmark polylines.
    us_image_size: (n_u, n_v) px of the ultrasound image (its field of view).
    """

    liver_vertices: np.ndarray
    liver_faces: np.ndarray
    tet_nodes: np.ndarray
    tets: np.ndarray
    tumour_vertices: np.ndarray
    tumour_faces: np.ndarray
    landmarks: dict[str, np.ndarray]
    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    silhouette: list[np.ndarray]
    falciform: list[np.ndarray]
    ridge: list[np.ndarray]
    mask_head: np.ndarray
    us_profile_px: np.ndarray
    us_scale: np.ndarray
    T_head_us0: np.ndarray
    probe_radius: float
    head_length: float
    transducer_length: float
    us_start: float
    T_cam_preop_nominal: np.ndarray
    gt_liver_vertices: np.ndarray
    gt_tumour_vertices: np.ndarray
    gt_T_cam_head: np.ndarray
    gt_e: float
    gt_landmarks: dict[str, np.ndarray]
    us_image_size: tuple[int, int] = (256, 384)
    mask_shaft: np.ndarray | None = None
    us_vessel_walls_px: tuple[tuple[int, np.ndarray], ...] = ()
    us_coupled_columns: np.ndarray | None = None
    vessel_vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    vessel_faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    vessel_of_face: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def tumour_profile(mask: np.ndarray, noise: OutlineNoise | None = None,
                   rng: np.random.Generator | None = None,
                   coupled_columns: np.ndarray | None = None) -> np.ndarray:
    """(P, 2) (u, v) px outline of the largest blob of a US tumour mask; (0, 2) if empty.

    With `noise` the outline is moved (`offset_outline`; rng default seed 0) except where
    it is the image's edge, not the tumour's: on the image border, or next to a column
    whose element is not coupled (`coupled_columns` (w,) bool; the image shows nothing
    there, so the mask stops at it).
    """
    m = np.asarray(mask, dtype=np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2))
    c = max(contours, key=cv2.contourArea)[:, 0, :]
    h, w = m.shape
    edge = (c[:, 0] == 0) | (c[:, 0] == w - 1) | (c[:, 1] == 0) | (c[:, 1] == h - 1)
    if coupled_columns is not None:
        dark = ~np.asarray(coupled_columns, bool)
        edge |= dark[np.clip(c[:, 0] - 1, 0, w - 1)] | dark[np.clip(c[:, 0] + 1, 0, w - 1)]
    return offset_outline(c, noise or OutlineNoise(), rng or np.random.default_rng(0), edge)


def vessel_walls(labels: np.ndarray, coupled_columns: np.ndarray | None = None,
                 min_area_px: float = 20.0, noise: OutlineNoise | None = None,
                 rng: np.random.Generator | None = None
                 ) -> tuple[tuple[int, np.ndarray], ...]:
    """The walls of the vessel sections of a US label image: per connected section of
    vessel i (label `Label.VESSEL` + i) of at least `min_area_px`, (i, its outline pixels
    (K, 2) (u, v) in order whose neighbours outside the section are all parenchyma). Where
    a section meets the liver's boundary (a vessel that leaves the liver), a tumour or
    another vessel, its outline is theirs, not the vessel's wall, and is left out; so is
    what lies in or next to an uncoupled column (`coupled_columns` (w,) bool: the image
    shows nothing there). With `noise`, each outline is moved (`offset_outline`; rng
    default seed 0) before its wall is taken."""
    noise = noise or OutlineNoise()
    rng = rng or np.random.default_rng(0)
    lab = np.asarray(labels)
    if coupled_columns is not None:
        lab = np.where(np.asarray(coupled_columns, bool)[None, :], lab, Label.BACKGROUND)
    out = []
    for value in np.unique(lab[lab >= Label.VESSEL]):
        m = (lab == value).astype(np.uint8)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        # Pixels next to anything but parenchyma or this vessel (3 x 3), or on the border.
        foreign = ((lab != Label.PARENCHYMA) & (m == 0)).astype(np.uint8)
        near = cv2.dilate(foreign, np.ones((3, 3), np.uint8)).astype(bool)
        near[[0, -1], :] = True
        near[:, [0, -1]] = True
        for c in contours:
            p = c[:, 0, :]
            wall = ~near[p[:, 1], p[:, 0]]
            if cv2.contourArea(c) >= min_area_px and wall.any():
                out.append((int(value) - Label.VESSEL, offset_outline(p, noise, rng)[wall]))
    return tuple(out)


def _surface_vertex_of(points: np.ndarray, preop_surface: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    return cKDTree(preop_surface).query(points)[1]


def registration_case(twin: Twin, frame: LaparoscopeFrame, us: UltrasoundFrame, tumour: int,
                      geometry: UltrasoundGeometry | None = None,
                      noise: AnnotationNoise | None = None,
                      rng: np.random.Generator | None = None,
                      us_noise: OutlineNoise | None = None) -> RegistrationCase:
    """Gather one registration case from the twin's current state.

    Args:
        twin: the scene, in the state `frame` and `us` were made from.
        frame: the laparoscope frame (its head mask is the probe observation).
        us: the ultrasound frame (its tumour mask gives the tumour profile).
        tumour: index of the tumour in the US image (the preop model registration uses).
        geometry: the US geometry `us` was made with (its `extrinsic_e` is the GT e; the
            case's `T_head_us0` is the nominal one, e = 0).
        noise: annotation noise of the laparoscopic image (none by default). rng: for the
            noise (default seed 0). us_noise: noise of the US tumour profile and vessel walls
            (none by default).
    """
    noise = noise or AnnotationNoise()
    rng = rng if rng is not None else np.random.default_rng(0)
    g = geometry or UltrasoundGeometry()
    cfg, pat, vol = twin.config, twin.patient, twin.volume
    intr = cfg.intrinsics
    size = (intr.width, intr.height)
    T_cam_world = inv_T(twin.T_world_cam())
    liver_cam = apply_T(T_cam_world, twin.liver_surface_world())
    faces = pat.liver.faces
    # Landmarks move with the surface vertex each of their points is nearest to.
    marks_cam = {k: liver_cam[_surface_vertex_of(v, pat.liver.vertices)] + 0.0
                 for k, v in pat.landmarks.items()}
    sil = liver_silhouette(liver_cam, faces, intr.K, size, noise.spacing_px)
    lines = {k: visible_polyline(marks_cam[k], liver_cam, faces, intr.K, size,
                                 noise.spacing_px) for k in ("falciform", "ridge")
             if k in marks_cam}
    probe = cfg.probe
    g0 = UltrasoundGeometry(g.width, g.depth, g.n_u, g.n_v, g.tip_offset, 0.0)
    vessels = stacked_meshes([v.mesh for v in pat.vessels])
    coupled = np.asarray(us.coupled_elements, bool).copy()  # the columns the image shows
    return RegistrationCase(
        liver_vertices=pat.liver.vertices.copy(), liver_faces=faces.copy(),
        tet_nodes=vol.nodes.copy(), tets=vol.tets.copy(),
        tumour_vertices=pat.tumours[tumour].vertices.copy(),
        tumour_faces=pat.tumours[tumour].faces.copy(),
        landmarks={k: v.copy() for k, v in pat.landmarks.items()},
        K=intr.K, dist=intr.dist.copy(), image_size=size,
        silhouette=perturb(sil, noise, rng),
        falciform=perturb(lines.get("falciform", []), noise, rng),
        ridge=perturb(lines.get("ridge", []), noise, rng),
        mask_head=frame.mask_head.copy(),
        us_profile_px=tumour_profile(us.seen_tumour_ids == tumour, us_noise, rng, coupled),
        us_scale=us.scale.copy(), T_head_us0=g0.T_head_us(probe),
        probe_radius=probe.radius, head_length=probe.head_length,
        transducer_length=probe.transducer_length, us_start=g.tip_offset,
        T_cam_preop_nominal=T_cam_world @ cfg.T_world_preop,
        gt_liver_vertices=liver_cam,
        gt_tumour_vertices=apply_T(T_cam_world, twin.tumours_world()[tumour]),
        gt_T_cam_head=twin.T_cam_head(), gt_e=float(g.extrinsic_e),
        gt_landmarks=marks_cam, us_image_size=(g.n_u, g.n_v),
        mask_shaft=frame.mask_shaft.copy(),
        us_vessel_walls_px=vessel_walls(us.labels, coupled, noise=us_noise, rng=rng),
        us_coupled_columns=coupled,
        vessel_vertices=vessels[0], vessel_faces=vessels[1], vessel_of_face=vessels[2],
    )


def stacked_meshes(meshes: list[SurfaceMesh]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Meshes as one: the stacked vertices (V, 3), the faces reindexed (F, 3), and the index
    of the mesh of each face (F,)."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])
    return (np.vstack([np.zeros((0, 3))] + [m.vertices for m in meshes]),
            np.vstack([np.zeros((0, 3), np.int64)]
                      + [m.faces + o for m, o in zip(meshes, offsets, strict=False)]),
            np.repeat(np.arange(len(meshes)), [len(m.faces) for m in meshes]))
