"""Benchmarks (`lustwin bench ...`): speed figures, printed, never asserted."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import cv2
import numpy as np
from threadpoolctl import threadpool_limits


def rate(fn: Callable[[], object], n: int) -> float:
    """Calls per second of `fn` over `n` calls, after one warm-up call."""
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - t0)


@contextmanager
def one_core() -> Iterator[bool]:
    """Pin the process to one core, OpenCV and BLAS to one thread; restore them afterwards.

    Pinned to one core, a BLAS thread pool still spins one thread per core it saw at import,
    and on a busy machine a 5x5 Cholesky then costs tens of ms instead of microseconds.

    Yields:
        Whether the process could be pinned (no affinity control on some systems).
    """
    old_aff = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    old_threads = cv2.getNumThreads()
    try:
        if old_aff:
            os.sched_setaffinity(0, {min(old_aff)})
        cv2.setNumThreads(1)
        with threadpool_limits(limits=1, user_api="blas"):
            yield bool(old_aff)
    finally:
        cv2.setNumThreads(old_threads)
        if old_aff:
            os.sched_setaffinity(0, old_aff)


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info(pinned: bool) -> dict:
    """What a figure was measured on: CPU, whether on one core, library versions."""
    return {"cpu": _cpu_name(), "one_core": pinned, "python": platform.python_version(),
            "numpy": np.__version__, "opencv": cv2.__version__}
