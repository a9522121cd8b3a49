"""Domain-randomised laparoscope frames from the twin for probe segmentation.

Layout (format `lustwin-seg`, version `FORMAT_VERSION`; docs/segmentation.md):

    OUT/manifest.json            format, version, labels, image size, options, one entry per
                                 frame (files, patient and texture seeds, K, dist,
                                 T_cam_head, T_cam_shaft, levers, probe joints, pixel counts,
                                 the randomised appearance)
    OUT/images/000000.png        laparoscope RGB
    OUT/masks/000000.png         uint8 labels: 0 background, 1 probe head, 2 probe shaft
    OUT/backgrounds/000000.png   frames of the same scenes with the probe withdrawn (for the
                                 cut-and-paste pipeline)

Each patient is a procedural `generate_patient(seed)` with its own texture seed; each frame
draws a probe pose aimed at the liver surface (pivots, insertion, roll, both levers), a
laparoscope pose looking at the head from 5-17 cm, the light, the tissue and probe
materials, then blur, gamma and sensor noise on the image.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from scenarios.seg.format import FORMAT, FORMAT_VERSION, LABELS, label_map
from twin.anatomy import Patient, default_patient
from twin.anatomy.generator import generate_patient
from twin.camera import CameraIntrinsics
from twin.config import SceneConfig
from twin.mjcf import PROBE_RANGES
from twin.render import LaparoscopeRenderer
from twin.sim import ProbeCommand, Twin, trocar_pivots_towards
from twin.transforms import look_at, make_T


@dataclass(frozen=True, slots=True)
class GenerateOptions:
    """What `generate_dataset` renders.

    Attributes:
        patient_seeds: seeds of the procedural patients; -1 stands for the shipped default.
        frames_per_patient: probe frames rendered per patient.
        backgrounds_per_patient: probe-free frames per patient.
        scale: laparoscope image scale (0.25: 480x270, 0.5: 960x540).
        seed: root seed; patient i's frames draw from SeedSequence(seed, (i,)).
        min_head_px: a frame is redrawn (up to 4 times) while fewer head pixels are seen.
    """

    patient_seeds: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8)
    frames_per_patient: int = 500
    backgrounds_per_patient: int = 20
    scale: float = 0.25
    seed: int = 0
    min_head_px: int = 20


class Appearance:
    """Randomises the light, the materials and the probe/laparoscope poses of one twin."""

    def __init__(self, twin: Twin) -> None:
        m = twin.model
        self.twin = twin
        self._mat = {n: m.material(n).id for n in ("liver_mat", "cavity_mat", "probe_mat",
                                                        "head_mat")}
        self._light = m.light("laparoscope_light").id
        self._defaults = {
            "mat_rgba": m.mat_rgba.copy(), "mat_specular": m.mat_specular.copy(),
            "mat_shininess": m.mat_shininess.copy(),
            "light_diffuse": m.light_diffuse.copy(), "light_attenuation":
            m.light_attenuation.copy(), "light_specular": m.light_specular.copy(),
            "ambient": m.vis.headlight.ambient.copy(),
        }
        surf = twin.liver_surface_world()
        # Anterior half of the liver surface: what a laparoscope sees and a probe touches.
        self._aims = surf[surf[:, 2] > np.median(surf[:, 2])]

    def randomise_materials(self, rng: np.random.Generator) -> dict[str, Any]:
        m, d = self.twin.model, self._defaults
        liver = np.clip(1.0 + rng.normal(0, 0.12, 3), 0.6, 1.0)
        cavity = np.clip(1.0 + rng.normal(0, 0.12, 3), 0.6, 1.0)
        # The twin's probe is one device: a dark shaft and a lighter head housing (as on
        # clinical LUS probes), each varied in brightness and tint but never swapped.
        probe = np.clip(rng.uniform(0.04, 0.25) * (1 + rng.normal(0, 0.08, 3)), 0.0, 1.0)
        head = np.clip(rng.uniform(0.35, 0.7) * (1 + rng.normal(0, 0.08, 3)), 0.0, 1.0)
        li, ca, pr = self._mat["liver_mat"], self._mat["cavity_mat"], self._mat["probe_mat"]
        hd = self._mat["head_mat"]
        m.mat_rgba[li, :3], m.mat_rgba[ca, :3], m.mat_rgba[pr, :3] = liver, cavity, probe
        m.mat_rgba[hd, :3] = head
        m.mat_specular[li] = rng.uniform(0.2, 0.9)
        m.mat_shininess[li] = rng.uniform(0.3, 0.95)
        m.mat_specular[[pr, hd]] = rng.uniform(0.3, 1.0)
        m.mat_shininess[[pr, hd]] = rng.uniform(0.4, 1.0)
        lt = self._light
        tint = np.clip(1 + rng.normal(0, 0.05, 3), 0.85, 1.0)
        m.light_diffuse[lt] = d["light_diffuse"][lt] * rng.uniform(0.6, 1.3) * tint
        m.light_specular[lt] = d["light_specular"][lt] * rng.uniform(0.4, 1.6)
        m.light_attenuation[lt] = d["light_attenuation"][lt] * rng.uniform(0.5, 1.5, 3)
        m.vis.headlight.ambient[:] = rng.uniform(0.02, 0.15) * np.ones(3)
        return {"liver_rgb": liver.tolist(), "cavity_rgb": cavity.tolist(),
                "probe_rgb": probe.tolist(), "head_rgb": head.tolist(),
                "liver_specular": float(m.mat_specular[li]),
                "probe_specular": float(m.mat_specular[pr]),
                "light_gain": float(m.light_diffuse[lt].max() / d["light_diffuse"][lt].max()),
                "ambient": float(m.vis.headlight.ambient[0])}

    def sample_probe(self, rng: np.random.Generator) -> ProbeCommand:
        """A probe pose aimed at an anterior liver point, backed off until it is clear."""
        twin = self.twin
        trocar = twin.config.probe_trocar
        aim = self._aims[rng.integers(len(self._aims))] + rng.normal(0, 0.01, 3)
        px, py = trocar_pivots_towards(trocar, aim)
        reach = float(np.linalg.norm(aim - np.asarray(trocar.position)))
        hl = twin.config.probe.head_length
        lo, hi = PROBE_RANGES["probe_insertion"]
        ins = float(np.clip(reach - hl - rng.uniform(-0.005, 0.03), lo, hi))
        cmd = ProbeCommand(pivot_x=float(np.clip(px, -0.8, 0.8)),
                           pivot_y=float(np.clip(py, -0.8, 0.8)), insertion=ins,
                           roll=float(rng.uniform(-np.pi, np.pi)),
                           lever_l1=float(rng.uniform(-1.0, 1.0)),
                           lever_l2=float(rng.uniform(-0.7, 0.7)))
        twin.set_probe(cmd, teleport=True)
        for _ in range(4):
            if not twin.contact()[0]:
                break
            cmd = dataclasses.replace(cmd, insertion=max(lo, cmd.insertion - 0.005))
            twin.set_probe(cmd, teleport=True)
        return cmd

    def sample_camera(self, rng: np.random.Generator) -> np.ndarray:
        """(4, 4) T_world_cam looking at the head from 5-17 cm, from the laparoscope's side."""
        twin = self.twin
        T_wh = twin.T_world_head()
        centre = T_wh[:3, 3] - 0.5 * twin.config.probe.head_length * T_wh[:3, 2]
        toward = np.asarray(twin.config.laparoscope_trocar.position) - centre
        toward /= np.linalg.norm(toward)
        # A random direction within ~40 deg of the laparoscope trocar's.
        d = toward + rng.normal(0, 0.4, 3)
        d /= np.linalg.norm(d)
        pos = centre + d * rng.uniform(0.05, 0.17)
        target = centre + rng.normal(0, 0.015, 3)
        up = rng.normal(size=3)
        R = look_at(pos, target, up)
        T = make_T(R, pos)
        twin.set_laparoscope_pose(T)
        return T


def _postprocess(rgb: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Gamma, optical or motion blur and sensor noise on a rendered frame."""
    x = rgb.astype(np.float32) / 255.0
    gamma = float(rng.uniform(0.8, 1.25))
    x = x**gamma
    blur = 0.0
    kind = rng.random()
    if kind < 0.5:
        blur = float(rng.uniform(0.3, 1.3))
        x = cv2.GaussianBlur(x, (0, 0), blur)
    elif kind < 0.65:
        n = int(rng.integers(3, 8))
        k = np.zeros((n, n), np.float32)
        k[n // 2] = 1.0 / n
        M = cv2.getRotationMatrix2D(((n - 1) / 2, (n - 1) / 2), float(rng.uniform(0, 180)), 1)
        k = cv2.warpAffine(k, M, (n, n))
        x = cv2.filter2D(x, -1, k / max(k.sum(), 1e-6))
        blur = -float(n)
    sigma = float(rng.uniform(0.0, 0.02))
    x = x + rng.normal(0, sigma, x.shape).astype(np.float32)
    out = (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)
    return out, {"gamma": gamma, "blur": blur, "noise_sigma": sigma * 255}


def sample_frame(look: Appearance, rend: LaparoscopeRenderer, rng: np.random.Generator,
                 min_head_px: int = 20) -> dict[str, Any]:
    """Randomise appearance, probe and camera (redrawn up to 4 times while fewer than
    `min_head_px` head pixels are seen) and render one frame.

    Returns:
        "rgb" (H, W, 3) uint8, "mask_head" and "mask_shaft" (H, W) bool, "K", "dist",
        "T_world_cam", "T_cam_head", "T_cam_shaft", "levers", "probe_joints", pixel counts
        "head_px", "shaft_px", and the drawn "appearance".
    """
    twin = look.twin
    for _try in range(5):
        meta = look.randomise_materials(rng)
        cmd = look.sample_probe(rng)
        T_wc = look.sample_camera(rng)
        head, shaft, _ = rend.render_masks_depth()
        if head.sum() >= min_head_px:
            break
    rgb, post = _postprocess(rend.render_rgb(), rng)
    intr = twin.config.intrinsics
    return {"rgb": rgb, "mask_head": head, "mask_shaft": shaft, "K": intr.K,
            "dist": intr.dist.copy(), "T_world_cam": T_wc, "T_cam_head": twin.T_cam_head(),
            "T_cam_shaft": twin.T_cam_shaft(), "levers": twin.levers(),
            "probe_joints": cmd.as_array(), "head_px": int(head.sum()),
            "shaft_px": int(shaft.sum()), "appearance": {**meta, **post}}


def _imwrite(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


def patient_for(seed: int) -> Patient:
    """The procedural patient of `seed`; -1 is the shipped default patient."""
    return default_patient() if seed < 0 else generate_patient(seed)


def generate_dataset(out_dir: Path, options: GenerateOptions | None = None,
                     progress: bool = True) -> Path:
    """Render a segmentation dataset into `out_dir` (see the module docstring for the layout).

    Returns:
        The path of manifest.json.
    """
    o = options or GenerateOptions()
    out = Path(out_dir)
    for sub in ("images", "masks", "backgrounds"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    intr = CameraIntrinsics.laparoscope(o.scale)
    frames: list[dict] = []
    backgrounds: list[str] = []
    total = len(o.patient_seeds) * (o.frames_per_patient + o.backgrounds_per_patient)
    bar = tqdm(total=total, desc="seg dataset", unit="frame", disable=not progress)
    for pi, pseed in enumerate(o.patient_seeds):
        ss = np.random.SeedSequence(o.seed, spawn_key=(pi,))
        tex_seed, frame_seed = (int(s) for s in ss.generate_state(2, np.uint32))
        rng = np.random.default_rng(frame_seed)
        twin = Twin(patient_for(pseed), SceneConfig(intrinsics=intr), seed=tex_seed)
        look = Appearance(twin)
        with LaparoscopeRenderer(twin) as rend:
            for _ in range(o.frames_per_patient):
                f = sample_frame(look, rend, rng, o.min_head_px)
                name = f"{len(frames):06d}.png"
                _imwrite(out / "images" / name, cv2.cvtColor(f.pop("rgb"), cv2.COLOR_RGB2BGR))
                _imwrite(out / "masks" / name, label_map(f.pop("mask_head"),
                                                         f.pop("mask_shaft")))
                frames.append({"image": f"images/{name}", "mask": f"masks/{name}",
                               "patient_seed": int(pseed), "texture_seed": tex_seed,
                               **{k: v.tolist() if isinstance(v, np.ndarray) else v
                                  for k, v in f.items()}})
                bar.update()
            withdrawn = ProbeCommand(insertion=0.0)
            for _ in range(o.backgrounds_per_patient):
                look.randomise_materials(rng)
                look.sample_probe(rng)
                look.sample_camera(rng)
                twin.set_probe(withdrawn, teleport=True)
                head, shaft, _ = rend.render_masks_depth()
                if head.any() or shaft.any():
                    bar.update()
                    continue
                rgb, _ = _postprocess(rend.render_rgb(), rng)
                name = f"backgrounds/{len(backgrounds):06d}.png"
                _imwrite(out / name, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                backgrounds.append(name)
                bar.update()
    bar.close()
    manifest = {"format": FORMAT, "version": FORMAT_VERSION, "labels": list(LABELS),
                "image_wh": [intr.width, intr.height],
                "options": {**dataclasses.asdict(o), "patient_seeds": list(o.patient_seeds)},
                "frames": frames, "backgrounds": backgrounds}
    path = out / "manifest.json"
    tmp = path.with_name("manifest.json.tmp")
    tmp.write_text(json.dumps(manifest, indent=1, allow_nan=False))
    tmp.replace(path)
    return path


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="render a lustwin-seg dataset from the twin")
    ap.add_argument("--out", required=True, help="dataset folder (created)")
    ap.add_argument("--patients", type=int, nargs="+",
                    default=list(GenerateOptions().patient_seeds),
                    help="patient seeds (-1: the shipped default patient)")
    ap.add_argument("--frames", type=int, default=500, help="frames per patient")
    ap.add_argument("--backgrounds", type=int, default=20, help="probe-free frames per patient")
    ap.add_argument("--scale", type=float, default=0.25, help="image scale of 1920x1080")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    print(generate_dataset(Path(a.out), GenerateOptions(tuple(a.patients), a.frames,
                                                        a.backgrounds, a.scale, a.seed)))
