"""Augmentations of thesis 3.3.4 keep images and label maps consistent."""

from __future__ import annotations

import numpy as np
import pytest

from scenarios.seg import augment as A

H, W = 64, 96


def _coded_batch(n: int = 6, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Images whose red channel is 100 * label: a probe bar (head 1, shaft 2) on background."""
    rng = np.random.default_rng(seed)
    labels = np.zeros((n, H, W), np.uint8)
    for i in range(n):
        y, x = rng.integers(10, H - 20), rng.integers(10, W - 40)
        labels[i, y:y + 10, x:x + 15] = 1
        labels[i, y:y + 10, x + 15:x + 30] = 2
    images = np.zeros((n, H, W, 3), np.uint8)
    images[..., 0] = 100 * labels
    images[..., 1] = 50
    return images, labels


def _agree(images: np.ndarray, labels: np.ndarray) -> float:
    """Fraction of pixels whose red code matches the label, away from black borders."""
    inside = images[..., 1] > 25
    code = np.rint(images[..., 0] / 100.0)
    return float(np.mean(code[inside] == labels[inside]))


@pytest.mark.parametrize("op", ["flips", "rotations", "crops", "circular_zoom_out"])
def test_geometric_ops_move_image_and_labels_together(op: str) -> None:
    images, labels = _coded_batch()
    rng = np.random.default_rng(1)
    fn = getattr(A, op)
    im, lb = fn(images, labels, rng, 1.0) if op != "flips" else fn(images, labels, rng)
    assert im.shape == images.shape and lb.shape == labels.shape
    assert lb.dtype == np.uint8 and set(np.unique(lb)) <= {0, 1, 2}
    # Interpolated image edges may disagree with nearest-neighbour labels on a pixel rim.
    assert _agree(im, lb) > 0.97
    # Outside the frame (black after a rotation or zoom-out) there is never a probe label.
    assert not np.any(lb[im[..., 1] == 0])


def test_flip_is_exact_and_rotation_moves_the_probe() -> None:
    images, labels = _coded_batch(4)
    im, lb = A.flips(images, labels, np.random.default_rng(0), p_h=1.0, p_v=0.0)
    np.testing.assert_array_equal(lb, labels[:, :, ::-1])
    np.testing.assert_array_equal(im, images[:, :, ::-1])
    im, lb = A.rotations(images, labels, np.random.default_rng(0), p=1.0, max_deg=90)
    assert np.any(lb != labels)
    assert _agree(im, lb) > 0.97


def test_zoom_out_applies_a_circular_field_of_view() -> None:
    images = np.full((2, H, W, 3), 200, np.uint8)
    labels = np.ones((2, H, W), np.uint8)
    im, lb = A.circular_zoom_out(images, labels, np.random.default_rng(3), p=1.0)
    corners = im[:, [0, 0, -1, -1], [0, -1, 0, -1]]
    assert np.all(corners == 0) and np.all(lb[:, [0, -1], [0, -1]] == 0)
    # Labels follow the image up to the interpolated rim of the shrunken frame.
    assert np.mean((im[..., 0] > 0) == (lb > 0)) > 0.95
    assert np.all(im[..., 0][lb > 0] > 0)


def test_photometric_ops_keep_shape_and_change_pixels() -> None:
    images, labels = _coded_batch()
    images = images.copy()
    images[..., 2] = np.linspace(0, 255, W, dtype=np.uint8)
    rng = np.random.default_rng(2)
    for fn in (A.colour_jitter, A.gaussian_noise):
        out = fn(images, rng)
        assert out.shape == images.shape and out.dtype == np.uint8 and np.any(out != images)
    perm = A.channel_permutation(images, rng, p=1.0)
    assert sorted(perm[0].reshape(-1, 3).sum(0)) == sorted(images[0].reshape(-1, 3).sum(0))
    post = A.posterize(images, rng, p=1.0, bits=(3, 3))
    assert np.all(post % 32 == 0)
    sol = A.solarize(images, rng, p=1.0, threshold=(128, 128))
    assert np.all(sol[images >= 128] == 255 - images[images >= 128])
    assert np.all(sol[images < 128] == images[images < 128])


def test_augment_is_seeded_and_checks_inputs() -> None:
    images, labels = _coded_batch()
    a = A.augment(images, labels, np.random.default_rng(5))
    b = A.augment(images, labels, np.random.default_rng(5))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    with pytest.raises(ValueError, match="labels"):
        A.flips(images, labels[:, :-1], np.random.default_rng(0))
    with pytest.raises(ValueError, match="uint8"):
        A.colour_jitter(images.astype(np.float32), np.random.default_rng(0))
