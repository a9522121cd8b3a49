"""Recording in parallel (a spawn pool, Ray), as MP4, with per-episode randomisation."""

from __future__ import annotations

import dataclasses
import importlib.util
import json

import numpy as np
import pytest

from scenarios.cli import main
from scenarios.record import episode_seeds, load_dataset, load_episode, record
from scenarios.scenario import (
    EstimatorSpec,
    EstimatorStack,
    FrameFormat,
    MaskSource,
    RandomiseSpec,
    RecordSpec,
    ScenarioError,
    SensorSpec,
    Stream,
    load_scenario,
    scenario_from_dict,
    scenario_to_dict,
)
from twin.config import SceneConfig
from twin.sim import trocar_tool_pose


def _tiny(streams=(Stream.ULTRASOUND, Stream.MASKS), duration=0.2, **record_kw):
    sc = load_scenario("sweep_shaft_visible")
    return dataclasses.replace(
        sc, scene=dataclasses.replace(sc.scene, image_scale=0.125),
        record=RecordSpec(duration=duration, frame_rate=25.0, streams=frozenset(streams),
                          **record_kw))


def _same_episode(a, b) -> None:
    assert a.meta == b.meta
    for ga, gb in zip(a.gt, b.gt, strict=True):
        np.testing.assert_array_equal(ga["T_cam_head"], gb["T_cam_head"])
    np.testing.assert_array_equal(a.bmode, b.bmode)
    np.testing.assert_array_equal(a.mask_head, b.mask_head)
    assert (a.estimates is None) == (b.estimates is None)
    for ea, eb in zip(a.estimates or [], b.estimates or [], strict=True):
        assert ea["num_dof"] == eb["num_dof"] and ea["method"] == eb["method"]
        np.testing.assert_array_equal(ea["T_cam_head"], eb["T_cam_head"])


@pytest.mark.slow  # two spawned processes each import and build the twin (~20 s)
def test_two_processes_record_what_one_records(tmp_path):
    # With noisy masks and the tracker: the sensors' noise and the estimates are the
    # episode's, whichever process records it.
    sc = dataclasses.replace(_tiny(), sensors=SensorSpec(masks=MaskSource.NOISY),
                             estimators=EstimatorSpec(stack=EstimatorStack.TRACKER))
    record(sc, 2, tmp_path / "one", progress=False, workers=1)
    record(sc, 2, tmp_path / "two", progress=False, workers=2)
    for i in range(2):
        _same_episode(load_episode(tmp_path / "one" / f"episode_{i:04d}"),
                      load_episode(tmp_path / "two" / f"episode_{i:04d}"))
    m = json.loads((tmp_path / "two" / "manifest.json").read_text())
    assert [e["index"] for e in m["episodes"]] == [0, 1]
    assert load_episode(tmp_path / "two" / "episode_0001").estimates is not None
    assert not list((tmp_path / "two").glob(".episode_*"))


def test_an_interrupted_run_keeps_finished_episodes_and_drops_partial_ones(tmp_path):
    sc = _tiny()
    record(sc, 1, tmp_path, progress=False, workers=1)
    stamp = (tmp_path / "episode_0000" / "episode.json").stat().st_mtime_ns
    # What an interruption leaves: a hidden partial folder of the episode in flight.
    junk = tmp_path / ".episode_0001.partial" / "bmode"
    junk.mkdir(parents=True)
    (junk / "000000.png").write_bytes(b"half a png")
    record(sc, 2, tmp_path, progress=False, workers=1)
    assert (tmp_path / "episode_0000" / "episode.json").stat().st_mtime_ns == stamp
    assert not (tmp_path / ".episode_0001.partial").exists()
    assert load_episode(tmp_path / "episode_0001").bmode.shape[0] == sc.record.n_frames


def test_mp4_frames_read_back_close_to_the_png_ones(tmp_path):
    streams = (Stream.RGB, Stream.ULTRASOUND, Stream.MASKS)
    png, mp4 = _tiny(streams), _tiny(streams, frames=FrameFormat.MP4)
    record(png, 1, tmp_path / "png", progress=False, workers=1)
    record(mp4, 1, tmp_path / "mp4", progress=False, workers=1)
    a = load_episode(tmp_path / "png" / "episode_0000")
    b = load_episode(tmp_path / "mp4" / "episode_0000")
    ep = tmp_path / "mp4" / "episode_0000"
    assert (ep / "rgb.mp4").is_file() and not (ep / "rgb").exists()
    assert b.meta["frame_format"] == "mp4" and a.meta["frame_format"] == "png"
    assert b.rgb.shape == a.rgb.shape == (5, 135, 240, 3)  # odd height: padded, cropped
    assert b.bmode.shape == a.bmode.shape
    # Lossy, but the same images: mean absolute difference of a few grey levels.
    assert np.abs(b.rgb.astype(float) - a.rgb).mean() < 6
    assert np.abs(b.bmode.astype(float) - a.bmode).mean() < 12
    np.testing.assert_array_equal(a.mask_head, b.mask_head)  # masks stay lossless


def test_randomisation_is_per_episode_seeded_and_recorded(tmp_path):
    from scenarios.record import randomised_scenario, scenario_patient

    sc = dataclasses.replace(_tiny(streams=(Stream.LABELS,)), randomise=RandomiseSpec(
        force_target=(0.5, 1.2), centre_jitter=0.004, laparoscope_jitter=0.02))
    assert scenario_from_dict(scenario_to_dict(sc)) == sc
    record(sc, 1, tmp_path, progress=False, workers=1)
    m = json.loads((tmp_path / "manifest.json").read_text())
    r0 = m["episodes"][0]["randomised"]
    assert set(r0) == {"force_target", "centre_x", "centre_z", "laparoscope_pivot_x",
                       "laparoscope_pivot_y"}
    assert 0.5 <= r0["force_target"] <= 1.2
    ep0 = load_episode(tmp_path / "episode_0000")
    assert ep0.meta["randomised"] == r0
    # The draws come from the episode's own seed: the same index draws the same values,
    # another index others, and they reach the recorded physics (the camera pose).
    patient = scenario_patient(None)
    sc0, d0 = randomised_scenario(sc, episode_seeds(sc, 0)["randomise"], patient)
    sc1, d1 = randomised_scenario(sc, episode_seeds(sc, 1)["randomise"], patient)
    assert d0 == r0 and d1 != r0 and sc0.probe.force_target == r0["force_target"]
    assert sc0.laparoscope.command(0.0) != sc1.laparoscope.command(0.0)
    c = sc0.laparoscope.command(0.0)  # static: the recorded camera sits at the drawn pose
    T = trocar_tool_pose(SceneConfig().laparoscope_trocar, c.pivot_x, c.pivot_y, c.insertion,
                         c.roll)
    np.testing.assert_allclose(ep0.gt[0]["T_world_cam"], T, atol=1e-9)
    assert randomised_scenario(_tiny(), 123, patient) == (_tiny(), {})
    scenario, _ = load_dataset(tmp_path)
    assert scenario == sc


def test_randomise_section_is_validated():
    with pytest.raises(ScenarioError, match=r"\[randomise\] force_target.*lo <= hi"):
        scenario_from_dict({"name": "x", "randomise": {"force_target": [1.0, 0.5]}})
    with pytest.raises(ScenarioError, match=r"\[randomise\] shaft: unknown key"):
        scenario_from_dict({"name": "x", "randomise": {"shaft": 1}})
    with pytest.raises(ScenarioError, match=r"\[record\] frames.*'png', 'mp4'"):
        scenario_from_dict({"name": "x", "record": {"frames": "avi"}})


def test_cli_records_with_the_frame_option_and_reports_a_missing_ray(tmp_path, monkeypatch,
                                                                    capsys):
    import builtins

    toml = tmp_path / "s.toml"
    toml.write_text('[scene]\nimage_scale = 0.125\n[record]\nduration = 0.08\n'
                    'streams = ["ultrasound"]\n')
    assert main(["record", str(toml), "--out", str(tmp_path / "d"), "--workers", "1",
                 "--frames", "mp4"]) == 0
    assert (tmp_path / "d" / "episode_0000" / "bmode.mp4").is_file()
    real_import = builtins.__import__

    def no_ray(name, *a, **kw):
        if name == "ray":
            raise ImportError("no ray")
        return real_import(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    assert main(["record", str(toml), "--out", str(tmp_path / "e"), "--ray", "local"]) == 2
    assert "ray" in capsys.readouterr().err.lower()


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="the ray extra")
def test_ray_tasks_record_what_one_process_records(tmp_path):
    import ray

    sc = _tiny()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        record(sc, 2, tmp_path / "ray", progress=False, ray_address="local")
    finally:
        ray.shutdown()
    record(sc, 2, tmp_path / "one", progress=False, workers=1)
    for i in range(2):
        _same_episode(load_episode(tmp_path / "one" / f"episode_{i:04d}"),
                      load_episode(tmp_path / "ray" / f"episode_{i:04d}"))
