"""Training augmentations of thesis 3.3.4 for (image, label map) batches, numpy and OpenCV.

Photometric: colour jitter, random channel permutation, additive Gaussian noise,
posterisation, solarisation. Geometric (applied to image and labels alike): flips,
rotations, crops, and the circular zoom-out mask of a laparoscope. Every function takes a
batch `images` (N, H, W, 3) uint8 and, where geometric, `labels` (N, H, W) uint8 (0
background, 1 head, 2 shaft), and an explicit `numpy.random.Generator`; photometric ones are
vectorised over the batch, geometric ones draw one warp per image and run it with OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

Batch = tuple[np.ndarray, np.ndarray]


def _check(images: np.ndarray, labels: np.ndarray | None = None) -> None:
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"images must be (N, H, W, 3) uint8, got {images.shape} {images.dtype}")
    if labels is not None and (labels.shape != images.shape[:3] or labels.dtype != np.uint8):
        raise ValueError(f"labels must be (N, H, W) uint8 matching the images, got "
                         f"{labels.shape} {labels.dtype}")


def _pick(rng: np.random.Generator, n: int, p: float) -> np.ndarray:
    return rng.random(n) < p


# ------------------------------------------------------------------ photometric
def colour_jitter(images: np.ndarray, rng: np.random.Generator, brightness: float = 0.3,
                  contrast: float = 0.3, saturation: float = 0.3, hue_mix: float = 0.08
                  ) -> np.ndarray:
    """Per image: brightness and contrast gains, saturation about the grey level, and a small
    random mixing of the channels (a hue shift). Factors are uniform in 1 -+ the argument."""
    _check(images)
    n = len(images)
    x = images.astype(np.float32)
    b = rng.uniform(1 - brightness, 1 + brightness, (n, 1, 1, 1)).astype(np.float32)
    c = rng.uniform(1 - contrast, 1 + contrast, (n, 1, 1, 1)).astype(np.float32)
    s = rng.uniform(1 - saturation, 1 + saturation, (n, 1, 1, 1)).astype(np.float32)
    grey = x.mean(axis=-1, keepdims=True)
    x = grey + s * (x - grey)
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    x = mean + c * (x - mean)
    x *= b
    mix = (np.eye(3)[None] + rng.uniform(-hue_mix, hue_mix, (n, 3, 3))).astype(np.float32)
    x = np.matmul(x.reshape(n, -1, 3), mix.transpose(0, 2, 1)).reshape(images.shape)
    return np.clip(x, 0, 255).astype(np.uint8)


def channel_permutation(images: np.ndarray, rng: np.random.Generator, p: float = 0.2
                        ) -> np.ndarray:
    """With probability `p` per image, a random permutation of R, G, B."""
    _check(images)
    out = images.copy()
    for i in np.nonzero(_pick(rng, len(images), p))[0]:
        out[i] = images[i][..., rng.permutation(3)]
    return out


def gaussian_noise(images: np.ndarray, rng: np.random.Generator, max_sigma: float = 8.0
                   ) -> np.ndarray:
    """Additive zero-mean Gaussian noise, sd uniform in [0, max_sigma] grey levels per image."""
    _check(images)
    sd = rng.uniform(0, max_sigma, (len(images), 1, 1, 1)).astype(np.float32)
    noise = rng.standard_normal(images.shape, dtype=np.float32) * sd
    return np.clip(images.astype(np.float32) + noise, 0, 255).astype(np.uint8)


def posterize(images: np.ndarray, rng: np.random.Generator, p: float = 0.2,
              bits: tuple[int, int] = (3, 6)) -> np.ndarray:
    """With probability `p` per image, keep only the top 3-6 bits of each channel."""
    _check(images)
    n = len(images)
    keep = rng.integers(bits[0], bits[1] + 1, n)
    keep[~_pick(rng, n, p)] = 8
    mask = (0xFF << (8 - keep)).astype(np.uint8).reshape(n, 1, 1, 1)
    return images & mask


def solarize(images: np.ndarray, rng: np.random.Generator, p: float = 0.1,
             threshold: tuple[int, int] = (160, 250)) -> np.ndarray:
    """With probability `p` per image, invert every value above a random threshold."""
    _check(images)
    n = len(images)
    thr = rng.integers(threshold[0], threshold[1] + 1, n)
    thr[~_pick(rng, n, p)] = 256
    over = images.astype(np.int16) >= thr.reshape(n, 1, 1, 1)
    return np.where(over, 255 - images, images).astype(np.uint8)


# -------------------------------------------------------------------- geometric
def flips(images: np.ndarray, labels: np.ndarray, rng: np.random.Generator, p_h: float = 0.5,
          p_v: float = 0.5) -> Batch:
    """Horizontal (p_h) and vertical (p_v) flips, drawn per image, of images and labels."""
    _check(images, labels)
    n = len(images)
    im, lb = images.copy(), labels.copy()
    h, v = _pick(rng, n, p_h), _pick(rng, n, p_v)
    im[h], lb[h] = im[h][:, :, ::-1], lb[h][:, :, ::-1]
    im[v], lb[v] = im[v][:, ::-1], lb[v][:, ::-1]
    return im, lb


def _warp(images: np.ndarray, labels: np.ndarray, mats: list[np.ndarray | None]) -> Batch:
    im, lb = images.copy(), labels.copy()
    h, w = images.shape[1:3]
    for i, M in enumerate(mats):
        if M is None:
            continue
        im[i] = cv2.warpAffine(images[i], M, (w, h), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        lb[i] = cv2.warpAffine(labels[i], M, (w, h), flags=cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return im, lb


def rotations(images: np.ndarray, labels: np.ndarray, rng: np.random.Generator,
              p: float = 0.5, max_deg: float = 30.0) -> Batch:
    """With probability `p`, rotate image and labels about the image centre by up to
    `max_deg` degrees (black where the rotation uncovers the frame)."""
    _check(images, labels)
    h, w = images.shape[1:3]
    mats = [cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), float(rng.uniform(-max_deg,
            max_deg)), 1.0) if on else None for on in _pick(rng, len(images), p)]
    return _warp(images, labels, mats)


def crops(images: np.ndarray, labels: np.ndarray, rng: np.random.Generator, p: float = 0.5,
          min_scale: float = 0.6) -> Batch:
    """With probability `p`, crop a random window of 60-100 % of each side (aspect kept) and
    resize it back to the full frame: a zoom-in."""
    _check(images, labels)
    h, w = images.shape[1:3]
    mats: list[np.ndarray | None] = []
    for on in _pick(rng, len(images), p):
        if not on:
            mats.append(None)
            continue
        s = float(rng.uniform(min_scale, 1.0))
        x0, y0 = rng.uniform(0, (1 - s) * w), rng.uniform(0, (1 - s) * h)
        # Maps crop pixel (x0 + s*u) to output u.
        mats.append(np.array([[1 / s, 0, -x0 / s], [0, 1 / s, -y0 / s]]))
    return _warp(images, labels, mats)


def circle_mask(h: int, w: int, radius: float, centre: tuple[float, float] | None = None
                ) -> np.ndarray:
    """(H, W) bool disc of `radius` pixels about `centre` (default: the image centre)."""
    cx, cy = ((w - 1) / 2, (h - 1) / 2) if centre is None else centre
    yy, xx = np.mgrid[0:h, 0:w]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= radius**2


def circular_zoom_out(images: np.ndarray, labels: np.ndarray, rng: np.random.Generator,
                      p: float = 0.3, scale: tuple[float, float] = (0.55, 1.0),
                      radius: tuple[float, float] = (0.45, 0.75)) -> Batch:
    """Zoom-out of a laparoscope (thesis 3.3.4): with probability `p`, shrink the frame by a
    random factor about its centre and black out everything beyond a circle of radius (a
    fraction of the image width) about a slightly shifted centre; labels follow."""
    _check(images, labels)
    n, h, w = images.shape[:3]
    mats: list[np.ndarray | None] = []
    discs = []
    for on in _pick(rng, n, p):
        if not on:
            mats.append(None)
            discs.append(None)
            continue
        s = float(rng.uniform(*scale))
        cx, cy = (w - 1) / 2, (h - 1) / 2
        mats.append(np.array([[s, 0, (1 - s) * cx], [0, s, (1 - s) * cy]]))
        r = float(rng.uniform(*radius)) * w * s
        centre = (cx + rng.uniform(-0.05, 0.05) * w, cy + rng.uniform(-0.05, 0.05) * h)
        discs.append(circle_mask(h, w, r, centre))
    im, lb = _warp(images, labels, mats)
    for i, d in enumerate(discs):
        if d is not None:
            im[i][~d] = 0
            lb[i][~d] = 0
    return im, lb


@dataclass(frozen=True, slots=True)
class AugmentOptions:
    """Probabilities and ranges of `augment` (defaults used to train the shipped model)."""

    brightness: float = 0.35
    contrast: float = 0.3
    saturation: float = 0.35
    p_channel_permutation: float = 0.2
    max_noise_sigma: float = 8.0
    p_posterize: float = 0.15
    p_solarize: float = 0.05
    p_hflip: float = 0.5
    p_vflip: float = 0.5
    p_rotate: float = 0.4
    max_rotate_deg: float = 30.0
    p_crop: float = 0.3
    p_zoom_out: float = 0.3


def augment_geometric(images: np.ndarray, labels: np.ndarray, rng: np.random.Generator,
                      options: AugmentOptions | None = None) -> Batch:
    """Flips, rotations, crops and the circular zoom-out, to images and labels alike."""
    o = options or AugmentOptions()
    im, lb = flips(images, labels, rng, o.p_hflip, o.p_vflip)
    im, lb = rotations(im, lb, rng, o.p_rotate, o.max_rotate_deg)
    im, lb = crops(im, lb, rng, o.p_crop)
    return circular_zoom_out(im, lb, rng, o.p_zoom_out)


def augment_photometric(images: np.ndarray, rng: np.random.Generator,
                        options: AugmentOptions | None = None) -> np.ndarray:
    """Colour jitter, channel permutation, posterisation, solarisation, Gaussian noise."""
    o = options or AugmentOptions()
    im = colour_jitter(images, rng, o.brightness, o.contrast, o.saturation)
    im = channel_permutation(im, rng, o.p_channel_permutation)
    im = posterize(im, rng, o.p_posterize)
    im = solarize(im, rng, o.p_solarize)
    return gaussian_noise(im, rng, o.max_noise_sigma)


def augment(images: np.ndarray, labels: np.ndarray, rng: np.random.Generator,
            options: AugmentOptions | None = None) -> Batch:
    """All the augmentations of 3.3.4 in sequence: geometric first, then photometric.

    Args:
        images: (N, H, W, 3) uint8. labels: (N, H, W) uint8 label maps.
        rng: the generator every draw comes from.
        options: probabilities and ranges.

    Returns:
        Augmented (images, labels), new arrays of the same shapes.
    """
    im, lb = augment_geometric(images, labels, rng, options)
    return augment_photometric(im, rng, options), lb
