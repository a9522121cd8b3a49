"""`scenarios.bench.env` runs end to end and reports positive rates (slow: ~30 s)."""

from __future__ import annotations

import pytest

from scenarios.bench.env import bench_env


@pytest.mark.slow
def test_bench_env_reports_every_figure():
    r = bench_env(quick=True)
    for key in ("bare_twin_steps_per_s", "env_no_render_steps_per_s", "env_render_steps_per_s",
                "env_render_full_gt_steps_per_s", "async_2_env_render_steps_per_s",
                "async_4_env_render_steps_per_s", "env_render_one_core_steps_per_s"):
        assert r[key] > 0, key
    assert r["mean_contact_force_N"] > 0  # the measured steps include contacts
