"""Offscreen laparoscope rendering: RGB, probe head and shaft masks, metric depth.

MuJoCo renders the ideal pinhole canvas (`twin.camera.make_canvas`); every image
is then distorted with the same maps, so RGB, masks and depth agree with each
other and with `K` and `dist`. Masks and depth come from a second context
without multisampling, so that no pixel blends two object ids.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from dataclasses import dataclass

import mujoco
import numpy as np

from twin.camera import circular_fov_mask
from twin.mjcf import GEOM_GROUP_BACKGROUND, GEOM_GROUP_SHAFT
from twin.sim import Twin


def _headless_gl() -> None:
    """Use EGL when MuJoCo was imported before `twin` and picked GLFW with no screen.

    MuJoCo chooses its GL backend from MUJOCO_GL when it is first imported; a user
    script that imports mujoco before twin gets GLFW, which cannot open a context
    headless. Swapping in EGL then keeps the documented default (DESIGN.md).
    """
    from mujoco.rendering.classic import gl_context

    glfw = getattr(gl_context.GLContext, "__module__", "").startswith("mujoco.glfw")
    if glfw and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        from mujoco.egl import GLContext

        gl_context.GLContext = GLContext


# Render passes between two `release_free_heap` calls (each takes < 1 ms; a pass 10-60 ms).
TRIM_PERIOD = 10
_passes = 0
_libc: ctypes.CDLL | None = None


def release_free_heap() -> bool:
    """Return the free pages of malloc's heaps to the OS (glibc's `malloc_trim(0)`).

    A frame's transient arrays sit just above glibc's initial 128 KiB mmap threshold
    (the (82, 140, 3) uint32 segmentation image MuJoCo's renderer makes, 138 kB) up to
    ~1 MB (the B-mode filter planes). Freeing the first, mmapped ones raises the
    threshold (glibc's default dynamic adjustment), so later ones are carved from the
    brk heap; interleaved with long-lived blocks they fragment it, and its free part
    grew by ~3 MB per 1000 soak steps while the bytes in use stayed flat (docs/envs.md,
    Reliability). `malloc_trim(0)` hands back every whole free page, inside the heap as
    well as at its top, so the resident set stays flat while the arrays keep their fast
    reuse of heap memory (pinning the threshold instead kept it flat too but made a
    rendering env step 10-15 % slower: every such array was page-faulted in afresh).
    The renderer calls it every `TRIM_PERIOD` render passes. Process-wide; False where
    malloc is not glibc's.
    """
    global _libc
    try:
        if _libc is None:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        _libc.malloc_trim(0)
    except (OSError, AttributeError):
        return False
    return True


def _count_pass() -> None:
    global _passes
    _passes += 1
    if _passes % TRIM_PERIOD == 0:
        release_free_heap()


@dataclass(frozen=True, slots=True)
class LaparoscopeFrame:
    """One rendered laparoscope frame.

    Attributes:
        rgb: (H, W, 3) uint8.
        mask_head, mask_shaft: (H, W) bool, visible probe head / shaft pixels.
        depth: (H, W) float32 metres along +z of `cam`; inf where nothing is seen.
    """

    rgb: np.ndarray
    mask_head: np.ndarray
    mask_shaft: np.ndarray
    depth: np.ndarray


class LaparoscopeRenderer:
    """Renders the twin's laparoscope view.

    Args:
        twin: the scene.
        show_shaft: draw the probe shaft (hide it for tests of the head alone).
    """

    def __init__(self, twin: Twin, show_shaft: bool = True) -> None:
        _headless_gl()
        self.twin = twin
        m = twin.model
        c = twin.canvas
        self._rgb = mujoco.Renderer(m, c.height, c.width)
        samples = m.vis.quality.offsamples
        m.vis.quality.offsamples = 0
        try:
            self._ids = mujoco.Renderer(m, c.height, c.width)
        finally:
            m.vis.quality.offsamples = samples
        self.scene_option = mujoco.MjvOption()
        # MuJoCo shows geom groups 0-2 by default; the background lives in group 3.
        self.scene_option.geomgroup[GEOM_GROUP_BACKGROUND] = 1
        self.scene_option.geomgroup[GEOM_GROUP_SHAFT] = int(show_shaft)
        intr = twin.config.intrinsics
        r = twin.config.fov_mask_radius
        # (H, W) bool circular field of view of the laparoscope, or None (full frame).
        self.fov_mask = None if r is None else circular_fov_mask(intr.width, intr.height, r)

    def close(self) -> None:
        self._rgb.close()
        self._ids.close()

    def __enter__(self) -> LaparoscopeRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def render_rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the current state."""
        _count_pass()
        self._rgb.update_scene(self.twin.data, self.twin.camera_id, self.scene_option)
        rgb = self.twin.canvas.resample(self._rgb.render())
        if self.fov_mask is not None:
            rgb = rgb * self.fov_mask[..., None].astype(np.uint8)
        return rgb

    def render_masks_depth(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Head mask, shaft mask (H, W) bool and depth (H, W) float32 of the current state."""
        _count_pass()
        r, twin = self._ids, self.twin
        r.update_scene(twin.data, twin.camera_id, self.scene_option)
        r.enable_segmentation_rendering()
        seg = r.render()
        r.disable_segmentation_rendering()
        r.enable_depth_rendering()
        depth = r.render()
        r.disable_depth_rendering()
        # int(): comparing an array with the enum object itself is elementwise Python.
        geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        # Each mask is resampled as a soft image and cut at one half: the edge then falls
        # between the canvas samples that straddle it, where nearest-neighbour resampling
        # would add up to half a canvas pixel of jitter to the pixel quantisation.
        masks = np.stack([geom == twin.head_geom, geom == twin.shaft_geom], axis=-1)
        masks = twin.canvas.resample(masks.astype(np.float32)) >= 0.5
        if masks.ndim == 2:  # cv2.remap drops a trailing axis of length 1
            masks = masks[..., None]
        mask_head, mask_shaft = masks[..., 0], masks[..., 1]
        depth = twin.canvas.resample(depth, nearest=True).astype(np.float32)
        # Beyond the far plane nothing was drawn.
        far = twin.model.vis.map.zfar * twin.model.stat.extent
        depth[depth >= 0.999 * far] = np.inf
        if self.fov_mask is not None:
            mask_head &= self.fov_mask
            mask_shaft &= self.fov_mask
            depth[~self.fov_mask] = np.inf
        return mask_head, mask_shaft, depth

    def render(self) -> LaparoscopeFrame:
        """RGB, masks and depth of the current state."""
        rgb = self.render_rgb()
        mask_head, mask_shaft, depth = self.render_masks_depth()
        return LaparoscopeFrame(rgb, mask_head, mask_shaft, depth)
