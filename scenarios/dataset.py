"""The `lustwin-gt` dataset format on disk: writing one frame's files, reading episodes back.

Layout (docs/recording.md; `scenarios.record` runs the episodes that fill it):

    OUT/manifest.json                 format, version, scenario, root seed, finished episodes
    OUT/episode_0000/episode.json     this episode's seeds, randomised values and counts
    OUT/episode_0000/gt.jsonl         one JSON object of numbers per frame
    OUT/episode_0000/estimates.jsonl  the scenario's estimators, one object per frame (v2)
    OUT/episode_0000/rgb/000000.png   laparoscope RGB (or rgb.mp4)  (stream "rgb")
    OUT/episode_0000/masks/000000.png 0 none, 1 head, 2 shaft       (stream "masks")
    OUT/episode_0000/depth/000000.npz depth float32 m, inf = none   (stream "depth")
    OUT/episode_0000/bmode/000000.png B-mode uint8 (or bmode.mp4)   (stream "ultrasound")
    OUT/episode_0000/labels/000000.npz us_labels, us_tumour_mask    (stream "labels")
    OUT/episode_0000/geometry/000000.npz liver_vertices_cam, tumour_<i>_cam ("geometry")

Version 2 adds `estimates.jsonl` and a scenario with `[sensors]` / `[estimators]`; a
dataset that uses neither is written as version 1, as before, and both are read. Every
file is data: JSON, PNG, H.264 and `.npz` read with `allow_pickle=False`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scenarios.scenario import (
    FrameFormat,
    Scenario,
    Stream,
    scenario_from_dict,
    uses_sensors_or_estimators,
)

__all__ = ["FORMAT", "FORMAT_VERSION", "READ_VERSIONS", "Episode", "dataset_version",
           "estimate_row", "load_dataset", "load_episode"]

FORMAT = "lustwin-gt"
# The newest version written; a dataset is written at the lowest version that holds it.
FORMAT_VERSION = 2
READ_VERSIONS = (1, 2)
# GT fields of gt.jsonl that are arrays, with their shapes (the rest are scalars).
ARRAY_FIELDS = {"K": (3, 3), "dist": (5,), "T_world_cam": (4, 4), "T_cam_head": (4, 4),
                "T_cam_shaft": (4, 4), "levers": (2,), "probe_joints": (6,),
                "T_head_us": (4, 4), "us_scale": (2,)}
SCALAR_FIELDS = ("frame", "time", "contact", "contact_force", "coupled", "coupled_fraction",
                 "tumour_in_slice")
ESTIMATE_FIELDS = ("frame", "time", "ok", "num_dof", "T_cam_head", "method", "reason")
IMAGE_DIRS = {Stream.RGB: "rgb", Stream.MASKS: "masks", Stream.DEPTH: "depth",
              Stream.ULTRASOUND: "bmode", Stream.LABELS: "labels", Stream.GEOMETRY: "geometry"}
# Streams that MP4 stores as one video per episode (lossy); the rest stay lossless.
VIDEO_STREAMS = (Stream.RGB, Stream.ULTRASOUND)


def dataset_version(scenario: Scenario) -> int:
    """The format version a dataset of `scenario` is written at: 2 when it sets [sensors]
    or [estimators] (and so may hold estimates), else 1 (readable by older readers)."""
    return 2 if uses_sensors_or_estimators(scenario) else 1


@dataclass(frozen=True, slots=True)
class Episode:
    """One recorded episode read back; a stream not recorded is None.

    Attributes:
        meta: the episode's `episode.json` (seeds, counts, sizes, label names).
        gt: per frame, the GT record of gt.jsonl (arrays as numpy, shapes as DESIGN.md).
        rgb: (T, H, W, 3) uint8, the image as sensed (with `[sensors] rgb_noise_sigma`).
        mask_head, mask_shaft: (T, H, W) bool, exact.
        depth: (T, H, W) float32 m along +z of `cam`, inf where nothing is seen.
        bmode: (T, h, w) uint8 B-mode images.
        us_labels: (T, h, w) uint8; us_tumour_mask: (T, h, w) bool.
        liver_vertices_cam: (T, V, 3); tumours_cam: per frame, one (M, 3) per tumour.
        estimates: per frame, the scenario's estimator's output (`estimate_row`, with
            `T_cam_head` a (4, 4) array or None), or None when no estimator ran.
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
    estimates: list[dict[str, Any]] | None = None


# ------------------------------------------------------------------ writing
def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (a crash leaves the old file or none, never half of one)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, allow_nan=False))
    os.replace(tmp, path)


def _imwrite(path: Path, img: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


def gt_row(index: int, gt: dict[str, Any], us_fraction: float, tumour: bool) -> dict:
    """The gt.jsonl object of frame `index` from the twin's GT mapping."""
    row: dict[str, Any] = {"frame": index, "time": float(gt["time"]),
                           "contact": bool(gt["contact"]),
                           "contact_force": float(gt["contact_force"]),
                           "coupled": bool(gt["coupled"]), "coupled_fraction": us_fraction,
                           "tumour_in_slice": tumour}
    for k in ARRAY_FIELDS:
        row[k] = np.asarray(gt[k], dtype=float).tolist()
    return row


def estimate_row(index: int, time: float, result: Any) -> dict[str, Any]:
    """The estimates.jsonl object of frame `index` from an estimator's `update` result.

    Fields: `frame`, `time` s, `ok` (a pose was given), `num_dof` (0 without a pose, else
    the result's, 6 when it has none), `T_cam_head` (4, 4) nested lists or null, `method`
    and `reason` (the result's, as strings; "" when it has none). A pose that is not finite
    counts as none.
    """
    T = getattr(result, "T_cam_head", None)
    if T is not None:
        T = np.asarray(T, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            T = None
    method = getattr(result, "method", "")
    return {"frame": index, "time": float(time), "ok": T is not None,
            "num_dof": int(getattr(result, "num_dof", 6)) if T is not None else 0,
            "T_cam_head": None if T is None else T.tolist(),
            "method": str(getattr(method, "value", method) or ""),
            "reason": str(getattr(result, "reason", "") or "")}


class Video:
    """An H.264 MP4 of uint8 frames, padded by edge replication to even sizes (4:2:0
    chroma needs them); the reader crops back to the size in episode.json."""

    def __init__(self, path: Path, fps: float) -> None:
        import imageio.v2 as imageio

        self._w = imageio.get_writer(path, format="FFMPEG", fps=fps, codec="libx264",
                                     quality=8, pixelformat="yuv420p", macro_block_size=1,
                                     ffmpeg_log_level="error")

    def append(self, img: np.ndarray) -> None:
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        h, w = img.shape[:2]
        img = np.pad(img, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        self._w.append_data(np.ascontiguousarray(img))

    def close(self) -> None:
        self._w.close()


def write_frame(folder: Path, k: int, streams, videos, rgb: np.ndarray, frame, us, gt
                ) -> None:
    """Write frame `k`'s stream files (`rgb`: the sensed image; the rest exact)."""
    name = f"{k:06d}"
    if Stream.RGB in videos:
        videos[Stream.RGB].append(rgb)
    elif Stream.RGB in streams:
        _imwrite(folder / "rgb" / f"{name}.png", rgb[..., ::-1])
    if Stream.MASKS in streams:
        masks = frame.mask_head.astype(np.uint8) + 2 * frame.mask_shaft.astype(np.uint8)
        _imwrite(folder / "masks" / f"{name}.png", masks)
    if Stream.DEPTH in streams:
        np.savez_compressed(folder / "depth" / f"{name}.npz", depth=frame.depth)
    if Stream.ULTRASOUND in videos:
        videos[Stream.ULTRASOUND].append(us.bmode)
    elif Stream.ULTRASOUND in streams:
        _imwrite(folder / "bmode" / f"{name}.png", us.bmode)
    if Stream.LABELS in streams:
        np.savez_compressed(folder / "labels" / f"{name}.npz", us_labels=us.labels,
                            us_tumour_mask=us.tumour_mask)
    if Stream.GEOMETRY in streams:
        tum = {f"tumour_{i}_cam": v for i, v in enumerate(gt["tumours_cam"])}
        np.savez_compressed(folder / "geometry" / f"{name}.npz",
                            liver_vertices_cam=gt["liver_vertices_cam"], **tum)


# ------------------------------------------------------------------ reading
def load_dataset(out_dir: Path) -> tuple[Scenario, list[Path]]:
    """The scenario of a dataset and its finished episode folders, in order.

    Raises:
        ValueError: not a `lustwin-gt` dataset of a version this reader reads.
    """
    out_dir = Path(out_dir)
    manifest = json.loads((out_dir / "manifest.json").read_text())
    if manifest.get("format") != FORMAT or manifest.get("format_version") not in READ_VERSIONS:
        raise ValueError(f"{out_dir}: not a {FORMAT} dataset of version "
                         f"{' or '.join(map(str, READ_VERSIONS))}")
    scenario = scenario_from_dict(manifest["scenario"], source=str(out_dir / "manifest.json"))
    return scenario, [out_dir / e["dir"] for e in manifest["episodes"]]


def _stack(paths: list[Path], read) -> np.ndarray:
    return np.stack([read(p) for p in paths])


def _png(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise OSError(f"could not read {path}")
    return img


def _video(path: Path, frames: int, height: int, width: int) -> np.ndarray:
    """(frames, height, width, 3) uint8 frames of an episode's MP4, cropped of padding."""
    import imageio.v2 as imageio

    with imageio.get_reader(path, format="FFMPEG") as reader:
        out = np.stack([f[:height, :width] for f in reader])
    if len(out) != frames:
        raise ValueError(f"{path}: {len(out)} frames for {frames}")
    return out


def _npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _estimates(path: Path, frames: int) -> list[dict[str, Any]]:
    out = []
    for line in path.read_text().splitlines():
        row = json.loads(line)
        rec = {k: row[k] for k in ESTIMATE_FIELDS}
        if rec["T_cam_head"] is not None:
            rec["T_cam_head"] = np.asarray(rec["T_cam_head"], dtype=float).reshape(4, 4)
        out.append(rec)
    if len(out) != frames:
        raise ValueError(f"{path}: {len(out)} estimate rows for {frames} frames")
    return out


def load_episode(folder: Path) -> Episode:
    """Read a finished episode folder back into arrays and GT records.

    Raises:
        ValueError: the folder is not a finished episode of a version this reader reads.
    """
    folder = Path(folder)
    try:
        meta = json.loads((folder / "episode.json").read_text())
    except OSError:
        raise ValueError(f"{folder}: no episode.json, not a finished episode") from None
    if meta.get("format_version") not in READ_VERSIONS:
        raise ValueError(f"{folder}: format version {meta.get('format_version')}, "
                         f"this reader reads {', '.join(map(str, READ_VERSIONS))}")
    gt = []
    for line in (folder / "gt.jsonl").read_text().splitlines():
        row = json.loads(line)
        rec = {k: row[k] for k in SCALAR_FIELDS}
        for k, shape in ARRAY_FIELDS.items():
            rec[k] = np.asarray(row[k], dtype=float).reshape(shape)
        gt.append(rec)
    if len(gt) != meta["frames"]:
        raise ValueError(f"{folder}: {len(gt)} GT rows for {meta['frames']} frames")
    streams = set(meta["streams"])
    names = [f"{k:06d}" for k in range(meta["frames"])]

    def files(sub: str, ext: str) -> list[Path]:
        return [folder / sub / f"{n}.{ext}" for n in names]

    rgb = masks = depth = bmode = labels = tumour = liver = tumours = None
    mp4 = meta.get("frame_format", FrameFormat.PNG.value) == FrameFormat.MP4.value
    W, H = meta["image_size"]
    w, h = meta["us_size"]
    if Stream.RGB.value in streams:
        rgb = (_video(folder / "rgb.mp4", meta["frames"], H, W) if mp4
               else _stack(files("rgb", "png"), lambda p: _png(p)[..., ::-1]))
    if Stream.MASKS.value in streams:
        masks = _stack(files("masks", "png"), _png)
    if Stream.DEPTH.value in streams:
        depth = _stack(files("depth", "npz"), lambda p: _npz(p)["depth"])
    if Stream.ULTRASOUND.value in streams:
        bmode = (_video(folder / "bmode.mp4", meta["frames"], h, w)[..., 0] if mp4
                 else _stack(files("bmode", "png"), _png))
    if Stream.LABELS.value in streams:
        z = [_npz(p) for p in files("labels", "npz")]
        labels = np.stack([x["us_labels"] for x in z])
        tumour = np.stack([x["us_tumour_mask"] for x in z])
    if Stream.GEOMETRY.value in streams:
        z = [_npz(p) for p in files("geometry", "npz")]
        liver = np.stack([x["liver_vertices_cam"] for x in z])
        tumours = [[x[f"tumour_{i}_cam"] for i in range(meta["tumours"])] for x in z]
    estimates = (_estimates(folder / "estimates.jsonl", meta["frames"])
                 if meta.get("estimates") else None)
    return Episode(meta=meta, gt=gt, rgb=rgb,
                   # Bits: a pixel both masks claim (3, at a few edge pixels) is in both.
                   mask_head=None if masks is None else (masks & 1) > 0,
                   mask_shaft=None if masks is None else (masks & 2) > 0,
                   depth=depth, bmode=bmode, us_labels=labels, us_tumour_mask=tumour,
                   liver_vertices_cam=liver, tumours_cam=tumours, estimates=estimates)
