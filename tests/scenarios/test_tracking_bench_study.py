"""Smoke runs of `bench_tracking` and `study_tracking` in quick mode: sane figures, files."""

from __future__ import annotations

import json
import math
import pathlib

import pytest

from scenarios.bench.tracking import bench_tracking
from scenarios.studies.tracking import COMPONENTS, METHODS, study_tracking


def test_bench_tracking_quick_gives_a_rate_for_every_method() -> None:
    b = bench_tracking(quick=True)
    for m in ("lup", "larlus", "mspdr"):
        assert b[f"{m}_frames"] > 0, m
        assert b[f"{m}_fps"] > 0 and math.isfinite(b[f"{m}_fps"]), m
        assert 0 < b[f"{m}_median_ms"] < 1e3
    # Each tracker run stays in its method on these frames (the sweep was chosen for it).
    assert b["larlus_run_other_method_frames"] == 0
    assert b["mspdr_run_other_method_frames"] == 0
    assert b["image_wh"] == [960, 540] and b["mspdr_window"] == 200
    json.dumps(b)  # the CLI prints it as JSON


@pytest.mark.slow
def test_study_tracking_quick_writes_errors_and_jitter(tmp_path: pathlib.Path) -> None:
    t = study_tracking(tmp_path, quick=True, seed=0)
    assert (tmp_path / "tracking_study.json").is_file()
    assert json.loads((tmp_path / "tracking_study.json").read_text())["errors"].keys() == set(
        METHODS)
    for name in t["plots"]:
        assert (tmp_path / name).stat().st_size > 1000
    for m in METHODS:
        e = t["errors"][m]
        assert e["frames"] > 0, m
        for c in COMPONENTS:
            unit = "mm" if c in COMPONENTS[:3] else "deg"
            stats = e[f"{c}_{unit}"]
            if m == "lup" and c == "self_rot":
                assert stats == {}  # 5 DoF: no self-rotation
                continue
            assert all(math.isfinite(v) for v in stats.values()), (m, c)
            assert 0 <= stats["median_abs"] <= stats["p95_abs"]
    # Exact masks: sub-millimetre lateral errors, a few mm in depth at most.
    for m in METHODS:
        assert t["errors"][m]["in_plane_lateral_mm"]["mae"] < 1.0
        assert t["errors"][m]["in_plane_depth_mm"]["mae"] < 5.0
    # MSPDR needs its window of 200 5-DoF poses: LUP before it.
    assert t["methods_used"]["mspdr_run"]["lup"] == 199
    j = t["jitter"]
    for masks in ("exact", "noisy"):
        f, u = j[f"{masks}_filtered"], j[f"{masks}_unfiltered"]
        assert f["frames"] > 10 and u["frames"] > 10
        assert f["median_deg"] < u["median_deg"], masks
    assert j["gt"]["median_deg"] < 0.1  # the probe is still
