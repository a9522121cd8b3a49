# Registration errors (thesis 2.4.3 and, where the truth is known, against it). cam frame,
# metres in, millimetres / pixels out (names end _mm / _px).
"""Target registration errors of a registered tumour, and the landmark error in pixels."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from algorithms.registration.geometry import (
    point_polyline_distance,
    project,
    query_surface,
    rigid_fit,
)

FloatArray = NDArray[np.float64]


def tre_us_contour_mm(contour_cam: FloatArray, tumour_vertices: FloatArray,
                      tumour_faces: NDArray[np.int64], iterations: int = 30
                      ) -> dict[str, float]:
    """The TRE variant of thesis 2.4.3 (Rabbani et al. 2022a).

    The US-derived tumour contour points (in cam, through the estimated US plane) are
    aligned rigidly to the registered tumour surface by ICP (point-to-surface, Kabsch
    updates); the rigid part is the misregistration's rigid component and the residual
    distances its non-rigid component.

    Args:
        contour_cam: (P, 3) tumour contour points from the US image, cam frame, m.
        tumour_vertices, tumour_faces: the registered tumour surface, cam frame.

    Returns:
        `tre_mm`: RMS (root of the average squared) point-to-surface distance after ICP;
        `rigid_mm`: the ICP translation plus the rotation's displacement at the contour
        centroid; `before_mm`: RMS distance before ICP.
    """
    P = np.asarray(contour_cam, dtype=np.float64).reshape(-1, 3)
    if len(P) == 0:
        return {"tre_mm": float("nan"), "rigid_mm": float("nan"), "before_mm": float("nan")}
    V = np.asarray(tumour_vertices, dtype=np.float64)
    d0 = query_surface(P, V, tumour_faces).signed
    X = P.copy()
    for _ in range(iterations):
        q = query_surface(X, V, tumour_faces)
        R, t = rigid_fit(X, q.point)
        Xn = X @ R.T + t
        if np.abs(Xn - X).max() < 1e-7:
            X = Xn
            break
        X = Xn
    d = query_surface(X, V, tumour_faces).signed
    c = P.mean(0)
    R_all, t_all = rigid_fit(P, X)
    return {"tre_mm": 1e3 * float(np.sqrt(np.mean(d**2))),
            "rigid_mm": 1e3 * float(np.linalg.norm(R_all @ c + t_all - c)),
            "before_mm": 1e3 * float(np.sqrt(np.mean(d0**2)))}


def true_tre_mm(tumour_est: FloatArray, tumour_gt: FloatArray) -> dict[str, float]:
    """True TRE against the GT tumour (twin): centroid distance and mean surface distance.

    Args:
        tumour_est: (M, 3) registered tumour vertices. tumour_gt: (N, 3) GT tumour vertices
            (the meshes need not correspond; vertex clouds of well-sampled surfaces).

    Returns:
        `centroid_mm`, and `surface_mm`: the symmetric mean nearest-vertex distance.
    """
    A = np.asarray(tumour_est, dtype=np.float64)
    B = np.asarray(tumour_gt, dtype=np.float64)
    dab = cKDTree(B).query(A)[0]
    dba = cKDTree(A).query(B)[0]
    return {"centroid_mm": 1e3 * float(np.linalg.norm(A.mean(0) - B.mean(0))),
            "surface_mm": 1e3 * float(0.5 * (dab.mean() + dba.mean()))}


def landmark_error_px(landmarks_cam: dict[str, FloatArray], annotations: dict[str, FloatArray],
                      K: FloatArray) -> float:
    """Mean distance (px) from annotated landmark points to the projected registered
    landmark polylines (thesis 5.4.3 (iii)); NaN when nothing is annotated."""
    d = []
    for name, q in annotations.items():
        q = np.asarray(q, dtype=np.float64).reshape(-1, 2)
        if len(q) == 0 or name not in landmarks_cam:
            continue
        uv, _ = project(landmarks_cam[name], K)
        d.append(point_polyline_distance(q, uv)[0])
    return float(np.concatenate(d).mean()) if d else float("nan")
