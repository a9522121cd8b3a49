"""`lustwin bench lup`: LUP poses per second on one core, beside the sphere baselines.

Masks are exact 960x540 renders of the 5 mm spherocylinder (algorithms.spherocylinder) at
seeded random poses, so the figures do not depend on the twin. Everything runs in one
process pinned to one CPU, with OpenCV's thread pool off; each figure is the best of a few
repeats of a loop over all poses, which is what a shared machine lets one compare. `*_per_s`
are wall-clock rates; `*_cpu_per_s` count only the CPU time of the process, which on a
loaded machine (see `load_average`) excludes the waits for the core.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np

from algorithms.lup import ContourMode, Label, LupOptions, estimate_pose, estimate_pose_from_contour
from algorithms.lup.baselines import sphere_from_ellipse, sphere_from_rays, sphere_ransac
from algorithms.lup.contour import extract_contour
from algorithms.lup.hemisphere import HemisphereEstimator
from algorithms.lup.ransac import RansacOptions, ransac
from algorithms.spherocylinder import project_points, silhouette_mask
from scenarios.bench import machine_info, one_core

W, H, F = 960, 540, 617.5
K = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])
RADIUS, LENGTH = 0.005, 0.04

THESIS = LupOptions(contour_mode=ContourMode.PIXEL_CENTRES, reclassify_rounds=0, refine=False)
NO_REFINE = LupOptions(refine=False)


def _random_poses(n: int, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    while len(out) < n:
        u, v = rng.uniform(200, W - 200), rng.uniform(150, H - 150)
        depth = rng.uniform(0.07, 0.14)
        ray = np.linalg.solve(K, [u, v, 1.0])
        tip = depth * ray / ray[2]
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        t_hat = tip / np.linalg.norm(tip)
        if abs(axis @ t_hat) < np.cos(np.deg2rad(40)):  # not end-on
            out.append((tip, axis))
    return out


def _best_rate(fn: Callable[[int], object], n: int, repeats: int) -> tuple[float, float]:
    """(calls/s by wall clock, calls/s by this thread's CPU time), each the best of `repeats`
    loops over range(n). On a loaded machine the CPU-time rate leaves out the time the
    process waited for its core, so it varies less between runs than the wall-clock one."""
    fn(0)  # warm-up (caches, first-call imports)
    best, best_cpu = np.inf, np.inf
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        for i in range(n):
            fn(i)
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.thread_time() - c0)
    return n / best, n / max(best_cpu, 1e-9)


def bench_lup(quick: bool = False) -> dict:
    """Poses/s of LUP from a 960x540 mask and from a contour, and of the baselines.

    Args:
        quick: fewer poses and repeats (a smoke run of a few seconds).

    Returns:
        A flat dict: `*_per_s` rates, `*_ms` per-call times, the set-up and the machine.
    """
    n_poses, repeats = (8, 2) if quick else (40, 5)
    rng = np.random.default_rng(0)
    poses = _random_poses(n_poses, rng)
    masks = [silhouette_mask(t, a, RADIUS, LENGTH, K, None, (W, H)) for t, a in poses]
    hints = [project_points((t - 1.3 * LENGTH * a)[None], K)[0] for t, a in poses]
    contours = [extract_contour(m) for m in masks]
    base = [estimate_pose(m, K, None, RADIUS, back_hint_px=h) for m, h in zip(masks, hints,
                                                                               strict=True)]
    # Time only poses LUP solves (all of them with these seeds), so every rate counts the same
    # work; the count of the others is reported.
    keep = [i for i, r in enumerate(base) if r.ok]
    unsolved = n_poses - len(keep)
    masks, hints = [masks[i] for i in keep], [hints[i] for i in keep]
    contours, base = [contours[i] for i in keep], [base[i] for i in keep]
    n_poses = len(keep)
    cap_px = [r.contour[r.labels == Label.CAP] for r in base]
    cap_rays = []
    for c in cap_px:
        r = np.column_stack([c, np.ones(len(c))]) @ np.linalg.inv(K).T
        cap_rays.append(r / np.linalg.norm(r, axis=1, keepdims=True))
    thr = 1.5 / F

    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    with one_core() as pinned:
        g = np.random.default_rng(1)

        def lup_mask(i: int, o: LupOptions | None = None) -> object:
            return estimate_pose(masks[i], K, None, RADIUS, rng=g, options=o,
                                 back_hint_px=hints[i])

        def lup_contour(i: int, o: LupOptions | None = None) -> object:
            c = contours[i]
            return estimate_pose_from_contour(c.points, K, None, RADIUS, rng=g, options=o,
                                              on_border=c.on_border, back_hint_px=hints[i])

        def lup_cap(i: int) -> object:
            est = HemisphereEstimator(cap_rays[i], base[i].m_plus, base[i].m_minus, RADIUS)
            return ransac(est, RansacOptions(threshold=thr), g)

        rates = {
            "lup_mask_per_s": _best_rate(lup_mask, n_poses, repeats),
            "lup_mask_no_refine_per_s": _best_rate(lambda i: lup_mask(i, NO_REFINE), n_poses,
                                                   repeats),
            "lup_mask_thesis_per_s": _best_rate(lambda i: lup_mask(i, THESIS), n_poses, repeats),
            "lup_contour_per_s": _best_rate(lup_contour, n_poses, repeats),
            "lup_contour_thesis_per_s": _best_rate(lambda i: lup_contour(i, THESIS), n_poses,
                                                   repeats),
            "contour_extraction_per_s": _best_rate(lambda i: extract_contour(masks[i]), n_poses,
                                                   repeats),
            "cap_lup_2pt_ransac_per_s": _best_rate(lup_cap, n_poses, repeats),
            "cap_toth_hajder_3pt_ransac_per_s": _best_rate(
                lambda i: sphere_ransac(cap_rays[i], RADIUS, thr, g), n_poses, repeats),
            "cap_toth_hajder_ls_per_s": _best_rate(
                lambda i: sphere_from_rays(cap_rays[i], RADIUS), n_poses, repeats),
            "cap_ellipse_wong_per_s": _best_rate(
                lambda i: sphere_from_ellipse(cap_px[i], K, RADIUS), n_poses, repeats),
        }
    wall = {k: v[0] for k, v in rates.items()}
    out: dict = {k: round(v, 1) for k, v in wall.items()}
    out.update({k.replace("_per_s", "_ms"): round(1e3 / v, 4) for k, v in wall.items()})
    out.update({k.replace("_per_s", "_cpu_per_s"): round(v[1], 1) for k, v in rates.items()})
    out.update({
        "image_wh": [W, H],
        "focal_px": F,
        "poses": n_poses,
        "unsolved_poses": unsolved,
        "repeats": repeats,
        "mean_contour_points": float(np.mean([len(c.points) for c in contours])),
        "mean_cap_points": float(np.mean([len(c) for c in cap_px])),
        # 1-min load average before and after the timing: the other processes on the machine
        "load_average": [round(load_before, 2),
                         round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None],
        **machine_info(pinned),
    })
    return out
