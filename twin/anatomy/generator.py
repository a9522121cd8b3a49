"""Seeded procedural patients: liver, tumours, vessels and landmarks.

Every random choice comes from the ``numpy.random.Generator`` given (or built
from the seed given), so the same seed gives bit-identical arrays. All output
is in the ``preop`` frame (right-handed, metres: +x to the patient's right,
+y anterior, +z cranial), translated so the liver's volume centroid is the origin.
"""

from __future__ import annotations

import numpy as np

from twin.anatomy.implicit import (
    LiverShape,
    liver_blob,
    liver_sdf,
    polygonise,
    sample_liver_shape,
    visceral_plane,
)
from twin.anatomy.patient import Patient, Vessel, quantise
from twin.anatomy.primitives import ellipsoid_mesh, random_rotation, tube_mesh
from twin.anatomy.surface import SurfaceMesh, closest_points, signed_distance

# Tumours: 10-40 mm across (issue 2), kept this far inside the parenchyma.
TUMOUR_SEMI_AXIS_RANGE = (0.005, 0.020)
TUMOUR_MARGIN = 0.003
# Vessel branches stay this far inside the liver surface (beyond their radius).
VESSEL_MARGIN = 0.002


def _as_rng(seed: int | np.random.Generator) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


def _resample(line: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a polyline (K, 3) at about uniform arc-length ``spacing``."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(np.ceil(s[-1] / spacing)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, line[:, k]) for k in range(3)], axis=1)


def _bezier(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, n: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2


def _vena_cava(shape: LiverShape, liver: SurfaceMesh) -> Vessel:
    z0, z1 = liver.vertices[:, 2].min() - 0.02, liver.vertices[:, 2].max() + 0.02
    z = np.linspace(z0, z1, 24)
    line = np.stack([np.full_like(z, shape.cava_x), np.full_like(z, shape.cava_y), z], axis=1)
    # Slightly thinner than its channel in the liver so the two surfaces do not coincide.
    radius = np.full(len(z), shape.cava_radius - 0.0005)
    return Vessel("vena_cava", line, radius, tube_mesh(line, radius, sides=20))


def _clip_inside(
    shape: LiverShape, line: np.ndarray, radius: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """The longest run of a branch that stays inside the parenchyma, or None if short."""
    f = liver_sdf(shape, line)
    r_cava = np.hypot(line[:, 0] - shape.cava_x, line[:, 1] - shape.cava_y)
    ok = (f < -(radius + VESSEL_MARGIN + 0.001)) & (r_cava > shape.cava_radius + radius + 0.001)
    best, start, best_run = None, None, (0, 0)
    for i, inside in enumerate(np.append(ok, False)):
        if inside and start is None:
            start = i
        elif not inside and start is not None:
            if i - start > best_run[1] - best_run[0]:
                best_run = (start, i)
            start = None
    a, b = best_run
    if b - a < 2:
        return best
    seg = line[a:b]
    if np.linalg.norm(np.diff(seg, axis=0), axis=1).sum() < 0.03:
        return None
    return seg, radius[a:b]


def _branches(
    shape: LiverShape, liver: SurfaceMesh, cava: Vessel, rng: np.random.Generator
) -> list[Vessel]:
    """Three to five portal and hepatic branches as tapering tubes inside the liver."""
    n_hepatic = int(rng.integers(2, 4))
    n_portal = int(rng.integers(1, 3))
    zmax = liver.vertices[:, 2].max()
    cx, cy = shape.cava_x, shape.cava_y
    # Hepatic veins fan out from the cranial vena cava towards the anterior-inferior
    # liver: right (+x), middle, left (-x).
    hepatic_dirs = [
        np.array([1.0, 0.6, -0.5]),
        np.array([-0.1, 1.0, -0.6]),
        np.array([-1.0, 0.5, -0.3]),
    ]
    order = rng.permutation(3)[:n_hepatic]
    specs = []
    for k in sorted(order):
        start = np.array([cx, cy, zmax - rng.uniform(0.03, 0.045)])
        d = hepatic_dirs[k] + rng.normal(0.0, 0.15, 3)
        specs.append(
            ("hepatic", start, d / np.linalg.norm(d), rng.uniform(0.09, 0.12), (0.0065, 0.0025))
        )
    # Portal branches leave the hilum on the visceral face towards the right and left lobes.
    hilum = np.array(
        [cx - rng.uniform(0.01, 0.025), cy + rng.uniform(0.025, 0.035), rng.uniform(-0.045, -0.03)]
    )
    portal_dirs = [np.array([1.0, 0.3, 0.4]), np.array([-1.0, 0.4, 0.3])]
    for k in range(n_portal):
        d = portal_dirs[k] + rng.normal(0.0, 0.15, 3)
        specs.append(
            ("portal", hilum, d / np.linalg.norm(d), rng.uniform(0.08, 0.11), (0.0055, 0.003))
        )
    out: list[Vessel] = []
    counts = {"hepatic": 0, "portal": 0}
    for kind, start, d, length, (r0, r1) in specs:
        bend = rng.normal(0.0, 0.015, 3)
        line = _bezier(start, start + 0.5 * length * d + bend, start + length * d, 80)
        radius = np.linspace(r0, r1, len(line))
        clipped = _clip_inside(shape, line, radius)
        if clipped is None:
            continue
        seg, rad = clipped
        idx = np.linspace(0, len(seg) - 1, min(len(seg), 16)).round().astype(int)
        seg, rad = seg[idx], rad[idx]
        mesh = tube_mesh(seg, rad, sides=10)
        if signed_distance(mesh.vertices, liver).max() > -0.0005:
            continue
        counts[kind] += 1
        out.append(Vessel(f"{kind}_{counts[kind]}", seg, rad, mesh))
    return out


def _segment_distance(p: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance from points (P, 3) to a polyline (K, 3)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(((p[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0.0, 1.0)
    q = a + t[..., None] * ab
    return np.linalg.norm(p[:, None] - q, axis=-1).min(axis=1)


def _tumours(
    shape: LiverShape,
    liver: SurfaceMesh,
    vessels: list[Vessel],
    n: int,
    rng: np.random.Generator,
) -> list[SurfaceMesh]:
    lo, hi = liver.vertices.min(axis=0), liver.vertices.max(axis=0)
    placed: list[tuple[np.ndarray, float]] = []
    out: list[SurfaceMesh] = []
    for _ in range(2000):
        if len(out) == n:
            return out
        r0 = rng.uniform(*TUMOUR_SEMI_AXIS_RANGE)
        axes = np.clip(r0 * rng.uniform(0.8, 1.25, 3), *TUMOUR_SEMI_AXIS_RANGE)
        centre = rng.uniform(lo, hi)
        rmax = axes.max()
        if liver_sdf(shape, centre) > -(rmax + TUMOUR_MARGIN + 0.002):
            continue
        if any(
            _segment_distance(centre[None], v.centerline)[0] < rmax + v.radius.max() + 0.002
            for v in vessels
        ):
            continue
        if any(np.linalg.norm(centre - c) < rmax + r + 0.003 for c, r in placed):
            continue
        mesh = ellipsoid_mesh(centre, axes, random_rotation(rng))
        if signed_distance(mesh.vertices, liver).max() > -TUMOUR_MARGIN:
            continue
        placed.append((centre, rmax))
        out.append(mesh)
    raise RuntimeError(f"could not place {n} tumours inside the liver; try another seed")


def _falciform(shape: LiverShape, liver: SurfaceMesh) -> np.ndarray:
    """The falciform ligament: along the groove over the anterior face to the dome."""
    phi = np.deg2rad(np.linspace(-70.0, 95.0, 120))
    d = np.stack([shape.groove_slope * np.sin(phi), np.cos(phi), np.sin(phi)], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.array([shape.groove_line_x(0.0), 0.0, 0.0])
    # Bisection of the implicit along each ray from the inside.
    lo, hi = np.zeros(len(phi)), np.full(len(phi), 0.2)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        inside = liver_sdf(shape, o + mid[:, None] * d) < 0
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    hits = o + lo[:, None] * d
    # Keep the anterior and superior surface, not the visceral face below the ridge.
    keep = visceral_plane(shape, hits) < -0.003
    run = np.flatnonzero(keep)
    hits = hits[run.min() : run.max() + 1][keep[run.min() : run.max() + 1]]
    return _resample(hits, 0.004)


def _ridge(shape: LiverShape, liver: SurfaceMesh) -> np.ndarray:
    """The lower ridge: where the visceral cut meets the anterior face, across both lobes."""
    n = shape.ridge_normal
    xs = np.arange(liver.vertices[:, 0].min() + 0.008, liver.vertices[:, 0].max() - 0.008, 0.002)
    s = np.arange(-0.2, 0.2, 0.001)
    pts = []
    for x in xs:
        rhs = shape.ridge_offset_at(x) - n[0] * x
        nyz = n[1:]
        base = rhs * nyz / (nyz @ nyz)
        u = np.array([-nyz[1], nyz[0]])  # anterior-inferior along the cut line
        cand = np.column_stack([np.full_like(s, x), base[0] + s * u[0], base[1] + s * u[1]])
        inside = liver_blob(shape, cand) < 0
        if not inside.any():
            continue
        i = np.flatnonzero(inside).max()
        pts.append(cand[i])
    return _resample(np.array(pts), 0.004)


def _project(line: np.ndarray, surface: SurfaceMesh) -> np.ndarray:
    q, _ = closest_points(line, surface)
    return q


def generate_patient(
    seed: int | np.random.Generator, name: str | None = None, n_tumours: int | None = None
) -> Patient:
    """A procedural adult patient.

    Args:
        seed: an int seed or the ``numpy.random.Generator`` to draw from.
        name: a label; defaults to ``"generated-<seed>"``.
        n_tumours: 1-3; drawn uniformly from 1-3 when None.

    Returns:
        The patient in the ``preop`` frame (metres), liver centroid at the origin.

    Raises:
        ValueError: if ``n_tumours`` is outside 1-3.
    """
    rng = _as_rng(seed)
    if name is None:
        name = f"generated-{seed}" if not isinstance(seed, np.random.Generator) else "generated"
    if n_tumours is None:
        n_tumours = int(rng.integers(1, 4))
    if not 1 <= n_tumours <= 3:
        raise ValueError(f"n_tumours must be 1-3, got {n_tumours}")
    shape = sample_liver_shape(rng)
    liver = polygonise(shape)
    cava = _vena_cava(shape, liver)
    branches = _branches(shape, liver, cava, rng)
    tumours = _tumours(shape, liver, [cava, *branches], n_tumours, rng)
    landmarks = {
        "falciform": _project(_falciform(shape, liver), liver),
        "ridge": _project(_ridge(shape, liver), liver),
    }
    # Recentre on the volume centroid and round to float32 precision (see quantise).
    c = liver.centroid()

    def moved(m: SurfaceMesh) -> SurfaceMesh:
        return SurfaceMesh(quantise(m.vertices - c), m.faces)

    vessels = tuple(
        Vessel(v.name, quantise(v.centerline - c), quantise(v.radius), moved(v.mesh))
        for v in [cava, *branches]
    )
    return Patient(
        name=name,
        liver=moved(liver),
        tumours=tuple(moved(t) for t in tumours),
        vessels=vessels,
        landmarks={k: quantise(v - c) for k, v in landmarks.items()},
    )
