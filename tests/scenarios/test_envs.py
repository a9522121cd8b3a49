"""The registered gymnasium envs: conventions, determinism, GT, tasks, vectorised use."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import scenarios.envs
from scenarios.envs import ENV_IDS, ActionMode, EnvOptions, GTMode
from scenarios.envs.scripted import TumourScan
from twin.sim import ProbeCommand, SimulationUnstable

# Cheap sensors for the tests that only need the physics and the ultrasound.
FAST = {"observe_laparoscope": False, "gt": "no_laparoscope_images"}


def rollout(env: gym.Env, seed: int, n: int) -> tuple[list, list, list]:
    obs, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    all_obs, rewards, infos = [obs], [], [info]
    for _ in range(n):
        obs, r, terminated, truncated, info = env.step(env.action_space.sample())
        all_obs.append(obs)
        rewards.append(r)
        infos.append(info)
        if terminated or truncated:
            break
    return all_obs, rewards, infos


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_env_checker_passes_without_warnings(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    assert env.spec.max_episode_steps > 0
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_same_rollout_other_seed_differs(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    a_obs, a_rew, a_info = rollout(env, 3, 6)
    b_obs, b_rew, _ = rollout(env, 3, 6)
    c_obs, _, _ = rollout(env, 4, 6)
    assert len(a_obs) == len(b_obs)
    for x, y in zip(a_obs, b_obs, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            assert np.array_equal(x[k], y[k]), k
    assert a_rew == b_rew
    assert not np.array_equal(a_obs[0]["joints"], c_obs[0]["joints"])
    assert not np.array_equal(a_obs[0]["laparoscope"], c_obs[0]["laparoscope"])
    for obs, info in zip(a_obs, a_info, strict=True):
        assert env.observation_space.contains(obs)
        assert "gt" not in obs
        gt = info["gt"]
        for field in ("K", "dist", "T_cam_head", "T_cam_shaft", "levers", "mask_head",
                      "mask_shaft", "depth", "contact", "contact_force", "liver_vertices_cam",
                      "tumours_cam", "T_head_us", "us_scale", "us_labels", "us_tumour_mask",
                      "coupled"):
            assert field in gt, field
        assert gt["mask_head"].shape == obs["laparoscope"].shape[:2]
        assert not info["unstable"]
    assert np.all(np.isfinite(a_rew))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape[0] == a_obs[0]["laparoscope"].shape[0]
    env.close()


def test_reset_without_seed_keeps_the_generator_going():
    env = gym.make("lustwin/FindTumour-v0", **FAST)
    first, _ = env.reset(seed=5)
    second, _ = env.reset()
    assert not np.array_equal(first["joints"], second["joints"])
    again, _ = env.reset(seed=5)
    assert np.array_equal(first["joints"], again["joints"])
    env.close()


def test_obs_gt_puts_fixed_size_gt_in_the_observation():
    env = gym.make("lustwin/Track-v0", obs_gt=True)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    np.testing.assert_allclose(obs["gt"]["T_cam_head"], info["gt"]["T_cam_head"], atol=1e-6)
    assert np.array_equal(obs["gt"]["mask_head"].astype(bool), info["gt"]["mask_head"])
    env.close()


def test_gt_without_laparoscope_images_leaves_out_only_those():
    env = gym.make("lustwin/FindTumour-v0", **FAST)
    obs, info = env.reset(seed=0)
    assert "laparoscope" not in obs
    gt = info["gt"]
    assert not {"mask_head", "mask_shaft", "depth"} & gt.keys()
    assert {"T_cam_head", "us_labels", "tumours_cam"} <= gt.keys()
    env.close()


def test_sensor_noise_perturbs_only_the_observation_by_the_configured_amount():
    noise = {"rgb_noise_std": 6.0, "us_noise_std": 4.0, "force_noise_std": 0.05,
             "joint_noise_std": (0.01, 0.01, 0.002, 0.02, 0.02, 0.02)}
    clean = gym.make("lustwin/FindTumour-v0")
    noisy = gym.make("lustwin/FindTumour-v0", **noise)
    clean.reset(seed=5)
    noisy.reset(seed=5)
    push = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0], dtype=np.float32)  # into contact
    for _ in range(20):
        c_obs, _, _, _, c_info = clean.step(push)
        n_obs, _, _, _, n_info = noisy.step(push)
    assert c_info["coupled"]
    assert noisy.observation_space.contains(n_obs)
    # Same state underneath: the GT in info is untouched by the sensors' noise.
    np.testing.assert_array_equal(c_info["gt"]["T_cam_head"], n_info["gt"]["T_cam_head"])
    np.testing.assert_array_equal(c_info["gt"]["mask_head"], n_info["gt"]["mask_head"])
    for key, std in (("laparoscope", 6.0), ("ultrasound", 4.0)):
        d = n_obs[key].astype(float) - c_obs[key].astype(float)
        inside = (c_obs[key] > 20) & (c_obs[key] < 235)  # away from clipping
        assert inside.sum() > 1000
        assert abs(d[inside].mean()) < 0.5
        assert d[inside].std() == pytest.approx(std, rel=0.1), key
    dj = (n_obs["joints"] - c_obs["joints"]) / np.asarray(noise["joint_noise_std"])
    assert np.all(np.abs(dj) < 5) and np.any(dj != 0)
    assert n_obs["force"][0] != c_obs["force"][0]
    # A seeded reset repeats the noise.
    again, _ = noisy.reset(seed=5)
    first, _ = noisy.reset(seed=5)
    for k in again:
        assert np.array_equal(again[k], first[k]), k
    clean.close()
    noisy.close()


def test_target_pose_actions_set_the_joint_targets():
    env = gym.make("lustwin/FindTumour-v0", action_mode="target_pose", **FAST).unwrapped
    env.reset(seed=0)
    cmd = ProbeCommand(pivot_x=0.1, pivot_y=-0.2, insertion=0.15, roll=1.0, lever_l1=-0.3,
                       lever_l2=0.2)
    env.step(env.normalise_pose(cmd))
    np.testing.assert_allclose(env.probe_target, cmd.as_array(), atol=1e-6)
    env.close()


def test_rate_actions_integrate_at_the_documented_rates():
    env = gym.make("lustwin/FindTumour-v0", **FAST).unwrapped
    env.reset(seed=0)
    before = env.probe_target
    a = np.array([1.0, -1.0, 0.5, 0.0, 0.0, -0.5], dtype=np.float32)
    env.step(a)
    expected = before + a * np.asarray(env.options.max_rates) * env.dt
    np.testing.assert_allclose(env.probe_target, expected, atol=1e-9)
    env.close()


def test_options_refuse_bad_values_and_name_the_allowed_ones():
    with pytest.raises(ValueError, match="rate"):
        EnvOptions(action_mode="velocity")
    with pytest.raises(ValueError, match="frame_skip"):
        EnvOptions(frame_skip=0)
    with pytest.raises(ValueError, match="rgb_noise_std"):
        EnvOptions(rgb_noise_std=-1.0)
    with pytest.raises(ValueError, match="joint_noise_std"):
        EnvOptions(joint_noise_std=(0.1, 0.1))
    assert EnvOptions(gt="full").gt is GTMode.FULL
    assert EnvOptions(action_mode="target_pose").action_mode is ActionMode.TARGET_POSE


def test_instability_truncates_with_info_instead_of_raising(monkeypatch):
    env = gym.make("lustwin/FindTumour-v0", **FAST)
    obs0, _ = env.reset(seed=0)

    def diverge(n: int = 1) -> None:
        raise SimulationUnstable("liver vertex speed 9 m/s exceeds SceneConfig.max_speed")

    monkeypatch.setattr(env.unwrapped.twin, "step", diverge)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert truncated and not terminated and info["unstable"]
    assert "max_speed" in info["unstable_reason"]
    assert reward == 0.0 and env.observation_space.contains(obs)
    monkeypatch.undo()
    again, _ = env.reset(seed=0)
    assert np.array_equal(again["joints"], obs0["joints"])
    env.close()


def test_scripted_scan_finds_the_tumour_better_than_random():
    n = 40
    env = gym.make("lustwin/FindTumour-v0", action_mode="target_pose", **FAST)
    obs, _ = env.reset(seed=1)
    policy = TumourScan(env.unwrapped)
    scripted = 0.0
    for _ in range(n):
        obs, r, terminated, truncated, info = env.step(policy(obs))
        scripted += r
        assert not (terminated or truncated)
    assert info["coupled"] and info["tumour_area_m2"] > 5e-5  # > 0.5 cm^2 in view
    env.close()
    env = gym.make("lustwin/FindTumour-v0", **FAST)
    _, rewards, _ = rollout(env, 1, n)
    assert scripted > sum(rewards) + 10.0
    env.close()


def test_sweep_rewards_newly_covered_area():
    env = gym.make("lustwin/Sweep-v0", action_mode="target_pose", **FAST)
    obs, info = env.reset(seed=2)
    assert info["coverage"] == 0.0
    policy = TumourScan(env.unwrapped, radii_xz=(0.012, 0.008), period=2.0)
    coverage, total = [0.0], 0.0
    for _ in range(40):
        obs, r, terminated, truncated, info = env.step(policy(obs))
        coverage.append(info["coverage"])
        total += r
    assert np.all(np.diff(coverage) >= 0) and coverage[-1] > 0.02
    region = env.unwrapped.region_area.sum()
    # Without force penalties the rewards add up to the covered area (cm^2).
    np.testing.assert_allclose(total, 1e4 * coverage[-1] * region, rtol=1e-6)
    env.close()


def test_track_liver_breathes_and_the_others_do_not():
    moved = {}
    for env_id in ("lustwin/Track-v0", "lustwin/FindTumour-v0"):
        env = gym.make(env_id, **FAST)
        env.reset(seed=0)
        twin = env.unwrapped.twin
        start = twin.tumours_world()[env.unwrapped.target_tumour].mean(axis=0)
        zero = np.zeros(6, dtype=np.float32)
        for _ in range(25):  # 1 s: a quarter period in, the pull is half its peak
            _, _, _, _, info = env.step(zero)
        end = twin.tumours_world()[env.unwrapped.target_tumour].mean(axis=0)
        moved[env_id] = end - start
        accel = info["gt"]["external_acceleration"]
        env.close()
        assert (accel[1] > 1.0) == (env_id == "lustwin/Track-v0")
    assert moved["lustwin/Track-v0"][1] > 1e-3  # caudal, > 1 mm
    assert np.linalg.norm(moved["lustwin/FindTumour-v0"]) < 2e-4


def test_async_vector_env_steps_two_processes():
    # "module:id" makes a spawned worker import the module that registers the ids.
    fns = [lambda: gym.make("scenarios.envs:lustwin/FindTumour-v0", render_mode="rgb_array")] * 2
    envs = gym.vector.AsyncVectorEnv(fns, context="spawn")
    try:
        obs, info = envs.reset(seed=[0, 1])
        assert obs["laparoscope"].shape == (2, 72, 128, 3)
        assert not np.array_equal(obs["joints"][0], obs["joints"][1])
        for _ in range(3):
            obs, rewards, terminated, truncated, info = envs.step(envs.action_space.sample())
        assert envs.observation_space.contains(obs)
        assert np.all(np.isfinite(rewards)) and "gt" in info
    finally:
        envs.close()


def test_registration_is_idempotent():
    import importlib

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.reload(scenarios.envs)
    assert set(ENV_IDS) <= set(gym.registry)
