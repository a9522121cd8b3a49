"""Train stable-baselines3 PPO on lustwin/FindTumour-v0 from low-resolution observations
and compare it with a random policy on the same evaluation seeds.

Needs the `rl` extra (`pip install -e '.[rl]'`: stable-baselines3 and torch); torch and
SB3 are imported only here. The policy sees what a real set-up senses, at low
resolution: the B-mode image area-downsampled to 12x8 pixels, the six probe joint
encoders and the force sensor, flattened into one vector (no laparoscope image, so the
env skips the laparoscope render). Episodes are cut at 60 steps (2.4 s of surgery) for
training and evaluation alike.

    python examples/ppo_find_tumour.py --timesteps 15000 --out out/ppo_find_tumour

writes `model.zip` and `result.json` (mean evaluation return of PPO and of uniform
random actions, with their per-episode returns). See docs/envs.md for measured figures.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import scenarios.envs  # noqa: F401  (registers the ids)
from scenarios.envs.base import FORCE_RANGE

ENV_ID = "lustwin/FindTumour-v0"
EPISODE_STEPS = 60
US_SHAPE = (12, 8)


class FlatSensors(gym.ObservationWrapper):
    """The Dict observation as one float32 vector in about [-1, 1]: the six joints
    scaled to their limits, the force over the sensor's range, the B-mode pixels / 255."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        joints = env.observation_space["joints"]
        self._lo, self._hi = joints.low.astype(np.float64), joints.high.astype(np.float64)
        n = 6 + 1 + US_SHAPE[0] * US_SHAPE[1]
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (n,), np.float32)

    def observation(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        j = 2.0 * (obs["joints"] - self._lo) / (self._hi - self._lo) - 1.0
        f = obs["force"] / FORCE_RANGE
        us = obs["ultrasound"].ravel() / 255.0
        return np.clip(np.concatenate([j, f, us]), -1.0, 1.0).astype(np.float32)


def make_env() -> gym.Env:
    """FindTumour with the low-resolution sensors, no laparoscope render, 60-step episodes."""
    env = gym.make(ENV_ID, max_episode_steps=EPISODE_STEPS, observe_laparoscope=False,
                   gt="no_laparoscope_images", us_obs_shape=US_SHAPE)
    return FlatSensors(env)


def evaluate(env: gym.Env, act, seeds: list[int]) -> list[float]:
    """Return of one episode per seed with `act(obs) -> action`."""
    returns = []
    for s in seeds:
        obs, _ = env.reset(seed=s)
        total, done = 0.0, False
        while not done:
            obs, r, terminated, truncated, _ = env.step(act(obs))
            total += float(r)
            done = terminated or truncated
        returns.append(total)
    return returns


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--timesteps", type=int, default=15000, help="PPO env steps (15000)")
    p.add_argument("--eval-episodes", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="out/ppo_find_tumour")
    args = p.parse_args(argv)

    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env()
    model = PPO("MlpPolicy", env, n_steps=512, batch_size=64, n_epochs=10,
                learning_rate=3e-4, gamma=0.98, seed=args.seed, device="cpu", verbose=1)
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.timesteps)
    train_s = time.perf_counter() - t0
    model.save(out / "model.zip")

    # Evaluation seeds are disjoint from the training resets (which continue seed 0's stream).
    seeds = [10_000 + i for i in range(args.eval_episodes)]
    ppo = evaluate(env, lambda o: model.predict(o, deterministic=True)[0], seeds)
    rng = np.random.default_rng(args.seed)
    rand = evaluate(env, lambda o: rng.uniform(-1, 1, 6).astype(np.float32), seeds)
    result = {"env": ENV_ID, "episode_steps": EPISODE_STEPS, "timesteps": args.timesteps,
              "train_s": round(train_s, 1),
              "train_steps_per_s": round(args.timesteps / train_s, 1),
              "eval_seeds": seeds,
              "ppo_mean_return": round(float(np.mean(ppo)), 3),
              "random_mean_return": round(float(np.mean(rand)), 3),
              "ppo_returns": [round(x, 3) for x in ppo],
              "random_returns": [round(x, 3) for x in rand]}
    (out / "result.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
