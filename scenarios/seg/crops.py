"""Training data for the head-refinement network: head-aligned crops of full-size frames.

    python -m scenarios.seg.crops --out .cache/seg/crops     (the defaults of CropOptions)

Each frame is a 960x540 render of a training patient (procedural seeds 1-8, never the
held-out ones of `lustwin bench seg`) with the domain randomisation of
`scenarios.seg.generate`. The first network pass (the shipped full-frame model) segments it;
its head mask (the exact one where it finds no head or overlaps it by IoU < 0.5) gives the
crop geometry (`algorithms.segmentation.crop.head_crop`), perturbed as the first pass is
wrong (centre, angle, scale). The crop image and the exact labels warped alike are written
as a `lustwin-seg` dataset (so `lustwin train-seg --input-wh W H --crop-wh W H` trains on it).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from algorithms.segmentation import Segmenter
from algorithms.segmentation.crop import head_crop, warp_labels, warp_to_crop
from scenarios.seg.format import FORMAT, FORMAT_VERSION, LABELS, label_map


@dataclass(frozen=True, slots=True)
class CropOptions:
    """What `generate_crops` renders and how it perturbs the crops."""

    patient_seeds: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8)
    frames_per_patient: int = 200
    crops_per_frame: int = 2
    crop_wh: tuple[int, int] = (224, 80)
    target_width_px: float = 32.0
    margin_px: float = 10.0
    centre_sd: float = 0.08  # head widths
    angle_sd_rad: float = 0.05
    log_scale_sd: float = 0.15
    image_scale: float = 0.5  # of the 1920x1080 laparoscope: 960x540
    seed: int = 5151


def generate_crops(out: Path, o: CropOptions = CropOptions()) -> Path:
    """Render frames and write their head crops; returns the manifest path."""
    from scenarios.seg.generate import Appearance, patient_for, sample_frame
    from twin.camera import CameraIntrinsics
    from twin.config import SceneConfig
    from twin.render import LaparoscopeRenderer
    from twin.sim import Twin

    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    seg = Segmenter()
    frames: list[dict] = []
    for i, p in enumerate(o.patient_seeds):
        tex, fr, jit = np.random.SeedSequence(o.seed, spawn_key=(i,)).generate_state(3, np.uint32)
        twin = Twin(patient_for(p), SceneConfig(
            intrinsics=CameraIntrinsics.laparoscope(o.image_scale)), seed=int(tex))
        rng, jrng = np.random.default_rng(int(fr)), np.random.default_rng(int(jit))
        look = Appearance(twin)
        with LaparoscopeRenderer(twin) as rend:
            for _ in range(o.frames_per_patient):
                f = sample_frame(look, rend, rng, 150)
                labels = label_map(f["mask_head"], f["mask_shaft"])
                first = seg.segment(f["rgb"]).head
                inter = np.count_nonzero(first & f["mask_head"])
                union = max(np.count_nonzero(first | f["mask_head"]), 1)
                src = first if inter / union >= 0.5 else f["mask_head"]
                for _k in range(o.crops_per_frame):
                    j = (*jrng.normal(0.0, o.centre_sd, 2), jrng.normal(0.0, o.angle_sd_rad),
                         jrng.normal(0.0, o.log_scale_sd))
                    crop = head_crop(src, o.crop_wh, o.target_width_px, o.margin_px, jitter=j)
                    if crop is None:
                        continue
                    name = f"{len(frames):06d}.png"
                    img = warp_to_crop(f["rgb"], crop)
                    cv2.imwrite(str(out / "images" / name), img[..., ::-1])
                    cv2.imwrite(str(out / "masks" / name), warp_labels(labels, crop))
                    frames.append({"image": f"images/{name}", "mask": f"masks/{name}",
                                   "patient_seed": int(p), "scale": crop.scale,
                                   "A": crop.A.tolist()})
            print(f"patient {p}: {len(frames)} crops", flush=True)
    man = {"format": FORMAT, "version": FORMAT_VERSION, "labels": list(LABELS),
           "image_wh": list(o.crop_wh), "options": asdict(o), "frames": frames,
           "backgrounds": []}
    path = out / "manifest.json"
    path.write_text(json.dumps(man))
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames-per-patient", type=int, default=CropOptions().frames_per_patient)
    args = ap.parse_args(argv)
    generate_crops(Path(args.out), CropOptions(frames_per_patient=args.frames_per_patient))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
