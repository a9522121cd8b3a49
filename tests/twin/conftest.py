"""Shared twin fixtures: one compiled default scene per test module (compiling costs ~2 s)."""

from __future__ import annotations

import pytest

from twin.render import LaparoscopeRenderer
from twin.sim import Twin


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin(seed=0)


@pytest.fixture(scope="module")
def renderer(twin: Twin):
    with LaparoscopeRenderer(twin) as r:
        yield r


@pytest.fixture(scope="module")
def head_renderer(twin: Twin):
    """Renders the head without the shaft, so nothing occludes it."""
    with LaparoscopeRenderer(twin, show_shaft=False) as r:
        yield r


@pytest.fixture()
def fresh(twin: Twin) -> Twin:
    """The module's twin, reset to its settled start-up state."""
    twin.reset()
    return twin
