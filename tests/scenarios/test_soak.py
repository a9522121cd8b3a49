"""`lustwin soak`: counts what goes wrong, measures speed and memory."""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from scenarios import soak as soak_mod
from scenarios.soak import heap_mb, resident_mb, soak

ONE = ("lustwin/FindTumour-v0",)


def test_resident_memory_is_read_from_proc():
    before = resident_mb()
    block = np.ones(64 * 2**20 // 8)  # 64 MB, touched
    assert resident_mb() - before > 50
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


# After an 8 MB block is freed, where does a 4 MB one (more than the heap has free) go:
# mmapped (hblkhd grows) or onto a grown brk heap? glibc's dynamic threshold grows the
# heap, as it did for the per-frame arrays that fragmented the soak's resident set;
# the renderer pins the threshold, so big blocks never grow the heap.
_WHERE_4MB = """
import ctypes, sys
import twin.render
from scenarios.soak import _MallInfo2
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
libc.mallinfo2.restype = _MallInfo2
if sys.argv[1] == "pinned":
    assert twin.render.pin_mmap_threshold()
if sys.argv[1] == "opted_out":
    assert not twin.render.pin_mmap_threshold()
libc.free(libc.malloc(8 << 20))
before = libc.mallinfo2().hblkhd
p = libc.malloc(4 << 20)
print("mmap" if libc.mallinfo2().hblkhd - before >= 4 << 20 else "heap")
libc.free(p)
"""


def test_the_renderer_keeps_big_arrays_from_growing_the_brk_heap():
    if not np.isfinite(heap_mb()[0]):
        pytest.skip("malloc is not glibc's (no mallinfo2)")

    def where(mode: str, **env: str) -> str:
        out = subprocess.run([sys.executable, "-c", _WHERE_4MB, mode], check=True,
                             capture_output=True, text=True, timeout=60,
                             env={**os.environ, **env})
        return out.stdout.strip()

    assert where("dynamic") == "heap"  # what the soak's growth came from
    assert where("pinned") == "mmap"
    # A user's choice for speed: LUSTWIN_MALLOC_PIN=0 leaves glibc's dynamic threshold.
    assert where("opted_out", LUSTWIN_MALLOC_PIN="0") == "heap"
