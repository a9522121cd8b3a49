"""Semi-synthetic pipelines (thesis 2.3.3): consistent image / mask / pose triples."""

from __future__ import annotations

import json

import numpy as np
import pytest

from algorithms.metrics import silhouette_iou
from algorithms.spherocylinder import silhouette_mask
from scenarios.seg.format import load_manifest, read_frame
from scenarios.seg.pipelines import CutPasteDataset, HeadRenderDataset, feathered_alpha

H, W = 90, 160
FG, BG = (20, 200, 30), (180, 60, 200)


def _frames() -> list[tuple[np.ndarray, np.ndarray]]:
    lab = np.zeros((H, W), np.uint8)
    lab[30:50, 40:70] = 1
    lab[35:45, 70:120] = 2
    img = np.zeros((H, W, 3), np.uint8)
    img[lab > 0] = FG
    return [(img, lab)]


def _backgrounds() -> list[np.ndarray]:
    return [np.full((2 * H, 2 * W, 3), BG, np.uint8)]


def test_cut_paste_mask_matches_the_composited_probe() -> None:
    ds = CutPasteDataset(_frames(), _backgrounds(), length=8, seed=4)
    assert len(ds) == 8
    for i in range(len(ds)):
        it = ds[i]
        img, lab, alpha = it["image"], it["mask"], it["alpha"]
        assert img.shape == (H, W, 3) and lab.shape == (H, W) and img.dtype == np.uint8
        assert set(np.unique(lab)) <= {0, 1, 2} and np.count_nonzero(lab) > 50
        # Alpha is 1 well inside the pasted probe and 0 well outside (feathered edge).
        core, far = alpha > 0.99, alpha < 0.01
        assert np.all(lab[core] > 0) and np.all(lab[far] == 0)
        np.testing.assert_allclose(img[core], np.broadcast_to(FG, img[core].shape), atol=3)
        np.testing.assert_allclose(img[far], np.broadcast_to(BG, img[far].shape), atol=3)
        # The matte's 0.5 level follows the mask edge.
        assert np.mean((alpha >= 0.5) == (lab > 0)) > 0.98
    a, b = ds[3], ds[3]
    np.testing.assert_array_equal(a["image"], b["image"])
    with pytest.raises(IndexError):
        ds[8]


def test_feathered_alpha_keeps_the_edge_at_one_half() -> None:
    m = np.zeros((40, 40), bool)
    m[:, 20:] = True
    a = feathered_alpha(m, 1.0)
    assert a[20, 19] < 0.5 < a[20, 20] and a[20, 0] < 1e-3 and a[20, -1] > 1 - 1e-3


def test_cut_paste_export_round_trips(tmp_path) -> None:
    ds = CutPasteDataset(_frames(), _backgrounds(), length=3, seed=1)
    path = ds.export(tmp_path / "cp", progress=False)
    man = load_manifest(path.parent)
    assert man["image_wh"] == [W, H] and len(man["frames"]) == 3
    img, lab = read_frame(path.parent, man["frames"][2])
    np.testing.assert_array_equal(img, ds[2]["image"])
    np.testing.assert_array_equal(lab, ds[2]["mask"])


@pytest.fixture(scope="module")
def head_dataset():
    ds = HeadRenderDataset(_backgrounds(), length=6, seed=11)
    yield ds
    ds.close()


def test_head_render_mask_is_the_analytic_silhouette_of_the_pose(head_dataset) -> None:
    ds = head_dataset
    intr = ds.intrinsics
    for i in range(4):
        it = ds[i]
        tip, axis = it["tip_cam"], it["axis_cam"]
        assert it["pose"].shape == (6,) and abs(np.linalg.norm(axis) - 1) < 1e-9
        np.testing.assert_allclose(it["pose"], np.concatenate([tip, axis]))
        # The head capsule: radius 5 mm, 30 mm between the hemisphere centres.
        sil = silhouette_mask(tip, axis, 0.005, 0.030, it["K"], it["dist"],
                              (intr.width, intr.height))
        mask = it["mask"] == 1
        assert mask.sum() > 100
        # Stated tolerance: IoU >= 0.95 between the rendered (tessellated, resampled) mask
        # and the exact silhouette, so pose and mask agree to a fraction of a pixel.
        assert silhouette_iou(mask, sil) >= 0.95
        assert it["image"].shape == (intr.height, intr.width, 3)


def test_head_render_is_seeded_and_exports_poses(head_dataset, tmp_path) -> None:
    a, b = head_dataset[1], head_dataset[1]
    np.testing.assert_array_equal(a["mask"], b["mask"])
    np.testing.assert_allclose(a["pose"], b["pose"])
    path = head_dataset.export(tmp_path / "hr", n=2, progress=False)
    entry = json.loads(path.read_text())["frames"][1]
    np.testing.assert_allclose(entry["tip_cam"], a["tip_cam"])
    _, lab = read_frame(path.parent, entry)
    np.testing.assert_array_equal(lab, a["mask"])
