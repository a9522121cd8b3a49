"""Scenario [sensors] and [estimators]: validation, noise against GT, estimates in datasets."""

from __future__ import annotations

import dataclasses
import json
import sys
import textwrap

import numpy as np
import pytest

from algorithms.lup.noise import SegmentationNoise
from algorithms.tracking import MspdrFilter, MspdrOptions, ProbeTracker, TrackerOptions
from scenarios.dataset import load_dataset, load_episode
from scenarios.record import advance, record, scenario_patient, scene_config, sweep_policy
from scenarios.regress import Case, run_case
from scenarios.scenario import (
    MSPDR_DEFAULT_WINDOW,
    EstimatorSpec,
    EstimatorStack,
    FilterKind,
    MaskSource,
    RecordSpec,
    ScenarioError,
    SensorSpec,
    SixthDof,
    Stream,
    load_scenario,
    scenario_from_dict,
    scenario_to_dict,
)
from scenarios.sensors import (
    EstimationLoop,
    estimator_factory,
    make_tracker,
    noisy_masks,
    scaled_noise,
)


# ------------------------------------------------------------------ validation
@pytest.mark.parametrize(("data", "needle"), [
    ({"sensors": {"masks": "fuzzy"}}, ["[sensors] masks", "'gt'", "'noisy'", "'segmentation'"]),
    ({"sensors": {"mask_noise_gain": 2.0}}, ["[sensors] mask_noise_gain",
                                             "only with masks = 'noisy'"]),
    ({"sensors": {"model": "net.onnx"}}, ["[sensors] model", "only with masks = 'segmentation'"]),
    ({"sensors": {"masks": "segmentation", "model": "net.pt"}}, ["[sensors] model", ".onnx",
                                                                  "'shipped'"]),
    ({"sensors": {"masks": "noisy", "mask_noise_gain": -1}}, ["mask_noise_gain", "[0, 100]"]),
    ({"sensors": {"rgb_noise_sigma": -1}}, ["[sensors] rgb_noise_sigma", "grey levels"]),
    ({"sensors": {"lever_noise_deg": 1.0}}, ["[sensors] lever_noise_deg", "joint_readings"]),
    ({"sensors": {"joint_readings": 1}}, ["[sensors] joint_readings", "true or false"]),
    ({"sensors": {"colour": 1}}, ["[sensors] colour", "unknown key", "masks", "rgb_noise_sigma"]),
    ({"estimators": {"stack": "kalman"}}, ["[estimators] stack", "'none'", "'tracker'",
                                           "'entry_point'"]),
    ({"estimators": {"stack": "tracker", "filter": "ekf"}}, ["[estimators] filter", "'ukf'",
                                                             "'isam2'", "'none'"]),
    ({"estimators": {"stack": "tracker", "sixth_dof": "imu"}}, ["sixth_dof", "'auto'",
                                                                "'larlus'", "'mspdr'"]),
    ({"estimators": {"filter": "ukf"}}, ["[estimators] filter", "only with stack = 'tracker'"]),
    ({"estimators": {"stack": "entry_point"}}, ["[estimators] entry_point", "required"]),
    ({"estimators": {"entry_point": "a:b"}}, ["[estimators] entry_point", "stack = 'none'"]),
    ({"estimators": {"stack": "entry_point", "entry_point": "no colon"}},
     ["[estimators] entry_point", "'module:callable'"]),
    ({"estimators": {"stack": "tracker", "mspdr_window": 10, "mspdr_min_poses": 20}},
     ["[estimators] mspdr_min_poses", "at most mspdr_window (10)"]),
    ({"estimators": {"stack": "tracker", "tau": 0}}, ["[estimators] tau", "(0, 1e+06]"]),
    ({"sensors": {"joint_readings": True}, "estimators": {"stack": "tracker"}},
     ["[sensors] joint_readings", "takes no joint readings"]),
])
def test_bad_sensor_and_estimator_keys_name_themselves_and_the_allowed_values(data, needle):
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict({"name": "bad", **data})
    for n in needle:
        assert n in str(err.value)


def test_defaults_keep_the_old_data_and_the_sections_round_trip(tmp_path):
    plain = load_scenario("sweep_shaft_visible")
    assert plain.sensors == SensorSpec() and plain.estimators == EstimatorSpec()
    d = scenario_to_dict(plain)
    assert "sensors" not in d and "estimators" not in d  # older manifests still match
    seg = load_scenario("sweep_segmented")
    assert seg.sensors.masks is MaskSource.SEGMENTATION and seg.sensors.model is None
    assert seg.sensors.rgb_noise_sigma == 2.0
    assert seg.estimators.stack is EstimatorStack.TRACKER
    assert scenario_from_dict(scenario_to_dict(seg)) == seg
    # A relative model path is the scenario file's folder's.
    p = tmp_path / "s.toml"
    p.write_text('[sensors]\nmasks = "segmentation"\nmodel = "models/mine.onnx"\n'
                 '[estimators]\nstack = "entry_point"\nentry_point = "pkg.mod:make"\n')
    sc = load_scenario(p)
    assert sc.sensors.model == str(tmp_path.resolve() / "models" / "mine.onnx")
    assert sc.estimators.entry_point == "pkg.mod:make"
    assert scenario_from_dict(scenario_to_dict(sc)) == sc
    assert "pkg" not in sys.modules  # named, but not imported by loading


def test_tracker_options_follow_the_section_and_default_to_the_trackers():
    K = np.array([[300.0, 0, 240], [0, 300.0, 135], [0, 0, 1]])
    assert MspdrOptions().window == MSPDR_DEFAULT_WINDOW
    t = make_tracker(EstimatorSpec(stack=EstimatorStack.TRACKER), K, None)
    assert isinstance(t, ProbeTracker) and t.options == TrackerOptions()
    t = make_tracker(EstimatorSpec(stack=EstimatorStack.TRACKER, sixth_dof=SixthDof.LARLUS,
                                   filter=FilterKind.ISAM2, tau=4.0, mspdr_window=30), K, None)
    o = t.options
    assert not o.use_mspdr and o.filter and o.mspdr_filter is MspdrFilter.ISAM2
    assert o.tau == 4.0 and o.mspdr.window == 30 and o.mspdr.min_poses == 30
    raw = make_tracker(EstimatorSpec(stack=EstimatorStack.TRACKER, filter=FilterKind.NONE),
                       K, None)
    assert not raw.options.filter
    assert estimator_factory(EstimatorSpec()) is None


# ------------------------------------------------------------------ sensors
@pytest.fixture(scope="module")
def frame():
    """One rendered frame of the shaft-visible sweep at 960x540 and its GT."""
    from twin.render import LaparoscopeRenderer
    from twin.sim import Twin

    sc = load_scenario("sweep_shaft_visible")
    cfg = scene_config(sc)
    twin = Twin(patient=scenario_patient(None), config=cfg, seed=0)
    policy = sweep_policy(twin, sc)
    with LaparoscopeRenderer(twin) as r:
        advance(twin, policy, sc, 20)
        f = r.render()
    return {"sc": sc, "cfg": cfg, "twin": twin, "frame": f, "K": cfg.intrinsics.K,
            "dist": cfg.intrinsics.dist, "T_head": twin.T_cam_head(),
            "T_shaft": twin.T_cam_shaft()}


def _noisy(fr, gain, seed):
    return noisy_masks(fr["frame"].mask_head, fr["frame"].mask_shaft, fr["T_head"],
                       fr["T_shaft"], fr["cfg"].probe.radius, fr["K"], fr["dist"],
                       scaled_noise(gain, fr["K"][0, 0]), np.random.default_rng(seed))


def _cap_side(fr):
    K, T = fr["K"], fr["T_head"]

    def proj(X):
        x = K @ X
        return x[:2] / x[2]
    tip = proj(T[:3, 3])
    axis = tip - proj(T[:3, 3] - 0.01 * T[:3, 2])
    axis /= np.linalg.norm(axis)
    h, w = fr["frame"].mask_head.shape
    yy, xx = np.mgrid[:h, :w]
    return (np.stack([xx, yy], -1) - tip) @ axis > 0, tip, axis


def test_noisy_masks_move_the_tip_cap_by_the_thesis_amount(frame):
    import cv2

    mh, ms = frame["frame"].mask_head, frame["frame"].mask_shaft
    head, shaft = _noisy(frame, 0.0, 0)
    np.testing.assert_array_equal(head, mh)  # no noise: the exact masks back
    np.testing.assert_array_equal(shaft, ms)
    a, b = _noisy(frame, 1.0, 3), _noisy(frame, 1.0, 3)
    np.testing.assert_array_equal(a[0], b[0])  # the same seed, the same noise
    assert not np.array_equal(a[0], _noisy(frame, 1.0, 4)[0])
    # Thesis 3.4.1: the cap's pixels move outwards by 3 px on average at 1920x1080, so
    # 1.5 px here (960x540); gain 2 doubles it. Measured as the area the cap gains per
    # unit length of its silhouette.
    cap, tip, axis = _cap_side(frame)
    cnt, _ = cv2.findContours(mh.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = max(cnt, key=len)[:, 0, :].astype(float)
    seg = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
    length = seg[(pts - tip) @ axis > 0].sum()
    assert SegmentationNoise().tip_mean_px == 3.0
    for gain in (1.0, 2.0):
        shift = [(((h & ~mh) & cap).sum() - ((mh & ~h) & cap).sum()) / length
                 for h, _ in (_noisy(frame, gain, s) for s in range(8))]
        assert np.mean(shift) == pytest.approx(1.5 * gain, rel=0.2)
    # The lines: sub-pixel at the thesis' noise (a few pixels flip at most), but they
    # move, both ways across seeds, when the noise is scaled up.
    _, s1 = _noisy(frame, 1.0, 5)
    assert (s1 != ms).sum() < 0.02 * ms.sum()
    growth = [int(s.sum()) - int(ms.sum()) for _, s in (_noisy(frame, 40.0, k)
                                                        for k in range(6))]
    assert max(growth) > 0 > min(growth)
    assert not (head & shaft).any() or (head & shaft).sum() <= (mh & ms).sum()


class _FakeTwin:
    time = 0.5

    def levers(self):
        return np.array([-0.4, 0.1])


class _Recorder:
    def __init__(self, K, dist, rng):
        self.seen = []

    def update(self, mask_head, mask_shaft, timestamp, levers=None):
        self.seen.append((mask_head, mask_shaft, timestamp, levers))
        return None


def _loop(sensors, factory=_Recorder, seed=11, show_shaft=True):
    sc = load_scenario("sweep_shaft_visible")
    sc = dataclasses.replace(sc, sensors=sensors,
                             scene=dataclasses.replace(sc.scene, show_shaft=show_shaft))
    return EstimationLoop(sc, scene_config(sc), seed, factory)


def test_rgb_and_lever_noise_have_the_configured_sd_and_repeat_with_the_seed():
    rgb = np.full((60, 80, 3), 128, np.uint8)
    loop = _loop(SensorSpec(rgb_noise_sigma=4.0))
    noisy = loop.sense_rgb(rgb).astype(float) - 128
    assert noisy.std() == pytest.approx(4.0, rel=0.05) and abs(noisy.mean()) < 0.2
    np.testing.assert_array_equal(_loop(SensorSpec(rgb_noise_sigma=4.0)).sense_rgb(rgb),
                                  _loop(SensorSpec(rgb_noise_sigma=4.0)).sense_rgb(rgb))
    assert _loop(SensorSpec()).sense_rgb(rgb) is rgb  # no noise: untouched
    spec = SensorSpec(joint_readings=True, lever_noise_deg=2.0)
    loop = _loop(spec)
    twin = _FakeTwin()
    m = np.zeros((4, 4), bool)
    for _ in range(2000):
        loop.update(twin, None, m, m)
    lv = np.array([s[3] for s in loop.estimator.seen])
    assert np.degrees((lv - twin.levers()).std(axis=0)) == pytest.approx([2.0, 2.0], rel=0.08)
    assert loop.estimator.seen[0][2] == 0.5
    # Without joint readings the estimator is called without them; a hidden shaft is None.
    loop = _loop(SensorSpec(), show_shaft=False)
    loop.update(twin, None, m, m)
    assert loop.estimator.seen[0][1] is None and loop.estimator.seen[0][3] is None

    class NoLevers:
        def __init__(self, K, dist, rng):
            pass

        def update(self, mask_head, mask_shaft, timestamp):
            return None
    with pytest.raises(ValueError, match="levers"):
        _loop(spec, factory=NoLevers)


def test_segmentation_masks_come_from_the_network_on_the_sensed_rgb(frame):
    f = frame["frame"]
    loop = _loop(SensorSpec(masks=MaskSource.SEGMENTATION, rgb_noise_sigma=2.0))
    assert loop.needs_rgb
    head, shaft = loop.masks(frame["twin"], loop.sense_rgb(f.rgb), f.mask_head, f.mask_shaft)
    iou = (head & f.mask_head).sum() / (head | f.mask_head).sum()
    assert 0.75 < iou < 1.0  # close to the GT, not the GT
    assert (shaft & f.mask_shaft).sum() > 0.7 * f.mask_shaft.sum()
    with pytest.raises(ValueError, match="RGB"):
        loop.masks(frame["twin"], None, f.mask_head, f.mask_shaft)


# ------------------------------------------------------------- record, regress
def _tiny_tracked():
    sc = load_scenario("sweep_shaft_visible")
    return dataclasses.replace(
        sc, scene=dataclasses.replace(sc.scene, image_scale=0.25),
        estimators=EstimatorSpec(stack=EstimatorStack.TRACKER),
        record=RecordSpec(duration=0.32, frame_rate=12.5, streams=frozenset({Stream.MASKS})))


def test_recorded_estimates_read_back_and_match_the_tracker_run_directly(tmp_path):
    sc = _tiny_tracked()
    manifest = record(sc, 1, tmp_path, progress=False, workers=1)
    m = json.loads(manifest.read_text())
    assert m["format_version"] == 2 and m["scenario"]["estimators"] == {"stack": "tracker"}
    ep = load_episode(tmp_path / "episode_0000")
    assert ep.meta["estimates"] is True and ep.meta["estimator"] == "tracker"
    assert len(ep.estimates) == len(ep.gt) == 4
    rows = [json.loads(x) for x in
            (tmp_path / "episode_0000" / "estimates.jsonl").read_text().splitlines()]
    # The same estimator on the recorded masks, with the episode's estimator generator.
    seed = ep.meta["seeds"]["sensors"]
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[3])
    intr = scene_config(sc).intrinsics
    tracker = ProbeTracker(intr.K, intr.dist, rng=rng)
    for k, (est, row, g) in enumerate(zip(ep.estimates, rows, ep.gt, strict=True)):
        res = tracker.update(ep.mask_head[k], ep.mask_shaft[k], g["time"])
        assert est["frame"] == k and est["time"] == g["time"]
        assert est["ok"] and est["num_dof"] == res.num_dof == 6
        assert est["method"] == res.method.value == "larlus"
        np.testing.assert_array_equal(est["T_cam_head"], res.T_cam_head)
        np.testing.assert_array_equal(est["T_cam_head"], np.array(row["T_cam_head"]))
        # ... and it estimates the recorded GT: the tip within a few mm.
        assert np.linalg.norm(est["T_cam_head"][:3, 3] - g["T_cam_head"][:3, 3]) < 5e-3
    scenario, _ = load_dataset(tmp_path)
    assert scenario == sc
    # A scenario without the sections still writes version 1, without estimates.
    plain = dataclasses.replace(sc, estimators=EstimatorSpec())
    assert json.loads(record(plain, 1, tmp_path / "v1", progress=False,
                             workers=1).read_text())["format_version"] == 1
    ep1 = load_episode(tmp_path / "v1" / "episode_0000")
    assert ep1.estimates is None and "estimates" not in ep1.meta


def test_regress_uses_the_scenarios_sensors_and_estimators(tmp_path, monkeypatch):
    (tmp_path / "my_levers.py").write_text(textwrap.dedent('''
        from algorithms.tracking import ProbeTracker
        SEEN = []

        class WithLevers:
            def __init__(self, K, dist, rng):
                self.inner = ProbeTracker(K, dist, rng=rng)

            def update(self, mask_head, mask_shaft, timestamp, levers=None):
                SEEN.append(levers)
                return self.inner.update(mask_head, mask_shaft, timestamp)

        def make(K, dist, rng):
            return WithLevers(K, dist, rng)
        '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    base = ('[scene]\ndeformation = "pneumoperitoneum"\nshow_shaft = true\n'
            '[probe]\ncentre_xz = "tumour"\n')
    files = {
        "gt": base,
        "noisy": base + '[sensors]\nmasks = "noisy"\nmask_noise_gain = 3.0\n',
        "user": base + ('[sensors]\njoint_readings = true\nlever_noise_deg = 1.0\n'
                        '[estimators]\nstack = "entry_point"\nentry_point = "my_levers:make"\n'),
    }
    metrics = {}
    for name, text in files.items():
        p = tmp_path / f"{name}.toml"
        p.write_text(text)
        metrics[name] = run_case(Case(str(p), 0.4, 0.25, 12.5, {}), seed=0)
    assert metrics["gt"]["pose_rate"] == metrics["noisy"]["pose_rate"] == 1.0
    assert metrics["noisy"]["in_plane_depth_mm"] != metrics["gt"]["in_plane_depth_mm"]
    # The user's estimator is the default tracker plus a levers argument: the same poses.
    assert metrics["user"] == metrics["gt"]
    import my_levers

    assert len(my_levers.SEEN) == 5 and all(lv.shape == (2,) for lv in my_levers.SEEN)
