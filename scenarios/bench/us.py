"""`lustwin bench us`: virtual-ultrasound slices per second beside one physics step.

Both are measured in the same run, on the same scene with the probe pressed on
the liver (ContactSweep), single-threaded (OpenCV is limited to one thread), so
the ratio is meaningful on a shared machine. `save_gallery` writes the docs image.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from scenarios.bench import rate
from scenarios.policies import ContactSweep
from twin.sim import Twin
from twin.transforms import make_T
from twin.ultrasound import TissueModel, TumourEchogenicity, UltrasoundProbe


def _pressed_twin(steps: int = 400) -> Twin:
    twin = Twin()
    policy = ContactSweep(twin)
    for _ in range(steps):
        twin.set_probe(policy(twin.time, twin.contact()[1], twin.config.timestep))
        twin.step(1)
    return twin


def bench_us(quick: bool = False) -> dict:
    """Slices/s for labels alone and labels + B-mode at the default size, on one core.

    Returns:
        A flat dict of figures (see docs/ultrasound.md).
    """
    n = 30 if quick else 200
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        twin = _pressed_twin()
        probe = UltrasoundProbe(twin)
        f = probe.frame()
        labels_fps = rate(probe.slice, n)
        full_fps = rate(probe.frame, n)
        step_s = 1.0 / rate(twin.step, max(20, n // 4))
    finally:
        cv2.setNumThreads(threads)
    g = probe.geometry
    return {
        "image": f"{g.n_u}x{g.n_v}",
        "scale_mm_per_px": [round(float(s) * 1e3, 4) for s in g.scale],
        "coupled_fraction": round(f.coupled_fraction, 3),
        "labels_per_s": round(labels_fps, 1),
        "labels_bmode_per_s": round(full_fps, 1),
        "labels_bmode_ms": round(1e3 / full_fps, 2),
        "physics_step_ms": round(step_s * 1e3, 2),
        "slices_per_physics_step": round(full_fps * step_s, 2),
        "threads": 1,
    }


def save_gallery(path: str | Path = "docs/us_gallery.png") -> Path:
    """A strip of B-mode slices and their labels: vessel (probe pressed), hypoechoic
    tumour, hyperechoic tumour with its shadow, and no contact. Returns the path."""
    twin = _pressed_twin()
    g = UltrasoundProbe(twin).geometry
    probe = UltrasoundProbe(twin, seed=3)
    panels = [(probe.frame().bmode, probe.frame().labels, "vessel, pressed")]
    c = probe.twin.tumours_world()[1].mean(axis=0)
    # A plane through a tumour, v (into tissue) towards world -z, like the probe above it.
    R = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    T = make_T(R, c - R @ np.array([128 * g.scale[0], 140 * g.scale[1], 0.0]))
    for kind, name in ((TumourEchogenicity.HYPOECHOIC, "hypoechoic tumour"),
                       (TumourEchogenicity.HYPERECHOIC, "hyperechoic, shadow")):
        us = UltrasoundProbe(twin, tissue=TissueModel(tumour=kind), seed=3)
        sl = us.slice(T)
        img = us._bmode.render(sl.labels, us._preop_full(sl, T), np.ones(g.n_u, bool))
        panels.append((img, sl.labels, name))
    air = UltrasoundProbe(Twin(), seed=3).frame()
    panels.append((air.bmode, air.labels, "no contact"))
    lut = np.zeros((256, 3), np.uint8)
    lut[:8] = [(0, 0, 0), (60, 90, 150), (60, 60, 230), (220, 120, 40), (220, 180, 40),
               (200, 80, 160), (120, 200, 80), (240, 230, 90)]
    cols = []
    for img, lab, name in panels:
        top = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        bottom = lut[lab]
        col = np.vstack([top, np.full((4, g.n_u, 3), 255, np.uint8), bottom])
        cv2.putText(col, name, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
        cols += [col, np.full((col.shape[0], 4, 3), 255, np.uint8)]
    out = Path(path)
    cv2.imwrite(str(out), np.hstack(cols[:-1]))
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(bench_us(), indent=1))
    print(save_gallery())
