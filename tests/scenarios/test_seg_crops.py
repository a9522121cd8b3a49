"""Head-crop training data for the refinement network (scenarios.seg.crops)."""

from __future__ import annotations

import numpy as np

from algorithms.segmentation.crop import HeadCrop
from scenarios.seg.crops import CropOptions, generate_crops
from scenarios.seg.format import load_manifest, read_frame


def test_crops_centre_the_head_at_the_target_width(tmp_path) -> None:
    o = CropOptions(patient_seeds=(-1,), frames_per_patient=3, crops_per_frame=2, seed=4)
    man = load_manifest(generate_crops(tmp_path, o).parent)
    assert man["image_wh"] == [224, 80] and len(man["frames"]) == 6
    assert man["options"]["target_width_px"] == 32.0
    for e in man["frames"]:
        img, lab = read_frame(tmp_path, e)
        assert img.shape == (80, 224, 3) and lab.shape == (80, 224)
        crop = HeadCrop(np.asarray(e["A"]), (224, 80), e["scale"])
        assert 0 < crop.scale <= 1.0
        ys, xs = np.nonzero(lab == 1)
        assert len(xs) > 100
        # The head lies across the middle, its width near the target (jitter and the shown
        # part of an occluded head make it approximate).
        assert 15 < ys.mean() < 65 and 40 < xs.mean() < 184
        widths = np.bincount(xs, minlength=224)
        assert 12 <= np.median(widths[widths > 0]) <= 60
