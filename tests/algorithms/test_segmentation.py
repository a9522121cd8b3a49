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

# Stated bound: mean head IoU of the shipped model on 4 fresh 960x540 twin frames. The shipped
# model reaches 0.93 over the 180 held-out frames of `lustwin bench seg` (0.90 on these four,
# the worst 0.84; docs/segmentation.md); this guards against regressions.
HEAD_IOU_BOUND = 0.8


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
