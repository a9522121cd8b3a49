"""B-mode synthesis on synthetic label images (no twin): speckle anchoring, seeds, tables."""

from __future__ import annotations

import numpy as np
import pytest

from twin.ultrasound import BModeSynthesizer, Label, TissueModel
from twin.ultrasound.bmode import hash_cells

SHAPE, SCALE = (384, 256), np.array([0.028 / 255, 0.06 / 383])


def _scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Labels (a capsule at row 40, a vessel disc, a tumour disc) and a sheared preop map."""
    h, w = SHAPE
    j, i = np.mgrid[:h, :w]
    labels = np.where(j >= 40, Label.PARENCHYMA, Label.BACKGROUND).astype(np.uint8)
    labels[(i - 80) ** 2 + (j - 150) ** 2 < 30**2] = Label.VESSEL + 1
    labels[(i - 180) ** 2 + (j - 220) ** 2 < 40**2] = Label.TUMOUR
    A = np.eye(3)[:, :2] @ np.diag(SCALE) + rng.normal(0, 2e-5, (3, 2))
    preop = (np.stack([i, j], -1) @ A.T + np.array([0.01, -0.02, 0.03])).astype(np.float32)
    return labels, preop


def test_speckle_is_anchored_in_preop_coordinates() -> None:
    labels, preop = _scene(np.random.default_rng(0))
    bm = BModeSynthesizer(SHAPE, SCALE, 5, TissueModel(), key=42)
    field = bm.scatterers(labels, preop)
    assert field.shape == (*SHAPE, 2) and field.dtype == np.float32
    # Tissue that moves down the image by k rows carries its scatterers with it.
    k = 17
    moved_labels, moved_preop = np.zeros_like(labels), np.zeros_like(preop)
    moved_labels[k:], moved_preop[k:] = labels[:-k], preop[:-k]
    np.testing.assert_array_equal(bm.scatterers(moved_labels, moved_preop)[k:], field[:-k])
    assert not np.any(field[labels == Label.BACKGROUND])
    # I and Q: zero-mean, equal variance, uncorrelated (circular: Rayleigh envelope).
    iq = field[labels == Label.PARENCHYMA] / 2.0**15
    assert np.abs(iq.mean(axis=0)).max() < 0.01
    np.testing.assert_allclose(iq.var(axis=0), 1.0 / 3.0, rtol=0.03)
    assert abs(np.corrcoef(iq.T)[0, 1]) < 0.02


def test_nan_preop_scatters_nothing() -> None:
    labels, preop = _scene(np.random.default_rng(1))
    preop[200:, :50] = np.nan
    bm = BModeSynthesizer(SHAPE, SCALE, 5, TissueModel(), key=3)
    assert not np.any(bm.scatterers(labels, preop)[200:, :50])
    img = bm.render(labels, preop, np.ones(SHAPE[1], bool))
    assert img.dtype == np.uint8 and img.shape == SHAPE


def test_render_is_deterministic_per_key() -> None:
    labels, preop = _scene(np.random.default_rng(2))
    cols = np.arange(SHAPE[1]) >= 30
    a = BModeSynthesizer(SHAPE, SCALE, 5, TissueModel(), key=11).render(labels, preop, cols)
    b = BModeSynthesizer(SHAPE, SCALE, 5, TissueModel(), key=11).render(labels, preop, cols)
    c = BModeSynthesizer(SHAPE, SCALE, 5, TissueModel(), key=12).render(labels, preop, cols)
    np.testing.assert_array_equal(a, b)
    assert np.mean(a != c) > 0.5
    assert a[:, :20].max() == 0  # uncoupled elements transmit nothing


@pytest.mark.parametrize("tissue", [TissueModel(), TissueModel(tgc=0.5, gain_db=6.0)])
def test_many_vessel_labels_take_the_general_table_path(tissue: TissueModel) -> None:
    labels, preop = _scene(np.random.default_rng(3))
    cols = np.ones(SHAPE[1], bool)
    packed = BModeSynthesizer(SHAPE, SCALE, 5, tissue, key=5)
    general = BModeSynthesizer(SHAPE, SCALE, 20, tissue, key=5)  # 23 labels: no byte pairs
    np.testing.assert_array_equal(packed.render(labels, preop, cols),
                                  general.render(labels, preop, cols))


def test_hash_cells_depends_on_every_coordinate_and_the_key() -> None:
    cells = np.random.default_rng(4).integers(-3000, 3000, (20000, 3)).astype(np.int32)
    h = hash_cells(cells, 7)
    assert h.dtype == np.uint32 and h.shape == (20000,)
    for axis in range(3):
        moved = cells.copy()
        moved[:, axis] += 1
        assert np.mean(hash_cells(moved, 7) == h) < 1e-3
    assert np.mean(hash_cells(cells, 8) == h) < 1e-3
    np.testing.assert_array_equal(hash_cells(cells, 7), h)
