# reg_Prp_to_Lap (thesis Algorithm 5, line 1; after Labrunie et al. 2022): deformable
# registration of the preop model to one laparoscopic image from the liver silhouette and
# the falciform / lower-ridge landmarks, minimising C1 + lambda2 C2 (cam frame, undistorted
# pixels). A rigid stage (C2 only) precedes the deformable one (C1 + lambda2 C2).
"""The base method: preoperative model to one laparoscopic image."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from algorithms.registration import terms
from algorithms.registration.model import DeformableModel, Pose
from algorithms.registration.solver import Block, SolveHistory, levenberg_marquardt

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ImageAnnotations:
    """2D annotations of one laparoscopic image, undistorted pixels (u, v).

    Attributes:
        silhouette, falciform, ridge: lists of (N, 2) polylines (gaps split a line).
    """

    silhouette: list[FloatArray] = field(default_factory=list)
    falciform: list[FloatArray] = field(default_factory=list)
    ridge: list[FloatArray] = field(default_factory=list)

    @staticmethod
    def _stack(lines: list[FloatArray]) -> FloatArray:
        pts = [np.asarray(x, dtype=np.float64).reshape(-1, 2) for x in lines]
        return np.vstack(pts) if pts else np.zeros((0, 2))

    def points(self, name: str) -> FloatArray:
        """(N, 2) all points of one annotation."""
        return self._stack(getattr(self, name))


@dataclass(frozen=True)
class BaseOptions:
    """Options of `reg_prp_to_lap`.

    Attributes:
        lambda2: weight of C2 against C1 (thesis 0.1).
        c1_weight: weight of C1 (normalised by mu * volume, see `DeformableModel.c1`); 100
            keeps the 0.3 px quantisation of exact annotations from deforming the model.
        px_scale: C2 residuals are divided by it (px), so lambda2 C2 is in units of it.
        rigid_iterations, deform_iterations: LM iterations of the two stages.
        min_points: fewest silhouette points for a registration.
    """

    lambda2: float = 0.1
    c1_weight: float = 100.0
    px_scale: float = 1.0
    rigid_iterations: int = 100
    deform_iterations: int = 25
    min_points: int = 20


@dataclass
class BaseResult:
    """Outcome of the base registration.

    Attributes:
        ok: a registration was made. reason: '' when ok, else why not (e.g. 'no_silhouette').
        pose: the deformation D (rigid placement and control displacements); the start
            pose when not ok.
        history: LM costs per iteration of both stages (rigid first).
        c2_px: RMS landmark + silhouette residual at the result, px.
        seconds: wall time.
    """

    ok: bool
    reason: str
    pose: Pose
    history: SolveHistory
    c2_px: float = float("nan")
    seconds: float = 0.0


def c2_blocks(model: DeformableModel, ann: ImageAnnotations, K: FloatArray, lam: float,
              px_scale: float = 1.0, rigid: bool = True, deform: bool = True
              ) -> tuple[callable, int]:
    """The C2 residual function of a pose (falciform, ridge, silhouette) and its point count.

    The blocks are weighted lam / N (N annotated points), so their sum is lam * C2 with C2 the
    mean squared residual (`terms.c2_landmarks`), in units of px_scale^2.
    """
    sil = ann.points("silhouette")
    marks = {k: ann.points(k) for k in ("falciform", "ridge")}
    marks = {k: v for k, v in marks.items() if len(v) and k in model.preop.landmarks}
    n_pts = len(sil) + sum(len(v) for v in marks.values())
    w = lam / max(n_pts, 1) / px_scale**2
    pre = model.preop

    match: dict[str, tuple] = {}

    def fn(pose: Pose, jac: bool = True) -> list[Block]:
        # Silhouette matches are made where the solver linearises (jac=True) and kept for the
        # trial steps from there, so that each LM step sees one smooth function (ICP).
        out = []
        for k, q in marks.items():
            X = model.landmark(k, pose)
            r, Jx = terms.polyline_residuals(X, q, K)
            Jp = model.chain(Jx, pre.landmarks[k], model.W3_landmarks[k], pose, rigid,
                             deform) if jac else None
            out.append(Block(k, w, r, Jp))
        if len(sil):
            V = model.surface(pose)
            if jac or "sil" not in match:
                match["sil"] = terms.silhouette_match(V, pre.liver_faces, sil, K)
            r, Jx = terms.silhouette_residuals(V, pre.liver_faces, sil, K, match["sil"])
            Jp = model.chain(Jx, pre.liver_vertices, model.W3_surface, pose, rigid,
                             deform) if jac else None
            out.append(Block("silhouette", w, r, Jp))
        return out

    return fn, n_pts


def reg_prp_to_lap(model: DeformableModel, ann: ImageAnnotations, K: FloatArray,
                   T_cam_preop_init: FloatArray, options: BaseOptions | None = None
                   ) -> BaseResult:
    """Register the preop model to one image from its silhouette and landmarks.

    Args:
        model: the deformable preop model. ann: the image annotations (undistorted px).
        K: (3, 3) intrinsics of the undistorted image.
        T_cam_preop_init: (4, 4) initial rigid placement preop -> cam.
        options: BaseOptions.

    Returns:
        BaseResult; not ok (with the start pose) when the silhouette has too few points.
    """
    o = options or BaseOptions()
    t0 = time.perf_counter()
    pose0 = model.rest_pose(T_cam_preop_init)
    hist = SolveHistory()
    sil = ann.points("silhouette")
    if len(sil) < o.min_points:
        return BaseResult(False, "no_silhouette" if len(sil) == 0 else "silhouette_too_short",
                          pose0, hist, seconds=time.perf_counter() - t0)
    K = np.asarray(K, dtype=np.float64)
    fn_rigid, _ = c2_blocks(model, ann, K, o.lambda2, o.px_scale, deform=False)
    pose, hist = levenberg_marquardt(model, pose0, fn_rigid, w1=0.0, free="rigid",
                                     max_iter=o.rigid_iterations, history=hist)
    fn, n_pts = c2_blocks(model, ann, K, o.lambda2, o.px_scale)
    pose, hist = levenberg_marquardt(model, pose, fn, w1=o.c1_weight, free="all",
                                     max_iter=o.deform_iterations, history=hist)
    blocks = fn(pose)
    ss = sum(float((b.r**2).sum()) for b in blocks)
    return BaseResult(True, "", pose, hist, c2_px=float(np.sqrt(ss / max(n_pts, 1))),
                      seconds=time.perf_counter() - t0)
