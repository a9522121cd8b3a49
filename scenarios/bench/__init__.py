"""Benchmarks (`lustwin bench ...`): speed figures, printed, never asserted."""

from __future__ import annotations

import time
from collections.abc import Callable


def rate(fn: Callable[[], object], n: int) -> float:
    """Calls per second of `fn` over `n` calls, after one warm-up call."""
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - t0)
