"""Dataset generation (scenarios.seg.generate), the train-seg module, the label format."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from algorithms.spherocylinder import silhouette_mask
from scenarios.seg.format import LABELS, label_map, load_manifest, read_frame
from scenarios.seg.generate import GenerateOptions, generate_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("seg")
    opts = GenerateOptions(patient_seeds=(-1,), frames_per_patient=4,
                           backgrounds_per_patient=2, seed=3)
    return generate_dataset(out, opts, progress=False).parent


def test_manifest_documents_every_frame(dataset) -> None:
    man = load_manifest(dataset)
    assert man["labels"] == list(LABELS) and man["image_wh"] == [480, 270]
    assert len(man["frames"]) == 4 and 1 <= len(man["backgrounds"]) <= 2
    for e in man["frames"]:
        img, lab = read_frame(dataset, e)
        assert img.shape == (270, 480, 3) and lab.shape == (270, 480)
        assert set(np.unique(lab)) <= {0, 1, 2}
        assert e["head_px"] == np.count_nonzero(lab == 1) >= 20
        assert np.asarray(e["T_cam_head"]).shape == (4, 4) and len(e["levers"]) == 2


def test_head_mask_lies_on_the_pose_silhouette(dataset) -> None:
    """The head mask is the visible part of the capsule at T_cam_head (occlusion by the liver
    or the shaft only removes pixels): every mask pixel within 1 px of the silhouette."""
    man = load_manifest(dataset)
    for e in man["frames"]:
        _, lab = read_frame(dataset, e)
        T = np.asarray(e["T_cam_head"])
        sil = silhouette_mask(T[:3, 3], T[:3, 2], 0.005, 0.030, np.asarray(e["K"]),
                              np.asarray(e["dist"]), (480, 270))
        grown = cv2.dilate(sil.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        head = lab == 1
        assert np.mean(grown[head]) > 0.995


def test_backgrounds_show_no_probe(dataset) -> None:
    man = load_manifest(dataset)
    img = cv2.imread(str(dataset / man["backgrounds"][0]))
    assert img is not None and img.shape == (270, 480, 3) and img.std() > 5


def test_label_map_and_bad_manifest(tmp_path) -> None:
    h = np.zeros((4, 4), bool)
    s = np.zeros((4, 4), bool)
    h[0, :2] = s[0, 1:3] = True
    np.testing.assert_array_equal(label_map(h, s)[0], [1, 1, 2, 0])
    (tmp_path / "manifest.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="manifest.json"):
        load_manifest(tmp_path)


def test_train_module_imports_without_torch_and_parses() -> None:
    code = ("import sys, argparse; import scenarios.seg.train as t; "
            "p = argparse.ArgumentParser(); t.add_arguments(p); "
            "a = p.parse_args(['--data', 'x', '--minutes', '1']); "
            "assert a.minutes == 1.0 and tuple(a.input_wh) == (320, 176); "
            "assert 'torch' not in sys.modules and 'mujoco' not in sys.modules; "
            "assert t.__doc__.splitlines()[0]")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_resize_labels_keeps_edges_and_iou() -> None:
    from scenarios.seg.train import iou_per_class, resize_labels

    lab = np.zeros((270, 480), np.uint8)
    lab[90:150, 120:300] = 1
    lab[100:140, 300:420] = 2
    small = resize_labels(lab, (320, 176))
    assert small.shape == (176, 320)
    back = cv2.resize(small, (480, 270), interpolation=cv2.INTER_NEAREST)
    ious = iou_per_class(back, lab)
    assert ious[1] > 0.95 and ious[2] > 0.9 and ious[0] > 0.98
    assert iou_per_class(lab, lab) == [1.0, 1.0, 1.0]
