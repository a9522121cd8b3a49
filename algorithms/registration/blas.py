# The registration's dense solves are small (about 600 x 600): on a loaded 2-core machine a
# multi-threaded BLAS spends 10-100x longer spinning than computing, so the solver runs them
# on one thread.
"""Single-threaded BLAS for the registration's small dense solves."""

from __future__ import annotations

from threadpoolctl import threadpool_limits


def single_threaded_blas() -> threadpool_limits:
    """A context manager that runs its block with every loaded BLAS on one thread."""
    return threadpool_limits(limits=1, user_api="blas")
