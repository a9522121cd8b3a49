"""`lustwin study tracking`: 6-DoF tracking errors and plane jitter on twin sequences.

One run of the default twin (960x540 laparoscope with distortion, 25 frames/s): the probe
sweeps the liver under `ContactSweep` (lever l1 rocking around -0.5 rad, l2 at rest), then its
last command is held so that it stays still. From the rendered exact masks:

- **Errors** (thesis Figs. 4.2-4.9): on the sweep, LUP (5 DoF, the LARLUS run's per-frame
  LUP), LARLUS + UKF (shaft visible, no MSPDR fallback) and MSPDR + UKF (the same frames with
  the shaft mask withheld; N = 200, so its first 199 frames are LUP only). Each method is scored
  on the frames where it gave its estimate, in the six components of Sec. 2.4.1; LUP has no
  self-rotation.
- **Jitter** (thesis Fig. 4.11): on the still segment, the frame-to-frame angle between
  consecutive imaging-plane normals (head +y) of LARLUS with and without the UKFs, on the exact
  masks and on masks with a fresh smooth boundary noise each frame (segmentation noise; the
  exact masks of a still probe barely change). The GT plane's own change is reported beside.

Not covered here: iSAM2 (not implemented), l2 moved, a moving laparoscope, AR videos.
"""

from __future__ import annotations

import json
import pathlib
import time
from collections import Counter
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from algorithms.lup import LupResult
from algorithms.metrics import PoseErrors, pose_errors
from algorithms.tracking import Method, ProbeTracker, TrackerOptions
from scenarios.policies import ContactSweep
from twin.render import LaparoscopeRenderer
from twin.sim import Twin

__all__ = ["study_tracking"]

COMPONENTS = ("out_of_plane", "in_plane_lateral", "in_plane_depth", "in_plane_rot",
              "out_of_plane_rot", "self_rot")
_LABELS = {"out_of_plane": "out-of-plane (mm)", "in_plane_lateral": "in-plane lateral (mm)",
           "in_plane_depth": "in-plane depth (mm)", "in_plane_rot": "in-plane rot. (deg)",
           "out_of_plane_rot": "out-of-plane rot. (deg)", "self_rot": "self-rotation (deg)"}
METHODS = ("lup", "larlus_ukf", "mspdr_ukf")
JITTER_WARMUP = 10  # frames of the still segment left out while the filters settle
MASK_NOISE = 0.25   # edge-band noise amplitude: an edge shift sd of ~0.6 px (as in study lup)


@dataclass(frozen=True, slots=True)
class _Sequence:
    """Rendered frames: (N, H, W) head and shaft masks, (N, 4, 4) GT T_cam_head, (N,) s."""

    head: NDArray[np.bool_]
    shaft: NDArray[np.bool_]
    T_gt: NDArray[np.float64]
    times: NDArray[np.float64]


def _record(n_sweep: int, n_still: int, seed: int) -> tuple[_Sequence, _Sequence, dict]:
    """Run the twin: the sweep, then the last command held. Returns both and the set-up."""
    twin = Twin(seed=seed)
    cfg = twin.config
    policy = ContactSweep(twin)
    steps = max(1, round(0.04 / cfg.timestep))  # 25 frames/s of surgery
    heads, shafts, Ts, times, forces = [], [], [], [], []
    cmd = None
    with LaparoscopeRenderer(twin) as renderer:
        for i in range(n_sweep + n_still):
            for _ in range(steps):
                if i < n_sweep or cmd is None:
                    cmd = policy(twin.time, twin.contact()[1], cfg.timestep)
                twin.set_probe(cmd)
                twin.step()
            frame = renderer.render()
            heads.append(frame.mask_head.copy())
            shafts.append(frame.mask_shaft.copy())
            Ts.append(twin.T_cam_head())
            times.append(twin.time)
            forces.append(twin.contact()[1])
    H, S, T, t = (np.array(a) for a in (heads, shafts, Ts, times))
    sweep = _Sequence(H[:n_sweep], S[:n_sweep], T[:n_sweep], t[:n_sweep])
    still = _Sequence(H[n_sweep:], S[n_sweep:], T[n_sweep:], t[n_sweep:])
    intr = cfg.intrinsics
    setup = {"image_wh": [intr.width, intr.height], "frame_rate_hz": round(1 / (steps *
             cfg.timestep), 2), "sweep_frames": n_sweep, "still_frames": n_still,
             "mean_force_sweep_N": float(np.mean(forces[:n_sweep])),
             "mean_force_still_N": float(np.mean(forces[n_sweep:])),
             "distortion": np.asarray(intr.dist).tolist()}
    return sweep, still, setup | {"K": np.asarray(intr.K).tolist(), "_dist": intr.dist}


def _noisy_mask(mask: NDArray[np.bool_], rng: np.random.Generator,
                amp: float) -> NDArray[np.bool_]:
    # A blurred step plus a spatially correlated field confined to the edge band (weight
    # 4 f (1 - f)), re-thresholded: the edge moves by ~amp / 0.4 px, correlated over ~3 px.
    f = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.0)
    n = cv2.GaussianBlur(rng.standard_normal(mask.shape).astype(np.float32), (0, 0), 3.0)
    n *= amp / max(float(n.std()), 1e-9)
    return (f + 4.0 * f * (1.0 - f) * n) > 0.5


def _lup_pose(lup: LupResult) -> NDArray[np.float64]:
    """(4, 4) holding a LUP result's tip and axis (+z); only those are scored (5 DoF)."""
    T = np.eye(4)
    T[:3, 3] = lup.tip
    T[:3, 2] = lup.axis
    return T


def _track(seq: _Sequence, K: NDArray, dist: NDArray | None, options: TrackerOptions,
           rng: np.random.Generator, shaft: bool, heads: NDArray | None = None,
           shafts: NDArray | None = None) -> list:
    tracker = ProbeTracker(K, dist, options, rng=rng)
    heads = seq.head if heads is None else heads
    shafts = seq.shaft if shafts is None else shafts
    return [tracker.update(h, s if shaft else None, float(t))
            for h, s, t in zip(heads, shafts, seq.times, strict=True)]


def _errors(rows: list, T_gt: NDArray, six_dof: bool) -> PoseErrors | None:
    if not rows:
        return None
    Te = np.array([r[0] for r in rows])
    Tg = T_gt[[r[1] for r in rows]]
    if six_dof:
        return pose_errors(Te[:, :3, 3], Te[:, :3, 2], Tg[:, :3, 3], Tg[:, :3, 2],
                           Te[:, :3, :3], Tg[:, :3, :3])
    e = pose_errors(Te[:, :3, 3], Te[:, :3, 2], Tg[:, :3, 3], Tg[:, :3, 2])
    return PoseErrors(e.out_of_plane, e.in_plane_lateral, e.in_plane_depth, e.in_plane_rot,
                      e.out_of_plane_rot, np.full(len(rows), np.nan))


def _report_units(e: PoseErrors) -> dict[str, NDArray]:
    return {c: np.asarray(getattr(e, c)) * (1e3 if c in COMPONENTS[:3] else 180 / np.pi)
            for c in COMPONENTS}


def _table(e: PoseErrors | None, frames: int) -> dict:
    out: dict = {"frames": frames}
    if e is None:
        return out
    for c, v in _report_units(e).items():
        v = v[np.isfinite(v)]
        unit = "mm" if c in COMPONENTS[:3] else "deg"
        out[f"{c}_{unit}"] = ({} if v.size == 0 else {
            "median_abs": float(np.median(np.abs(v))), "mae": float(np.abs(v).mean()),
            "mean": float(v.mean()), "sd": float(v.std()),
            "p95_abs": float(np.percentile(np.abs(v), 95))})
    return out


def _plane_jitter_deg(Ts: NDArray) -> NDArray[np.float64]:
    """(N-1,) angles (deg) between consecutive imaging-plane normals (head +y) of (N, 4, 4)."""
    n = Ts[:, :3, 1]
    c = np.clip((n[1:] * n[:-1]).sum(-1), -1.0, 1.0)
    return np.degrees(np.arccos(c))


def _jitter_stats(j: NDArray) -> dict:
    if j.size == 0:
        return {"frames": 0}
    return {"frames": int(j.size), "median_deg": float(np.median(j)),
            "mean_deg": float(j.mean()), "p95_deg": float(np.percentile(j, 95)),
            "rms_deg": float(np.sqrt(np.mean(j ** 2)))}


def _still_jitter(seq: _Sequence, results: list) -> NDArray[np.float64]:
    # Consecutive 6-DoF LARLUS frames only, after the warm-up.
    idx = [i for i, r in enumerate(results)
           if i >= JITTER_WARMUP and r.method is Method.LARLUS]
    pairs = [(a, b) for a, b in zip(idx[:-1], idx[1:], strict=True) if b == a + 1]
    if not pairs:
        return np.zeros(0)
    Ts = np.array([[results[a].T_cam_head, results[b].T_cam_head] for a, b in pairs])
    n0, n1 = Ts[:, 0, :3, 1], Ts[:, 1, :3, 1]
    return np.degrees(np.arccos(np.clip((n0 * n1).sum(-1), -1.0, 1.0)))


def _plot(errors: dict[str, PoseErrors | None], jitter: dict[str, NDArray], out_dir:
          pathlib.Path, title: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = {"lup": "LUP", "larlus_ukf": "LARLUS+UKF", "mspdr_ukf": "MSPDR+UKF"}
    fig, axs = plt.subplots(2, 3, figsize=(13, 7))
    for ax, c in zip(axs.ravel(), COMPONENTS, strict=True):
        data, labels = [], []
        for m in METHODS:
            e = errors[m]
            if e is None:
                continue
            v = _report_units(e)[c]
            v = v[np.isfinite(v)]
            if v.size >= 2:
                data.append(v)
                labels.append(f"{names[m]}\n(n={v.size})")
        if data:
            ax.violinplot(data, showmedians=True, showextrema=True)
            ax.set_xticks(np.arange(1, len(data) + 1), labels, fontsize=8)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title(_LABELS[c], fontsize=10)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out_dir / "tracking_errors.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4))
    keys = [k for k, v in jitter.items() if v.size >= 2]
    if keys:
        ax.violinplot([np.maximum(jitter[k], 1e-6) for k in keys], showmedians=True)
        ax.set_xticks(np.arange(1, len(keys) + 1), [k.replace("_", "\n") for k in keys],
                      fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("frame-to-frame plane normal change (deg)")
    ax.set_title("Imaging-plane jitter, still probe (LARLUS)", fontsize=10)
    ax.grid(alpha=0.3, axis="y", which="both")
    fig.tight_layout()
    fig.savefig(out_dir / "tracking_jitter.png", dpi=110)
    plt.close(fig)
    return ["tracking_errors.png", "tracking_jitter.png"]


def study_tracking(out_dir: pathlib.Path, quick: bool = False, seed: int = 0) -> dict:
    """Run the tracking study; write violin plots and `tracking_study.json` to out_dir.

    Args:
        out_dir: output folder (created).
        quick: a 250-frame sweep (10 s, one loop of the path) and a 50-frame still probe,
            instead of 500 and 125.
        seed: seeds the twin (textures) and, through one SeedSequence, the trackers' RANSAC
            and the mask noise.

    Returns:
        The table written to JSON: `setup`; `errors[method]` with the frame count and, per
        Sec. 2.4.1 component (mm, deg), `median_abs`, `mae`, signed `mean`, `sd`, `p95_abs`;
        `methods_used` (per run, frames per Method); `jitter[condition]` with `median_deg`,
        `mean_deg`, `p95_deg`, `rms_deg`; `jitter_ratio` (unfiltered / filtered medians);
        `plots`.
    """
    t0 = time.perf_counter()
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n_sweep, n_still = (250, 50) if quick else (500, 125)
    sweep, still, setup = _record(n_sweep, n_still, seed)
    K, dist = np.array(setup.pop("K")), setup.pop("_dist")
    g_lar, g_msp, g_jit, g_noise = (np.random.default_rng(s) for s in
                                    np.random.SeedSequence(seed).spawn(4))
    larlus_only = TrackerOptions(use_mspdr=False)
    lar = _track(sweep, K, dist, larlus_only, g_lar, shaft=True)
    msp = _track(sweep, K, dist, TrackerOptions(), g_msp, shaft=False)
    rows = {
        "lup": [(_lup_pose(r.lup), i) for i, r in enumerate(lar)
                if r.lup is not None and r.lup.ok],
        "larlus_ukf": [(r.T_cam_head, i) for i, r in enumerate(lar) if r.method is Method.LARLUS],
        "mspdr_ukf": [(r.T_cam_head, i) for i, r in enumerate(msp) if r.method is Method.MSPDR],
    }
    errors = {m: _errors(v, sweep.T_gt, six_dof=m != "lup") for m, v in rows.items()}
    table: dict = {"setup": setup | {"seed": seed, "quick": quick, "mspdr_window": 200,
                                     "lever_l2": "at rest", "laparoscope": "static",
                                     "units": "mm and deg"}}
    table["errors"] = {m: _table(errors[m], len(rows[m])) for m in METHODS}
    table["methods_used"] = {
        "larlus_run": dict(Counter(r.method.value for r in lar)),
        "mspdr_run": dict(Counter(r.method.value for r in msp)),
        "larlus_run_reasons": dict(Counter(r.reason.split(" (")[0] for r in lar if r.reason)),
        "mspdr_run_reasons": dict(Counter(r.reason.split(";")[-1].split(" (")[0].strip()
                                          for r in msp if r.reason)),
    }

    noisy_h = np.array([_noisy_mask(m, g_noise, MASK_NOISE) for m in still.head])
    noisy_s = np.array([_noisy_mask(m, g_noise, MASK_NOISE) & ~h
                        for m, h in zip(still.shaft, noisy_h, strict=True)])
    jitter: dict[str, NDArray] = {"gt": _plane_jitter_deg(still.T_gt[JITTER_WARMUP:])}
    for masks, hs, ss in (("exact", None, None), ("noisy", noisy_h, noisy_s)):
        for filt in (True, False):
            res = _track(still, K, dist, TrackerOptions(use_mspdr=False, filter=filt), g_jit,
                         shaft=True, heads=hs, shafts=ss)
            jitter[f"{masks}_{'filtered' if filt else 'unfiltered'}"] = _still_jitter(still, res)
    table["jitter"] = {k: _jitter_stats(v) for k, v in jitter.items()}
    table["jitter"]["mask_noise"] = (f"edge band field, amplitude {MASK_NOISE}, fresh each "
                                     "frame: edge shift sd ~0.6 px")
    table["jitter_ratio"] = {}
    for masks in ("exact", "noisy"):
        f, u = jitter[f"{masks}_filtered"], jitter[f"{masks}_unfiltered"]
        ok = f.size and u.size and np.median(f) > 0
        table["jitter_ratio"][masks] = float(np.median(u) / np.median(f)) if ok else None
    title = (f"Twin ContactSweep, {n_sweep} frames at {setup['image_wh'][0]}x"
             f"{setup['image_wh'][1]}: pose errors (Sec. 2.4.1 frames) against GT")
    table["plots"] = _plot(errors, jitter, out_dir, title)
    table["setup"]["seconds"] = round(time.perf_counter() - t0, 1)
    (out_dir / "tracking_study.json").write_text(json.dumps(table, indent=1))
    return table
