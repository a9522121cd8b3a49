"""`lustwin soak`: counts what goes wrong, measures speed and memory."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from scenarios import soak as soak_mod
from scenarios.soak import resident_mb, soak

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
