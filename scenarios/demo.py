"""`lustwin demo`: the flagship closed-loop scenario on the default patient.

The probe sweeps the liver under force control, the laparoscope and the
virtual ultrasound render, the tracker (LUP for 5 DoF, LARLUS for the sixth
from the shaft, UKF filtering) estimates the probe pose from each frame's head
and shaft masks, and the AR overlay of the ultrasound plane is drawn where the
tracker's covariance gate allows. The first time the coupled ultrasound shows a
tumour well, the preoperative model is registered to that moment's image,
probe and ultrasound (thesis chapter 5; the base method and lines 1-4 in the
quick run, all of Algorithm 5 otherwise) and its tumour is drawn into the
laparoscope view from then on (full-tumour AR). The run writes an MP4 (AR view
beside the B-mode slice and the depth), error plots against GT and a Markdown
report.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import imageio.v2 as imageio
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from algorithms.ar import (  # noqa: E402
    OverlayMode,
    UltrasoundPlane,
    render_overlay,
    render_tumour_overlay,
)
from algorithms.metrics import pose_errors  # noqa: E402
from algorithms.registration.metrics import true_tre_mm  # noqa: E402
from algorithms.registration.refine import theta_of  # noqa: E402
from algorithms.tracking import ProbeTracker, TrackedPose  # noqa: E402
from scenarios.policies import ContactSweep  # noqa: E402
from scenarios.studies.registration import NOISE, register_case  # noqa: E402
from twin.annotations import registration_case  # noqa: E402
from twin.camera import CameraIntrinsics  # noqa: E402
from twin.config import DeformationPreset, SceneConfig  # noqa: E402
from twin.gt import ground_truth, ultrasound_ground_truth  # noqa: E402
from twin.render import LaparoscopeRenderer  # noqa: E402
from twin.sim import Twin  # noqa: E402
from twin.ultrasound import UltrasoundFrame, UltrasoundProbe  # noqa: E402

_ERROR_NAMES = ("out_of_plane", "in_plane_lateral", "in_plane_depth", "in_plane_rot",
                "out_of_plane_rot", "self_rot")
# The AR view shows each visualisation mode of thesis 4.4.4 in turn, 4 s each.
_MODES = (OverlayMode.PLANE_OUTLINE, OverlayMode.BLENDED, OverlayMode.BLENDED_WITH_INSET)
# The registration starts when the coupled ultrasound shows this many pixels of one tumour
# (a section of about 5 x 5 mm at the default ultrasound geometry).
_REGISTER_MIN_TUMOUR_PX = 300


def _register(twin: Twin, frame, us: UltrasoundFrame, seed: int, full: bool) -> dict | None:
    """Register the preoperative model to this moment when the coupled ultrasound shows a
    tumour well (else None): the registered tumour in the camera frame and the scores."""
    seen = us.seen_tumour_ids
    ids, counts = np.unique(seen[seen >= 0], return_counts=True)
    if not us.coupled or not len(ids) or counts.max() < _REGISTER_MIN_TUMOUR_PX:
        return None
    target = int(ids[np.argmax(counts)])
    case = registration_case(twin, frame, us, target, noise=NOISE,
                             rng=np.random.default_rng(seed))
    reg = register_case(case, case.T_cam_preop_nominal, seed, full=full)
    res = reg.full or reg.contact
    out = {"time": twin.time, "tumour": target, "method": "all terms" if reg.full else
           "base + contact" if reg.contact else "base", "probe_pose": reg.pose_source,
           "seconds": round(reg.base.seconds + (res.seconds if res else 0.0), 1),
           "base_tre_mm": true_tre_mm(reg.model.tumour(reg.base.pose), case.gt_tumour_vertices),
           "faces": case.tumour_faces}
    if res is None:
        out.update(reason=reg.reason, show_ar=False,
                   tumour_cam=reg.model.tumour(reg.base.pose))
    else:
        th = theta_of(case.gt_T_cam_head, res.xi)
        out.update(tre_mm=true_tre_mm(res.tumour_cam, case.gt_tumour_vertices),
                   show_ar=bool(res.show_ar), flags=list(res.flags), tumour_cam=res.tumour_cam,
                   theta_err_deg=float(np.degrees(abs(np.angle(np.exp(1j * (res.theta - th)))))),
                   e_mm=1e3 * res.e, e_err_mm=1e3 * abs(res.e - case.gt_e))
    return out


def _draw_axis(img: np.ndarray, intr: CameraIntrinsics, tip: np.ndarray, axis: np.ndarray,
               length: float, colour: tuple[int, int, int], thickness: int) -> None:
    pts = intr.project(np.stack([tip, tip - length * axis]))
    if not np.all(np.isfinite(pts)):
        return
    p0, p1 = (tuple(int(round(c)) for c in p) for p in pts)
    cv2.line(img, p0, p1, colour, thickness, cv2.LINE_AA)
    cv2.circle(img, p0, 3 + thickness, colour, thickness, cv2.LINE_AA)


def _ultrasound_panel(us: UltrasoundFrame, height: int) -> np.ndarray:
    """The B-mode slice with its exact tumour contours (yellow), scaled to `height` rows
    with square millimetres."""
    rgb = cv2.cvtColor(us.bmode, cv2.COLOR_GRAY2RGB)
    for c in us.tumour_contours:
        cv2.polylines(rgb, [np.round(c).astype(np.int32)], True, (255, 220, 0), 1, cv2.LINE_AA)
    h, w = us.bmode.shape
    width = max(1, round(height * (w * us.scale[0]) / (h * us.scale[1])))
    panel = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
    state = f"US {'coupled' if us.coupled else 'not coupled'} {us.coupled_fraction:.0%}"
    cv2.putText(panel, state, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                cv2.LINE_AA)
    return panel


def _compose(frame, us: UltrasoundFrame, gt: dict, tp: TrackedPose, intr: CameraIntrinsics,
             head_length: float, t: float, reg: dict | None) -> np.ndarray:
    """Left: the AR view (the registered tumour, then the ultrasound plane placed with the
    tracked 6-DoF pose), with the GT (blue) and estimated (green) head axes and GT tumour
    outlines. Middle: the B-mode slice. Right: metric depth with the probe masks."""
    mode = _MODES[int(t // 4.0) % len(_MODES)]
    left = frame.rgb.copy()
    if reg is not None:
        # Green when the registration says AR may be shown, red when it flags a mismatch.
        colour = (60, 220, 60) if reg["show_ar"] else (220, 60, 60)
        left = render_tumour_overlay(left, reg["tumour_cam"], reg["faces"], intr.K, intr.dist,
                                     colour, alpha=0.45)
    if tp.overlay_visible:
        plane = UltrasoundPlane(gt["T_head_us"], gt["us_scale"], us.bmode.shape[::-1])
        left = render_overlay(left, us.bmode, tp.T_cam_head, plane, intr.K, intr.dist, mode,
                              frame.mask_head | frame.mask_shaft)
    for tum in gt["tumours_cam"]:
        uv = intr.project(tum).astype(np.float32)
        if len(uv) >= 3 and np.all(np.isfinite(uv)):
            hull = cv2.convexHull(uv).astype(np.int32)
            cv2.polylines(left, [hull], True, (255, 220, 0), 1, cv2.LINE_AA)
    T = gt["T_cam_head"]
    _draw_axis(left, intr, T[:3, 3], T[:3, 2], head_length, (60, 120, 255), 2)
    if tp.T_cam_head is not None:
        _draw_axis(left, intr, tp.T_cam_head[:3, 3], tp.T_cam_head[:3, 2], head_length,
                   (0, 255, 0), 1)
    depth = np.where(np.isfinite(frame.depth), frame.depth, 0.3)
    d8 = np.clip((depth - 0.03) / 0.2 * 255, 0, 255).astype(np.uint8)
    right = cv2.applyColorMap(255 - d8, cv2.COLORMAP_VIRIDIS)[..., ::-1].copy()
    right[frame.mask_head] = (0, 255, 0)
    right[frame.mask_shaft] = (255, 0, 255)
    canvas = np.concatenate([left, _ultrasound_panel(us, left.shape[0]), right], axis=1)
    verdict = (f"{tp.method.name} {tp.num_dof}-DoF"
               + (f" AR {mode.name.lower()}" if tp.overlay_visible else "")
               + (f" ({tp.reason})" if tp.reason else ""))
    label = f"t={t:5.2f}s  force={gt['contact_force']:.2f}N  {verdict}"
    cv2.putText(canvas, label, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                cv2.LINE_AA)
    return canvas


def _plot(out: Path, times: np.ndarray, errors: dict[str, np.ndarray],
          force: np.ndarray) -> Path:
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for name in _ERROR_NAMES[:3]:
        axes[0].plot(times, errors[name] * 1e3, label=name.replace("_", " "))
    axes[0].set_ylabel("translation error (mm)")
    axes[0].legend(fontsize=8)
    for name in _ERROR_NAMES[3:]:
        axes[1].plot(times, np.degrees(errors[name]), label=name.replace("_", " "))
    axes[1].set_ylabel("rotation error (deg)")
    axes[1].legend(fontsize=8)
    axes[2].plot(times, force, color="k")
    axes[2].set_ylabel("contact force (N)")
    axes[2].set_xlabel("time (s)")
    fig.suptitle("Tracked probe pose (LUP + LARLUS + UKF) on GT masks vs twin GT "
                 "(Sec. 2.4.1 frames)")
    fig.tight_layout()
    path = out / "errors.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_demo(out: Path, quick: bool = False, seed: int = 0) -> Path:
    """Run the scenario, write demo.mp4, errors.png, frame.png, report.md, summary.json.

    Args:
        out: output folder (created).
        quick: 2 s at quarter resolution (the smoke run of `make test`), else 12 s at 960x540.
        seed: seeds textures and RANSAC.

    Returns:
        Path of the Markdown report.
    """
    out.mkdir(parents=True, exist_ok=True)
    duration, scale = (2.0, 0.25) if quick else (12.0, 0.5)
    intr = CameraIntrinsics.laparoscope(scale=scale)
    cfg = SceneConfig(intrinsics=intr, deformation=DeformationPreset.PNEUMOPERITONEUM)
    t0 = time.perf_counter()
    twin = Twin(config=cfg, seed=seed)
    build_s = time.perf_counter() - t0
    policy = ContactSweep(twin)
    ultrasound = UltrasoundProbe(twin, seed=seed)
    rng = np.random.default_rng(seed)
    tracker = ProbeTracker(intr.K, intr.dist, rng=rng)
    steps = max(1, round(0.04 / cfg.timestep))  # 25 frames/s of surgery
    frame_dt = steps * cfg.timestep
    n_frames = round(duration / frame_dt)
    rows, video = [], []
    reg = None
    sim_s = render_s = track_s = 0.0
    with LaparoscopeRenderer(twin) as renderer:
        for _ in tqdm(range(n_frames), desc="demo", unit="frame"):
            tic = time.perf_counter()
            for _ in range(steps):
                twin.set_probe(policy(twin.time, twin.contact()[1], cfg.timestep))
                twin.step()
            sim_s += time.perf_counter() - tic
            tic = time.perf_counter()
            frame = renderer.render()
            us = ultrasound.frame()
            gt = ground_truth(twin, frame) | ultrasound_ground_truth(us)
            render_s += time.perf_counter() - tic
            tic = time.perf_counter()
            tp = tracker.update(frame.mask_head, frame.mask_shaft, twin.time)
            track_s += time.perf_counter() - tic
            T = gt["T_cam_head"]
            row = {"time": twin.time, "force": gt["contact_force"], "contact": gt["contact"],
                   "coupled": gt["coupled"], "tumour_in_slice": bool(us.tumour_mask.any()),
                   "ok": tp.T_cam_head is not None, "dof": tp.num_dof,
                   "overlay": tp.overlay_visible, "reason": tp.reason}
            if tp.T_cam_head is not None:
                Te = tp.T_cam_head
                e = pose_errors(Te[:3, 3], Te[:3, 2], T[:3, 3], T[:3, 2],
                                R_est=Te[:3, :3] if tp.num_dof == 6 else None,
                                R_gt=T[:3, :3] if tp.num_dof == 6 else None)
                row.update({k: float(getattr(e, k)) for k in _ERROR_NAMES})
                if tp.num_dof != 6:
                    row["self_rot"] = float("nan")
            rows.append(row)
            if reg is None:
                reg = _register(twin, frame, us, seed, full=not quick)
            video.append(_compose(frame, us, gt, tp, intr, cfg.probe.head_length, twin.time,
                                  reg))

    imageio.mimwrite(out / "demo.mp4", video, fps=round(1 / frame_dt), macro_block_size=1)
    imageio.imwrite(out / "frame.png", video[len(video) // 2])
    times = np.array([r["time"] for r in rows])
    force = np.array([r["force"] for r in rows])
    errors = {k: np.array([r.get(k, np.nan) for r in rows]) for k in _ERROR_NAMES}
    _plot(out, times, errors, force)
    summary = _summary(rows, errors, build_s, sim_s, render_s, track_s, n_frames * steps,
                       cfg.timestep, intr)
    summary["registration"] = None if reg is None else {
        k: v for k, v in reg.items() if k not in ("tumour_cam", "faces")}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    report = out / "report.md"
    report.write_text(_report(summary, quick))
    return report


def _summary(rows, errors, build_s, sim_s, render_s, track_s, n_steps, dt, intr) -> dict:
    ok = np.array([r["ok"] for r in rows])
    six = np.array([r["dof"] == 6 for r in rows])
    stats = {}
    for k, v in errors.items():
        v = v[np.isfinite(v)]
        scale, unit = (1e3, "mm") if k in _ERROR_NAMES[:3] else (180 / np.pi, "deg")
        stats[f"{k}_{unit}"] = {"mae": float(np.abs(v).mean() * scale) if v.size else None,
                                "sd": float(v.std() * scale) if v.size else None}
    reasons = sorted({r["reason"] for r in rows if r["reason"]})
    return {
        "frames": len(rows),
        "image": f"{intr.width}x{intr.height}",
        "pose_rate": float(ok.mean()),
        "six_dof_rate": float(six.mean()),
        "overlay_rate": float(np.mean([r["overlay"] for r in rows])),
        "tracker_reasons": reasons,
        "contact_fraction": float(np.mean([r["contact"] for r in rows])),
        "coupled_fraction": float(np.mean([r["coupled"] for r in rows])),
        "tumour_in_slice_fraction": float(np.mean([r["tumour_in_slice"] for r in rows])),
        "mean_force_N": float(np.mean([r["force"] for r in rows])),
        "errors": stats,
        "build_s": round(build_s, 2),
        "sim_real_time_factor": round(n_steps * dt / sim_s, 2),
        "render_fps": round(len(rows) / render_s, 1),
        "tracker_ms_per_frame": round(1e3 * track_s / len(rows), 2),
    }


def _registration_line(r: dict | None) -> str:
    if r is None:
        return ("Not run: the coupled ultrasound never showed a tumour section of "
                f"{_REGISTER_MIN_TUMOUR_PX} pixels.")
    head = (f"At t = {r['time']:.2f} s, with tumour {r['tumour']} in the ultrasound: "
            f"{r['method']} in {r['seconds']} s. True TRE of the base method "
            f"{r['base_tre_mm']['centroid_mm']:.2f} mm (centroid), "
            f"{r['base_tre_mm']['surface_mm']:.2f} mm (mean surface)")
    if "tre_mm" not in r:
        return head + f"; the refinement did not run ({r['reason']})."
    flags = f", flags: {', '.join(r['flags'])}" if r["flags"] else ""
    return (head + f"; after the refinement {r['tre_mm']['centroid_mm']:.2f} mm and "
            f"{r['tre_mm']['surface_mm']:.2f} mm{flags}; probe pose from {r['probe_pose']}, "
            f"self-rotation theta {r['theta_err_deg']:.1f} deg off, ultrasound extrinsic "
            f"e = {r['e_mm']:.2f} mm ({r['e_err_mm']:.2f} mm off). The registered tumour is "
            f"drawn in {'green' if r['show_ar'] else 'red (AR should not be shown)'} from then on.")


def _report(s: dict, quick: bool) -> str:
    lines = [
        "# lustwin demo report",
        "",
        f"Default patient, pneumoperitoneum preset, {s['frames']} laparoscope frames at "
        f"{s['image']}{' (quick smoke run)' if quick else ''}. The probe sweeps the liver "
        "over a tumour holding 0.8 N; the tracker estimates the 6-DoF probe pose from each "
        "frame's exact head and shaft masks (LUP, thesis Algorithm 2 with the nonlinear "
        "refinement, for 5 DoF; LARLUS, Algorithm 3, for the sixth; quadruplet UKFs) and "
        "the AR overlay shows the ultrasound plane when the covariance gate passes, cycling "
        "through the three visualisation modes of thesis 4.4.4.",
        "",
        "![frame](frame.png)",
        "",
        "Left: the AR view, with the GT head axis (blue), the tracked axis (green) and the "
        "GT tumour outlines (yellow). Middle: the virtual B-mode slice with the "
        "exact tumour contours (yellow). Right: metric depth, head (green) and shaft "
        "(magenta) masks. Video: `demo.mp4`.",
        "",
        "## Tracking errors against GT (Sec. 2.4.1 frames)",
        "",
        f"A pose in {s['pose_rate']:.0%} of frames, 6 DoF in {s['six_dof_rate']:.0%}, the "
        f"overlay shown in {s['overlay_rate']:.0%}"
        + (f" (reasons given otherwise: {'; '.join(s['tracker_reasons'])})"
           if s["tracker_reasons"] else "") + ". Self-rotation is scored on 6-DoF frames.",
        "",
        "| component | MAE | SD |",
        "|---|---|---|",
    ]
    for k, v in s["errors"].items():
        mae = "n/a" if v["mae"] is None else f"{v['mae']:.2f}"
        sd = "n/a" if v["sd"] is None else f"{v['sd']:.2f}"
        lines.append(f"| {k} | {mae} | {sd} |")
    lines += [
        "",
        "![errors](errors.png)",
        "",
        "## Run",
        "",
        f"- probe in contact in {s['contact_fraction']:.0%} of frames, mean force "
        f"{s['mean_force_N']:.2f} N; transducer coupled in {s['coupled_fraction']:.0%}, a "
        f"tumour in the slice in {s['tumour_in_slice_fraction']:.0%}",
        f"- scene build {s['build_s']} s; physics real-time factor {s['sim_real_time_factor']}; "
        f"rendering {s['render_fps']} frames/s (laparoscope RGB, masks, depth and the "
        f"ultrasound slice); "
        f"tracker {s['tracker_ms_per_frame']} ms/frame",
        "",
        "## Registration of the preoperative model (thesis chapter 5)",
        "",
        _registration_line(s["registration"]),
        "",
        "Not in this demo: MSPDR and its iSAM2 filter (the shaft stays in view here; see "
        "`lustwin study tracking`).",
        "",
    ]
    return "\n".join(lines)
