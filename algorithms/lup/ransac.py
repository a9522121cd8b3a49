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

__all__ = ["Estimator", "RansacOptions", "RansacResult", "draw_samples", "ransac", "ransac_pair"]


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

    Pairs (k = 2) are uniform over the ordered pairs of distinct indices: i = floor(u n) and
    j' = floor(u' (n - 1)), j = j' + (j' >= i), from one call for uniform floats, which costs a
    sixth of two `integers` calls. Larger samples redraw rows with repeated indices, which is
    cheap because k << n in practice.
    """
    if k > n:
        raise ValueError("sample size exceeds the number of data")
    if k <= 2:
        # u < 1 and n < 2^53, so floor(u n) < n exactly (the product rounds below n).
        u = rng.random((batch, k))
        u *= np.array((n, n - 1.0)[:k])
        out = u.astype(np.int64)
        if k == 2:
            j = out[:, 1]
            j += j >= out[:, 0]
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


def _msac_cost(res: NDArray[np.float64], thr2: float) -> NDArray[np.float64]:
    """(M,) truncated squared residuals summed over the data of (M, N) residuals."""
    rt = res * res
    np.minimum(rt, thr2, out=rt)
    return rt.sum(axis=1)


class _Best:
    """Best hypothesis so far: consensus size first, MSAC cost as the tie-break.

    `rest`, when given, is the (N,) mask of the data that count (sequential RANSAC: the data
    outside an earlier model's consensus set); the inlier matrices offered are already masked.
    """

    __slots__ = ("count", "inl", "k", "model", "n", "needed", "options", "res", "rest", "score",
                 "thr2", "tie", "count_type")

    def __init__(self, n: int, k: int, thr: float, options: RansacOptions,
                 rest: NDArray[np.bool_] | None = None) -> None:
        self.n, self.k, self.options, self.rest = n, k, options, rest
        self.thr2 = thr * thr
        # cost/(n thr^2) lies in [0, 1): the MSAC term never outweighs one inlier.
        self.tie = 0.999 / (n * self.thr2)
        self.model: NDArray[np.float64] | None = None
        self.inl: NDArray[np.bool_] | None = None
        self.res: NDArray[np.float64] | None = None  # residuals of the best, for a later tie
        self.score = -np.inf  # NaN until a tie needs it
        self.count = -1
        self.needed = options.max_iterations
        self.count_type = np.uint16 if n < 65536 else np.int64

    def _cost(self, res: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.rest is not None:
            res = res.compress(self.rest, axis=1)
        return _msac_cost(res, self.thr2)

    def offer(self, models: NDArray[np.float64], res: NDArray[np.float64],
              inl: NDArray[np.bool_]) -> None:
        """Score a batch: (M, P) models, their (M, N) residuals and inlier matrix."""
        # Summing the bytes of the bool matrix into uint16 is 3x faster than bool.sum (exact
        # while the counts fit).
        counts = inl.view(np.uint8).sum(axis=1, dtype=self.count_type)
        j = int(counts.argmax())
        cmax = int(counts[j])
        # The MSAC term lies in [0, 0.999): a smaller consensus set can never win.
        if cmax < self.count:
            return
        top = np.flatnonzero(counts == cmax)
        if top.size == 1 and cmax > self.count:
            # A unique, larger consensus set wins whatever its MSAC cost: score it only if a
            # later batch ties with it.
            self._take(models[j], inl[j], res[j], cmax, math.nan)
            return
        if math.isnan(self.score) and self.res is not None:
            self.score = self.count - self.tie * float(self._cost(self.res[None])[0])
        # The MSAC cost only for the rows that tie on the consensus size: cheap.
        score = cmax - self.tie * self._cost(res.take(top, axis=0))
        jj = int(score.argmax())
        s_j = float(score[jj])
        if s_j > self.score:
            j = int(top[jj])
            self._take(models[j], inl[j], res[j], cmax, s_j)

    def _take(self, model: NDArray[np.float64], inl: NDArray[np.bool_],
              res: NDArray[np.float64], count: int, score: float) -> None:
        self.model, self.inl, self.res, self.count, self.score = model, inl, res, count, score
        o = self.options
        self.needed = _needed(count / self.n, self.k, o.confidence, o.max_iterations)

    def go_on(self, drawn: int) -> bool:
        o = self.options
        return drawn < max(self.needed, o.min_iterations) and drawn < o.max_iterations


def _batch(est: Estimator, n: int, k: int, drawn: int, thr: float, options: RansacOptions,
           rng: np.random.Generator, size: int
           ) -> tuple[int, tuple[NDArray[np.float64], NDArray[np.float64],
                                 NDArray[np.bool_]] | None]:
    """Draw and score one batch of `size` samples (fewer at the iteration cap): (samples drawn
    so far, (models, residuals, inliers) or None)."""
    b = min(size, options.max_iterations - drawn)
    models = est.generate(draw_samples(n, k, b, rng))
    if models.shape[0] == 0:
        return drawn + b, None
    res = est.residuals(models)
    return drawn + b, (models, res, res < thr)


def _finish(est: Estimator, best: _Best, thr: float, options: RansacOptions,
            drawn: int) -> RansacResult | None:
    """The least-squares refinement rounds on the best hypothesis' consensus set."""
    if best.model is None or best.inl is None:
        return None
    inliers, n_inl, k = best.inl, best.count, best.k
    model, refined = best.model, False
    for _ in range(options.refine_rounds):
        if n_inl < k:
            break
        cand = est.refine(model, inliers)
        if cand is None:
            break
        cand_inl = est.residuals(cand[None, :])[0] < thr
        if best.rest is not None:
            cand_inl &= best.rest
        n_cand = int(np.count_nonzero(cand_inl))
        if n_cand < n_inl:
            break
        model, refined = cand, True
        if n_cand == n_inl and (cand_inl == inliers).all():
            break
        inliers, n_inl = cand_inl, n_cand
    return RansacResult(model=np.asarray(model, dtype=np.float64), inliers=inliers,
                        num_samples=drawn, refined=refined)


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
    best = _Best(n, k, thr, options)
    drawn = 0
    while best.go_on(drawn):
        drawn, batch = _batch(est, n, k, drawn, thr, options, rng, options.batch_size)
        if batch is not None:
            best.offer(*batch)
    return _finish(est, best, thr, options, drawn)


_POOL_FACTOR = 2.0  # batch size of `ransac_pair`'s pool, relative to options.batch_size


def ransac_pair(est: Estimator, options: RansacOptions, rng: np.random.Generator,
                min_rest: int = 0) -> tuple[RansacResult | None, RansacResult | None]:
    """Sequential RANSAC for two models from one pool of hypotheses.

    The first result is `ransac`'s. The second is the best model on the data outside the first
    one's (refined) consensus set: the same hypotheses are scored again on those data, and more
    batches are drawn (from all data) while its own adaptive stop asks for them, with the
    all-inlier probability of a sample taken over all N data. That saves generating and scoring
    a second set of hypotheses, which is most of a RANSAC run on data this small.

    Args:
        est, options, rng: as for `ransac`.
        min_rest: no second model when fewer data than this (or than a sample) remain.

    Returns:
        (first, second); `second.inliers` is (N,) over all data, False on the first's
        consensus set. Either is None as `ransac` would return None.
    """
    n, k = est.num_data, est.sample_size
    if n < k:
        return None, None
    thr = float(options.threshold)
    best = _Best(n, k, thr, options)
    batches = []
    drawn = 0
    # One pool serves both models: batches twice the size, so that the second model, whose
    # all-inlier samples are rarer among samples of all data, has as many good hypotheses as
    # a run of its own would.
    size = int(_POOL_FACTOR * options.batch_size)
    while best.go_on(drawn):
        drawn, batch = _batch(est, n, k, drawn, thr, options, rng, size)
        if batch is not None:
            best.offer(*batch)
            batches.append(batch)
    first = _finish(est, best, thr, options, drawn)
    if first is None:
        return None, None
    rest = ~first.inliers
    if np.count_nonzero(rest) < max(k, min_rest):
        return first, None
    second = _Best(n, k, thr, options, rest)
    for models, res, inl in batches:
        second.offer(models, res, inl & rest)
    drawn2 = drawn
    while second.go_on(drawn2):
        drawn2, batch = _batch(est, n, k, drawn2, thr, options, rng, size)
        if batch is not None:
            models, res, inl = batch
            second.offer(models, res, inl & rest)
    return first, _finish(est, second, thr, options, drawn2)
