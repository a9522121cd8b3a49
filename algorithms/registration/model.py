# The deformable preop model in the cam frame: x_cam = R (X + W(X) U) + t for every model
# point X (preop frame), with the rigid pose (R, t) and the control displacements U (M, 3)
# of `deformation.ReducedDeformation`. Parameters are updated as R <- exp([dw]) R, t <- t + dt,
# U <- U + dU, so d x_cam / d(dw, dt, dU) = [-[R y]x, I, R W] with y = X + W U.
"""The reduced deformable preoperative model and its parameter Jacobians."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from algorithms.registration.deformation import NeoHookean, ReducedDeformation

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class PreopModel:
    """The preoperative model (thesis 5.3.1), preop frame, metres.

    Attributes:
        liver_vertices, liver_faces: closed outward liver surface surf(D_Prp).
        tet_nodes, tets: its tetrahedral volume mesh (for C1).
        tumour_vertices, tumour_faces: the tumour surface.
        landmarks: ordered (L, 3) polylines on the surface: "falciform", "ridge".
        vessel_vertices, vessel_faces: the vessels' closed tube surfaces, one mesh (empty:
            none; the ultrasound's vessel sections are then not used). vessel_of_face:
            (F,) the vessel each face belongs to (the index the ultrasound's walls name).
    """

    liver_vertices: FloatArray
    liver_faces: IntArray
    tet_nodes: FloatArray
    tets: IntArray
    tumour_vertices: FloatArray
    tumour_faces: IntArray
    landmarks: dict[str, FloatArray] = field(default_factory=dict)
    vessel_vertices: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    vessel_faces: IntArray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    vessel_of_face: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        for name in ("liver_vertices", "tet_nodes", "tumour_vertices", "vessel_vertices"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.ndim != 2 or a.shape[1] != 3:
                raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
            object.__setattr__(self, name, a)
        for name, k in (("liver_faces", 3), ("tets", 4), ("tumour_faces", 3),
                        ("vessel_faces", 3)):
            a = np.asarray(getattr(self, name), dtype=np.int64)
            if a.ndim != 2 or a.shape[1] != k:
                raise ValueError(f"{name} must have shape (N, {k}), got {a.shape}")
            object.__setattr__(self, name, a)
        owner = np.asarray(self.vessel_of_face, dtype=np.int64).reshape(-1)
        if len(owner) != len(self.vessel_faces):
            raise ValueError(f"vessel_of_face must have one entry per vessel face "
                             f"({len(self.vessel_faces)}), got {len(owner)}")
        object.__setattr__(self, "vessel_of_face", owner)


@dataclass(frozen=True)
class Pose:
    """Rigid preop -> cam placement and control displacements: the deformation D."""

    R: FloatArray
    t: FloatArray
    U: FloatArray

    def T(self) -> FloatArray:
        """(4, 4) the rigid part, preop -> cam."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def step(self, dp: FloatArray) -> Pose:
        """The pose after a parameter step dp = (dw (3), dt (3), dU (3M))."""
        Rn = Rotation.from_rotvec(dp[:3]).as_matrix() @ self.R
        return Pose(Rn, self.t + dp[3:6], self.U + dp[6:].reshape(self.U.shape))


def kron_weights(W: sp.spmatrix) -> sp.csr_matrix:
    """(3P, 3M) kron(W, I3): flattened point displacements from flattened U."""
    return sp.kron(W, sp.eye(3), format="csr")


class DeformableModel:
    """A `PreopModel` reduced to M control nodes, with the neo-Hookean energy on its tets.

    Args:
        preop: the model. n_controls: M (thesis: 200). support: kernel support in FPS
            covering radii. mu, lam: Lame parameters of C1, Pa.
    """

    def __init__(self, preop: PreopModel, n_controls: int = 200, support: float = 2.5,
                 mu: float = 6000.0 / 2.9, lam: float = 6000.0 * 0.45 / (1.45 * 0.1)) -> None:
        self.preop = preop
        self.reduction = ReducedDeformation.from_nodes(preop.tet_nodes, n_controls, support)
        red = self.reduction
        self.W_nodes = red.weights(preop.tet_nodes)
        self.W_surface = red.weights(preop.liver_vertices)
        self.W_tumour = red.weights(preop.tumour_vertices)
        self.W_landmarks = {k: red.weights(v) for k, v in preop.landmarks.items()}
        self.W_vessels = red.weights(preop.vessel_vertices)
        self.W3_surface = kron_weights(self.W_surface)
        self.W3_tumour = kron_weights(self.W_tumour)
        self.W3_vessels = kron_weights(self.W_vessels)
        self.W3_landmarks = {k: kron_weights(v) for k, v in self.W_landmarks.items()}
        self.energy_model = NeoHookean(preop.tet_nodes, preop.tets, mu, lam)
        self.volume = float(self.energy_model.volumes.sum())
        # C1 is reported normalised by mu * volume (dimensionless, ~ strain^2).
        self._c1_scale = 1.0 / (mu * self.volume)
        Wn3 = kron_weights(self.W_nodes)
        K = self.energy_model.rest_stiffness()
        self.K_reduced = (Wn3.T @ K @ Wn3).toarray() * self._c1_scale

    @property
    def n_controls(self) -> int:
        return self.reduction.n_controls

    @property
    def n_params(self) -> int:
        return 6 + 3 * self.n_controls

    def rest_pose(self, T_cam_preop: FloatArray) -> Pose:
        T = np.asarray(T_cam_preop, dtype=np.float64)
        return Pose(T[:3, :3].copy(), T[:3, 3].copy(), np.zeros((self.n_controls, 3)))

    # -------------------------------------------------------------- points in cam
    def points(self, X: FloatArray, W: sp.csr_matrix, pose: Pose) -> FloatArray:
        """(P, 3) cam positions of model points X (P, 3) with weights W."""
        return (X + W @ pose.U) @ pose.R.T + pose.t

    def surface(self, pose: Pose) -> FloatArray:
        return self.points(self.preop.liver_vertices, self.W_surface, pose)

    def tumour(self, pose: Pose) -> FloatArray:
        return self.points(self.preop.tumour_vertices, self.W_tumour, pose)

    def vessels(self, pose: Pose) -> FloatArray:
        return self.points(self.preop.vessel_vertices, self.W_vessels, pose)

    def landmark(self, name: str, pose: Pose) -> FloatArray:
        return self.points(self.preop.landmarks[name], self.W_landmarks[name], pose)

    def chain(self, Jx: sp.spmatrix, X: FloatArray, W3: sp.csr_matrix, pose: Pose,
              rigid: bool = True, deform: bool = True) -> sp.csr_matrix:
        """(n_r, n_params) dr/d(dw, dt, dU) from dr/dx_cam `Jx` (n_r, 3P) of points X.

        `W3` is the constant kron(W, I3) of the points (see `kron_weights`); the rotation is
        applied on the control side, kron(W, R) = kron(W, I3) kron(I_M, R), so only the rows
        of W3 that Jx touches are used.
        """
        Jx = sp.csr_matrix(Jx)
        n_r = Jx.shape[0]
        if rigid:
            Ry = (X + (W3 @ pose.U.ravel()).reshape(-1, 3)) @ pose.R.T
            P = len(X)
            S = np.zeros((P, 3, 3))  # d(exp([dw]) R y)/d dw = -[R y]x
            S[:, 0, 1], S[:, 0, 2] = Ry[:, 2], -Ry[:, 1]
            S[:, 1, 0], S[:, 1, 2] = -Ry[:, 2], Ry[:, 0]
            S[:, 2, 0], S[:, 2, 1] = Ry[:, 1], -Ry[:, 0]
            Jr = Jx @ np.hstack([S.reshape(3 * P, 3), np.tile(np.eye(3), (P, 1))])
        else:
            Jr = np.zeros((n_r, 6))
        if deform:
            Ju = (Jx @ W3) @ sp.kron(sp.eye(self.n_controls), pose.R, format="csr")
        else:
            Ju = sp.csr_matrix((n_r, 3 * self.n_controls))
        return sp.csr_matrix(sp.hstack([sp.csr_matrix(Jr), Ju], format="csr"))

    # --------------------------------------------------------------------- C1
    def c1(self, pose: Pose) -> float:
        """C1 (normalised, dimensionless): neo-Hookean energy / (mu * volume)."""
        x = self.preop.tet_nodes + self.W_nodes @ pose.U
        return self.energy_model.energy(x) * self._c1_scale

    def c1_gradient(self, pose: Pose) -> FloatArray:
        """(n_params,) gradient of normalised C1 (zero on the rigid part: C1 ignores R, t)."""
        x = self.preop.tet_nodes + self.W_nodes @ pose.U
        g = self.W_nodes.T @ self.energy_model.gradient(x) * self._c1_scale
        return np.concatenate([np.zeros(6), g.ravel()])

    def with_pose(self, pose: Pose, **kw: FloatArray) -> Pose:
        return replace(pose, **kw)
