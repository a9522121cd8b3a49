"""algorithms.segmentation: model loading and checking, inference, the shipped model."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from algorithms.metrics import silhouette_iou
from algorithms.segmentation import DEFAULT_MODEL, ModelError, Segmenter, segment
from algorithms.segmentation.model import _probe_box, _upsample_window

# Stated bound: mean head IoU of the shipped models (first pass and head refinement) on 4 fresh
# 960x540 twin frames. They reach 0.967 over the 180 held-out frames of `lustwin bench seg`
# (the first pass alone 0.933; docs/segmentation.md); this guards against regressions.
HEAD_IOU_BOUND = 0.8
# Stated bounds for the refinement pass on 8 fresh frames (root seed 92): the median |depth
# error| of LUP on its outline at most half that on the first pass's thresholded mask, and at
# most 2 mm (measured: 1.0 vs 4.2 mm over the 6 frames where both give a pose; on the 180
# held-out frames of `lustwin bench seg` the median is 0.9 vs 3.0 mm).
N_DEPTH_FRAMES = 8
DEPTH_GAIN = 0.5
DEPTH_BOUND_M = 2e-3


@pytest.fixture()
def model_copy(tmp_path):
    onnx = tmp_path / "m.onnx"
    shutil.copy(DEFAULT_MODEL, onnx)
    shutil.copy(DEFAULT_MODEL.with_suffix(".json"), tmp_path / "m.json")
    return onnx


def _edit_json(onnx, **changes) -> None:
    p = onnx.with_suffix(".json")
    d = json.loads(p.read_text())
    for k, v in changes.items():
        if k in ("width", "height"):
            d["input"][k] = v
        else:
            d[k] = v
    p.write_text(json.dumps(d))


def test_shipped_model_is_small_and_described() -> None:
    assert DEFAULT_MODEL.stat().st_size < 2_000_000
    seg = Segmenter()
    d = seg.description
    assert set(d.classes) == {"background", "head", "shaft"}
    assert d.width % 16 == 0 and d.height % 16 == 0


def test_user_model_by_path_gives_the_same_masks(model_copy) -> None:
    img = np.random.default_rng(0).integers(0, 255, (270, 480, 3), dtype=np.uint8)
    a, b = Segmenter(model_copy).segment(img), segment(img)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert a.head.shape == (270, 480) and a.head.dtype == bool
    assert not np.any(a.head & a.shaft)
    np.testing.assert_array_equal(a.background, a.labels == 0)


def test_missing_model_and_missing_json_name_the_file(model_copy, tmp_path) -> None:
    with pytest.raises(ModelError, match="nope.onnx"):
        Segmenter(tmp_path / "nope.onnx")
    model_copy.with_suffix(".json").unlink()
    with pytest.raises(ModelError, match=r"m\.json.*missing"):
        Segmenter(model_copy)


def test_corrupt_model_names_the_file(model_copy) -> None:
    model_copy.write_bytes(b"\x08\x07not an onnx graph" * 10)
    with pytest.raises(ModelError, match=r"m\.onnx: cannot load"):
        Segmenter(model_copy)
    model_copy.with_suffix(".json").write_text("{ truncated")
    with pytest.raises(ModelError, match=r"m\.json: not valid JSON"):
        Segmenter(model_copy)


@pytest.mark.parametrize(("change", "match"), [
    ({"width": 256}, r"m\.onnx: input shape"),
    ({"classes": ["background", "head"]}, r"m\.json: classes"),
    ({"classes": ["background", "head", "tool"]}, r"m\.json: classes"),
    ({"format": "something-else"}, r"m\.json: 'format'"),
    ({"version": 99}, r"m\.json: version"),
])
def test_mismatched_description_is_refused(model_copy, change, match) -> None:
    _edit_json(model_copy, **change)
    with pytest.raises(ModelError, match=match):
        Segmenter(model_copy)


def test_bad_image_is_refused() -> None:
    seg = Segmenter()
    with pytest.raises(ValueError, match="uint8 RGB"):
        seg.segment(np.zeros((100, 100), np.uint8))


def test_windowed_upsampling_equals_the_full_resize() -> None:
    rng = np.random.default_rng(1)
    low = cv2.GaussianBlur(rng.normal(size=(44, 80, 2)).astype(np.float32), (0, 0), 2)
    full = cv2.resize(low, (240, 135), interpolation=cv2.INTER_LINEAR)
    for box in [(0, 0, 240, 135), (30, 20, 111, 97), (200, 100, 240, 135)]:
        x0, y0, x1, y1 = box
        np.testing.assert_allclose(_upsample_window(low, 240, 135, box),
                                   full[y0:y1, x0:x1], atol=5e-3)
    on = np.zeros((44, 80), bool)
    on[10:12, 20:30] = True
    x0, y0, x1, y1 = _probe_box(on, 240, 135)
    assert x0 <= 20 * 3 and x1 >= 30 * 3 and y0 <= 10 * 135 / 44 and y1 >= 12 * 135 / 44
    assert _probe_box(np.zeros((44, 80), bool), 240, 135) is None


def test_shipped_model_segments_a_fresh_twin_frame() -> None:
    """Frames of the default patient (never in training: procedural seeds 1-8 were) with
    texture and pose seeds of their own, rendered at 960x540."""
    from scenarios.seg.generate import Appearance, sample_frame
    from twin.camera import CameraIntrinsics
    from twin.config import SceneConfig
    from twin.render import LaparoscopeRenderer
    from twin.sim import Twin

    twin = Twin(config=SceneConfig(intrinsics=CameraIntrinsics.laparoscope(0.5)), seed=91)
    rng = np.random.default_rng(91)
    look = Appearance(twin)
    seg = Segmenter()
    ious = []
    with LaparoscopeRenderer(twin) as rend:
        for _ in range(4):
            f = sample_frame(look, rend, rng, min_head_px=400)
            m = seg.segment(f["rgb"])
            ious.append(silhouette_iou(m.head, f["mask_head"]))
            assert np.mean(m.shaft[f["mask_head"]]) < 0.2
    assert np.mean(ious) >= HEAD_IOU_BOUND, ious
    # Where head and shaft are told apart, the edges are right to about a pixel.
    assert max(ious) > 0.9, ious


def test_head_crop_maps_points_both_ways_and_warps_exactly() -> None:
    from algorithms.segmentation.crop import head_crop, warp_labels, warp_to_crop

    H, W = 540, 960
    yy, xx = np.mgrid[0:H, 0:W]
    ang = 0.5
    a = (xx - 400) * np.cos(ang) + (yy - 300) * np.sin(ang)
    b = -(xx - 400) * np.sin(ang) + (yy - 300) * np.cos(ang)
    mask = (a / 120) ** 2 + (b / 30) ** 2 <= 1
    crop = head_crop(mask, (224, 80), target_width_px=32.0)
    assert crop is not None and 0.5 < crop.scale < 0.6  # the 61 px wide blob -> ~32 px
    p = np.array([[400.0, 300.0], [500.0, 250.0]])
    np.testing.assert_allclose(crop.to_image(crop.to_crop(p)), p, atol=1e-9)
    # The blob's centre lands at the crop centre, its axis along the crop's x.
    np.testing.assert_allclose(crop.to_crop(p[:1]), [[111.5, 39.5]], atol=1.0)
    # A linear ramp is warped exactly (area averaging and bilinear rotation keep it linear).
    ramp = (0.37 * xx + 1.1 * yy).astype(np.float32)
    out = warp_to_crop(ramp, crop)
    q = np.stack(np.meshgrid(np.arange(224), np.arange(80)), -1).reshape(-1, 2)
    want = crop.to_image(q) @ np.array([0.37, 1.1])
    np.testing.assert_allclose(out.reshape(-1), want, atol=0.2)
    lab = warp_labels(mask.astype(np.uint8), crop)
    assert lab.shape == (80, 224)
    # The warped blob is ~120/30 * 2 * scale across: about 32 x 131 crop pixels.
    ys, xs = np.nonzero(lab == 1)
    assert abs((xs.max() - xs.min() + 1) - 240 * crop.scale) < 2
    assert abs((ys.max() - ys.min() + 1) - 60 * crop.scale) < 2
    assert head_crop(np.zeros((H, W), bool)) is None


def _fresh_frames(n: int, seed: int) -> list[dict]:
    from scenarios.seg.generate import Appearance, sample_frame
    from twin.camera import CameraIntrinsics
    from twin.config import SceneConfig
    from twin.render import LaparoscopeRenderer
    from twin.sim import Twin

    twin = Twin(config=SceneConfig(intrinsics=CameraIntrinsics.laparoscope(0.5)), seed=seed)
    rng = np.random.default_rng(seed)
    look = Appearance(twin)
    with LaparoscopeRenderer(twin) as rend:
        return [sample_frame(look, rend, rng, min_head_px=400) for _ in range(n)]


def test_refined_outline_beats_the_thresholded_mask_for_lup_depth() -> None:
    """LUP's depth error on fresh 960x540 frames of the default patient (never in training),
    on the refinement pass's sub-pixel outline vs on the first pass's thresholded head mask."""
    from algorithms.lup import estimate_pose
    from algorithms.metrics import pose_errors
    from algorithms.segmentation import head_pose, shaft_hint

    seg, first_pass = Segmenter(), Segmenter(refine_model=None)
    plain, refined, iou_plain, iou_refined = [], [], [], []
    for f in _fresh_frames(N_DEPTH_FRAMES, 92):
        m, m1 = seg.segment(f["rgb"]), first_pass.segment(f["rgb"])
        assert m.head_contour is not None and m1.head_contour is None
        iou_plain.append(silhouette_iou(m1.head, f["mask_head"]))
        iou_refined.append(silhouette_iou(m.head, f["mask_head"]))
        T = f["T_cam_head"]
        a = estimate_pose(m1.head, f["K"], f["dist"], 0.005, rng=np.random.default_rng(0),
                          back_hint_px=shaft_hint(m1.shaft))
        b = head_pose(m, f["K"], f["dist"], 0.005, rng=np.random.default_rng(0))
        if a.ok and b.ok:
            plain.append(abs(pose_errors(a.tip, a.axis, T[:3, 3], T[:3, 2]).in_plane_depth))
            refined.append(abs(pose_errors(b.tip, b.axis, T[:3, 3], T[:3, 2]).in_plane_depth))
    assert len(plain) >= N_DEPTH_FRAMES - 3
    assert np.median(refined) <= DEPTH_GAIN * np.median(plain), (refined, plain)
    assert np.median(refined) <= DEPTH_BOUND_M, refined
    # The refined outline, filled, is the head mask inside the crop: a better one.
    assert np.mean(iou_refined) >= np.mean(iou_plain) + 0.02, (iou_refined, iou_plain)


def test_missing_refinement_model_names_the_file(tmp_path) -> None:
    with pytest.raises(ModelError, match="nope.onnx"):
        Segmenter(refine_model=tmp_path / "nope.onnx")


# The consistency guard of `head_pose` (thresholds chosen on training-patient frames,
# docs/segmentation.md). One side of the outline pushed out by this fraction of the head's
# width makes LUP see a wider, so nearer, head: ~1/(1 + f) of the distance, far past the 25 %
# the guard allows against the first pass's pose.
CORRUPT_WIDTH_FRACTION = 0.6


def _one_side_dilated(points: np.ndarray, fraction: float) -> np.ndarray:
    """(N, 2) outline with the points on one side of its principal axis moved outwards by
    `fraction` of its width across that axis."""
    mu = points.mean(0)
    _, vecs = np.linalg.eigh(np.cov((points - mu).T))
    n = np.array([-vecs[1, 1], vecs[0, 1]])
    across = (points - mu) @ n
    out = points.copy()
    out[across > 0] += fraction * np.ptp(across) * n
    return out


def test_guard_keeps_a_clean_outline_and_rejects_a_dilated_one() -> None:
    """Fresh 960x540 frames of the default patient (never in training)."""
    from algorithms.metrics import pose_errors
    from algorithms.segmentation import (
        GuardOptions,
        PoseSource,
        ProbeMasks,
        RefinedHeadContour,
        head_pose,
    )

    seg = Segmenter()
    off = GuardOptions(max_depth_sd_ratio=np.inf, max_first_pass_depth_ratio=np.inf)
    checked = 0
    for f in _fresh_frames(4, 93):
        T = f["T_cam_head"]
        m = seg.segment(f["rgb"])
        c = m.head_contour
        assert isinstance(c, RefinedHeadContour) and c.first_pass_head is not None
        h = head_pose(m, f["K"], f["dist"], 0.005, rng=np.random.default_rng(0))
        if h.source is not PoseSource.OUTLINE or not np.isfinite(h.first_pass_depth_ratio):
            continue  # the guard needs a clean outline pose and a first-pass pose
        assert h.ok and h.reason == "" and h.rejected == () and h.lup is h.outline
        assert abs(pose_errors(h.tip, h.axis, T[:3, 3], T[:3, 2]).in_plane_depth) < 5e-3
        bad = ProbeMasks(m.head, m.shaft, m.labels, RefinedHeadContour(
            _one_side_dilated(c.points, CORRUPT_WIDTH_FRACTION), c.on_border,
            c.first_pass_head))
        unguarded = head_pose(bad, f["K"], f["dist"], 0.005, rng=np.random.default_rng(0),
                              guard=off)
        if unguarded.source is not PoseSource.OUTLINE:
            continue  # LUP found no pose on the corrupted outline: nothing to guard
        # Without the guard the corrupted outline's pose is used, and is far off...
        e = pose_errors(unguarded.tip, unguarded.axis, T[:3, 3], T[:3, 2]).in_plane_depth
        assert abs(e) > 0.2 * T[2, 3], e
        # ... with it, it is rejected, and the caller is told why.
        g = head_pose(bad, f["K"], f["dist"], 0.005, rng=np.random.default_rng(0))
        assert g.source is PoseSource.NONE and not g.ok, g
        assert g.reason == "disagrees_with_first_pass"
        assert g.rejected == ((PoseSource.OUTLINE, "disagrees_with_first_pass"),)
        assert g.outline is not None and g.outline.ok and np.isnan(g.tip).all()
        checked += 1
    assert checked >= 2, checked


def test_guard_rejects_an_uncertain_depth_and_says_so() -> None:
    from algorithms.lup import LupResult
    from algorithms.segmentation import GuardOptions, PoseSource, depth_sd_ratio, head_pose

    tip = np.array([0.0, 0.06, 0.08])  # 0.1 m along its ray
    cov = np.zeros((5, 5))
    cov[:3, :3] = np.outer(tip, tip) / 0.1**2 * 0.002**2  # 2 mm sd along the ray only
    cov[3:, 3:] = np.eye(2)
    r = LupResult(ok=True, reason="", tip=tip, axis=np.array([1.0, 0, 0]), cov=cov)
    assert depth_sd_ratio(r) == pytest.approx(0.02)
    assert np.isnan(depth_sd_ratio(LupResult(ok=False, reason="empty_mask")))
    # A frame whose outline LUP poses (the second of seed 94): with a zero tolerance both
    # candidates are refused for their depth's uncertainty, in order, and no pose is given.
    f = _fresh_frames(2, 94)[1]
    m = Segmenter().segment(f["rgb"])
    assert head_pose(m, f["K"], f["dist"], 0.005, rng=np.random.default_rng(0)).source is (
        PoseSource.OUTLINE)
    h = head_pose(m, f["K"], f["dist"], 0.005, rng=np.random.default_rng(0),
                  guard=GuardOptions(max_depth_sd_ratio=1e-9))
    assert h.source is PoseSource.NONE and h.reason == "depth_uncertain" and not h.ok
    assert h.rejected == ((PoseSource.OUTLINE, "depth_uncertain"),
                          (PoseSource.MASK, "depth_uncertain"))
    with pytest.raises(ValueError, match="positive"):
        GuardOptions(max_depth_sd_ratio=0.0)
