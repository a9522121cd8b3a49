"""The `lustwin` command line: each subcommand runs or says clearly why it cannot."""

from __future__ import annotations

import json

from scenarios.cli import main


def test_view_without_a_screen_says_so(monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view"]) == 2
    assert "needs a screen" in capsys.readouterr().err


def test_bench_sim_reports_ours_beside_bare_mujoco(capsys):
    assert main(["bench", "sim", "--json", "--quick"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["flex_vertices"] >= 1500
    assert result["probe_in_contact"]
    for key in ("steps_per_s", "bare_mj_step_per_s", "rgb_fps", "bare_render_fps",
                "rgb_masks_depth_fps", "bare_rgb_seg_depth_fps"):
        assert result[key] > 0


def test_record_refuses_an_unknown_scenario_and_names_the_shipped_ones(tmp_path, capsys):
    assert main(["record", "no_such_scenario", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "no_such_scenario" in err and "sweep_shaft_visible" in err
