"""Procedural tissue textures (seeded), encoded as PNG bytes for MuJoCo assets."""

from __future__ import annotations

import cv2
import numpy as np


def _fractal_noise(rng: np.random.Generator, size: int, octaves: int = 5) -> np.ndarray:
    """(size, size) float in [0, 1]: sum of upsampled random grids, each octave half as strong."""
    out = np.zeros((size, size))
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 4 * 2**o
        grid = rng.random((cells, cells))
        # Wrap a border so the texture tiles without seams.
        grid = np.pad(grid, 1, mode="wrap")
        up = cv2.resize(grid, (size + 2 * size // cells, size + 2 * size // cells),
                        interpolation=cv2.INTER_CUBIC)
        off = size // cells
        out += amp * up[off : off + size, off : off + size]
        total += amp
        amp *= 0.55
    out /= total
    return (out - out.min()) / max(out.max() - out.min(), 1e-12)


def _png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("could not encode texture")
    return buf.tobytes()


def liver_texture(rng: np.random.Generator, size: int = 512) -> bytes:
    """Mottled red-brown parenchyma with fine capsule vessels."""
    n = _fractal_noise(rng, size)
    fine = _fractal_noise(rng, size, octaves=3)
    base = np.array([118.0, 38.0, 30.0])
    dark = np.array([78.0, 20.0, 18.0])
    rgb = base[None, None] * (1 - 0.6 * n[..., None]) + dark[None, None] * 0.6 * n[..., None]
    rgb *= (0.9 + 0.2 * fine)[..., None]
    # Thin dark-purple capillary lines where the fine noise crosses a level set.
    lines = np.abs(fine - 0.5) < 0.012
    rgb[lines] = rgb[lines] * 0.7 + np.array([70.0, 25.0, 45.0]) * 0.3
    return _png(np.clip(rgb, 0, 255).astype(np.uint8))


def cavity_texture(rng: np.random.Generator, size: int = 256) -> bytes:
    """Pink-yellow peritoneum and fat for the background of the abdominal cavity."""
    n = _fractal_noise(rng, size)
    pink = np.array([170.0, 95.0, 85.0])
    fat = np.array([200.0, 165.0, 95.0])
    w = np.clip((n - 0.45) * 3.0, 0, 1)[..., None]
    rgb = pink * (1 - w) + fat * w
    return _png(np.clip(rgb, 0, 255).astype(np.uint8))
