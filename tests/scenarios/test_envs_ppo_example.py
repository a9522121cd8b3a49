"""The PPO example's observation wrapper and evaluation loop (without training: no torch)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "ppo_find_tumour.py"


def _example():
    spec = importlib.util.spec_from_file_location("ppo_find_tumour", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_example_imports_no_torch_and_its_flat_observation_fits_its_space():
    had_torch = "torch" in sys.modules
    ex = _example()
    assert had_torch or "torch" not in sys.modules  # torch only inside main()
    env = ex.make_env()
    obs, _ = env.reset(seed=0)
    assert obs.shape == (6 + 1 + 12 * 8,) and env.observation_space.contains(obs)
    # Joints scaled to [-1, 1], force 0 before contact, B-mode pixels in [0, 1].
    assert obs[6] == 0.0 and np.all(obs[7:] >= 0)
    env.close()


@pytest.mark.slow
def test_example_evaluation_runs_60_step_episodes():
    ex = _example()
    env = ex.make_env()
    push = np.array([0, 0, 1, 0, 0, 0], np.float32)
    returns = ex.evaluate(env, lambda o: push, seeds=[0])
    assert len(returns) == 1 and np.isfinite(returns[0])
    assert env.unwrapped.twin.time > 2.3  # the 60-step (2.4 s) cut
    env.close()
