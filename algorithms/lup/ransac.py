# Generic RANSAC: maximise the consensus set |{i : r_i(model) < threshold}| over models generated
# from random minimal samples, ties broken by the MSAC cost; then refine on the inliers.
"""Generic RANSAC over an estimator interface (PoseLib style), batched for numpy.

An estimator describes its data only through the interface below, so the loop is tested with a
mock. Models are fixed-length parameter vectors, which lets one batch of hypotheses be scored
with a single (M, N) residual evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = ["Estimator", "RansacOptions", "RansacResult", "draw_samples", "ransac"]


class Estimator(Protocol):
    """What RANSAC needs to know about a problem."""

    @property
    def sample_size(self) -> int:
        """Size k of a minimal sample."""
        ...

    @property
    def num_data(self) -> int:
        """Number N of data points."""
        ...

    def generate(self, samples: NDArray[np.int64]) -> NDArray[np.float64]:
        """All valid candidate models of a batch of minimal samples.

        Args:
            samples: (B, k) data indices, distinct within a row.

        Returns:
            (M, P) models, M >= 0 (a sample may give none or several).
        """
        ...

    def residuals(self, models: NDArray[np.float64]) -> NDArray[np.float64]:
        """(M, N) non-negative residuals of every datum under each of (M, P) models."""
        ...

    def refine(self, model: NDArray[np.float64],
               inliers: NDArray[np.bool_]) -> NDArray[np.float64] | None:
        """Least-squares model (P,) from the (N,) inlier mask, or None if it fails."""
        ...


@dataclass(frozen=True, slots=True)
class RansacOptions:
    """RANSAC settings.

    Attributes:
        threshold: inlier threshold, in the estimator's residual units.
        confidence: probability of drawing at least one all-inlier sample (adaptive stop).
        max_iterations: most minimal samples drawn.
        min_iterations: fewest minimal samples drawn.
        batch_size: samples scored together.
        refine_rounds: inlier re-selection rounds after the least-squares refinement.
    """

    threshold: float
    confidence: float = 0.999
    max_iterations: int = 2000
    min_iterations: int = 16
    batch_size: int = 64
    refine_rounds: int = 1

    def __post_init__(self) -> None:
        if not (self.threshold > 0.0 and np.isfinite(self.threshold)):
            raise ValueError("threshold must be positive and finite")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError("confidence must be in (0, 1)")
        if self.max_iterations < 1 or self.min_iterations < 0 or self.batch_size < 1:
            raise ValueError("iteration counts must be positive")


@dataclass(frozen=True, slots=True)
class RansacResult:
    """Best model found.

    Attributes:
        model: (P,) parameters.
        inliers: (N,) bool consensus set of `model`.
        num_samples: minimal samples drawn.
        refined: whether `model` is the least-squares refinement (else the minimal model).
    """

    model: NDArray[np.float64]
    inliers: NDArray[np.bool_]
    num_samples: int
    refined: bool

    def __post_init__(self) -> None:
        if self.model.ndim != 1 or self.inliers.ndim != 1 or self.inliers.dtype != np.bool_:
            raise ValueError("model must be (P,) and inliers (N,) bool")


def draw_samples(n: int, k: int, batch: int, rng: np.random.Generator) -> NDArray[np.int64]:
    """(batch, k) random index samples of range(n), distinct within each row.

    Rows with repeated indices are redrawn, which is cheap because k << n in practice.
    """
    if k > n:
        raise ValueError("sample size exceeds the number of data")
    if k == 1:
        return rng.integers(n, size=(batch, 1))
    if k == 2:
        out = np.empty((batch, 2), dtype=np.int64)
        i, j = out[:, 0], out[:, 1]
        i[:] = rng.integers(n, size=batch)
        np.add(i, rng.integers(1, n, size=batch), out=j)
        j %= n
        return out
    out = rng.integers(n, size=(batch, k))
    while True:
        srt = np.sort(out, axis=1)
        bad = np.any(srt[:, 1:] == srt[:, :-1], axis=1)
        if not bad.any():
            return out
        out[bad] = rng.integers(n, size=(int(bad.sum()), k))


def _needed(inlier_ratio: float, k: int, confidence: float, cap: int) -> int:
    w = inlier_ratio**k
    if w >= 1.0 - 1e-12:
        return 0
    if w <= 0.0:
        return cap
    return int(min(cap, math.ceil(math.log1p(-confidence) / math.log1p(-w))))


def ransac(est: Estimator, options: RansacOptions,
           rng: np.random.Generator) -> RansacResult | None:
    """Run RANSAC on `est`.

    Returns:
        The best model with its consensus set, or None when there are fewer data than a minimal
        sample or no sample produced a valid model.
    """
    n, k = est.num_data, est.sample_size
    if n < k:
        return None
    thr = float(options.threshold)
    thr2 = thr * thr
    # Consensus size first, MSAC cost as the tie-break: cost/(n thr^2) lies in [0, 1].
    tie = 0.999 / (n * thr2)
    best_model: NDArray[np.float64] | None = None
    best_inl: NDArray[np.bool_] | None = None
    best_score = -np.inf
    best_count = -1
    drawn = 0
    needed = options.max_iterations
    count_type = np.uint16 if n < 65536 else np.int64
    while drawn < max(needed, options.min_iterations) and drawn < options.max_iterations:
        b = min(options.batch_size, options.max_iterations - drawn)
        drawn += b
        models = est.generate(draw_samples(n, k, b, rng))
        if models.shape[0] == 0:
            continue
        res = est.residuals(models)
        inl = res < thr
        # Summing the bytes of the bool matrix into uint16 is 3x faster than bool.sum (exact
        # while the counts fit).
        counts = inl.view(np.uint8).sum(axis=1, dtype=count_type)
        cmax = int(counts.max())
        # The MSAC term lies in [0, 0.999): a smaller consensus set can never win.
        if cmax < best_count:
            continue
        top = np.flatnonzero(counts == cmax)
        # The MSAC cost only for the rows that tie on the consensus size: cheap.
        rt = res[top]
        rt *= rt
        np.minimum(rt, thr2, out=rt)
        score = cmax - tie * rt.sum(axis=1)
        jj = int(np.argmax(score))
        s_j = float(score[jj])
        if s_j > best_score:
            j = int(top[jj])
            best_score, best_model, best_inl, best_count = s_j, models[j], inl[j], cmax
            needed = _needed(cmax / n, k, options.confidence, options.max_iterations)
    if best_model is None or best_inl is None:
        return None
    inliers = best_inl
    n_inl = best_count
    model, refined = best_model, False
    for _ in range(options.refine_rounds):
        if n_inl < k:
            break
        cand = est.refine(model, inliers)
        if cand is None:
            break
        cand_inl = est.residuals(cand[None, :])[0] < thr
        n_cand = int(np.count_nonzero(cand_inl))
        if n_cand < n_inl:
            break
        model, refined = cand, True
        if n_cand == n_inl and (cand_inl == inliers).all():
            break
        inliers, n_inl = cand_inl, n_cand
    return RansacResult(model=np.asarray(model, dtype=np.float64), inliers=inliers,
                        num_samples=drawn, refined=refined)
