"""`lustwin regress`: suites validate, a run passes its own baselines, a worse estimator fails."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from scenarios.cli import main
from scenarios.regress import (
    METRICS,
    Case,
    Tolerance,
    compare,
    load_suite,
)
from scenarios.scenario import ScenarioError
from scenarios.sensors import load_estimator

# A user's estimator module, as a file on their path: the default tracker with its tip
# pushed 5 mm along the camera's viewing axis (a depth bias a regression must catch).
WORSE = '''
import numpy as np
from algorithms.tracking import ProbeTracker


class Biased:
    def __init__(self, K, dist, rng):
        self.inner = ProbeTracker(K, dist, rng=rng)

    def update(self, mask_head, mask_shaft, timestamp):
        res = self.inner.update(mask_head, mask_shaft, timestamp)
        if res.T_cam_head is None:
            return res
        T = res.T_cam_head.copy()
        T[:3, 3] *= 1.0 + 0.005 / np.linalg.norm(T[:3, 3])
        return type("Result", (), {"T_cam_head": T, "num_dof": res.num_dof})()


def make(K, dist, rng):
    return Biased(K, dist, rng)
'''


@pytest.fixture(scope="module")
def suite_file(tmp_path_factory):
    """A one-case suite (0.4 s, 5 frames) whose baselines this run wrote (--update)."""
    path = tmp_path_factory.mktemp("suite") / "tiny.toml"
    path.write_text(textwrap.dedent('''\
        # a tiny suite
        description = "one short case"

        [[case]]
        scenario = "sweep_shaft_visible"
        duration = 0.4
        image_scale = 0.25
        frame_rate = 12.5
        '''))
    assert main(["regress", str(path), "--update", "--json"]) == 0
    return path


def test_update_writes_every_baseline_and_the_same_run_passes(suite_file, capsys):
    suite = load_suite(suite_file)
    assert suite_file.read_text().startswith("# a tiny suite\n")
    assert set(suite.cases[0].baseline) == set(METRICS)
    assert suite.cases[0].baseline["pose_rate"] > 0.5
    capsys.readouterr()
    assert main(["regress", str(suite_file)]) == 0
    out = capsys.readouterr().out
    assert "no regression" in out and "in_plane_depth_mm" in out


def test_a_worse_estimator_fails_the_regression(suite_file, tmp_path, monkeypatch, capsys):
    (tmp_path / "my_estimator.py").write_text(WORSE)
    monkeypatch.syspath_prepend(str(tmp_path))
    capsys.readouterr()
    rc = main(["regress", str(suite_file), "--estimator", "my_estimator:make", "--json"])
    result = json.loads(capsys.readouterr().out)
    assert rc == 1 and result["regressions"] >= 1
    bad = {c["metric"] for c in result["checks"] if not c["ok"]}
    assert "in_plane_depth_mm" in bad and "pose_rate" not in bad


def test_compare_applies_the_tolerances_one_way():
    case = Case("x", 1.0, 0.25, 12.5, {"pose_rate": 0.9, "in_plane_depth_mm": 2.0})
    tol = Tolerance(error_rel=0.25, error_abs_mm=0.5, rate_abs=0.05)
    good = dict.fromkeys(METRICS, float("nan")) | {"pose_rate": 1.0, "in_plane_depth_mm": 0.1}
    assert all(c.ok for c in compare(case, good, tol))  # improvements pass
    at_limit = good | {"pose_rate": 0.85, "in_plane_depth_mm": 3.0}
    assert all(c.ok for c in compare(case, at_limit, tol))
    worse = good | {"pose_rate": 0.84, "in_plane_depth_mm": 3.01}
    assert {c.metric for c in compare(case, worse, tol) if not c.ok} == {
        "pose_rate", "in_plane_depth_mm"}
    lost = good | {"in_plane_depth_mm": float("nan")}  # no pose any more: a regression
    assert not all(c.ok for c in compare(case, lost, tol))


def test_shipped_suites_validate_and_carry_baselines():
    from scenarios.regress import REGRESS_DIR

    assert len(load_suite("quick").cases) >= 4
    names = sorted(p.stem for p in REGRESS_DIR.glob("*.toml"))
    assert {"quick", "segmented"} <= set(names)
    for name in names:
        for case in load_suite(name).cases:
            assert set(case.baseline) == set(METRICS), (name, case.scenario)
            assert case.duration * case.frame_rate <= 50  # a few seconds each


def test_the_quick_suite_has_a_case_on_non_default_sensors():
    from scenarios.scenario import MaskSource, load_scenario

    sensors = [load_scenario(c.scenario).sensors for c in load_suite("quick").cases]
    assert any(s.masks is not MaskSource.GT for s in sensors)
    assert sensors[0].masks is MaskSource.GT  # the first cases' baselines: exact masks


@pytest.mark.parametrize(("text", "needle"), [
    ('[[case]]\nscenario = "no_such"\n', "no_such"),
    ('[[case]]\nscenario = "sweep_shaft_visible"\nspeed = 2\n', "speed: unknown key"),
    ('[[case]]\nscenario = "sweep_shaft_visible"\nframe_rate = 30\n', "frame_rate"),
    ('[tolerance]\nerror_rel = "big"\n[[case]]\nscenario = "sweep_shaft_visible"\n',
     "error_rel"),
    ('description = "no cases"\n', "at least one"),
])
def test_bad_suites_are_refused_naming_the_key(tmp_path, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError, match=needle):
        load_suite(p)


def test_estimators_are_imported_only_when_named_and_errors_are_clear(capsys):
    assert load_estimator("algorithms.tracking:ProbeTracker").__name__ == "ProbeTracker"
    for spec in ("nocolon", "no_such_module_xyz:f", "numpy:no_such_attr", "numpy:pi"):
        with pytest.raises(ValueError, match="--estimator"):
            load_estimator(spec)
    assert main(["regress", "quick", "--estimator", "nocolon"]) == 2
    assert "module:callable" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("name", ["quick", "segmented"])
def test_the_stored_suites_pass(name):
    assert main(["regress", name]) == 0
    assert np.isfinite(load_suite(name).cases[0].baseline["in_plane_depth_mm"])
