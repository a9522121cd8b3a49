"""`lustwin record`: GT sequences of a scenario on disk, in parallel, resumable.

Each episode builds a fresh twin, runs the scenario's scripted surgery, and writes its
frames in the `lustwin-gt` format of `scenarios.dataset` (docs/recording.md), which also
reads them back (`load_dataset`, `load_episode`, re-exported here). When the scenario
names estimators (`[estimators]`), they run on what `[sensors]` says they see, and their
per-frame estimates are written next to the GT (`estimates.jsonl`).

Each episode is recorded into a hidden `.episode_0000.partial` folder and renamed to
`episode_0000` when it is complete, so an interruption loses only the episodes in
flight; a re-run skips finished episodes and redoes the rest. Episodes run in a
spawn-context process pool (one twin and one EGL context per process) or as Ray tasks.
Nothing is pickled to disk (`allow_pickle=False`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from scenarios.dataset import (
    FORMAT,
    FORMAT_VERSION,
    IMAGE_DIRS,
    READ_VERSIONS,
    VIDEO_STREAMS,
    Episode,
    Video,
    dataset_version,
    estimate_row,
    gt_row,
    load_dataset,
    load_episode,
    write_frame,
    write_json,
)
from scenarios.scenario import (
    FrameFormat,
    LeverMode,
    PolicyKind,
    Scenario,
    ScenarioError,
    scenario_from_dict,
    scenario_to_dict,
)

# The reader's names, importable from here as before the split into scenarios.dataset.
__all__ = ["FORMAT", "FORMAT_VERSION", "READ_VERSIONS", "Episode", "advance",
           "episode_seeds", "load_dataset", "load_episode", "randomised_scenario", "record",
           "record_episode", "scenario_patient", "scene_config", "sweep_policy"]




def episode_seeds(scenario: Scenario, index: int) -> dict[str, int]:
    """Seeds of episode `index` from `SeedSequence(seed, (index,))`: textures, speckle, the
    scenario's randomisation and the sensors' noise (each word as before the next existed:
    `generate_state` words do not depend on how many are asked for)."""
    twin_seed, us_seed, rand_seed, sensor_seed = np.random.SeedSequence(
        scenario.seed, spawn_key=(index,)).generate_state(4, np.uint32)
    return {"root": scenario.seed, "spawn_key": index, "twin": int(twin_seed),
            "ultrasound": int(us_seed), "randomise": int(rand_seed),
            "sensors": int(sensor_seed)}


def _front_tumour_xz(patient) -> tuple[float, float]:
    """Preop (x, z) of the tumour nearest the right lobe's front (ContactSweep's centre)."""
    c = np.array([t.vertices.mean(axis=0)[[0, 2]] for t in patient.tumours])
    x, z = c[np.argmin(np.linalg.norm(c - np.array([0.025, 0.0]), axis=1))]
    return float(x), float(z)


def randomised_scenario(scenario: Scenario, seed: int, patient
                        ) -> tuple[Scenario, dict[str, float]]:
    """The episode's scenario with the `[randomise]` draws applied, and the draws.

    Each randomised key is drawn uniformly, in the order of `RandomiseSpec`'s fields,
    from `default_rng(seed)` (the episode's "randomise" seed); nothing is drawn when
    no key is randomised, so such a scenario is unchanged.
    """
    rz = scenario.randomise
    rng = np.random.default_rng(seed)
    draws: dict[str, float] = {}
    sc, pr, lp = scenario.scene, scenario.probe, scenario.laparoscope
    if rz.force_target is not None:
        draws["force_target"] = float(rng.uniform(*rz.force_target))
        pr = dataclasses.replace(pr, force_target=draws["force_target"])
    if rz.period is not None:
        draws["period"] = float(rng.uniform(*rz.period))
        pr = dataclasses.replace(pr, period=draws["period"])
    if rz.centre_jitter is not None:
        cx, cz = pr.centre_xz if pr.centre_xz is not None else _front_tumour_xz(patient)
        dx, dz = rng.uniform(-rz.centre_jitter, rz.centre_jitter, 2)
        draws["centre_x"], draws["centre_z"] = float(cx + dx), float(cz + dz)
        pr = dataclasses.replace(pr, centre_xz=(draws["centre_x"], draws["centre_z"]))
    if rz.laparoscope_jitter is not None:
        dx, dy = rng.uniform(-rz.laparoscope_jitter, rz.laparoscope_jitter, 2)
        draws["laparoscope_pivot_x"] = float(lp.pivot_x + dx)
        draws["laparoscope_pivot_y"] = float(lp.pivot_y + dy)
        lp = dataclasses.replace(lp, pivot_x=draws["laparoscope_pivot_x"],
                                 pivot_y=draws["laparoscope_pivot_y"])
    if rz.deformation_strength is not None:
        draws["deformation_strength"] = float(rng.uniform(*rz.deformation_strength))
        sc = dataclasses.replace(sc, deformation_strength=draws["deformation_strength"])
    if rz.tumour_scale is not None:
        draws["tumour_scale"] = float(rng.uniform(*rz.tumour_scale))
        sc = dataclasses.replace(sc, tumour_scale=draws["tumour_scale"])
    return dataclasses.replace(scenario, scene=sc, probe=pr, laparoscope=lp), draws


def scene_config(scenario: Scenario):
    """The twin's `SceneConfig` for `scenario` (intrinsics, deformation, tumour growth)."""
    from twin.camera import CameraIntrinsics
    from twin.config import SceneConfig

    sc = scenario.scene
    return SceneConfig(intrinsics=CameraIntrinsics.laparoscope(scale=sc.image_scale),
                       deformation=sc.deformation, deformation_strength=sc.deformation_strength,
                       tumour_scale=sc.tumour_scale)


_PATIENTS: dict[int | None, Any] = {}


def scenario_patient(seed: int | None):
    """The scenario's patient, built once per process."""
    if seed not in _PATIENTS:
        from twin.anatomy import default_patient
        from twin.anatomy.generator import generate_patient

        _PATIENTS[seed] = default_patient() if seed is None else generate_patient(seed)
    return _PATIENTS[seed]


def sweep_policy(twin, scenario: Scenario):
    """The scenario's scripted probe policy on `twin`."""
    from scenarios.policies import ContactSweep

    pr = scenario.probe
    if pr.policy is not PolicyKind.CONTACT_SWEEP:  # the only policy today
        raise ValueError(f"unknown policy {pr.policy}")
    return ContactSweep(twin, force_target=pr.force_target, period=pr.period,
                        centre_xz=pr.centre_xz, radii_xz=pr.radii_xz)


def advance(twin, policy, scenario: Scenario, steps: int) -> None:
    """`steps` physics steps of the scripted surgery: the laparoscope's motion, the policy
    on the measured contact force, lever l2 as the scenario says."""
    pr, lap, dt = scenario.probe, scenario.laparoscope, twin.config.timestep
    for _ in range(steps):
        t = twin.time
        twin.set_laparoscope(lap.command(t))
        cmd = policy(t, twin.contact()[1], dt)
        if pr.lever_l2 is LeverMode.MOVED:
            l2 = pr.lever_l2_amplitude * math.sin(2 * math.pi * t / pr.lever_l2_period)
            cmd = dataclasses.replace(cmd, lever_l2=l2)
        twin.set_probe(cmd)
        twin.step()


def record_episode(scenario: Scenario, index: int, folder: Path,
                   on_frame: Callable[[], None] | None = None) -> dict[str, Any]:
    """Run episode `index` of `scenario` and write it into the new folder `folder`.

    Returns:
        Its `episode.json` mapping (written by the caller, which makes the episode final).
    """
    from scenarios.sensors import EstimationLoop, estimator_factory
    from twin.gt import ground_truth, ultrasound_ground_truth
    from twin.render import LaparoscopeRenderer
    from twin.sim import Twin
    from twin.ultrasound import UltrasoundProbe

    seeds = episode_seeds(scenario, index)
    version = dataset_version(scenario)
    patient = scenario_patient(scenario.patient.seed)
    scenario, draws = randomised_scenario(scenario, seeds["randomise"], patient)
    rc = scenario.record
    streams = rc.streams
    mp4 = rc.frames is FrameFormat.MP4
    folder.mkdir(parents=True)
    for s in streams:
        if not (mp4 and s in VIDEO_STREAMS):
            (folder / IMAGE_DIRS[s]).mkdir()
    cfg = scene_config(scenario)
    twin = Twin(patient=patient, config=cfg, seed=seeds["twin"])
    policy = sweep_policy(twin, scenario)
    probe = UltrasoundProbe(twin, seed=seeds["ultrasound"])
    loop = EstimationLoop(scenario, cfg, seeds["sensors"],
                          estimator_factory(scenario.estimators))
    steps, n_frames = rc.steps_per_frame, rc.n_frames
    videos = {s: Video(folder / f"{IMAGE_DIRS[s]}.mp4", rc.frame_rate)
              for s in VIDEO_STREAMS if mp4 and s in streams}
    twin.set_laparoscope(scenario.laparoscope.command(twin.time))
    est_file = (folder / "estimates.jsonl").open("w") if loop.estimates else None
    try:
        with LaparoscopeRenderer(twin, show_shaft=scenario.scene.show_shaft) as renderer, \
                (folder / "gt.jsonl").open("w") as gt_file:
            for k in range(n_frames):
                advance(twin, policy, scenario, steps)
                frame = renderer.render()
                us = probe.frame()
                gt = ground_truth(twin, frame) | ultrasound_ground_truth(us)
                rgb = loop.sense_rgb(frame.rgb)
                write_frame(folder, k, streams, videos, rgb, frame, us, gt)
                row = gt_row(k, gt, float(us.coupled_fraction), bool(us.tumour_mask.any()))
                gt_file.write(json.dumps(row, allow_nan=False) + "\n")
                if est_file is not None:
                    res = loop.update(twin, rgb, frame.mask_head, frame.mask_shaft)
                    est_file.write(json.dumps(estimate_row(k, twin.time, res),
                                              allow_nan=False) + "\n")
                if on_frame is not None:
                    on_frame()
    finally:
        for v in videos.values():
            v.close()
        if est_file is not None:
            est_file.close()
    intr = cfg.intrinsics
    meta = {"format": FORMAT, "format_version": version, "index": index,
            "scenario": scenario.name, "seeds": seeds, "randomised": draws,
            "frames": n_frames, "frame_rate": rc.frame_rate, "steps_per_frame": steps,
            "timestep": cfg.timestep, "image_size": [intr.width, intr.height],
            "us_size": [int(probe.geometry.n_u), int(probe.geometry.n_v)],
            "streams": sorted(s.value for s in streams), "frame_format": rc.frames.value,
            "tumours": len(twin.tumours_intraop),
            "label_names": {str(k): v for k, v in probe.label_names.items()}}
    if version >= 2:
        meta["estimates"] = loop.estimates
        meta["estimator"] = loop.description
    return meta


def _finished(folder: Path, scenario: Scenario) -> dict[str, Any] | None:
    """The episode's `episode.json` if it is a finished episode of this scenario."""
    try:
        meta = json.loads((folder / "episode.json").read_text())
    except (OSError, ValueError):
        return None
    ok = (meta.get("format_version") == dataset_version(scenario)
          and meta.get("frames") == scenario.record.n_frames)
    return meta if ok else None


def _partial(out_dir: Path, index: int) -> Path:
    return out_dir / f".episode_{index:04d}.partial"


def _finish(out_dir: Path, index: int, meta: dict[str, Any]) -> None:
    """Make a complete partial folder final: episode.json, then one rename."""
    tmp = _partial(out_dir, index)
    write_json(tmp / "episode.json", meta)
    final = out_dir / f"episode_{index:04d}"
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)


# ---------------------------------------------------------------- workers
def _pool_task(sdict: dict[str, Any], index: int, out_dir: str) -> dict[str, Any]:
    """One episode in a pool worker (a spawned process: its own twin and EGL context)."""
    scenario = scenario_from_dict(sdict)
    return record_episode(scenario, index, _partial(Path(out_dir), index))


def _bytes_task(sdict: dict[str, Any], index: int) -> tuple[dict[str, Any], dict[str, bytes]]:
    """One episode recorded in a temporary folder, returned as (meta, {relpath: bytes}):
    a Ray worker need not share a file system with the driver."""
    scenario = scenario_from_dict(sdict)
    with tempfile.TemporaryDirectory(prefix="lustwin-record-") as tmp:
        folder = Path(tmp) / "episode"
        meta = record_episode(scenario, index, folder)
        files = {p.relative_to(folder).as_posix(): p.read_bytes()
                 for p in sorted(folder.rglob("*")) if p.is_file()}
    return meta, files


def _unpack(out_dir: Path, index: int, files: dict[str, bytes]) -> None:
    folder = _partial(out_dir, index)
    for rel, data in files.items():
        path = folder / rel
        if ".." in Path(rel).parts or Path(rel).is_absolute():
            raise ValueError(f"refusing the file name {rel!r} from a worker")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise RuntimeError("--ray needs Ray: pip install 'lustwin[ray]' (the `ray` extra)"
                           ) from None
    return ray


def record(scenario: Scenario, episodes: int, out_dir: Path, progress: bool = True,
           workers: int | None = None, ray_address: str | None = None) -> Path:
    """Record `episodes` episodes of `scenario` into `out_dir`, resuming a previous run.

    Episode i uses the seeds `episode_seeds(scenario, i)` and nothing else, so a
    resumed, extended or parallel dataset equals one recorded in a single run.

    Args:
        scenario: the validated scenario.
        episodes: number of episodes (>= 1); finished ones already in `out_dir` are kept.
        out_dir: the dataset folder (created).
        progress: show a tqdm progress bar (of frames in one process, else of episodes).
        workers: local processes (a spawn-context pool); None: one per CPU core; 1
            records in this process. Never more than the episodes left to record.
        ray_address: run the episodes as Ray tasks on this cluster ("auto", "ray://...",
            or "local" for a local `ray.init()`) instead of the local pool.

    Returns:
        The path of `out_dir/manifest.json`.

    Raises:
        ValueError: `out_dir` holds a dataset of another scenario or format version.
        RuntimeError: `ray_address` is given and Ray is not installed.
    """
    from tqdm import tqdm

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    ray = _import_ray() if ray_address is not None else None
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest_path = out_dir / "manifest.json"
    sdict = scenario_to_dict(scenario)
    version = dataset_version(scenario)
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        if old.get("format_version") != version or old.get("scenario") != sdict:
            raise ValueError(f"{out_dir} holds a dataset of another scenario or format "
                             f"version; record into an empty folder")
    manifest = {"format": FORMAT, "format_version": version, "scenario": sdict,
                "seed": scenario.seed, "episodes": []}
    todo, done = [], {}
    for i in range(episodes):
        meta = _finished(out_dir / f"episode_{i:04d}", scenario)
        if meta is None:
            todo.append(i)
        else:
            done[i] = meta
    for p in out_dir.glob(".episode_*.partial"):  # left by an interrupted run
        shutil.rmtree(p)
    for i in todo:  # an old-style partial episode (no episode.json): redo it
        if (out_dir / f"episode_{i:04d}").exists():
            shutil.rmtree(out_dir / f"episode_{i:04d}")

    def finished(i: int, meta: dict[str, Any]) -> None:
        _finish(out_dir, i, meta)
        done[i] = meta
        manifest["episodes"] = [_entry(done[j]) for j in sorted(done)]
        write_json(manifest_path, manifest)

    n_workers = min(len(todo), workers or os.cpu_count() or 1)
    n = scenario.record.n_frames
    if ray is not None and todo:
        _record_ray(ray, ray_address, sdict, todo, out_dir, finished, progress, scenario.name)
    elif n_workers <= 1:
        with tqdm(total=len(todo) * n, desc=f"record {scenario.name}", unit="frame",
                  disable=not progress) as bar:
            for i in todo:
                finished(i, record_episode(scenario, i, _partial(out_dir, i),
                                           lambda: bar.update(1)))
    else:
        _record_pool(n_workers, sdict, todo, out_dir, finished, progress, scenario.name)
    manifest["episodes"] = [_entry(done[j]) for j in sorted(done)]
    write_json(manifest_path, manifest)
    return manifest_path


def _record_pool(n_workers: int, sdict, todo, out_dir: Path, finished, progress: bool,
                 name: str) -> None:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from tqdm import tqdm

    # spawn: an EGL context (or a half-initialised MuJoCo) does not survive a fork.
    with ProcessPoolExecutor(n_workers, mp_context=mp.get_context("spawn")) as pool, \
            tqdm(total=len(todo), desc=f"record {name} ({n_workers} processes)",
                 unit="episode", disable=not progress) as bar:
        futures = {pool.submit(_pool_task, sdict, i, str(out_dir)): i for i in todo}
        try:
            pending = set(futures)
            while pending:
                ready, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in ready:
                    finished(futures[f], f.result())
                    bar.update(1)
        except BaseException:
            # Finished episodes are already final; drop the queue, keep nothing partial.
            for f in futures:
                f.cancel()
            raise


def _record_ray(ray, address: str, sdict, todo, out_dir: Path, finished, progress: bool,
                name: str) -> None:
    from tqdm import tqdm

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=None if address == "local" else address,
                 log_to_driver=False, include_dashboard=False)
    try:
        task = ray.remote(num_cpus=1)(_bytes_task)
        refs = {task.remote(sdict, i): i for i in todo}
        with tqdm(total=len(todo), desc=f"record {name} (ray)", unit="episode",
                  disable=not progress) as bar:
            pending = list(refs)
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                i = refs[ready[0]]
                meta, files = ray.get(ready[0])
                _unpack(out_dir, i, files)
                finished(i, meta)
                bar.update(1)
    finally:
        if started_here:
            ray.shutdown()


def _entry(meta: dict[str, Any]) -> dict[str, Any]:
    return {"dir": f"episode_{meta['index']:04d}", "index": meta["index"],
            "seeds": meta["seeds"], "randomised": meta.get("randomised", {}),
            "frames": meta["frames"]}


# -------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `lustwin record`."""
    parser.add_argument("scenario", help="a scenario .toml file or a shipped scenario's name")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--out", required=True,
                        help="dataset folder (created; resumed if present)")
    parser.add_argument("--workers", type=int, default=None,
                        help="local processes (default: one per CPU core; 1: in this one)")
    parser.add_argument("--ray", metavar="ADDRESS", default=None,
                        help="run the episodes as Ray tasks on this cluster ('auto', "
                             "'ray://host:10001', or 'local'); needs the `ray` extra")
    parser.add_argument("--frames", choices=[f.value for f in FrameFormat], default=None,
                        help="store RGB and B-mode frames as PNG or MP4 (default: the "
                             "scenario's [record] frames)")


def run(args: argparse.Namespace) -> int:
    """`lustwin record SCENARIO --episodes N --out DIR`."""
    from scenarios.scenario import load_scenario

    try:
        scenario = load_scenario(args.scenario)
        if args.frames is not None:
            scenario = dataclasses.replace(scenario, record=dataclasses.replace(
                scenario.record, frames=FrameFormat(args.frames)))
        manifest = record(scenario, episodes=args.episodes, out_dir=Path(args.out),
                          progress=True, workers=args.workers, ray_address=args.ray)
    except (ScenarioError, RuntimeError, ValueError) as e:
        print(f"lustwin record: {e}", file=sys.stderr)
        return 2
    print(f"recorded into {manifest.parent} (manifest: {manifest.name})")
    return 0
