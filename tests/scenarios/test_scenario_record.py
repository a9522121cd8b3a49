"""Scenario files (validation, shipped library) and dataset recording (round trip, resume)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from scenarios.record import load_dataset, load_episode, record
from scenarios.scenario import (
    LaparoscopeMotion,
    LeverMode,
    RecordSpec,
    ScenarioError,
    Stream,
    load_scenario,
    scenario_from_dict,
    scenario_to_dict,
    shipped_scenarios,
)
from twin.camera import CameraIntrinsics
from twin.config import DeformationPreset


def test_shipped_scenarios_load_and_round_trip_through_dicts():
    assert set(shipped_scenarios()) >= {"sweep_shaft_visible", "tumour_evolution",
                                        "pneumoperitoneum_off"}
    for name in shipped_scenarios():
        sc = load_scenario(name)
        assert scenario_from_dict(scenario_to_dict(sc)) == sc
    assert load_scenario("tumour_evolution").scene.tumour_scale == 1.3
    assert load_scenario("tumour_evolution").probe.lever_l2 is LeverMode.MOVED
    off = load_scenario("pneumoperitoneum_off")
    assert off.scene.deformation is DeformationPreset.NONE
    assert off.laparoscope.motion is LaparoscopeMotion.ORBIT
    assert load_scenario("sweep_shaft_visible").scene.show_shaft


def test_shipped_library_covers_the_thesis_experiments():
    scs = [load_scenario(n) for n in shipped_scenarios()]
    assert len(scs) >= 7
    assert {sc.scene.show_shaft for sc in scs} == {True, False}  # shaft visible, hidden
    assert {sc.probe.lever_l2 for sc in scs} == set(LeverMode)  # l2 fixed, moved
    assert {sc.laparoscope.motion for sc in scs} == set(LaparoscopeMotion)  # static, moving
    assert any(sc.scene.tumour_scale != 1.0 for sc in scs)  # tumour evolution
    assert any(sc.randomise.tumour_scale is not None for sc in scs)
    assert len({sc.seed for sc in scs}) == len(scs)  # no two share their episodes' seeds
    for sc in scs:
        assert sc.description and sc.name == load_scenario(sc.name).name


@pytest.mark.slow
@pytest.mark.parametrize("name", shipped_scenarios())
def test_every_shipped_scenario_records_a_frame(name, tmp_path):
    sc = load_scenario(name)
    sc = dataclasses.replace(sc, scene=dataclasses.replace(sc.scene, image_scale=0.125),
                             record=dataclasses.replace(sc.record, duration=0.04))
    record(sc, 1, tmp_path, progress=False, workers=1)
    ep = load_episode(tmp_path / "episode_0000")
    assert len(ep.gt) == 1 and np.isfinite(ep.gt[0]["T_cam_head"]).all()
    if ep.mask_shaft is not None:
        assert ep.mask_shaft.any() == sc.scene.show_shaft


@pytest.mark.parametrize(("data", "needle"), [
    ({"scene": {"deformation": "insufflated"}}, ["[scene] deformation", "'pneumoperitoneum'",
                                                 "'none'"]),
    ({"scene": {"tumour_scael": 1.3}}, ["[scene] tumour_scael", "unknown key",
                                        "tumour_scale"]),
    ({"probe": {"force_target": -1.0}}, ["[probe] force_target", "(0, 5] N"]),
    ({"probe": {"policy": "random"}}, ["[probe] policy", "'contact_sweep'"]),
    ({"probe": {"lever_l2": "wiggle"}}, ["[probe] lever_l2", "'fixed'", "'moved'"]),
    ({"record": {"frame_rate": 30}}, ["[record] frame_rate", "50, 25"]),
    ({"record": {"streams": ["rgb", "video"]}}, ["[record] streams", "'video'", "'masks'"]),
    ({"patient": {"seed": "mine"}}, ["[patient] seed", "'default'"]),
    ({"seed": {"root": -3}}, ["[seed] root", ">= 0"]),
    ({"laparoscope": {"motion": "handheld"}}, ["[laparoscope] motion", "'orbit'"]),
    ({"extra": {}}, ["extra", "unknown key", "laparoscope"]),
    ({"scene": "big"}, ["scene", "a table"]),
])
def test_validation_errors_name_the_key_and_the_allowed_values(data, needle):
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict({"name": "bad", **data})
    for n in needle:
        assert n in str(err.value)


def test_loader_reports_file_errors(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[probe]\nperiod = 0\n")
    with pytest.raises(ScenarioError, match=r"\[probe\] period"):
        load_scenario(p)
    p.write_text("[probe\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(p)
    with pytest.raises(ScenarioError, match="sweep_shaft_visible"):
        load_scenario("no_such_scenario")
    p.write_text('[record]\nduration = 2.0\n')
    assert load_scenario(p).name == "s"
    assert load_scenario(p).record.n_frames == 50


def _tiny(streams=tuple(Stream)):
    sc = load_scenario("tumour_evolution")
    assert CameraIntrinsics.laparoscope(scale=0.125).width == 240
    return dataclasses.replace(
        sc, scene=dataclasses.replace(sc.scene, image_scale=0.125),
        record=RecordSpec(duration=0.5, frame_rate=25.0, streams=frozenset(streams)))


def test_record_round_trip_and_resume(tmp_path):
    sc = _tiny()
    out = tmp_path / "ds"
    manifest = record(sc, 1, out, progress=False, workers=1)
    m = json.loads(manifest.read_text())
    assert m["format_version"] == 1 and len(m["episodes"]) == 1
    ep = load_episode(out / "episode_0000")
    n = sc.record.n_frames
    assert n == 12 and len(ep.gt) == n
    assert ep.rgb.shape == (n, 135, 240, 3) and ep.rgb.dtype == np.uint8
    assert ep.mask_head.shape == (n, 135, 240) and ep.mask_head.any() and ep.mask_shaft.any()
    assert not (ep.mask_head & ep.mask_shaft).any()
    assert ep.depth.dtype == np.float32 and np.isfinite(ep.depth).any()
    assert ep.bmode.shape == (n, 384, 256) and ep.us_labels.dtype == np.uint8
    assert ep.us_tumour_mask.dtype == bool
    assert len(ep.tumours_cam[0]) == ep.meta["tumours"]
    times = np.array([g["time"] for g in ep.gt])
    np.testing.assert_allclose(np.diff(times), 0.04, atol=1e-9)
    g = ep.gt[-1]
    assert g["T_cam_head"].shape == (4, 4) and g["K"][0, 0] == pytest.approx(1235 * 0.125)
    levers = np.array([r["levers"] for r in ep.gt])
    assert np.ptp(levers[:, 1]) > 0.01  # lever l2 is moved in this scenario
    # The recorded GT is the twin's: the head's mask centroid lies where the middle of
    # the head (15 mm behind the tip centre along its axis) projects.
    mid = g["T_cam_head"] @ np.array([0.0, 0.0, -0.015, 1.0])
    u, v = CameraIntrinsics.laparoscope(scale=0.125).project(mid[None, :3])[0]
    rows, cols = np.nonzero(ep.mask_head[-1])
    assert np.hypot(cols.mean() - u, rows.mean() - v) < 4
    # The loader reads back the scenario itself.
    scenario, folders = load_dataset(out)
    assert scenario == sc and folders == [out / "episode_0000"]

    # Resume: the finished episode is kept untouched, a partial one is redone.
    stamp = (out / "episode_0000" / "gt.jsonl").stat().st_mtime_ns
    partial = out / "episode_0001"
    (partial / "rgb").mkdir(parents=True)
    (partial / "rgb" / "junk.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="no episode.json"):
        load_episode(partial)
    record(sc, 2, out, progress=False, workers=1)
    assert (out / "episode_0000" / "gt.jsonl").stat().st_mtime_ns == stamp
    assert not (partial / "rgb" / "junk.png").exists()
    ep1 = load_episode(partial)
    assert ep1.meta["seeds"] != ep.meta["seeds"]
    # The same seeds give the same episode (the physics and the probe do not depend on them).
    np.testing.assert_allclose(ep1.gt[-1]["T_cam_head"], ep.gt[-1]["T_cam_head"], atol=1e-9)
    assert not np.array_equal(ep1.rgb, ep.rgb)  # another texture seed
    assert len(json.loads(manifest.read_text())["episodes"]) == 2
    with pytest.raises(ValueError, match="another scenario"):
        record(dataclasses.replace(sc, seed=99), 1, out, progress=False, workers=1)


def test_record_writes_only_the_chosen_streams(tmp_path):
    sc = _tiny(streams=(Stream.ULTRASOUND,))
    record(sc, 1, tmp_path, progress=False, workers=1)
    ep = load_episode(tmp_path / "episode_0000")
    assert ep.rgb is None and ep.depth is None and ep.mask_head is None
    assert ep.bmode.shape[0] == len(ep.gt) == sc.record.n_frames
    assert not (tmp_path / "episode_0000" / "rgb").exists()
