"""`lustwin bench tracking`: frames per second of each 6-DoF tracking method from masks.

Masks are exact 960x540 renders of the twin's probe geometry (`algorithms.tracking.synthetic`)
along a seeded planar sweep at 25 frames/s, so the figures do not depend on the twin. Making
the masks is set-up and is not timed. One process pinned to one CPU with OpenCV's thread pool
and OpenBLAS's off times, in one run:

- LUP alone: the 5-DoF pose of the head mask, with the shaft centroid as the back hint (as the
  tracker does);
- LARLUS: `ProbeTracker.update` with the shaft visible and the UKFs on, over the frames that
  end as LARLUS;
- MSPDR: `ProbeTracker.update` with the shaft hidden and the UKFs on, once the window of
  N = 200 5-DoF poses is full (the fill is run from masks too, untimed);
- MSPDR + iSAM2: the same with `mspdr_filter=MspdrFilter.ISAM2` (the factor graph, W = 3).

Each rate is frames / total time of that method's frames, beside the median per-frame time,
in wall-clock time and in the thread's CPU time (`*_cpu_*`: the rate on a core of its own,
robust to other processes sharing the machine).
"""

from __future__ import annotations

import time

import numpy as np

from algorithms.lup import estimate_pose
from algorithms.spherocylinder import silhouette_mask
from algorithms.tracking import Method, MspdrFilter, MspdrOptions, ProbeTracker, TrackerOptions
from algorithms.tracking.synthetic import ProbeShape, probe_masks, sweep_trajectory
from algorithms.tracking.tracker import mask_centroid
from scenarios.bench import machine_info, one_core

__all__ = ["bench_tracking"]

W, H, F = 960, 540, 617.5
K = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])
LEVER_L1 = -0.5  # rad: the transducer on the outside of the bend (TransducerSide.CONVEX)
FPS = 25.0
SHAFT_START = 40



def _timed_updates(tracker: ProbeTracker, frames: list, method: Method
                   ) -> tuple[list[tuple[float, float]], int]:
    """(wall, thread CPU) seconds of each `update` over (head, shaft or None, t) frames that
    ended in `method`, and how many ended in another method."""
    seconds, other = [], 0
    for head, shaft, t in frames:
        t0, c0 = time.perf_counter(), time.thread_time()
        r = tracker.update(head, shaft, float(t))
        dt = (time.perf_counter() - t0, time.thread_time() - c0)
        if r.method is method:
            seconds.append(dt)
        else:
            other += 1
    return seconds, other


def _figures(name: str, seconds: list[tuple[float, float]]) -> dict:
    """`{name}_fps` (frames over their total wall time), `{name}_median_ms`, the same over
    thread CPU time (`{name}_cpu_fps`, `{name}_cpu_median_ms`: what a core of its own gives,
    robust to other processes on a shared machine) and `{name}_frames`."""
    s = np.asarray(seconds, dtype=np.float64).reshape(-1, 2)
    out: dict = {}
    for key, col in (("", 0), ("_cpu", 1)):
        v = s[:, col]
        out[f"{name}{key}_fps"] = round(float(v.size / v.sum()), 1) if v.size else 0.0
        out[f"{name}{key}_median_ms"] = (round(float(np.median(v) * 1e3), 3) if v.size
                                         else float("nan"))
    out[f"{name}_frames"] = int(s.shape[0])
    return out


def bench_tracking(quick: bool = False) -> dict:
    """Frames/s from masks of LUP (5 DoF), LARLUS + UKF, MSPDR + UKF and MSPDR + iSAM2, one core.

    Args:
        quick: 30 LARLUS/LUP frames and 20 MSPDR frames after the fill, instead of 120 and 100
            with a window of N = 120 instead of 200 (its fill of N - 1 head masks to draw is most
            of the bench's time; the per-frame cost barely depends on N).

    Returns:
        A flat dict: `lup_*`, `larlus_*`, `mspdr_*`, `mspdr_isam2_*` figures (`_fps`,
        `_median_ms`, `_frames`), the frames each tracker run ended in another method, the
        set-up and the machine.
    """
    n_shaft, n_mspdr = (30, 20) if quick else (120, 100)
    window = 120 if quick else MspdrOptions().window
    mspdr_options = MspdrOptions(window=window, min_poses=window)
    shape = ProbeShape()
    rng = np.random.default_rng(3)
    T, ts = sweep_trajectory(window - 1 + n_mspdr, rng, fps=FPS)
    # The shaft is in view (long enough for its lines) over frames 40-165 of this sweep.
    shaft_frames = slice(SHAFT_START, SHAFT_START + n_shaft)
    shaft_masks = [probe_masks(Ti, LEVER_L1, K, None, (W, H), shape) for Ti in T[shaft_frames]]
    # With the shaft hidden only the head mask is needed, and it is ~3x cheaper to draw.
    head_masks = [silhouette_mask(Ti[:3, 3], Ti[:3, 2], shape.radius, shape.head_length, K,
                                  None, (W, H)) for Ti in T]
    options = TrackerOptions(radius=shape.radius, mspdr=mspdr_options)
    isam2 = TrackerOptions(radius=shape.radius, mspdr=mspdr_options,
                           mspdr_filter=MspdrFilter.ISAM2)

    with one_core() as pinned:
        g = np.random.default_rng(1)

        # Warm-up (first-call imports and caches), then LUP alone.
        estimate_pose(shaft_masks[0][0], K, None, shape.radius, g, options.lup,
                      back_hint_px=mask_centroid(shaft_masks[0][1]))
        lup_s, lup_failed = [], 0
        for head, shaft in shaft_masks:
            t0, c0 = time.perf_counter(), time.thread_time()
            r = estimate_pose(head, K, None, shape.radius, g, options.lup,
                              back_hint_px=mask_centroid(shaft))
            dt = (time.perf_counter() - t0, time.thread_time() - c0)
            if r.ok:
                lup_s.append(dt)
            else:
                lup_failed += 1

        tracker = ProbeTracker(K, None, options, rng=g)
        larlus_s, larlus_other = _timed_updates(
            tracker, [(h, s, t) for (h, s), t in zip(shaft_masks, ts[shaft_frames], strict=True)],
            Method.LARLUS)

        mspdr: dict[str, tuple[list[float], int]] = {}
        for name, opts in (("mspdr", options), ("mspdr_isam2", isam2)):
            tracker = ProbeTracker(K, None, opts, rng=g)
            for head, t in zip(head_masks[:window - 1], ts, strict=False):
                tracker.update(head, None, float(t))
            mspdr[name] = _timed_updates(
                tracker, [(h, None, t) for h, t in zip(head_masks[window - 1:], ts[window - 1:],
                                                       strict=True)], Method.MSPDR)
        mspdr_s, mspdr_other = mspdr["mspdr"]
        isam2_s, isam2_other = mspdr["mspdr_isam2"]

    out: dict = {}
    out.update(_figures("lup", lup_s))
    out.update(_figures("larlus", larlus_s))
    out.update(_figures("mspdr", mspdr_s))
    out.update(_figures("mspdr_isam2", isam2_s))
    out.update({
        "lup_failed_frames": lup_failed,
        "larlus_run_other_method_frames": larlus_other,
        "mspdr_run_other_method_frames": mspdr_other,
        "mspdr_isam2_run_other_method_frames": isam2_other,
        "targets_fps": {"larlus": 200, "mspdr": 100, "mspdr_isam2": 100},
        "image_wh": [W, H],
        "focal_px": F,
        "lever_l1_rad": LEVER_L1,
        "sequence": f"sweep_trajectory seed 3 at {FPS:g} frames/s, exact masks",
        "shaft_frames": [SHAFT_START, SHAFT_START + n_shaft],
        "mspdr_window": window,
        "filtered": options.filter,
        "quick": quick,
        **machine_info(pinned),
    })
    return out
