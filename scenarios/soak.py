"""`lustwin soak --steps N`: random actions through every env, across resets and patients.

One env per (task, patient) pair is built first (the shipped default patient and
generated ones); then episodes run round-robin over them, each from `reset(seed=k)`
with uniform random actions until it terminates or its time limit truncates it. It
counts non-finite values (observations, rewards, GT poses), instability resets
(`info["unstable"]`, truncated episodes after `twin.sim.SimulationUnstable`) and
exceptions, and measures env steps per second and the growth of the resident set
after warm-up (from /proc/self/statm), split, where malloc is glibc's, into the heap's
bytes in use and its free but retained bytes (mallinfo2): a leak grows the first,
allocator fragmentation only the second. Prints JSON.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import json
import os
import sys
import time
from typing import Any

TASKS = ("lustwin/FindTumour-v0", "lustwin/Sweep-v0", "lustwin/Track-v0")


def resident_mb() -> float:
    """Resident set size of this process, MB (Linux /proc/self/statm; NaN elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
    except (OSError, ValueError, IndexError):
        return float("nan")
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


class _MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]


def heap_mb() -> tuple[float, float]:
    """(in use, free but retained) MB of malloc's heap, all arenas, mmapped blocks in the
    first (glibc mallinfo2; NaN elsewhere)."""
    try:
        f = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return float("nan"), float("nan")
    f.restype = _MallInfo2
    m = f()
    return (m.uordblks + m.hblkhd) / 2**20, m.fordblks / 2**20


def _finite(x: Any) -> bool:
    import numpy as np

    if isinstance(x, dict):
        return all(_finite(v) for v in x.values())
    a = np.asarray(x)
    return not np.issubdtype(a.dtype, np.floating) or bool(np.isfinite(a).all())


def soak(steps: int = 10_000, patients: tuple[int | None, ...] = (None, 1),
         warmup_steps: int = 300, seed: int = 0, render: bool = True,
         progress: bool = False, tasks: tuple[str, ...] = TASKS) -> dict[str, Any]:
    """Run `steps` random env steps; returns the figures (see the module docstring).

    Args:
        steps: env steps measured after the warm-up.
        patients: None for the shipped default patient, integers for generated ones.
        warmup_steps: steps run (shared among the envs) before the memory baseline is
            taken, so that caches and GL buffers exist.
        seed: reset seeds are seed, seed + 1, ... and the action generator's seed.
        render: observe the laparoscope (128x72) and the full GT (masks, depth); else
            ultrasound and joints only.
        progress: print a line per 1000 steps to stderr.
        tasks: the env ids.
    """
    import gymnasium as gym
    import numpy as np

    import scenarios.envs  # noqa: F401  (registers the ids)

    kw = {} if render else {"observe_laparoscope": False, "gt": "no_laparoscope_images"}
    t0 = time.perf_counter()
    envs = [gym.make(task, patient_seed=p, **kw) for p in patients for task in tasks]
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    counts = {"episodes": 0, "non_finite": 0, "unstable_resets": 0, "exceptions": 0,
              "terminated": 0, "truncated": 0}
    reasons: list[str] = []
    state = {"env": -1, "obs": None}

    def new_episode() -> None:
        state["env"] = (state["env"] + 1) % len(envs)
        obs, info = envs[state["env"]].reset(seed=seed + counts["episodes"])
        counts["episodes"] += 1
        if not _finite(obs) or not _finite(info["gt"]["T_cam_head"]):
            counts["non_finite"] += 1

    def one_step() -> None:
        env = envs[state["env"]]
        try:
            obs, r, terminated, truncated, info = env.step(
                rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        except Exception as e:  # noqa: BLE001  (counted and reported, then a fresh episode)
            counts["exceptions"] += 1
            reasons.append(f"{type(e).__name__}: {e}"[:200])
            new_episode()
            return
        if info.get("unstable"):
            counts["unstable_resets"] += 1
            reasons.append(info.get("unstable_reason", "")[:200])
        elif not (_finite(obs) and np.isfinite(r) and _finite(info["gt"]["T_cam_head"])):
            counts["non_finite"] += 1
        if terminated or truncated:
            counts["terminated" if terminated else "truncated"] += 1
            new_episode()

    # Warm-up touches every env (each makes its GL context and buffers on first use),
    # then the round-robin starts afresh: the memory baseline is taken after both.
    for _ in envs:
        new_episode()
        for _ in range(max(1, warmup_steps // len(envs))):
            one_step()
    state["env"] = -1
    new_episode()
    rss0 = resident_mb()
    heap0 = heap_mb()
    samples = [rss0]
    t1 = time.perf_counter()
    for k in range(steps):
        one_step()
        if (k + 1) % 1000 == 0:
            samples.append(resident_mb())
            if progress:
                print(f"soak: {k + 1}/{steps} steps, {samples[-1]:.0f} MB", file=sys.stderr,
                      flush=True)
    wall = time.perf_counter() - t1
    rss1 = resident_mb()
    heap1 = heap_mb()
    for env in envs:
        env.close()
    return {
        "steps": steps, "warmup_steps": warmup_steps, "envs": len(envs),
        "tasks": list(tasks), "patients": ["default" if p is None else p for p in patients],
        "render": render, "build_s": round(build_s, 1),
        **counts,
        "first_failures": reasons[:5],
        "steps_per_s": round(steps / wall, 1),
        "rss_after_warmup_mb": round(rss0, 1), "rss_end_mb": round(rss1, 1),
        "rss_growth_mb": round(rss1 - rss0, 1),
        "rss_max_mb": round(max(samples + [rss1]), 1),
        "heap_in_use_growth_mb": round(heap1[0] - heap0[0], 1),
        "heap_free_growth_mb": round(heap1[1] - heap0[1], 1),
        "cpu_cores": os.cpu_count(),
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `lustwin soak`."""
    parser.add_argument("--steps", type=int, default=None,
                        help="env steps after warm-up (default 10000; 600 with --quick)")
    parser.add_argument("--quick", action="store_true", help="600 steps, 100 warm-up")
    parser.add_argument("--patients", type=int, default=2,
                        help="patients: the default one and N-1 generated (default 2)")
    parser.add_argument("--no-render", action="store_true",
                        help="no laparoscope images (ultrasound and joints only)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="also write the JSON to this file")


def run(args: argparse.Namespace) -> int:
    """Exit 0 when no step was non-finite, unstable or raised; 1 otherwise."""
    steps = args.steps if args.steps is not None else (600 if args.quick else 10_000)
    if steps < 1 or args.patients < 1:
        print("lustwin soak: --steps and --patients must be >= 1", file=sys.stderr)
        return 2
    patients = (None, *range(1, args.patients))
    result = soak(steps, patients, warmup_steps=100 if args.quick else 300, seed=args.seed,
                  render=not args.no_render, progress=True)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    bad = result["non_finite"] + result["unstable_resets"] + result["exceptions"]
    return 1 if bad else 0
