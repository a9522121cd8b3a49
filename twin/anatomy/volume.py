"""Volumetric (tetrahedral) liver meshes with pytetwild, cached on disk by content hash.

A simulated node is a MuJoCo body, so the node count is the performance budget
(~1,500-2,000). fTetWild's envelope ``epsilon`` (relative to the bounding-box
diagonal) bounds how far the tet boundary may stray from the surface; the edge
length sets the node count and is searched for, a few meshings at most. The
result is cached by sha256 of (liver geometry, parameters, pytetwild version),
and meshes shipped in ``scenes/patients/*_tets.npz`` are found by the same key,
so neither a second build nor a fresh install of the default patient meshes anything.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from twin.anatomy.surface import SurfaceMesh

SHIPPED_DIR = Path(__file__).resolve().parents[2] / "scenes" / "patients"
# Bump when the post-processing below changes, so stale cache entries are not reused.
ALGORITHM_VERSION = "1"
EPSILON = 3e-3  # envelope / bbox diagonal: about 0.8 mm on an adult liver
NODE_TOLERANCE = 0.15  # accept node counts within this fraction of the target
MAX_MESHINGS = 4


@dataclass(frozen=True, slots=True)
class VolumeMesh:
    """A tetrahedral mesh of the liver.

    Attributes:
        nodes: (N, 3) float64 node positions, metres, ``preop`` frame.
        tets: (T, 4) int64 node indices, positively oriented
            (``det[n1-n0, n2-n0, n3-n0] > 0``).
        boundary_faces: (B, 3) int64 boundary triangles, counter-clockwise seen
            from outside.
    """

    nodes: np.ndarray
    tets: np.ndarray
    boundary_faces: np.ndarray

    def __post_init__(self) -> None:
        n = np.ascontiguousarray(self.nodes, dtype=np.float64)
        t = np.ascontiguousarray(self.tets, dtype=np.int64)
        b = np.ascontiguousarray(self.boundary_faces, dtype=np.int64)
        if n.ndim != 2 or n.shape[1] != 3:
            raise ValueError(f"nodes must have shape (N, 3), got {n.shape}")
        if t.ndim != 2 or t.shape[1] != 4:
            raise ValueError(f"tets must have shape (T, 4), got {t.shape}")
        if b.ndim != 2 or b.shape[1] != 3:
            raise ValueError(f"boundary_faces must have shape (B, 3), got {b.shape}")
        for a in (n, t, b):
            a.flags.writeable = False
        object.__setattr__(self, "nodes", n)
        object.__setattr__(self, "tets", t)
        object.__setattr__(self, "boundary_faces", b)

    def volumes(self) -> np.ndarray:
        """(T,) signed tet volumes, m^3."""
        return tet_volumes(self.nodes, self.tets)

    def boundary_nodes(self) -> np.ndarray:
        """Sorted int64 indices of the nodes on the boundary."""
        return np.unique(self.boundary_faces)

    def surface(self) -> SurfaceMesh:
        """The boundary as a surface over all nodes (interior nodes unreferenced)."""
        return SurfaceMesh(self.nodes, self.boundary_faces)

    def min_dihedral_deg(self) -> np.ndarray:
        """(T,) smallest dihedral angle of each tet, degrees (slivers have ~0)."""
        return np.rad2deg(dihedral_angles(self.nodes, self.tets).min(axis=1))


def tet_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(T,) signed volumes of tets (T, 4) over nodes (N, 3)."""
    p = nodes[tets]
    return (
        np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]))
        / 6.0
    )


def dihedral_angles(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(T, 6) interior dihedral angles (radians) at the six edges of each tet."""
    p = nodes[tets]
    # Outward normals of the faces opposite each corner.
    opp = [(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)]
    nrm = np.stack([np.cross(p[:, b] - p[:, a], p[:, c] - p[:, a]) for a, b, c in opp], axis=1)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=2, keepdims=True), 1e-300)
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    cos = np.stack([-(nrm[:, i] * nrm[:, j]).sum(axis=1) for i, j in pairs], axis=1)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """(B, 3) faces used by one tet only, outward for positively oriented tets."""
    f = np.concatenate(
        [tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]]
    )
    _, inv, counts = np.unique(np.sort(f, axis=1), axis=0, return_inverse=True, return_counts=True)
    return f[counts[inv.ravel()] == 1]


def clean_tets(
    nodes: np.ndarray, tets: np.ndarray, min_volume_fraction: float = 1e-6
) -> VolumeMesh:
    """Orient tets positively, drop degenerate ones and unused nodes.

    Args:
        nodes: (N, 3) node positions.
        tets: (T, 4) indices, any orientation.
        min_volume_fraction: tets below this fraction of the mean |volume| are dropped.

    Returns:
        The cleaned mesh with its boundary.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64).copy()
    vol = tet_volumes(nodes, tets)
    neg = vol < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    vol = np.abs(vol)
    tets = tets[vol > min_volume_fraction * vol.mean()]
    used, inv = np.unique(tets, return_inverse=True)
    tets = inv.reshape(tets.shape).astype(np.int64)
    nodes = nodes[used]
    return VolumeMesh(nodes, tets, boundary_faces(tets))


def _pytetwild_version() -> str:
    try:
        return version("pytetwild")
    except PackageNotFoundError:
        return "unknown"


def cache_key(liver: SurfaceMesh, target_nodes: int) -> str:
    """sha256 of the liver geometry, meshing parameters and pytetwild version."""
    params = {
        "target_nodes": int(target_nodes),
        "epsilon": EPSILON,
        "tolerance": NODE_TOLERANCE,
        "max_meshings": MAX_MESHINGS,
        "algorithm": ALGORITHM_VERSION,
        "pytetwild": _pytetwild_version(),
    }
    h = hashlib.sha256(liver.content_hash().encode())
    h.update(json.dumps(params, sort_keys=True).encode())
    return h.hexdigest()


def default_cache_dir() -> Path:
    """``$LUSTWIN_CACHE`` if set, else ``~/.cache/lustwin``."""
    env = os.environ.get("LUSTWIN_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "lustwin"


def save_volume(vol: VolumeMesh, path: Path, key: str) -> None:
    """Write a tet mesh (and its cache key) atomically to ``path`` (.npz, no pickle)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez_compressed(
                fh,
                key=np.array(key),
                nodes=vol.nodes,
                tets=vol.tets.astype(np.int32),
                boundary_faces=vol.boundary_faces.astype(np.int32),
            )
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; shipped and shared caches must be readable
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_volume(path: Path, key: str | None = None) -> VolumeMesh | None:
    """Read a tet mesh written by :func:`save_volume`; None if unreadable or of another key."""
    try:
        with np.load(path, allow_pickle=False) as d:
            if key is not None and str(d["key"]) != key:
                return None
            return VolumeMesh(
                d["nodes"], d["tets"].astype(np.int64), d["boundary_faces"].astype(np.int64)
            )
    except (OSError, KeyError, ValueError):
        return None


def _mesh_once(liver: SurfaceMesh, edge_length: float) -> VolumeMesh:
    import pytetwild  # build-time dependency: only imported when meshing is needed

    nodes, tets = pytetwild.tetrahedralize(
        np.array(liver.vertices),
        liver.faces.astype(np.int32),
        edge_length_abs=float(edge_length),
        epsilon=EPSILON,
        coarsen=True,
        quiet=True,
    )
    return clean_tets(nodes, tets)


def mesh_liver(liver: SurfaceMesh, target_nodes: int = 1600) -> VolumeMesh:
    """Tetrahedralise with pytetwild (no cache), searching the edge length for ``target_nodes``.

    Args:
        liver: closed liver surface, metres.
        target_nodes: the wanted node count; the result lies within
            ``NODE_TOLERANCE`` of it unless ``MAX_MESHINGS`` runs did not get there,
            in which case the closest is returned.

    Returns:
        A cleaned, positively oriented tet mesh.
    """
    # Empirical (default liver, 1.2 l): ~1,700 nodes at 10.5 mm edges, count ~ 1/edge.
    h = 0.0985 * abs(liver.volume()) ** (1.0 / 3.0) * (1700.0 / target_nodes)
    best: VolumeMesh | None = None
    for _ in range(MAX_MESHINGS):
        vol = _mesh_once(liver, h)
        n = len(vol.nodes)
        if best is None or abs(n - target_nodes) < abs(len(best.nodes) - target_nodes):
            best = vol
        if abs(n - target_nodes) <= NODE_TOLERANCE * target_nodes:
            break
        # Bounded steps: far from the target fTetWild's count barely responds.
        h *= float(np.clip((n / target_nodes) ** 0.9, 0.5, 2.0))
    assert best is not None
    return best


def tetrahedralize(
    liver: SurfaceMesh, target_nodes: int = 1600, cache_dir: Path | None = None
) -> VolumeMesh:
    """The liver's tet mesh, from the shipped meshes, the disk cache, or pytetwild.

    Args:
        liver: closed, outward-oriented liver surface, metres, ``preop`` frame.
        target_nodes: wanted node count (each node is a simulated body).
        cache_dir: cache folder; defaults to :func:`default_cache_dir`.

    Returns:
        The volume mesh; a second call with the same liver and parameters loads
        it from disk without meshing.
    """
    key = cache_key(liver, target_nodes)
    for shipped in sorted(SHIPPED_DIR.glob("*_tets.npz")):
        vol = load_volume(shipped, key)
        if vol is not None:
            return vol
    path = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = path / f"tets-{key[:40]}.npz"
    vol = load_volume(path, key) if path.exists() else None
    if vol is not None:
        return vol
    vol = mesh_liver(liver, target_nodes)
    try:
        save_volume(vol, path, key)
    except OSError as err:
        # A read-only cache costs time on the next build, never correctness.
        warnings.warn(f"could not cache the tet mesh at {path} ({err})", stacklevel=2)
    return vol
