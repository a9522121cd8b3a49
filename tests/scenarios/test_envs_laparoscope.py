"""Optional laparoscope actions of the envs, and envs on a generated patient."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import scenarios.envs  # noqa: F401
from twin.sim import LaparoscopeCommand, ProbeCommand

FAST = {"observe_laparoscope": False, "gt": "no_laparoscope_images"}


@pytest.mark.parametrize("mode", ["rate", pytest.param("target_pose", marks=pytest.mark.slow)])
def test_env_checker_passes_with_laparoscope_actions(mode):
    env = gym.make("lustwin/FindTumour-v0", laparoscope_actions=True, action_mode=mode,
                   **FAST)
    assert env.action_space.shape == (10,)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()


def test_laparoscope_actions_move_the_camera_and_are_off_by_default():
    assert gym.make("lustwin/Track-v0", **FAST).action_space.shape == (6,)
    env = gym.make("lustwin/Track-v0", laparoscope_actions=True, **FAST)
    _, info = env.reset(seed=0)
    T0 = info["gt"]["T_world_cam"].copy()
    for _ in range(5):  # pivot x at full rate, the probe held
        *_, info = env.step(np.array([0] * 6 + [1, 0, 0, 0], np.float32))
    T1 = info["gt"]["T_world_cam"]
    assert not np.allclose(T0[:3, :3], T1[:3, :3])
    lap = env.unwrapped.laparoscope_target
    assert lap.pivot_x > 0 and abs(lap.pivot_y - LaparoscopeCommand().pivot_y) < 0.05
    # Same seed, same actions: the same camera path.
    env.reset(seed=0)
    for _ in range(5):
        *_, info2 = env.step(np.array([0] * 6 + [1, 0, 0, 0], np.float32))
    np.testing.assert_array_equal(info2["gt"]["T_world_cam"], T1)
    with pytest.raises(ValueError, match=r"\(10,\)"):
        env.step(np.zeros(6, np.float32))
    env.close()


def test_target_pose_laparoscope_actions_reach_the_commanded_pose():
    env = gym.make("lustwin/FindTumour-v0", laparoscope_actions=True,
                   action_mode="target_pose", **FAST)
    env.reset(seed=1)
    u = env.unwrapped
    want = LaparoscopeCommand(0.05, -0.04, 0.1, 0.2)
    a = np.concatenate([u.normalise_pose(ProbeCommand(*u.probe_target)),
                        u.normalise_laparoscope(want)])
    env.step(a)
    got = u.laparoscope_target
    np.testing.assert_allclose([got.pivot_x, got.pivot_y, got.insertion, got.roll],
                               [want.pivot_x, want.pivot_y, want.insertion, want.roll],
                               atol=1e-6)
    env.close()


@pytest.mark.slow
def test_env_on_a_generated_patient():
    env = gym.make("lustwin/FindTumour-v0", patient_seed=3, **FAST)
    obs, info = env.reset(seed=0)
    default = gym.make("lustwin/FindTumour-v0", **FAST)
    _, info_d = default.reset(seed=0)
    assert info["gt"]["liver_vertices_cam"].shape != info_d["gt"]["liver_vertices_cam"].shape \
        or not np.allclose(info["gt"]["liver_vertices_cam"], info_d["gt"]["liver_vertices_cam"])
    env.step(env.action_space.sample())
    env.close()
    default.close()
