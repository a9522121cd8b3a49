"""`lustwin study tracking`: 6-DoF tracking errors, plane jitter and AR videos on twin sequences.

One run of the default twin (960x540 laparoscope with distortion, 25 frames/s), in segments
that each start a fresh tracker:

- **sweep**: the probe sweeps the liver under `ContactSweep` (transducer rolled into the
  surface, the head laid along it, lever l1 rocking gently, l2 at rest), static laparoscope:
  the assumptions of both LARLUS and MSPDR hold (MSPDR's only as far as the liver is planar
  under the loop).
- **still**: the sweep's last command held (the probe still), for jitter (thesis Fig. 4.11):
  the frame-to-frame angle between consecutive imaging-plane normals (head +y) of LARLUS
  with and without the UKFs, on the exact masks and on masks with a fresh smooth boundary
  noise each frame (segmentation noise; exact masks of a still probe barely change).
- **l2_moved**: the sweep goes on with lever l2 swinging (0.3 rad, 4 s period): LARLUS's
  assumption (imaging plane containing the shaft) fails.
- **moving_laparoscope**: the sweep goes on, l2 at rest, while the laparoscope pans (4 deg
  and 6 mm, 5 s period): MSPDR's Staticity assumption fails.

From the rendered exact masks, on each of sweep, l2_moved and moving_laparoscope (thesis Figs.
4.2-4.9): LUP (5 DoF, the LARLUS run's per-frame LUP), LARLUS + UKF (shaft visible, no MSPDR
fallback) and MSPDR + UKF and MSPDR + iSAM2 (the same frames with the shaft mask withheld;
N = 200, so their first 199 frames are LUP only). Each method is scored on the frames where it
gave its estimate, in the six components of Sec. 2.4.1; LUP has no self-rotation. The last
frames of the sweep are also rendered in colour with the virtual ultrasound, and the LARLUS
track is drawn on them as one AR video per visualisation mode of `algorithms.ar`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time
from collections import Counter
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from algorithms.ar import OverlayMode, UltrasoundPlane, render_overlay
from algorithms.lup import LupResult
from algorithms.metrics import PoseErrors, pose_errors
from algorithms.tracking import Method, MspdrFilter, ProbeTracker, TrackerOptions
from scenarios.policies import ContactSweep
from twin.render import LaparoscopeRenderer
from twin.sim import ProbeCommand, Twin
from twin.transforms import make_T, rot_y

__all__ = ["study_tracking"]

COMPONENTS = ("out_of_plane", "in_plane_lateral", "in_plane_depth", "in_plane_rot",
              "out_of_plane_rot", "self_rot")
_LABELS = {"out_of_plane": "out-of-plane (mm)", "in_plane_lateral": "in-plane lateral (mm)",
           "in_plane_depth": "in-plane depth (mm)", "in_plane_rot": "in-plane rot. (deg)",
           "out_of_plane_rot": "out-of-plane rot. (deg)", "self_rot": "self-rotation (deg)"}
METHODS = ("lup", "larlus_ukf", "mspdr_ukf", "mspdr_isam2")
_NAMES = {"lup": "LUP", "larlus_ukf": "LARLUS+UKF", "mspdr_ukf": "MSPDR+UKF",
          "mspdr_isam2": "MSPDR+iSAM2"}
SEQUENCES = ("sweep", "l2_moved", "moving_laparoscope")
JITTER_WARMUP = 10  # frames of the still segment left out while the filters settle
MASK_NOISE = 0.25   # edge-band noise amplitude: an edge shift sd of ~0.6 px (as in study lup)
L2_AMPLITUDE, L2_PERIOD = 0.3, 4.0             # rad, s
PAN_DEG, PAN_MM, PAN_PERIOD = 4.0, 6.0, 5.0    # laparoscope pan: yaw, sideways shift, period


@dataclass(slots=True)
class _Sequence:
    """Rendered frames: (N, H, W) head and shaft masks, (N, 4, 4) GT T_cam_head, (N,) s, and
    for the AR segment the colour frames and ultrasound images."""

    head: list = field(default_factory=list)
    shaft: list = field(default_factory=list)
    T_gt: list = field(default_factory=list)
    times: list = field(default_factory=list)
    forces: list = field(default_factory=list)
    rgb: list = field(default_factory=list)
    us: list = field(default_factory=list)

    def frozen(self) -> _Sequence:
        return _Sequence(*(np.array(getattr(self, f.name)) if f.name not in ("rgb", "us")
                           else getattr(self, f.name) for f in dataclasses.fields(self)))


def _record(lengths: dict[str, int], n_ar: int, seed: int) -> tuple[dict[str, _Sequence], dict]:
    """Run the twin through the segments of `lengths` (in its order). Returns them, set-up."""
    from twin.ultrasound import UltrasoundProbe

    twin = Twin(seed=seed)
    cfg = twin.config
    policy = ContactSweep(twin)
    steps = max(1, round(0.04 / cfg.timestep))  # 25 frames/s of surgery
    T0_cam = twin.T_world_cam()
    seqs: dict[str, _Sequence] = {}
    us_geom: dict = {}
    cmd: ProbeCommand | None = None
    with LaparoscopeRenderer(twin) as renderer:
        ultrasound = UltrasoundProbe(twin, seed=seed) if n_ar else None
        for name, n in lengths.items():
            seq = seqs[name] = _Sequence()
            t_start = twin.time
            for i in range(n):
                for _ in range(steps):
                    if name != "still" or cmd is None:
                        cmd = policy(twin.time, twin.contact()[1], cfg.timestep)
                        if name == "l2_moved":
                            cmd = dataclasses.replace(cmd, lever_l2=L2_AMPLITUDE * math.sin(
                                2 * math.pi * (twin.time - t_start) / L2_PERIOD))
                    twin.set_probe(cmd)
                    twin.step()
                if name == "moving_laparoscope":
                    ph = math.sin(2 * math.pi * (twin.time - t_start) / PAN_PERIOD)
                    twin.set_laparoscope_pose(T0_cam @ make_T(
                        rot_y(math.radians(PAN_DEG) * ph), np.array([PAN_MM * 1e-3 * ph, 0, 0])))
                frame = renderer.render()
                seq.head.append(frame.mask_head.copy())
                seq.shaft.append(frame.mask_shaft.copy())
                seq.T_gt.append(twin.T_cam_head())
                seq.times.append(twin.time)
                seq.forces.append(twin.contact()[1])
                if name == "sweep" and ultrasound is not None and i >= n - n_ar:
                    us = ultrasound.frame()
                    seq.rgb.append(frame.rgb.copy())
                    seq.us.append(us.bmode.copy())
                    us_geom = {"T_head_us": us.T_head_us.copy(), "scale": us.scale.copy()}
            if name == "moving_laparoscope":
                twin.set_laparoscope_pose(T0_cam)
    intr = cfg.intrinsics
    setup = {"image_wh": [intr.width, intr.height],
             "frame_rate_hz": round(1 / (steps * cfg.timestep), 2), "frames": dict(lengths),
             "mean_force_N": {k: float(np.mean(v.forces)) for k, v in seqs.items()},
             "distortion": np.asarray(intr.dist).tolist(),
             "lever_l2": {"l2_moved": f"{L2_AMPLITUDE} rad sine, {L2_PERIOD} s period",
                          "others": "at rest"},
             "laparoscope": {"moving_laparoscope": f"pans {PAN_DEG} deg yaw and {PAN_MM} mm "
                             f"sideways, {PAN_PERIOD} s period", "others": "static"}}
    return ({k: v.frozen() for k, v in seqs.items()},
            setup | {"K": np.asarray(intr.K).tolist(), "_dist": intr.dist, "_us": us_geom})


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
    """One fresh tracker over the sequence; the shaft mask withheld unless `shaft`."""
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


def _plot_errors(errors: dict[str, PoseErrors | None], path: pathlib.Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(2, 3, figsize=(14, 7))
    for ax, c in zip(axs.ravel(), COMPONENTS, strict=True):
        data, labels = [], []
        for m in METHODS:
            e = errors.get(m)
            if e is None:
                continue
            v = _report_units(e)[c]
            v = v[np.isfinite(v)]
            if v.size >= 2:
                data.append(v)
                labels.append(f"{_NAMES[m]}\n(n={v.size})")
        if data:
            ax.violinplot(data, showmedians=True, showextrema=True)
            ax.set_xticks(np.arange(1, len(data) + 1), labels, fontsize=7)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title(_LABELS[c], fontsize=10)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_jitter(jitter: dict[str, NDArray], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _ar_videos(seq: _Sequence, results: list, us_geom: dict, K: NDArray, dist: NDArray | None,
               out_dir: pathlib.Path) -> dict[str, dict]:
    """One MP4 per OverlayMode of the AR segment (the sweep's last frames), LARLUS track."""
    import imageio.v2 as imageio

    n = len(seq.rgb)
    if n == 0:
        return {}
    first = len(results) - n
    plane = UltrasoundPlane(us_geom["T_head_us"], us_geom["scale"], seq.us[0].shape[::-1])
    out: dict[str, dict] = {}
    for mode in OverlayMode:
        frames, shown = [], 0
        for k in range(n):
            r, i = results[first + k], first + k
            img = seq.rgb[k]
            if r.overlay_visible:
                img = render_overlay(img, seq.us[k], r.T_cam_head, plane, K, dist, mode,
                                     probe_mask=seq.head[i] | seq.shaft[i])
                shown += 1
            else:
                img = img.copy()
            label = f"{mode.value}  {r.method.name} {r.num_dof}-DoF" + (
                "" if r.overlay_visible else f" (hidden: {r.reason or 'gate'})")
            cv2.putText(img, label[:90], (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (255, 255, 255), 1, cv2.LINE_AA)
            frames.append(img)
        name = f"tracking_ar_{mode.value}.mp4"
        imageio.mimwrite(out_dir / name, frames, fps=25, macro_block_size=1)
        out[mode.value] = {"file": name, "frames": n, "overlay_frames": shown}
    return out


def _sequence_errors(seq: _Sequence, K: NDArray, dist: NDArray | None,
                     gens: list[np.random.Generator]) -> tuple[dict, dict, list]:
    """The four methods on one sequence: (errors, methods_used, LARLUS results)."""
    lar = _track(seq, K, dist, TrackerOptions(use_mspdr=False), gens[0], shaft=True)
    ukf = _track(seq, K, dist, TrackerOptions(), gens[1], shaft=False)
    isam2 = _track(seq, K, dist, TrackerOptions(mspdr_filter=MspdrFilter.ISAM2), gens[2],
                   shaft=False)
    rows = {
        "lup": [(_lup_pose(r.lup), i) for i, r in enumerate(lar)
                if r.lup is not None and r.lup.ok],
        "larlus_ukf": [(r.T_cam_head, i) for i, r in enumerate(lar) if r.method is Method.LARLUS],
        "mspdr_ukf": [(r.T_cam_head, i) for i, r in enumerate(ukf) if r.method is Method.MSPDR],
        "mspdr_isam2": [(r.T_cam_head, i) for i, r in enumerate(isam2)
                        if r.method is Method.MSPDR],
    }
    errors = {m: _errors(v, seq.T_gt, six_dof=m != "lup") for m, v in rows.items()}

    def reasons(res: list) -> dict:
        return dict(Counter(r.reason.split(";")[-1].split(" (")[0].strip()
                            for r in res if r.reason))

    used = {"larlus_run": dict(Counter(r.method.value for r in lar)),
            "mspdr_run": dict(Counter(r.method.value for r in ukf)),
            "mspdr_isam2_run": dict(Counter(r.method.value for r in isam2)),
            "larlus_run_reasons": reasons(lar), "mspdr_run_reasons": reasons(ukf)}
    return errors, used, lar


def study_tracking(out_dir: pathlib.Path, quick: bool = False, seed: int = 0) -> dict:
    """Run the tracking study; write violin plots, AR videos and `tracking_study.json`.

    Args:
        out_dir: output folder (created).
        quick: a 250-frame sweep (10 s, one loop of the path), a 50-frame still probe, 60
            frames each of l2 moved and a moving laparoscope (too short for MSPDR's window of
            200) and a 25-frame AR segment; instead of 500, 125, 300, 300 and 100.
        seed: seeds the twin (textures, ultrasound speckle) and, through one SeedSequence,
            the trackers' RANSAC and the mask noise.

    Returns:
        The table written to JSON: `setup`; `sequences[name]` with `errors[method]` (the frame
        count and, per Sec. 2.4.1 component (mm, deg), `median_abs`, `mae`, signed `mean`,
        `sd`, `p95_abs`) and `methods_used`; `errors` and `methods_used`, the sweep's
        (as before); `jitter[condition]` with `median_deg`, `mean_deg`, `p95_deg`,
        `rms_deg`; `jitter_ratio` (unfiltered / filtered medians); `ar_videos`; `plots`.
    """
    t0 = time.perf_counter()
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    lengths = ({"sweep": 250, "still": 50, "l2_moved": 60, "moving_laparoscope": 60} if quick
               else {"sweep": 500, "still": 125, "l2_moved": 300, "moving_laparoscope": 300})
    n_ar = 25 if quick else 100
    seqs, setup = _record(lengths, n_ar, seed)
    K, dist, us_geom = np.array(setup.pop("K")), setup.pop("_dist"), setup.pop("_us")
    root = np.random.SeedSequence(seed)
    g_seq, g_jit, g_noise = root.spawn(3)
    gens = {name: [np.random.default_rng(s) for s in ss.spawn(3)]
            for name, ss in zip(SEQUENCES, g_seq.spawn(len(SEQUENCES)), strict=True)}
    table: dict = {"setup": setup | {"seed": seed, "quick": quick, "mspdr_window": 200,
                                     "isam2_window": 3, "units": "mm and deg"}}
    table["sequences"] = {}
    plots = []
    lar_sweep: list = []
    for name in SEQUENCES:
        seq = seqs[name]
        errors, used, lar = _sequence_errors(seq, K, dist, gens[name])
        if name == "sweep":
            lar_sweep = lar
        table["sequences"][name] = {
            "errors": {m: _table(errors[m], 0 if errors[m] is None else len(errors[m].self_rot))
                       for m in METHODS},
            "methods_used": used}
        plot = f"tracking_errors_{name}.png"
        _plot_errors(errors, out_dir / plot,
                     f"Twin {name.replace('_', ' ')}, {len(seq.times)} frames at "
                     f"{setup['image_wh'][0]}x{setup['image_wh'][1]}: pose errors "
                     "(Sec. 2.4.1 frames) against GT")
        plots.append(plot)
    table["errors"] = table["sequences"]["sweep"]["errors"]
    table["methods_used"] = table["sequences"]["sweep"]["methods_used"]

    still = seqs["still"]
    rng_jit, rng_noise = np.random.default_rng(g_jit), np.random.default_rng(g_noise)
    noisy_h = np.array([_noisy_mask(m, rng_noise, MASK_NOISE) for m in still.head])
    noisy_s = np.array([_noisy_mask(m, rng_noise, MASK_NOISE) & ~h
                        for m, h in zip(still.shaft, noisy_h, strict=True)])
    jitter: dict[str, NDArray] = {"gt": _plane_jitter_deg(still.T_gt[JITTER_WARMUP:])}
    for masks, hs, ss in (("exact", None, None), ("noisy", noisy_h, noisy_s)):
        for filt in (True, False):
            res = _track(still, K, dist, TrackerOptions(use_mspdr=False, filter=filt), rng_jit,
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
    _plot_jitter(jitter, out_dir / "tracking_jitter.png")
    plots.append("tracking_jitter.png")
    table["ar_videos"] = _ar_videos(seqs["sweep"], lar_sweep, us_geom, K, dist, out_dir)
    table["plots"] = plots
    table["setup"]["seconds"] = round(time.perf_counter() - t0, 1)
    (out_dir / "tracking_study.json").write_text(json.dumps(table, indent=1))
    return table
