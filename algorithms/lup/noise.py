# Segmentation-noise model of thesis 3.4.1. Lines: the interpretation-plane normal
# m = (sin t cos p, sin t sin p, cos t) (ISO 80000-2 spherical angles) gets t += N(0, s_t),
# p += N(0, s_p). Cap pixels: each moves along the cap ellipse's outward normal by
# d ~ Gamma(k = (mu/sd)^2, scale = sd^2/mu), so E[d] = mu = 3 px and sd[d] = 2.5 px.
"""Segmentation-noise model of the thesis sensitivity analysis (Sec. 3.4.1)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "SegmentationNoise",
    "TipNoiseDirection",
    "cap_outward_normals",
    "perturb_cap_pixels",
    "perturb_plane_normals",
    "tip_pixel_offsets",
]

FloatArray = NDArray[np.float64]


class TipNoiseDirection(Enum):
    """Sign of the tip-pixel displacement along the cap's outward normal."""

    OUTWARD = "outward"
    """Always outwards: the network's cap is larger than the annotation. The thesis reports
    the distances as positive (mean 3 px) with a non-Gaussian shape; outwards is the reading
    that keeps that bias (a symmetric sign would cancel it)."""
    RANDOM_SIGN = "random_sign"
    """Outwards or inwards with probability 1/2 each: the same distance distribution, no
    bias."""


@dataclass(frozen=True, slots=True)
class SegmentationNoise:
    """Noise of LUP's inputs from a segmentation network (thesis 3.4.1), scaled by `gain`.

    The tip-pixel distance distribution is chosen as a gamma law with the reported moments
    (mean 3 px, sd 2.5 px): it is positive, right-skewed and unimodal, unlike a Gaussian, as
    the thesis describes its empirical samples (which are not published).

    Attributes:
        sigma_theta: sd of the polar angle of plane normals, rad.
        sigma_phi: sd of the azimuth of plane normals, rad.
        tip_mean_px: mean tip-pixel distance to the reference ellipse, pixels.
        tip_sd_px: its sd, pixels.
        gain: multiplies every sd and the tip mean (0: noiseless).
        direction: sign convention of the tip-pixel displacement.
    """

    sigma_theta: float = 1.5e-4
    sigma_phi: float = 1.2e-3
    tip_mean_px: float = 3.0
    tip_sd_px: float = 2.5
    gain: float = 1.0
    direction: TipNoiseDirection = TipNoiseDirection.OUTWARD

    def __post_init__(self) -> None:
        vals = (self.sigma_theta, self.sigma_phi, self.tip_mean_px, self.tip_sd_px, self.gain)
        if min(vals) < 0 or not np.all(np.isfinite(vals)):
            raise ValueError("noise parameters must be finite and non-negative")
        if self.tip_mean_px == 0 and self.tip_sd_px > 0:
            raise ValueError("a gamma law needs a positive mean")


def perturb_plane_normals(m: FloatArray, noise: SegmentationNoise,
                          rng: np.random.Generator) -> FloatArray:
    """Perturb (..., 3) unit plane normals in their spherical angles."""
    m = np.asarray(m, dtype=np.float64)
    theta = np.arccos(np.clip(m[..., 2], -1.0, 1.0))
    phi = np.arctan2(m[..., 1], m[..., 0])
    theta = theta + noise.gain * noise.sigma_theta * rng.standard_normal(theta.shape)
    phi = phi + noise.gain * noise.sigma_phi * rng.standard_normal(phi.shape)
    st = np.sin(theta)
    return np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)], axis=-1)


def tip_pixel_offsets(shape: tuple[int, ...], noise: SegmentationNoise,
                      rng: np.random.Generator) -> FloatArray:
    """Signed displacements (pixels, + outwards) of cap pixels along the outward normal."""
    if noise.gain == 0 or noise.tip_mean_px == 0:
        return np.zeros(shape)
    k = (noise.tip_mean_px / noise.tip_sd_px) ** 2 if noise.tip_sd_px > 0 else np.inf
    if np.isinf(k):
        d = np.full(shape, noise.tip_mean_px)
    else:
        d = rng.gamma(k, noise.tip_sd_px**2 / noise.tip_mean_px, size=shape)
    if noise.direction is TipNoiseDirection.RANDOM_SIGN:
        d = d * rng.choice([-1.0, 1.0], size=shape)
    return noise.gain * d


def cap_outward_normals(arc_px: FloatArray, centre_px: FloatArray) -> FloatArray:
    """Unit outward normals of an ordered arc of (n, 2) pixels, pointing away from centre_px.

    Args:
        arc_px: (n, 2) or (T, n, 2) ordered points along the cap silhouette.
        centre_px: (2,) or (T, 2) a pixel inside the silhouette (the tip centre's image).
    """
    t = np.gradient(arc_px, axis=-2, edge_order=2)
    n = np.stack([t[..., 1], -t[..., 0]], axis=-1)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    away = ((arc_px - np.asarray(centre_px)[..., None, :]) * n).sum(-1, keepdims=True)
    return np.where(away < 0, -n, n)


def perturb_cap_pixels(px: FloatArray, normals: FloatArray, noise: SegmentationNoise,
                       rng: np.random.Generator) -> FloatArray:
    """Move (..., 2) cap pixels along their (..., 2) unit outward normals by the tip noise."""
    d = tip_pixel_offsets(px.shape[:-1], noise, rng)
    return px + d[..., None] * normals
