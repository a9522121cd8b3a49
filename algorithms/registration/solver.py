# Levenberg-Marquardt on F(p) = w1 C1(U) + sum_k lam_k |r_k(p)|^2 over the deformation
# parameters p = (dw, dt, dU) of `model.Pose`; C1 enters with its exact gradient and its rest
# stiffness as the Hessian model (its Gauss-Newton form), the data terms as J^T J.
"""Gauss-Newton / Levenberg-Marquardt over the deformable model's parameters."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from numpy.typing import NDArray

from algorithms.registration.blas import single_threaded_blas
from algorithms.registration.model import DeformableModel, Pose

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Block:
    """One weighted least-squares block: cost lam * |r|^2, Jacobian J = dr/dp (n_r, n_params)."""

    name: str
    lam: float
    r: FloatArray
    J: sp.csr_matrix | None


# fn(pose, jac) -> blocks; with jac=False the Jacobians may be left out (None).
ResidualFn = Callable[[Pose, bool], list[Block]]


@dataclass
class SolveHistory:
    """Per-iteration costs of one solve: `costs[i][name]` is lam-weighted, `total` their sum."""

    costs: list[dict[str, float]] = field(default_factory=list)
    iterations: int = 0
    seconds: float = 0.0
    converged: bool = False


def _evaluate(model: DeformableModel, pose: Pose, fn: ResidualFn, w1: float, jac: bool = True
              ) -> tuple[float, dict[str, float], list[Block]]:
    blocks = fn(pose, jac)
    costs: dict[str, float] = {}
    for b in blocks:  # blocks of one name (one per vessel, C10) add up
        costs[b.name] = costs.get(b.name, 0.0) + float(b.lam * (b.r @ b.r))
    if w1 > 0:
        costs["C1"] = w1 * model.c1(pose)
    total = float(sum(costs.values()))
    costs["total"] = total
    return total, costs, blocks


def levenberg_marquardt(*args, **kwargs) -> tuple[Pose, SolveHistory]:
    """`_levenberg_marquardt` with single-threaded BLAS (see `blas`)."""
    with single_threaded_blas():
        return _levenberg_marquardt(*args, **kwargs)


def _levenberg_marquardt(model: DeformableModel, pose: Pose, fn: ResidualFn, w1: float = 1.0,
                        free: str = "all", max_iter: int = 30, tol: float = 1e-6,
                        history: SolveHistory | None = None) -> tuple[Pose, SolveHistory]:
    """Minimise w1 C1 + sum lam |r|^2 from `pose`.

    Args:
        model: the deformable model. pose: the start. fn: residual blocks of a pose.
        w1: weight of C1. free: "all", "rigid" (dw, dt only) or "deform" (dU only).
        max_iter: LM iterations. tol: stop when the relative cost decrease is below it.
        history: appended to (a new one when None).

    Returns:
        The final pose and the history (costs per iteration, time, convergence).
    """
    hist = history or SolveHistory()
    t0 = time.perf_counter()
    n = model.n_params
    sel = {"all": np.arange(n), "rigid": np.arange(6), "deform": np.arange(6, n)}[free]
    Kc = np.zeros((n, n))
    Kc[6:, 6:] = model.K_reduced * w1
    F, costs, blocks = _evaluate(model, pose, fn, w1)
    hist.costs.append(costs)
    mu = 1e-3
    for _ in range(max_iter):
        g = np.zeros(n)
        H = Kc.copy()
        if w1 > 0:
            g += w1 * model.c1_gradient(pose)
        for b in blocks:
            if len(b.r) == 0:
                continue
            Js = b.J[:, sel]
            g[sel] += 2 * b.lam * (Js.T @ b.r)
            H[np.ix_(sel, sel)] += 2 * b.lam * (Js.T @ Js).toarray()
        Hs, gs = H[np.ix_(sel, sel)], g[sel]
        d = np.diag(Hs).copy()
        d = np.where(d > 0, d, 1.0)
        improved = False
        for _ in range(10):
            A = Hs + mu * np.diag(d)
            try:
                step = -scipy.linalg.cho_solve(scipy.linalg.cho_factor(A), gs)
            except (np.linalg.LinAlgError, ValueError):
                mu *= 10
                continue
            dp = np.zeros(n)
            dp[sel] = step
            cand = pose.step(dp)
            Fn, cn, _ = _evaluate(model, cand, fn, w1, jac=False)
            if np.isfinite(Fn) and Fn < F:
                improved = True
                rel = (F - Fn) / max(F, 1e-300)
                pose = cand
                # Re-linearise (and re-match) at the accepted pose.
                F, costs, blocks = _evaluate(model, pose, fn, w1, jac=True)
                mu = max(mu / 3, 1e-9)
                break
            mu *= 4
        hist.iterations += 1
        hist.costs.append(costs)
        if not improved or rel < tol:
            hist.converged = True
            break
    hist.seconds += time.perf_counter() - t0
    return pose, hist
