"""`lustwin study lup`: the Monte Carlo sensitivity analysis of thesis Sec. 3.4.1, and more.

Set-up of the thesis: a 1920x1080 laparoscope with f = 1235 px, the tip at the image centre
10 cm away, the head rotated about the camera y axis (pitch = angle between the head axis and
the camera xy plane); the cap's silhouette sampled at 50 points of which 10 are drawn per
trial; the two silhouette lines and the cap pixels perturbed by the segmentation-noise model
(algorithms.lup.noise); 10,000 trials per setting. Four sweeps follow the thesis' Figs.
3.4-3.7 (pitch, depth, noise gain, number of cap inliers with both sphere baselines). The
trials feed lines 9-11 of Algorithm 2 directly (all inputs are inliers, so the hemisphere is
the n-point least squares of Eq. 3.4-3.5, batched over trials).

A fifth experiment goes beyond the thesis: whole masks rendered at the twin's 960x540, exact
and with a smooth boundary noise, through the full pipeline, comparing the thesis pipeline,
the de-biased contour with re-classification, and the nonlinear silhouette refinement. It
measures how much the refinement improves depth.
"""

from __future__ import annotations

import json
import pathlib
import time

import cv2
import numpy as np

from algorithms.lup import ContourMode, LupOptions, estimate_pose
from algorithms.lup.baselines import sphere_from_ellipse, sphere_from_rays_batch
from algorithms.lup.hemisphere import centre_from_scaled_ray
from algorithms.lup.noise import (
    SegmentationNoise,
    cap_outward_normals,
    perturb_cap_pixels,
    perturb_plane_normals,
)
from algorithms.metrics import pose_errors
from algorithms.spherocylinder import project_points, silhouette_contour, silhouette_mask

W, H, F = 1920, 1080, 1235.0
K = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])
RADIUS, LENGTH = 0.005, 0.03
N_CAP = 50
PITCH_DEG = np.arange(-70, 71, 10)
DEPTHS = np.array([0.05, 0.075, 0.10, 0.125, 0.15, 0.175, 0.20])
GAINS = np.array([0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0])
INLIERS = np.array([2, 3, 4, 5, 6, 8, 10, 12, 15, 20, 30])
COMPONENTS = ["out_of_plane_mm", "in_plane_lateral_mm", "in_plane_depth_mm",
              "out_of_plane_rot_deg", "in_plane_rot_deg"]

# Ablation of the mask experiment, from the thesis pipeline to the default one.
MASK_METHODS = {
    "thesis": LupOptions(contour_mode=ContourMode.PIXEL_CENTRES, reclassify_rounds=0,
                         refine=False),
    "thesis+refine": LupOptions(contour_mode=ContourMode.PIXEL_CENTRES, reclassify_rounds=0),
    "edge": LupOptions(reclassify_rounds=0, refine=False),
    "edge+reclassify": LupOptions(refine=False),
    "edge+reclassify+refine": LupOptions(),
}


def _gt(pitch_rad: float, depth: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([0.0, 0.0, depth]), np.array([np.cos(pitch_rad), 0.0, np.sin(pitch_rad)])


def _setting(pitch_rad: float, depth: float) -> dict:
    tip, axis = _gt(pitch_rad, depth)
    c = silhouette_contour(tip, axis, RADIUS, LENGTH, K, None, n_cap=N_CAP)
    centre = project_points(tip[None], K)[0]
    return {"tip": tip, "axis": axis, "cap": c.cap, "normals": cap_outward_normals(c.cap, centre),
            "m_plus": c.m_plus, "m_minus": c.m_minus}


def _rays(px: np.ndarray) -> np.ndarray:
    r = np.concatenate([px, np.ones(px.shape[:-1] + (1,))], axis=-1) @ np.linalg.inv(K).T
    return r / np.linalg.norm(r, axis=-1, keepdims=True)


def _lup_batch(S: np.ndarray, mp: np.ndarray, mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 3.4-3.5 and the axis, over (T, n, 3) cap rays and (T, 3) plane normals."""
    QT = np.concatenate([S + mp[:, None, :], S + mm[:, None, :]], axis=1)
    A = np.einsum("bni,bnj->bij", QT, QT)
    t = np.linalg.solve(A, QT.sum(axis=1)[..., None])[..., 0]
    tip = centre_from_scaled_ray(t, RADIUS)
    u0 = np.cross(mp, mm)
    u0 /= np.linalg.norm(u0, axis=1, keepdims=True)
    # Orient the axis towards the cap: the cap's outward normals lean along +h.
    X = (S * tip[:, None, :]).sum(-1, keepdims=True) * S
    side = ((X - tip[:, None, :]) * u0[:, None, :]).sum(-1).mean(axis=1)
    return tip, np.where(side[:, None] >= 0, u0, -u0)


def _trials(settings: list[dict], n_trials: int, n_pts: int, noise: SegmentationNoise,
            rng: np.random.Generator, baselines: bool = False) -> dict:
    """n_trials Monte Carlo trials, each on a setting drawn uniformly from `settings`."""
    which = rng.integers(len(settings), size=n_trials)
    pick = np.argsort(rng.random((n_trials, N_CAP)), axis=1)[:, :n_pts]
    cap = np.stack([s["cap"] for s in settings])[which[:, None], pick]
    nrm = np.stack([s["normals"] for s in settings])[which[:, None], pick]
    tip_gt = np.stack([s["tip"] for s in settings])[which]
    axis_gt = np.stack([s["axis"] for s in settings])[which]
    mp = perturb_plane_normals(np.stack([s["m_plus"] for s in settings])[which], noise, rng)
    mm = perturb_plane_normals(np.stack([s["m_minus"] for s in settings])[which], noise, rng)
    px = perturb_cap_pixels(cap, nrm, noise, rng)
    S = _rays(px)
    tip, axis = _lup_batch(S, mp, mm)
    out = {"lup": _summary(pose_errors(tip, axis, tip_gt, axis_gt))}
    if baselines:
        if n_pts >= 3:
            th = sphere_from_rays_batch(S, RADIUS)
            out["toth_hajder"] = _summary(pose_errors(th, axis_gt, tip_gt, axis_gt), rot=False)
        if n_pts >= 5:
            el = np.full((n_trials, 3), np.nan)
            for i in range(n_trials):
                c = sphere_from_ellipse(px[i], K, RADIUS)
                if c is not None:
                    el[i] = c
            out["ellipse_wong"] = _summary(pose_errors(el, axis_gt, tip_gt, axis_gt), rot=False)
    return out


def _summary(e, rot: bool = True) -> dict:
    s = e.summary_mm_deg()
    fails = float(np.mean(~np.isfinite(np.asarray(e.in_plane_depth))))
    keep = COMPONENTS if rot else COMPONENTS[:3]
    return {**{k: s[k] for k in keep}, "fail_rate": fails}


def _collect(rows: list[dict]) -> dict:
    """List of per-setting results -> {method: {component: {stat: [values]}}}."""
    out: dict = {}
    for row in rows:
        for method, comps in row.items():
            for comp, val in comps.items():
                slot = out.setdefault(method, {}).setdefault(comp, {} if isinstance(val, dict)
                                                             else [])
                if isinstance(val, dict):
                    for stat, v in val.items():
                        slot.setdefault(stat, []).append(v)
                else:
                    slot.append(val)
    return out


def _noisy_mask(mask: np.ndarray, rng: np.random.Generator, amp: float) -> np.ndarray:
    # Smooth boundary noise: a blurred step plus a spatially correlated field confined to the
    # edge band (weight 4 f (1 - f)), re-thresholded. The edge moves by about amp / 0.4 px
    # (0.4 /px: the slope of the sigma = 1 px blurred step), correlated over ~3 px.
    f = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.0)
    n = cv2.GaussianBlur(rng.standard_normal(mask.shape).astype(np.float32), (0, 0), 3.0)
    n *= amp / max(float(n.std()), 1e-9)
    return (f + 4.0 * f * (1.0 - f) * n) > 0.5


def _mask_experiment(n_poses: int, rng: np.random.Generator) -> dict:
    w, h, f = 960, 540, 617.5
    Km = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    methods = MASK_METHODS
    est: dict = {c: {m: [] for m in methods} for c in ("exact", "noisy")}
    gts: list = []
    tried = 0
    failed = {c: dict.fromkeys(methods, 0) for c in est}
    while len(gts) < n_poses and tried < 20 * n_poses:
        u, v, depth = rng.uniform(200, w - 200), rng.uniform(150, h - 150), rng.uniform(0.06, 0.15)
        ray = np.linalg.solve(Km, [u, v, 1.0])
        tip = depth * ray / ray[2]
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        if abs(axis @ tip) / np.linalg.norm(tip) > np.cos(np.deg2rad(35)):
            continue
        tried += 1
        mask = silhouette_mask(tip, axis, RADIUS, LENGTH, Km, None, (w, h))
        hint = project_points((tip - 1.3 * LENGTH * axis)[None], Km)[0]
        masks = {"exact": mask, "noisy": _noisy_mask(mask, rng, 0.25)}
        results = {c: {m: estimate_pose(mk, Km, None, RADIUS, rng=rng, options=o,
                                        back_hint_px=hint) for m, o in methods.items()}
                   for c, mk in masks.items()}
        for c, rs in results.items():
            for m, r in rs.items():
                failed[c][m] += not r.ok
        if not all(r.ok for rs in results.values() for r in rs.values()):
            continue  # only poses every method solves, so the comparison is paired
        gts.append((tip, axis))
        for c, rs in results.items():
            for m, r in rs.items():
                est[c][m].append((r.tip, r.axis))
    tip_gt = np.array([g[0] for g in gts])
    axis_gt = np.array([g[1] for g in gts])
    out: dict = {"image_wh": [w, h], "focal_px": f, "poses": len(gts), "poses_tried": tried,
                 "failures": failed,
                 "boundary_noise": "edge band field, sd 0.25 over the sigma=1 px blurred step, "
                                   "correlated over 3 px: edge shift sd ~0.6 px"}
    for c in est:
        out[c] = {}
        for m, vals in est[c].items():
            t = np.array([x[0] for x in vals])
            a = np.array([x[1] for x in vals])
            out[c][m] = _summary(pose_errors(t, a, tip_gt, axis_gt))
    return out


def _plot(table: dict, out_dir: pathlib.Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    labels = {"out_of_plane_mm": "out-of-plane (mm)",
              "in_plane_lateral_mm": "in-plane lateral (mm)",
              "in_plane_depth_mm": "in-plane depth (mm)",
              "out_of_plane_rot_deg": "out-of-plane rot. (deg)",
              "in_plane_rot_deg": "in-plane rot. (deg)"}
    sweeps = [("pitch", "values_deg", "head pitch (deg)"), ("depth", "values_mm", "depth (mm)"),
              ("noise", "gains", "noise gain")]
    for key, xkey, xlabel in sweeps:
        sw = table[key]
        x = np.asarray(sw[xkey])
        fig, axs = plt.subplots(1, 5, figsize=(17, 3.2))
        for ax, comp in zip(axs, COMPONENTS, strict=True):
            d = sw["lup"][comp]
            ax.errorbar(x, d["mae"], yerr=d["sd"], fmt="o-", capsize=3, ms=3)
            ax.set_title(labels[comp], fontsize=9)
            ax.set_xlabel(xlabel, fontsize=8)
            ax.grid(alpha=0.3)
        axs[0].set_ylabel("MAE, bars: sd")
        fig.suptitle(f"LUP sensitivity vs {xlabel} (thesis 3.4.1 set-up, "
                     f"{table['setup']['trials_per_setting']} trials per point)", fontsize=10)
        fig.tight_layout()
        name = f"lup_{key}.png"
        fig.savefig(out_dir / name, dpi=110)
        plt.close(fig)
        files.append(name)
    sw = table["inliers"]
    fig, axs = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, comp in zip(axs, COMPONENTS[:3], strict=True):
        for method, style in (("lup", "o-"), ("toth_hajder", "s--"), ("ellipse_wong", "^:")):
            n = np.asarray(sw["n"])
            mae = np.full(len(n), np.nan)
            vals = sw[method][comp]["mae"]
            mae[len(n) - len(vals):] = vals
            ax.semilogy(n, mae, style, ms=4, label=method)
        ax.set_title(labels[comp], fontsize=9)
        ax.set_xlabel("cap inliers", fontsize=8)
        ax.grid(alpha=0.3, which="both")
    axs[0].set_ylabel("MAE")
    axs[0].legend(fontsize=8)
    fig.suptitle("Hemisphere centre vs number of cap inliers: LUP and the sphere baselines",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(out_dir / "lup_inliers.png", dpi=110)
    plt.close(fig)
    files.append("lup_inliers.png")
    mk = table["masks"]
    fig, axs = plt.subplots(1, 2, figsize=(13, 3.8), sharey=True)
    methods = list(MASK_METHODS)
    xs = np.arange(len(COMPONENTS))
    bw = 0.8 / len(methods)
    for ax, cond in zip(axs, ("exact", "noisy"), strict=True):
        for i, m in enumerate(methods):
            ax.bar(xs + (i - (len(methods) - 1) / 2) * bw,
                   [mk[cond][m][c]["mae"] for c in COMPONENTS], bw, label=m)
        ax.set_xticks(xs, [labels[c] for c in COMPONENTS], rotation=20, fontsize=7)
        ax.set_title(f"{cond} 960x540 masks, {mk['poses']} poses", fontsize=9)
        ax.set_yscale("log")
        ax.grid(alpha=0.3, axis="y", which="both")
    axs[0].set_ylabel("MAE (mm / deg)")
    axs[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "lup_masks.png", dpi=110)
    plt.close(fig)
    files.append("lup_masks.png")
    return files


def study_lup(out_dir: pathlib.Path, quick: bool = False, seed: int = 0) -> dict:
    """Run the LUP sensitivity study; write PNG plots and `lup_study.json` to out_dir.

    Args:
        out_dir: output folder (created).
        quick: 300 trials per setting and 24 mask poses instead of 10,000 and 300.
        seed: root seed; each sweep gets its own child generator.

    Returns:
        The table written to JSON: for every sweep and method, per error component of thesis
        Sec. 2.4.1, lists of `mae`, signed `mean` and `sd` (mm, deg) over the sweep values.
    """
    t0 = time.perf_counter()
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n_trials, n_masks = (300, 24) if quick else (10_000, 300)
    g_pitch, g_depth, g_noise, g_inl, g_mask = (np.random.default_rng(s) for s in
                                                np.random.SeedSequence(seed).spawn(5))
    noise = SegmentationNoise()
    pitches = np.deg2rad(PITCH_DEG)
    at_10cm = [_setting(p, 0.10) for p in pitches]
    table: dict = {"setup": {
        "image_wh": [W, H], "focal_px": F, "radius_m": RADIUS, "tip": "image centre",
        "cap_samples": N_CAP, "cap_points_used": 10, "trials_per_setting": n_trials,
        "noise": {"sigma_theta_rad": noise.sigma_theta, "sigma_phi_rad": noise.sigma_phi,
                  "tip_px": f"gamma, mean {noise.tip_mean_px}, sd {noise.tip_sd_px}, outward"},
        "seed": seed, "quick": quick,
        "random_pitch": "uniform over the pitch grid", "units": "mm and deg",
    }}
    rows = [_trials([s], n_trials, 10, noise, g_pitch) for s in at_10cm]
    table["pitch"] = {"values_deg": PITCH_DEG.tolist(), **_collect(rows)}
    rows = [_trials([_setting(p, d) for p in pitches], n_trials, 10, noise, g_depth)
            for d in DEPTHS]
    table["depth"] = {"values_mm": (DEPTHS * 1e3).tolist(), **_collect(rows)}
    rows = [_trials(at_10cm, n_trials, 10, SegmentationNoise(gain=float(gn)), g_noise)
            for gn in GAINS]
    table["noise"] = {"gains": GAINS.tolist(), **_collect(rows)}
    rows = [_trials(at_10cm, n_trials, int(n), noise, g_inl, baselines=True) for n in INLIERS]
    table["inliers"] = {"n": INLIERS.tolist(), **_collect(rows)}
    table["masks"] = _mask_experiment(n_masks, g_mask)
    table["setup"]["seconds"] = round(time.perf_counter() - t0, 1)
    table["plots"] = _plot(table, out_dir)
    (out_dir / "lup_study.json").write_text(json.dumps(table, indent=1))
    return table
