"""`lustwin bench seg`: probe segmentation quality and speed on held-out twin frames.

Held-out frames: 960x540 renders with the domain randomisation of `scenarios.seg.generate`
of patients the shipped model never saw (the shipped default patient and procedural seeds
1001-1002; training used seeds 1-8) from a root seed (7,001) no training set used. Reported:
head and shaft IoU over the set (and the per-frame head IoU), a confusion summary (rows:
true class, columns: predicted, fractions of the true class's pixels), segmentation and
end-to-end (image -> masks -> LUP pose) frames per second on one pinned core and with two
threads unpinned, and the LUP pose errors (algorithms.metrics, thesis Sec. 2.4.1) on
the segmentation beside those on the exact GT masks. The segmentation's pose is the default
image -> pose path (`algorithms.segmentation.head_pose`: LUP on the sub-pixel head outline
of the refinement pass, the head mask where that gives none); the errors of LUP on the
first pass's head mask alone are reported beside them (`..._first_pass_mask`). `head_pose`'s
consistency guard may reject a pose: `pose_source_counts` and `pose_rejections` say how
often, and `lup_worst5_abs_depth_mm` gives the five largest |depth errors| (the guard's
target: single gross failures).
"""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

from algorithms.lup import estimate_pose
from algorithms.metrics import pose_errors
from algorithms.segmentation import (
    CLASSES,
    GuardOptions,
    Segmenter,
    depth_sd_ratio,
    head_pose,
    shaft_hint,
)
from scenarios.bench import machine_info, one_core

HELD_OUT_PATIENTS = (-1, 1001, 1002)
HELD_OUT_SEED = 7001
RADIUS = 0.005


def held_out_frames(n_per_patient: int, patients: tuple[int, ...] = HELD_OUT_PATIENTS,
                    scale: float = 0.5, seed: int = HELD_OUT_SEED,
                    min_head_px: int = 150) -> list[dict]:
    """Rendered frames (see `scenarios.seg.generate.sample_frame`) of held-out patients."""
    from scenarios.seg.generate import Appearance, patient_for, sample_frame
    from twin.camera import CameraIntrinsics
    from twin.config import SceneConfig
    from twin.render import LaparoscopeRenderer
    from twin.sim import Twin

    out = []
    for i, p in enumerate(patients):
        tex, fr = np.random.SeedSequence(seed, spawn_key=(i,)).generate_state(2, np.uint32)
        twin = Twin(patient_for(p), SceneConfig(intrinsics=CameraIntrinsics.laparoscope(scale)),
                    seed=int(tex))
        rng = np.random.default_rng(int(fr))
        look = Appearance(twin)
        with LaparoscopeRenderer(twin) as rend:
            for _ in range(n_per_patient):
                f = sample_frame(look, rend, rng, min_head_px)
                f["patient_seed"] = p
                out.append(f)
    return out


def _best_rate(fn: Callable[[int], object], n: int, repeats: int) -> float:
    fn(0)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        best = min(best, time.perf_counter() - t0)
    return n / best


def evaluate(seg: Segmenter, frames: list[dict], first_pass: Segmenter | None = None) -> dict:
    """IoU, confusion and LUP errors of `seg` on rendered frames (no timing); with
    `first_pass` (a Segmenter without refinement), also LUP's errors on its head masks."""
    conf = np.zeros((3, 3), np.int64)
    per_frame_head = []
    tips_gt, axes_gt, gt_res, pred_res, first_res = [], [], [], [], []
    conf1 = np.zeros((3, 3), np.int64)
    refined = 0
    for f in frames:
        m = seg.segment(f["rgb"])
        gt = f["mask_head"].astype(np.int64) + 2 * (f["mask_shaft"] & ~f["mask_head"])
        conf += np.bincount(3 * gt.ravel() + m.labels.ravel(), minlength=9).reshape(3, 3)
        union = np.count_nonzero(m.head | f["mask_head"])
        per_frame_head.append(np.count_nonzero(m.head & f["mask_head"]) / max(union, 1))
        T = f["T_cam_head"]
        tips_gt.append(T[:3, 3])
        axes_gt.append(T[:3, 2])
        g = np.random.default_rng(0)
        gt_res.append(estimate_pose(f["mask_head"], f["K"], f["dist"], RADIUS, rng=g,
                                    back_hint_px=shaft_hint(f["mask_shaft"])))
        pred_res.append(head_pose(m, f["K"], f["dist"], RADIUS, rng=np.random.default_rng(0)))
        refined += m.head_contour is not None
        if first_pass is not None:
            m1 = first_pass.segment(f["rgb"])
            conf1 += np.bincount(3 * gt.ravel() + m1.labels.ravel(),
                                 minlength=9).reshape(3, 3)
            first_res.append(estimate_pose(m1.head, f["K"], f["dist"], RADIUS,
                                           rng=np.random.default_rng(0),
                                           back_hint_px=shaft_hint(m1.shaft)))
    iou = {c: float(conf[k, k] / max(conf[k].sum() + conf[:, k].sum() - conf[k, k], 1))
           for k, c in enumerate(CLASSES)}
    rows = conf / np.maximum(conf.sum(1, keepdims=True), 1)
    tips_gt, axes_gt = np.array(tips_gt), np.array(axes_gt)
    def errs(res: list, both: np.ndarray) -> dict:
        tip = np.array([r.tip for r in res])[both]
        axis = np.array([r.axis for r in res])[both]
        return pose_errors(tip, axis, tips_gt[both], axes_gt[both]).summary_mm_deg()

    def ratios(e_pred: dict, e_gt: dict) -> dict:
        return {k: round(e_pred[k]["mae"] / e_gt[k]["mae"], 2)
                if e_gt[k]["mae"] > 0 and np.isfinite(e_pred[k]["mae"]) else None
                for k in e_gt if k != "self_rot_deg"}

    def rounded(e: dict) -> dict:
        return {k: {s: round(v, 3) if np.isfinite(v) else None for s, v in d.items()}
                for k, d in e.items()}

    both = np.array([a.ok and b.ok for a, b in zip(gt_res, pred_res, strict=True)])
    e_gt, e_pred = errs(gt_res, both), errs(pred_res, both)

    def worst5_depth_mm(res: list, sel: np.ndarray) -> list[float]:
        tip = np.array([r.tip for r in res])[sel]
        axis = np.array([r.axis for r in res])[sel]
        e = np.abs(pose_errors(tip, axis, tips_gt[sel], axes_gt[sel]).in_plane_depth) * 1e3
        return [round(float(v), 1) for v in np.sort(e)[::-1][:5]]

    pred_ok = np.array([r.ok for r in pred_res])
    # The guard drops poses whose depth LUP itself finds uncertain; where GT-mask LUP fails
    # grossly on the same frame (a view, not a segmentation, problem) that removes its error
    # from the GT side too and raises the ratio. Like for like: GT-mask LUP held to the same
    # depth rule (it has no first pass to be compared with).
    kappa = GuardOptions().max_depth_sd_ratio
    gt_kept = np.array([r.ok and not depth_sd_ratio(r) > kappa for r in gt_res])
    both_g = gt_kept & pred_ok
    e_gt_g, e_pred_g = errs(gt_res, both_g), errs(pred_res, both_g)
    r4, g4 = rounded(e_pred), rounded(e_gt)
    out = {
        "frames": len(frames),
        "head_iou": round(iou["head"], 4), "shaft_iou": round(iou["shaft"], 4),
        "background_iou": round(iou["background"], 4),
        "head_iou_per_frame_mean": round(float(np.mean(per_frame_head)), 4),
        "head_iou_per_frame_p10": round(float(np.percentile(per_frame_head, 10)), 4),
        "confusion_rows_true_cols_pred": {c: [round(float(v), 4) for v in rows[k]]
                                          for k, c in enumerate(CLASSES)},
        "lup_ok_gt_masks": int(sum(r.ok for r in gt_res)),
        "lup_ok_predicted_masks": int(sum(r.ok for r in pred_res)),
        "lup_compared": int(both.sum()),
        "lup_errors_gt_masks": g4, "lup_errors_predicted_masks": r4,
        "lup_mae_ratio_predicted_over_gt": ratios(e_pred, e_gt),
        "frames_with_refined_outline": int(refined),
        "lup_ok_gt_masks_guarded": int(gt_kept.sum()),
        "lup_compared_guarded": int(both_g.sum()),
        "lup_mae_ratio_predicted_over_gt_guarded": ratios(e_pred_g, e_gt_g),
        "pose_source_counts": dict(Counter(r.source.value for r in pred_res)),
        "pose_rejections": dict(Counter(f"{src.value}:{why}" for r in pred_res
                                        for src, why in r.rejected)),
        "lup_worst5_abs_depth_mm": {"gt_masks": worst5_depth_mm(gt_res, both),
                                    "predicted": worst5_depth_mm(pred_res, both),
                                    "predicted_all_posed_frames": worst5_depth_mm(
                                        pred_res, pred_ok)},
    }
    if first_res:
        both1 = np.array([a.ok and b.ok for a, b in zip(gt_res, first_res, strict=True)])
        e_gt1, e_first = errs(gt_res, both1), errs(first_res, both1)
        # The two comparisons above cover different frames; all three on the same ones.
        all3 = both & both1
        e_gt3, e_pred3, e_first3 = (errs(r, all3) for r in (gt_res, pred_res, first_res))

        def median_depth_mm(res: list) -> float:
            tip = np.array([r.tip for r in res])[all3]
            axis = np.array([r.axis for r in res])[all3]
            e = pose_errors(tip, axis, tips_gt[all3], axes_gt[all3]).in_plane_depth
            return round(float(np.median(np.abs(e)) * 1e3), 3)

        out.update({
            "first_pass_head_iou": round(float(conf1[1, 1] / max(
                conf1[1].sum() + conf1[:, 1].sum() - conf1[1, 1], 1)), 4),
            "lup_ok_first_pass_mask": int(sum(r.ok for r in first_res)),
            "lup_compared_first_pass_mask": int(both1.sum()),
            "lup_errors_first_pass_mask": rounded(e_first),
            "lup_errors_gt_masks_first_pass_frames": rounded(e_gt1),
            "lup_mae_ratio_first_pass_mask_over_gt": ratios(e_first, e_gt1),
            "lup_compared_all_three": int(all3.sum()),
            "lup_mae_ratio_predicted_over_gt_all_three": ratios(e_pred3, e_gt3),
            "lup_mae_ratio_first_pass_mask_over_gt_all_three": ratios(e_first3, e_gt3),
            "lup_median_abs_depth_mm_all_three": {"gt_masks": median_depth_mm(gt_res),
                                                  "predicted": median_depth_mm(pred_res),
                                                  "first_pass_mask": median_depth_mm(
                                                      first_res)},
        })
    return out


def bench_seg(quick: bool = False, model: str | None = None) -> dict:
    """Quality and speed of the shipped (or a given) segmentation model.

    Args:
        quick: 12 frames of the default patient and fewer repeats (a smoke run).
        model: an .onnx path; the shipped model if None.

    Returns:
        A flat JSON-able dict (see the module docstring).
    """
    n, patients, repeats = (12, (-1,), 2) if quick else (60, HELD_OUT_PATIENTS, 5)
    t0 = time.perf_counter()
    frames = held_out_frames(n, patients)
    render_s = time.perf_counter() - t0
    seg1 = Segmenter(model, threads=1)
    out: dict = {"model": str(seg1.path), "held_out_patients": list(patients),
                 "held_out_seed": HELD_OUT_SEED, "image_wh": list(frames[0]["rgb"].shape[1::-1]),
                 "network_input_wh": [seg1.description.width, seg1.description.height]}
    out["refine_model"] = str(seg1.refiner.path) if seg1.refiner is not None else None
    out.update(evaluate(seg1, frames, Segmenter(model, threads=1, refine_model=None)))
    k = min(len(frames), 20)

    def seg_only(s: Segmenter) -> Callable[[int], object]:
        return lambda i: s.segment(frames[i % k]["rgb"])

    def end_to_end(s: Segmenter) -> Callable[[int], object]:
        def fn(i: int) -> object:
            f = frames[i % k]
            return head_pose(s.segment(f["rgb"]), f["K"], f["dist"], RADIUS)
        return fn

    with one_core() as pinned:
        out["seg_fps_one_core"] = round(_best_rate(seg_only(seg1), k, repeats), 1)
        out["end_to_end_fps_one_core"] = round(_best_rate(end_to_end(seg1), k, repeats), 1)
    seg2 = Segmenter(model, threads=2)
    out["seg_fps_two_threads"] = round(_best_rate(seg_only(seg2), k, repeats), 1)
    out["end_to_end_fps_two_threads"] = round(_best_rate(end_to_end(seg2), k, repeats), 1)
    out["render_held_out_s"] = round(render_s, 1)
    # Other processes share the CPU: the rates above are only comparable at a similar load.
    out["load_average_1min"] = round(os.getloadavg()[0], 2)
    out.update(machine_info(pinned))
    import onnxruntime

    out["onnxruntime"] = onnxruntime.__version__
    return out
