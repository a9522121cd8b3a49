"""Segmentation-noise model of thesis 3.4.1: moments and geometry."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.lup.noise import (
    SegmentationNoise,
    TipNoiseDirection,
    cap_outward_normals,
    perturb_cap_pixels,
    perturb_plane_normals,
    tip_pixel_offsets,
)


def test_tip_offsets_have_the_thesis_moments_and_are_skewed():
    d = tip_pixel_offsets((200_000,), SegmentationNoise(), np.random.default_rng(0))
    assert abs(d.mean() - 3.0) < 0.03 and abs(d.std() - 2.5) < 0.03
    assert d.min() >= 0.0
    skew = np.mean((d - d.mean()) ** 3) / d.std() ** 3
    assert skew > 1.0  # not Gaussian: gamma(k=1.44) has skewness 2/sqrt(k) = 1.67


def test_random_sign_removes_the_bias_and_gain_scales():
    rng = np.random.default_rng(1)
    d = tip_pixel_offsets((200_000,), SegmentationNoise(direction=TipNoiseDirection.RANDOM_SIGN),
                          rng)
    assert abs(d.mean()) < 0.05 and abs(np.abs(d).mean() - 3.0) < 0.05
    d2 = tip_pixel_offsets((200_000,), SegmentationNoise(gain=2.0), rng)
    assert abs(d2.mean() - 6.0) < 0.06
    assert np.all(tip_pixel_offsets((5,), SegmentationNoise(gain=0.0), rng) == 0)


def test_plane_normal_noise_is_in_spherical_angles():
    rng = np.random.default_rng(2)
    m = np.array([0.6, 0.0, 0.8])
    out = perturb_plane_normals(np.tile(m, (100_000, 1)), SegmentationNoise(), rng)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-12)
    theta = np.arccos(out[:, 2])
    phi = np.arctan2(out[:, 1], out[:, 0])
    assert abs(theta.std() - 1.5e-4) < 3e-6 and abs(phi.std() - 1.2e-3) < 2e-5
    assert abs(theta.mean() - np.arccos(0.8)) < 3e-6 and abs(phi.mean()) < 2e-5


def test_cap_pixels_move_outwards_along_the_normal():
    ang = np.linspace(0, np.pi, 50)
    arc = np.c_[100 + 30 * np.cos(ang), 200 - 30 * np.sin(ang)]
    n = cap_outward_normals(arc, np.array([100.0, 200.0]))
    np.testing.assert_allclose(n, (arc - [100, 200]) / 30, atol=5e-3)
    moved = perturb_cap_pixels(arc, n, SegmentationNoise(), np.random.default_rng(3))
    assert np.all(np.linalg.norm(moved - [100, 200], axis=1) >= 30 - 1e-9)


def test_bad_parameters():
    with pytest.raises(ValueError):
        SegmentationNoise(gain=-1.0)
    with pytest.raises(ValueError):
        SegmentationNoise(tip_mean_px=0.0)
