"""Smoke runs of `bench_tracking` and `study_tracking` in quick mode: sane figures, files."""

from __future__ import annotations

import json
import math
import pathlib

import pytest

from scenarios.bench.tracking import bench_tracking
from scenarios.studies.tracking import COMPONENTS, METHODS, SEQUENCES, study_tracking


def test_bench_tracking_quick_gives_a_rate_for_every_method() -> None:
    b = bench_tracking(quick=True)
    for m in ("lup", "larlus", "mspdr", "mspdr_isam2"):
        assert b[f"{m}_frames"] > 0, m
        assert b[f"{m}_fps"] > 0 and math.isfinite(b[f"{m}_fps"]), m
        assert 0 < b[f"{m}_median_ms"] < 1e3
    # Each tracker run stays in its method on these frames (the sweep was chosen for it).
    assert b["larlus_run_other_method_frames"] == 0
    assert b["mspdr_run_other_method_frames"] == 0
    assert b["mspdr_isam2_run_other_method_frames"] == 0
    assert b["image_wh"] == [960, 540] and b["mspdr_window"] == 120  # quick: N = 120
    json.dumps(b)  # the CLI prints it as JSON


@pytest.mark.slow
def test_study_tracking_quick_writes_errors_jitter_and_videos(tmp_path: pathlib.Path) -> None:
    t = study_tracking(tmp_path, quick=True, seed=0)
    saved = json.loads((tmp_path / "tracking_study.json").read_text())
    assert saved["sequences"].keys() == set(SEQUENCES)
    assert saved["errors"].keys() == set(METHODS)
    for name in t["plots"]:
        assert (tmp_path / name).stat().st_size > 1000
    for seq in SEQUENCES:
        for m in METHODS:
            e = t["sequences"][seq]["errors"][m]
            if e["frames"] == 0:
                # Quick: l2_moved and moving_laparoscope are shorter than MSPDR's window.
                assert seq != "sweep" and m.startswith("mspdr"), (seq, m)
                continue
            for c in COMPONENTS:
                unit = "mm" if c in COMPONENTS[:3] else "deg"
                stats = e[f"{c}_{unit}"]
                if m == "lup" and c == "self_rot":
                    assert stats == {}  # 5 DoF: no self-rotation
                    continue
                assert all(math.isfinite(v) for v in stats.values()), (seq, m, c)
                assert 0 <= stats["median_abs"] <= stats["p95_abs"]
            # Exact masks: sub-millimetre lateral errors, a few mm in depth at most.
            assert e["in_plane_lateral_mm"]["mae"] < 1.0, (seq, m)
            assert e["in_plane_depth_mm"]["mae"] < 5.0, (seq, m)
    sweep = t["sequences"]["sweep"]
    for m in METHODS:
        assert sweep["errors"][m]["frames"] > 0, m
    # MSPDR needs its window of 200 5-DoF poses: LUP before it, with either filter.
    assert sweep["methods_used"]["mspdr_run"]["lup"] == 199
    assert sweep["methods_used"]["mspdr_isam2_run"]["lup"] == 199
    # On the sweep LARLUS meets the target; with l2 swinging its assumption fails.
    lar = sweep["errors"]["larlus_ukf"]["self_rot_deg"]["median_abs"]
    assert lar <= 3.0
    assert t["sequences"]["l2_moved"]["errors"]["larlus_ukf"]["self_rot_deg"]["median_abs"] > lar
    j = t["jitter"]
    for masks in ("exact", "noisy"):
        f, u = j[f"{masks}_filtered"], j[f"{masks}_unfiltered"]
        assert f["frames"] > 10 and u["frames"] > 10
        assert f["median_deg"] < u["median_deg"], masks
    assert j["gt"]["median_deg"] < 0.1  # the probe is still
    for mode in ("plane_outline", "blended", "blended_with_inset"):
        v = t["ar_videos"][mode]
        assert (tmp_path / v["file"]).stat().st_size > 1000 and v["overlay_frames"] > 0
