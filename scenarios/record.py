"""Dataset recording: GT sequences of a scenario on disk, and their reader.

Layout (format `lustwin-gt`, version `FORMAT_VERSION`; docs/recording.md):

    OUT/manifest.json                 format, version, scenario, root seed, finished episodes
    OUT/episode_0000/episode.json     this episode's seeds and counts; written last
    OUT/episode_0000/gt.jsonl         one JSON object of numbers per frame
    OUT/episode_0000/rgb/000000.png   laparoscope RGB              (stream "rgb")
    OUT/episode_0000/masks/000000.png 0 none, 1 head, 2 shaft      (stream "masks")
    OUT/episode_0000/depth/000000.npz depth float32 m, inf = none  (stream "depth")
    OUT/episode_0000/bmode/000000.png B-mode uint8                 (stream "ultrasound")
    OUT/episode_0000/labels/000000.npz us_labels, us_tumour_mask   (stream "labels")
    OUT/episode_0000/geometry/000000.npz liver_vertices_cam, tumour_<i>_cam ("geometry")

An episode is finished when its `episode.json` exists; a re-run skips finished
episodes and redoes a folder without one. Nothing is pickled (`allow_pickle=False`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from scenarios.policies import ContactSweep
from scenarios.scenario import (
    LeverMode,
    PolicyKind,
    Scenario,
    Stream,
    scenario_from_dict,
    scenario_to_dict,
)
from twin.anatomy import default_patient
from twin.anatomy.generator import generate_patient
from twin.camera import CameraIntrinsics
from twin.config import SceneConfig
from twin.gt import ground_truth, ultrasound_ground_truth
from twin.render import LaparoscopeRenderer
from twin.sim import Twin
from twin.ultrasound import UltrasoundProbe

FORMAT = "lustwin-gt"
FORMAT_VERSION = 1
# GT fields of gt.jsonl that are arrays, with their shapes (the rest are scalars).
_ARRAY_FIELDS = {"K": (3, 3), "dist": (5,), "T_world_cam": (4, 4), "T_cam_head": (4, 4),
                 "T_cam_shaft": (4, 4), "levers": (2,), "probe_joints": (6,),
                 "T_head_us": (4, 4), "us_scale": (2,)}
_SCALAR_FIELDS = ("frame", "time", "contact", "contact_force", "coupled", "coupled_fraction",
                  "tumour_in_slice")
_IMAGE_DIRS = {Stream.RGB: "rgb", Stream.MASKS: "masks", Stream.DEPTH: "depth",
               Stream.ULTRASOUND: "bmode", Stream.LABELS: "labels", Stream.GEOMETRY: "geometry"}


@dataclass(frozen=True, slots=True)
class Episode:
    """One recorded episode read back; a stream not recorded is None.

    Attributes:
        meta: the episode's `episode.json` (seeds, counts, sizes, label names).
        gt: per frame, the GT record of gt.jsonl (arrays as numpy, shapes as DESIGN.md).
        rgb: (T, H, W, 3) uint8.
        mask_head, mask_shaft: (T, H, W) bool.
        depth: (T, H, W) float32 m along +z of `cam`, inf where nothing is seen.
        bmode: (T, h, w) uint8 B-mode images.
        us_labels: (T, h, w) uint8; us_tumour_mask: (T, h, w) bool.
        liver_vertices_cam: (T, V, 3); tumours_cam: per frame, one (M, 3) per tumour.
    """

    meta: dict[str, Any]
    gt: list[dict[str, Any]]
    rgb: np.ndarray | None
    mask_head: np.ndarray | None
    mask_shaft: np.ndarray | None
    depth: np.ndarray | None
    bmode: np.ndarray | None
    us_labels: np.ndarray | None
    us_tumour_mask: np.ndarray | None
    liver_vertices_cam: np.ndarray | None
    tumours_cam: list[list[np.ndarray]] | None


def episode_seeds(scenario: Scenario, index: int) -> dict[str, int]:
    """Seeds of episode `index`: textures and speckle from `SeedSequence(seed, (index,))`."""
    twin_seed, us_seed = np.random.SeedSequence(scenario.seed, spawn_key=(index,)
                                                ).generate_state(2, np.uint32)
    return {"root": scenario.seed, "spawn_key": index, "twin": int(twin_seed),
            "ultrasound": int(us_seed)}


def _write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (a crash leaves the old file or none, never half of one)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, allow_nan=False))
    os.replace(tmp, path)


def _imwrite(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


def _gt_row(index: int, gt: dict[str, Any], us_fraction: float, tumour: bool) -> dict:
    row: dict[str, Any] = {"frame": index, "time": float(gt["time"]),
                           "contact": bool(gt["contact"]),
                           "contact_force": float(gt["contact_force"]),
                           "coupled": bool(gt["coupled"]), "coupled_fraction": us_fraction,
                           "tumour_in_slice": tumour}
    for k in _ARRAY_FIELDS:
        row[k] = np.asarray(gt[k], dtype=float).tolist()
    return row


def _scene_config(scenario: Scenario) -> SceneConfig:
    sc = scenario.scene
    return SceneConfig(intrinsics=CameraIntrinsics.laparoscope(scale=sc.image_scale),
                       deformation=sc.deformation, deformation_strength=sc.deformation_strength,
                       tumour_scale=sc.tumour_scale)


def _record_episode(scenario: Scenario, patient, index: int, folder: Path,
                    bar: tqdm) -> dict[str, Any]:
    """Run and write one episode into `folder` (empty); returns its `episode.json`."""
    seeds = episode_seeds(scenario, index)
    streams = scenario.record.streams
    for s in streams:
        (folder / _IMAGE_DIRS[s]).mkdir(parents=True)
    cfg = _scene_config(scenario)
    twin = Twin(patient=patient, config=cfg, seed=seeds["twin"])
    pr, lap = scenario.probe, scenario.laparoscope
    if pr.policy is not PolicyKind.CONTACT_SWEEP:  # the only policy today
        raise ValueError(f"unknown policy {pr.policy}")
    policy = ContactSweep(twin, force_target=pr.force_target, period=pr.period,
                          centre_xz=pr.centre_xz, radii_xz=pr.radii_xz)
    probe = UltrasoundProbe(twin, seed=seeds["ultrasound"])
    dt = cfg.timestep
    steps, n_frames = scenario.record.steps_per_frame, scenario.record.n_frames
    twin.set_laparoscope(lap.command(twin.time))
    with LaparoscopeRenderer(twin, show_shaft=scenario.scene.show_shaft) as renderer, \
            (folder / "gt.jsonl").open("w") as gt_file:
        for k in range(n_frames):
            for _ in range(steps):
                t = twin.time
                twin.set_laparoscope(lap.command(t))
                cmd = policy(t, twin.contact()[1], dt)
                if pr.lever_l2 is LeverMode.MOVED:
                    l2 = pr.lever_l2_amplitude * math.sin(2 * math.pi * t / pr.lever_l2_period)
                    cmd = dataclasses.replace(cmd, lever_l2=l2)
                twin.set_probe(cmd)
                twin.step()
            frame = renderer.render()
            us = probe.frame()
            gt = ground_truth(twin, frame) | ultrasound_ground_truth(us)
            name = f"{k:06d}"
            if Stream.RGB in streams:
                _imwrite(folder / "rgb" / f"{name}.png", frame.rgb[..., ::-1])
            if Stream.MASKS in streams:
                masks = frame.mask_head.astype(np.uint8) + 2 * frame.mask_shaft.astype(np.uint8)
                _imwrite(folder / "masks" / f"{name}.png", masks)
            if Stream.DEPTH in streams:
                np.savez_compressed(folder / "depth" / f"{name}.npz", depth=frame.depth)
            if Stream.ULTRASOUND in streams:
                _imwrite(folder / "bmode" / f"{name}.png", us.bmode)
            if Stream.LABELS in streams:
                np.savez_compressed(folder / "labels" / f"{name}.npz", us_labels=us.labels,
                                    us_tumour_mask=us.tumour_mask)
            if Stream.GEOMETRY in streams:
                tum = {f"tumour_{i}_cam": v for i, v in enumerate(gt["tumours_cam"])}
                np.savez_compressed(folder / "geometry" / f"{name}.npz",
                                    liver_vertices_cam=gt["liver_vertices_cam"], **tum)
            row = _gt_row(k, gt, float(us.coupled_fraction), bool(us.tumour_mask.any()))
            gt_file.write(json.dumps(row, allow_nan=False) + "\n")
            bar.update(1)
    intr = cfg.intrinsics
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "index": index,
            "scenario": scenario.name, "seeds": seeds, "frames": n_frames,
            "frame_rate": scenario.record.frame_rate, "steps_per_frame": steps,
            "timestep": dt, "image_size": [intr.width, intr.height],
            "us_size": [int(probe.geometry.n_u), int(probe.geometry.n_v)],
            "streams": sorted(s.value for s in streams),
            "tumours": len(twin.tumours_intraop),
            "label_names": {str(k): v for k, v in probe.label_names.items()}}


def _finished(folder: Path, scenario: Scenario) -> dict[str, Any] | None:
    """The episode's `episode.json` if it is a finished episode of this scenario."""
    try:
        meta = json.loads((folder / "episode.json").read_text())
    except (OSError, ValueError):
        return None
    ok = (meta.get("format_version") == FORMAT_VERSION
          and meta.get("frames") == scenario.record.n_frames)
    return meta if ok else None


def record(scenario: Scenario, episodes: int, out_dir: Path, progress: bool = True) -> Path:
    """Record `episodes` episodes of `scenario` into `out_dir`, resuming a previous run.

    Episode i uses the seeds `episode_seeds(scenario, i)`, so a resumed or extended
    dataset equals one recorded in a single run.

    Args:
        scenario: the validated scenario.
        episodes: number of episodes (>= 1); finished ones already in `out_dir` are kept.
        out_dir: the dataset folder (created).
        progress: show a tqdm progress bar of frames.

    Returns:
        The path of `out_dir/manifest.json`.

    Raises:
        ValueError: `out_dir` holds a dataset of another scenario or format version.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest_path = out_dir / "manifest.json"
    sdict = scenario_to_dict(scenario)
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        if old.get("format_version") != FORMAT_VERSION or old.get("scenario") != sdict:
            raise ValueError(f"{out_dir} holds a dataset of another scenario or format "
                             f"version; record into an empty folder")
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "scenario": sdict,
                "seed": scenario.seed, "episodes": []}
    todo, done = [], {}
    for i in range(episodes):
        meta = _finished(out_dir / f"episode_{i:04d}", scenario)
        if meta is None:
            todo.append(i)
        else:
            done[i] = meta
    patient = None
    n = scenario.record.n_frames
    with tqdm(total=len(todo) * n, desc=f"record {scenario.name}", unit="frame",
              disable=not progress) as bar:
        for i in todo:
            if patient is None:
                seed = scenario.patient.seed
                patient = default_patient() if seed is None else generate_patient(seed)
            folder = out_dir / f"episode_{i:04d}"
            if folder.exists():  # a partial episode: redo it from scratch
                shutil.rmtree(folder)
            folder.mkdir()
            meta = _record_episode(scenario, patient, i, folder, bar)
            _write_json(folder / "episode.json", meta)
            done[i] = meta
            manifest["episodes"] = [_entry(done[j]) for j in sorted(done)]
            _write_json(manifest_path, manifest)
    manifest["episodes"] = [_entry(done[j]) for j in sorted(done)]
    _write_json(manifest_path, manifest)
    return manifest_path


def _entry(meta: dict[str, Any]) -> dict[str, Any]:
    return {"dir": f"episode_{meta['index']:04d}", "index": meta["index"],
            "seeds": meta["seeds"], "frames": meta["frames"]}


def load_dataset(out_dir: Path) -> tuple[Scenario, list[Path]]:
    """The scenario of a dataset and its finished episode folders, in order."""
    out_dir = Path(out_dir)
    manifest = json.loads((out_dir / "manifest.json").read_text())
    if manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{out_dir}: not a {FORMAT} v{FORMAT_VERSION} dataset")
    scenario = scenario_from_dict(manifest["scenario"], source=str(out_dir / "manifest.json"))
    return scenario, [out_dir / e["dir"] for e in manifest["episodes"]]


def _stack(paths: list[Path], read) -> np.ndarray:
    return np.stack([read(p) for p in paths])


def _png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise OSError(f"could not read {path}")
    return img


def _npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def load_episode(folder: Path) -> Episode:
    """Read a finished episode folder back into arrays and GT records.

    Raises:
        ValueError: the folder is not a finished episode of this format version.
    """
    folder = Path(folder)
    try:
        meta = json.loads((folder / "episode.json").read_text())
    except OSError:
        raise ValueError(f"{folder}: no episode.json, not a finished episode") from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{folder}: format version {meta.get('format_version')}, "
                         f"this reader reads {FORMAT_VERSION}")
    gt = []
    for line in (folder / "gt.jsonl").read_text().splitlines():
        row = json.loads(line)
        rec = {k: row[k] for k in _SCALAR_FIELDS}
        for k, shape in _ARRAY_FIELDS.items():
            rec[k] = np.asarray(row[k], dtype=float).reshape(shape)
        gt.append(rec)
    if len(gt) != meta["frames"]:
        raise ValueError(f"{folder}: {len(gt)} GT rows for {meta['frames']} frames")
    streams = set(meta["streams"])
    names = [f"{k:06d}" for k in range(meta["frames"])]

    def files(sub: str, ext: str) -> list[Path]:
        return [folder / sub / f"{n}.{ext}" for n in names]

    rgb = masks = depth = bmode = labels = tumour = liver = tumours = None
    if Stream.RGB.value in streams:
        rgb = _stack(files("rgb", "png"), lambda p: _png(p)[..., ::-1])
    if Stream.MASKS.value in streams:
        masks = _stack(files("masks", "png"), _png)
    if Stream.DEPTH.value in streams:
        depth = _stack(files("depth", "npz"), lambda p: _npz(p)["depth"])
    if Stream.ULTRASOUND.value in streams:
        bmode = _stack(files("bmode", "png"), _png)
    if Stream.LABELS.value in streams:
        z = [_npz(p) for p in files("labels", "npz")]
        labels = np.stack([x["us_labels"] for x in z])
        tumour = np.stack([x["us_tumour_mask"] for x in z])
    if Stream.GEOMETRY.value in streams:
        z = [_npz(p) for p in files("geometry", "npz")]
        liver = np.stack([x["liver_vertices_cam"] for x in z])
        tumours = [[x[f"tumour_{i}_cam"] for i in range(meta["tumours"])] for x in z]
    return Episode(meta=meta, gt=gt, rgb=rgb,
                   mask_head=None if masks is None else masks == 1,
                   mask_shaft=None if masks is None else masks == 2,
                   depth=depth, bmode=bmode, us_labels=labels, us_tumour_mask=tumour,
                   liver_vertices_cam=liver, tumours_cam=tumours)
