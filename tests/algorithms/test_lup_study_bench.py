"""Smoke runs of `lustwin study lup --quick` and `lustwin bench lup --quick`, and the
algorithms package's import boundary."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from scenarios.bench.lup import bench_lup
from scenarios.studies.lup import COMPONENTS, study_lup


def test_quick_study_writes_plots_and_a_table(tmp_path):
    table = study_lup(tmp_path, quick=True, seed=3)
    on_disk = json.loads((tmp_path / "lup_study.json").read_text())
    assert on_disk["pitch"]["values_deg"] == table["pitch"]["values_deg"]
    for name in table["plots"]:
        assert (tmp_path / name).stat().st_size > 10_000
    for sweep in ("pitch", "depth", "noise"):
        for comp in COMPONENTS:
            mae = np.asarray(table[sweep]["lup"][comp]["mae"])
            assert np.all(np.isfinite(mae)) and np.all(mae >= 0)
    # Noise gain 0 is noiseless: exact to numerical precision.
    assert table["noise"]["gains"][0] == 0.0
    assert max(table["noise"]["lup"][c]["mae"][0] for c in COMPONENTS) < 1e-6
    # Errors grow with the noise gain, and LUP beats the 3-point sphere on depth at 10 points.
    depth = table["noise"]["lup"]["in_plane_depth_mm"]["mae"]
    assert depth[-1] > depth[3] > depth[1]
    i10 = table["inliers"]["n"].index(10)
    th = table["inliers"]["toth_hajder"]["in_plane_depth_mm"]["mae"]
    assert table["inliers"]["lup"]["in_plane_depth_mm"]["mae"][i10] < th[i10 - 1]
    assert table["masks"]["poses"] == 24


def test_same_seed_same_table(tmp_path):
    a = study_lup(tmp_path / "a", quick=True, seed=5)
    b = study_lup(tmp_path / "b", quick=True, seed=5)
    a["setup"].pop("seconds")
    b["setup"].pop("seconds")
    assert a == b


def test_quick_bench_reports_rates():
    r = bench_lup(quick=True)
    for key in ("lup_mask_per_s", "lup_contour_per_s", "lup_mask_thesis_per_s",
                "cap_ellipse_wong_per_s", "cap_toth_hajder_3pt_ransac_per_s"):
        assert r[key] > 0 and abs(r[key.replace("_per_s", "_ms")] * r[key] / 1e3 - 1) < 5e-3
    assert r["image_wh"] == [960, 540]


def test_algorithms_import_no_simulator_or_scenarios():
    code = (
        "import sys, pkgutil, importlib, algorithms\n"
        "for m in pkgutil.walk_packages(algorithms.__path__, 'algorithms.'):\n"
        "    importlib.import_module(m.name)\n"
        "bad = [n for n in sys.modules if n.split('.')[0] in "
        "('mujoco', 'gymnasium', 'twin', 'scenarios')]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == ""
