"""`lustwin soak`: counts what goes wrong, measures speed and memory."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from scenarios import soak as soak_mod
from scenarios.soak import heap_mb, resident_mb, soak

ONE = ("lustwin/FindTumour-v0",)


def test_resident_memory_is_read_from_proc():
    # 256 MB, touched: other memory freed meanwhile (a worker's earlier tests) may offset
    # part of the growth, so only half of it is asserted.
    before = resident_mb()
    block = np.ones(256 * 2**20 // 8)
    assert resident_mb() - before > 128
    del block


def test_a_short_soak_is_clean_and_reports_its_figures():
    r = soak(steps=40, patients=(None,), warmup_steps=5, render=False, tasks=ONE)
    assert r["non_finite"] == r["unstable_resets"] == r["exceptions"] == 0
    assert r["steps"] == 40 and r["steps_per_s"] > 0 and r["episodes"] >= 2
    assert r["rss_end_mb"] > 100 and np.isfinite(r["rss_growth_mb"])


def test_non_finite_rewards_and_instability_are_counted(monkeypatch):
    class Faulty(gym.Wrapper):
        """Every 7th step a NaN reward, every 11th an instability truncation."""

        n = 0

        def step(self, action):
            obs, r, term, trunc, info = self.env.step(action)
            Faulty.n += 1
            if Faulty.n % 11 == 0:
                return obs, 0.0, False, True, {"unstable": True, "unstable_reason": "test"}
            return obs, (float("nan") if Faulty.n % 7 == 0 else r), term, trunc, info

    make = gym.make
    monkeypatch.setattr(gym, "make", lambda *a, **kw: Faulty(make(*a, **kw)))
    r = soak(steps=22, patients=(None,), warmup_steps=0, render=False, tasks=ONE)
    assert soak_mod.TASKS  # the module's default tasks are untouched
    assert r["unstable_resets"] == 2 and r["non_finite"] >= 2
    assert r["first_failures"][0] == "test"


def test_heap_figures_count_a_live_block_as_in_use():
    in_use, free = heap_mb()
    if not np.isfinite(in_use):
        pytest.skip("malloc is not glibc's (no mallinfo2)")
    block = np.ones(64 * 2**20 // 8)
    assert heap_mb()[0] - in_use > 50
    del block


# A fragmented heap: 400 blocks of 100 kB, touched, each followed by a small block that
# stays; the big ones are then freed, so the free space lies between live blocks, where
# only malloc_trim(0) can return it. The thresholds are raised first, as glibc's dynamic
# adjustment had raised them when the soak's resident set grew (other libraries loaded
# by the import may have set them otherwise).
_FRAGMENTED = """
import ctypes, sys
import twin.render
from scenarios.soak import resident_mb
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
libc.mallopt(-3, 32 << 20)  # M_MMAP_THRESHOLD: the 100 kB blocks come from the heap
libc.mallopt(-1, 256 << 20)  # M_TRIM_THRESHOLD: free() keeps the heap's top
big, small = [], []
for _ in range(400):
    p = libc.malloc(100_000)
    ctypes.memset(p, 1, 100_000)
    big.append(p)
    small.append(libc.malloc(64))
for p in big:
    libc.free(p)
before = resident_mb()
if sys.argv[1] == "trim":
    assert twin.render.release_free_heap()
print(before - resident_mb())
"""


def test_the_renderers_heap_release_returns_fragmented_free_memory():
    if not np.isfinite(heap_mb()[0]):
        pytest.skip("malloc is not glibc's (no mallinfo2)")

    def released_mb(mode: str) -> float:
        out = subprocess.run([sys.executable, "-c", _FRAGMENTED, mode], check=True,
                             capture_output=True, text=True, timeout=60)
        return float(out.stdout.strip())

    assert released_mb("keep") < 5  # freed but kept: what the soak's growth came from
    assert released_mb("trim") > 30  # of the 40 MB freed
