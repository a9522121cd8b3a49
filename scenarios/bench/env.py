"""`lustwin bench env`: gymnasium env steps per second beside the bare twin's physics.

Every figure comes from one run on one machine, so ratios cancel a shared machine's
noise. The probe is first pushed onto the liver (rate actions, insertion at full
speed for 0.8 s) so that contacts are part of every measured step; the measured
steps then hold the pose (zero rates). A rendering step is one laparoscope frame and
one ultrasound slice (with and without the mask/depth pass of the full GT).

Issue 8's speed targets are per core: one rendering env on one core, and two processes
on two cores. The one-core figures pin this process (and the threads its renderer
starts, Mesa's llvmpipe among them) to one CPU; the parallel envs pin each worker
process to a CPU of its own, round-robin over the CPUs this process may use.
"""

from __future__ import annotations

import contextlib
import functools
import multiprocessing
import os
from collections.abc import Iterator

import gymnasium as gym
import numpy as np

import scenarios.envs  # noqa: F401  (registers the ids)
from scenarios.bench import rate
from twin.camera import CameraIntrinsics

ENV_ID = "scenarios.envs:lustwin/FindTumour-v0"
_PUSH = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0], dtype=np.float32)
_PUSH_STEPS = 20



@contextlib.contextmanager
def _one_core() -> Iterator[None]:
    """Run the block on the first CPU this process may use (threads started inside it
    inherit that); the CPU set is restored after."""
    allowed = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(allowed)})
    try:
        yield
    finally:
        os.sched_setaffinity(0, allowed)


def _make(scale: float, render: bool, full_gt: bool) -> gym.Env:
    return gym.make(ENV_ID, intrinsics=CameraIntrinsics.laparoscope(scale=scale),
                    observe_laparoscope=render,
                    gt="full" if full_gt else "no_laparoscope_images")


def _worker_env(scale: float, cpu: int) -> gym.Env:
    """A rendering env for a vector-env worker process, pinned to `cpu`. AsyncVectorEnv also
    calls the first env function in the parent (for the spaces): that one is not pinned."""
    if multiprocessing.parent_process() is not None:
        os.sched_setaffinity(0, {cpu})
    return _make(scale, True, False)


def _envrate(scale: float, render: bool, full_gt: bool, n: int
              ) -> tuple[float, float, float]:
    """(env steps/s, mean contact force N over the measured steps, bare twin physics
    for one env step per s on the same pressed state) of one env."""
    env = _make(scale, render, full_gt)
    env.reset(seed=0)
    for _ in range(_PUSH_STEPS):
        env.step(_PUSH)
    zero = np.zeros(6, dtype=np.float32)
    forces: list[float] = []

    def step() -> None:
        forces.append(env.step(zero)[4]["contact_force"])

    steps_per_s = rate(step, n)
    twin = env.unwrapped.twin
    bare = rate(lambda: twin.step(env.unwrapped.options.frame_skip), n)
    env.close()
    return steps_per_s, float(np.mean(forces)), bare


def _vector_rate(scale: float, n_envs: int, n: int) -> float:
    """Env steps/s summed over `n_envs` rendering envs in their own processes."""
    cpus = sorted(os.sched_getaffinity(0))
    fns = [functools.partial(_worker_env, scale, cpus[i % len(cpus)]) for i in range(n_envs)]
    envs = gym.vector.AsyncVectorEnv(fns, context="spawn")
    try:
        envs.reset(seed=list(range(n_envs)))
        push = np.repeat(_PUSH[None], n_envs, axis=0)
        for _ in range(_PUSH_STEPS):
            envs.step(push)
        zero = np.zeros((n_envs, 6), dtype=np.float32)
        return n_envs * rate(lambda: envs.step(zero), n)
    finally:
        envs.close()


def bench_env(quick: bool = False) -> dict:
    """Env steps/s with and without rendering, one env (on all cores and on one) and two
    and four in parallel (on a machine with fewer cores than four, four processes share
    them; speedups are against the one-core env), and the bare twin's physics for one
    env step (`frame_skip` timesteps), all in the same run.

    Returns:
        A flat dict of figures; `*_steps_per_s` are env steps (40 ms of physics each).
    """
    n = 15 if quick else 60
    scale = 0.25  # 480x270, the target resolution
    frame_skip = scenarios.envs.EnvOptions().frame_skip
    no_render, f0, bare = _envrate(scale, render=False, full_gt=False, n=n)
    render, f1, _ = _envrate(scale, render=True, full_gt=False, n=n)
    render_gt, _, _ = _envrate(scale, render=True, full_gt=True, n=n)
    with _one_core():
        one_core, _, _ = _envrate(scale, render=True, full_gt=False, n=n)
    small, _, _ = _envrate(1 / 15, render=True, full_gt=True, n=n)
    two = _vector_rate(scale, 2, n)
    four = _vector_rate(scale, 4, n)
    return {
        "cpu_cores": os.cpu_count(),
        "frame_skip": frame_skip,
        "image": "480x270",
        "mean_contact_force_N": round(0.5 * (f0 + f1), 2),
        "bare_twin_steps_per_s": round(bare, 1),
        "env_no_render_steps_per_s": round(no_render, 1),
        "env_render_steps_per_s": round(render, 1),
        "env_render_full_gt_steps_per_s": round(render_gt, 1),
        "env_render_full_gt_128x72_steps_per_s": round(small, 1),
        "env_render_one_core_steps_per_s": round(one_core, 1),
        "async_2_env_render_steps_per_s": round(two, 1),
        # Issue 8: two processes on two cores against one env on one core.
        "async_2_speedup": round(two / one_core, 2),
        "async_4_env_render_steps_per_s": round(four, 1),
        "async_4_speedup": round(four / one_core, 2),
        # Share of a rendering env step spent in the twin's physics.
        "physics_share_of_render_step": round(render / bare, 2),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(bench_env(quick=bool(os.environ.get("QUICK"))), indent=2))
