# Reduced deformation model (thesis 5.3.3, after Labrunie et al. 2024) and the neo-Hookean
# energy C1 (thesis 5.3.2). All points are in the `preop` frame, metres; the map from the
# control displacements U (M, 3) to the displacement of any point is linear: u(x) = W(x) U.
"""Reduced deformation model and neo-Hookean energy C1.

Reduction: M (default 200) control nodes are picked among the volume-mesh nodes by
farthest-point sampling (deterministic: the first is the node nearest the centroid). The
displacement of any point x is a partition-of-unity blend of the control displacements,

    u(x) = sum_j w_j(x) U_j,   w_j(x) = phi(|x - c_j| / rho) / sum_k phi(|x - c_k| / rho),

with the compactly supported Wendland C2 kernel phi(r) = (1 - r)^4 (4 r + 1) on [0, 1] and
rho = `support` times the FPS covering radius (so every point sees several controls). The
weights sum to one, so a uniform control displacement translates everything; rotations are
carried by the separate rigid pose of the registration, not by U. Because w does not depend
on U, the Jacobian of every deformed point w.r.t. U is the fixed sparse matrix W.

C1 is the compressible neo-Hookean energy summed over the tets at rest volume V_t,

    Psi(F) = mu/2 (tr(F^T F) - 3) - mu ln J + lam/2 (ln J)^2,   F = D_s D_m^-1,  J = det F,

which is zero with zero gradient at rest, invariant to rigid motions, and infinite for an
inverted tet (J <= 0). Its Gauss-Newton-usable form is the constant rest stiffness matrix
(the Hessian at rest, positive semi-definite), used as the Hessian model of C1 beside the
exact gradient: see `rest_stiffness`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.spatial import cKDTree

FloatArray = NDArray[np.float64]


def _check_points(x: object, name: str) -> FloatArray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    return a


def farthest_point_sampling(points: FloatArray, m: int) -> NDArray[np.int64]:
    """Indices of `m` points by farthest-point sampling, starting near the centroid.

    Args:
        points: (N, 3).
        m: number of samples, 1 <= m <= N.
    """
    p = _check_points(points, "points")
    if not 1 <= m <= len(p):
        raise ValueError(f"m must be in [1, {len(p)}], got {m}")
    idx = np.empty(m, dtype=np.int64)
    idx[0] = int(np.argmin(np.linalg.norm(p - p.mean(0), axis=1)))
    d = np.linalg.norm(p - p[idx[0]], axis=1)
    for k in range(1, m):  # m iterations of a vectorised update: O(m N)
        idx[k] = int(np.argmax(d))
        d = np.minimum(d, np.linalg.norm(p - p[idx[k]], axis=1))
    return idx


def _wendland(r: FloatArray) -> FloatArray:
    r = np.clip(r, 0.0, 1.0)
    return (1.0 - r) ** 4 * (4.0 * r + 1.0)


@dataclass(frozen=True)
class ReducedDeformation:
    """Control nodes and the partition-of-unity blend that moves any point with them.

    Attributes:
        controls: (M, 3) control-node rest positions, preop frame, m.
        rho: kernel support radius, m.
    """

    controls: FloatArray
    rho: float

    @classmethod
    def from_nodes(cls, nodes: object, n_controls: int = 200, support: float = 2.5
                   ) -> ReducedDeformation:
        """Controls by farthest-point sampling of `nodes` (N, 3); rho = support * cover radius."""
        p = _check_points(nodes, "nodes")
        m = min(int(n_controls), len(p))
        idx = farthest_point_sampling(p, m)
        ctrl = p[idx]
        cover = float(cKDTree(ctrl).query(p)[0].max()) if m > 1 else 1.0
        return cls(ctrl.copy(), support * max(cover, 1e-6))

    @property
    def n_controls(self) -> int:
        return len(self.controls)

    def weights(self, points: object) -> sp.csr_matrix:
        """(P, M) sparse blend weights of `points` (P, 3); rows sum to one.

        A point farther than rho from every control (outside the model) takes the
        nearest control's displacement.
        """
        x = _check_points(points, "points")
        tree = cKDTree(self.controls)
        dist = tree.sparse_distance_matrix(cKDTree(x), self.rho, output_type="coo_matrix")
        ctrl, pt, d = dist.row, dist.col, dist.data
        # sparse_distance_matrix drops exact zeros (a point on a control): add them back.
        d0, i0 = tree.query(x)
        on = d0 == 0.0
        ctrl = np.concatenate([ctrl, i0[on]])
        pt = np.concatenate([pt, np.nonzero(on)[0]])
        d = np.concatenate([d, np.zeros(int(on.sum()))])
        w = _wendland(d / self.rho)
        keep = w > 0
        W = sp.coo_matrix((w[keep], (pt[keep], ctrl[keep])), shape=(len(x), self.n_controls))
        W = W.tocsr()
        W.sum_duplicates()
        s = np.asarray(W.sum(axis=1)).ravel()
        lonely = s == 0
        if lonely.any():
            rows = np.nonzero(lonely)[0]
            W = W + sp.csr_matrix((np.ones(len(rows)), (rows, i0[rows])), W.shape)
            s[lonely] = 1.0
        return sp.csr_matrix(sp.diags(1.0 / s) @ W)


def expand3(W: sp.spmatrix) -> sp.csr_matrix:
    """(3P, 3M) Jacobian of flattened points (x0, y0, z0, x1, ...) w.r.t. flattened U."""
    return sp.csr_matrix(sp.kron(W, sp.eye(3), format="csr"))


# ----------------------------------------------------------------------------- neo-Hookean


@dataclass(frozen=True)
class NeoHookean:
    """Neo-Hookean energy of a tet mesh at rest shape `rest` (N, 3) with tets (T, 4).

    Attributes:
        rest: (N, 3) rest node positions, m.
        tets: (T, 4) int node indices (either orientation).
        mu, lam: Lame parameters, Pa (defaults: E = 6 kPa, nu = 0.45, the twin's liver).
    """

    rest: FloatArray
    tets: NDArray[np.int64]
    mu: float = 6000.0 / (2 * 1.45)
    lam: float = 6000.0 * 0.45 / (1.45 * 0.1)

    def __post_init__(self) -> None:
        rest = _check_points(self.rest, "rest")
        tets = np.asarray(self.tets, dtype=np.int64)
        if tets.ndim != 2 or tets.shape[1] != 4:
            raise ValueError(f"tets must have shape (T, 4), got {tets.shape}")
        Dm = self._edges(rest, tets)
        det = np.linalg.det(Dm)
        flip = det < 0
        if flip.any():  # orient every tet positively so that J = 1 at rest
            tets = tets.copy()
            tets[flip] = tets[flip][:, [0, 2, 1, 3]]
            Dm = self._edges(rest, tets)
            det = np.linalg.det(Dm)
        good = np.abs(det) > 1e-18
        tets, Dm, det = tets[good], Dm[good], det[good]
        object.__setattr__(self, "rest", rest)
        object.__setattr__(self, "tets", tets)
        object.__setattr__(self, "_Dm_inv", np.linalg.inv(Dm))
        object.__setattr__(self, "_vol", det / 6.0)

    @staticmethod
    def _edges(x: FloatArray, tets: NDArray[np.int64]) -> FloatArray:
        x0 = x[tets[:, 0]]
        return np.stack([x[tets[:, 1]] - x0, x[tets[:, 2]] - x0, x[tets[:, 3]] - x0], axis=2)

    @property
    def volumes(self) -> FloatArray:
        """(T,) rest volumes, m^3."""
        return self._vol

    def deformation_gradients(self, x: object) -> FloatArray:
        """(T, 3, 3) F of deformed nodes `x` (N, 3)."""
        return self._edges(_check_points(x, "x"), self.tets) @ self._Dm_inv

    def energy(self, x: object) -> float:
        """C1: total energy, J; inf when a tet is inverted or flat."""
        F = self.deformation_gradients(x)
        J = np.linalg.det(F)
        if np.any(J <= 0):
            return float("inf")
        lnJ = np.log(J)
        psi = 0.5 * self.mu * (np.einsum("tij,tij->t", F, F) - 3.0) - self.mu * lnJ \
            + 0.5 * self.lam * lnJ**2
        return float(self._vol @ psi)

    def gradient(self, x: object) -> FloatArray:
        """(N, 3) dC1/dx: the nodal elastic forces, negated; NaN when a tet is inverted."""
        xx = _check_points(x, "x")
        F = self.deformation_gradients(xx)
        J = np.linalg.det(F)
        if np.any(J <= 0):
            return np.full_like(xx, np.nan)
        FinvT = np.transpose(np.linalg.inv(F), (0, 2, 1))
        P = self.mu * (F - FinvT) + self.lam * np.log(J)[:, None, None] * FinvT
        H = self._vol[:, None, None] * P @ np.transpose(self._Dm_inv, (0, 2, 1))  # (T, 3, 3)
        g = np.zeros_like(xx)
        for c in range(3):  # columns of H are the forces on nodes 1..3; node 0 balances them
            for a in range(3):
                g[:, a] += np.bincount(self.tets[:, c + 1], H[:, a, c], minlength=len(xx))
                g[:, a] -= np.bincount(self.tets[:, 0], H[:, a, c], minlength=len(xx))
        return g

    def rest_stiffness(self) -> sp.csr_matrix:
        """(3N, 3N) Hessian of C1 at rest (PSD): the Gauss-Newton model of C1.

        At F = I, Psi has Hessian mu (dF:dF + dF:dF^T) + lam tr(dF)^2; dF = dX B with
        B = [-1 -1 -1; I] D_m^-1 per tet, assembled over the 12 tet coordinates.
        """
        T = len(self.tets)
        G = np.concatenate([-self._Dm_inv.sum(axis=1, keepdims=True), self._Dm_inv], axis=1)
        # G[t, i, :] = gradient of the barycentric coordinate of node i (4 nodes).
        GG = np.einsum("tik,tjk->tij", G, G)  # (T, 4, 4)
        # d^2/dx_ia dx_jb = V [mu (delta_ab GG_ij + G_ib G_ja) + lam G_ia G_jb]
        eye = np.eye(3)
        K = (self.mu * (GG[:, :, None, :, None] * eye[None, None, :, None, :]
                        + np.einsum("tib,tja->tiajb", G, G))
             + self.lam * np.einsum("tia,tjb->tiajb", G, G))
        K = K * self._vol[:, None, None, None, None]
        dof = (3 * self.tets[:, :, None] + np.arange(3)[None, None, :]).reshape(T, 12)
        rows = np.repeat(dof, 12, axis=1).ravel()
        cols = np.tile(dof, (1, 12)).ravel()
        n = 3 * len(self.rest)
        return sp.csr_matrix((K.reshape(T, 144).ravel(), (rows, cols)), shape=(n, n))
