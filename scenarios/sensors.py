"""What the estimators of a scenario see and which estimators run: the `[sensors]` and
`[estimators]` sections of a scenario file, executed.

`EstimationLoop` holds one episode's sensors and estimator; `lustwin regress` scores its
output against the GT and `lustwin record` writes it next to the GT. `noisy_masks` is the
thesis 3.4.1 mask-noise model placed with the GT pose; `make_tracker` builds
`algorithms.tracking.ProbeTracker` from an `EstimatorSpec`; `load_estimator` imports a
user's `module:callable` factory (only when it is named; interface in
`scenarios/regress.py`).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import inspect
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from scenarios.scenario import (
    EstimatorSpec,
    EstimatorStack,
    FilterKind,
    MaskSource,
    Scenario,
    SixthDof,
)

# ------------------------------------------------------------------- sensors
# Noisy masks (thesis 3.4.1, algorithms.lup.noise): each of the two silhouette lines of the
# head and of the shaft moves as its interpretation-plane normal m does when its spherical
# angles get N(0, sigma_theta), N(0, sigma_phi); every pixel of the tip cap's silhouette
# moves outwards by a Gamma(mean 3 px, sd 2.5 px) draw (pixels of the thesis' 1920x1080
# images, scaled with the focal length), the draws spatially correlated over ~3 px. The
# exact GT pose gives the lines (the planes through the camera tangent to the cylinder of
# radius r about the axis) and the cap (the boundary beyond the tip centre's image along
# the axis).
_THESIS_FOCAL_PX = 1235.0
_CAP_CORRELATION_PX = 3.0  # sd of the Gaussian that smooths the cap's shift field, px


def _edge_distance(mask: np.ndarray) -> np.ndarray:
    """(H, W) signed distance (px, + outside) of each pixel centre from the mask's edge:
    sub-pixel near it (from the sigma = 1 px blurred step), the distance transform beyond."""
    import cv2
    from scipy.special import ndtri

    m8 = mask.astype(np.uint8)
    s = np.where(mask, 0.5 - cv2.distanceTransform(m8, cv2.DIST_L2, 5),
                 cv2.distanceTransform(1 - m8, cv2.DIST_L2, 5) - 0.5)
    f = cv2.GaussianBlur(m8.astype(np.float32), (0, 0), 1.0)
    near = (f > 0.02) & (f < 0.98)
    sub = ndtri(1.0 - f[near].astype(np.float64))
    # The sign stays the mask's, so a zero displacement gives the mask back exactly.
    s[near] = np.where(mask[near], np.minimum(sub, -1e-3), np.maximum(sub, 1e-3))
    return s


def _line_shift(p_u: np.ndarray, m: np.ndarray, m_new: np.ndarray, K: np.ndarray
                ) -> np.ndarray:
    """Outward shift (N,) of each undistorted pixel (N, 2) when the planes m (P, 3) become
    m_new: the nearer line's new inside-positive distance minus its old one."""
    Kinv_T = np.linalg.inv(K).T
    ph = np.column_stack([p_u, np.ones(len(p_u))])
    lo, ln = m @ Kinv_T.T, m_new @ Kinv_T.T  # rows: image lines K^-T m
    d_old = ph @ (lo / np.linalg.norm(lo[:, :2], axis=1, keepdims=True)).T
    d_new = ph @ (ln / np.linalg.norm(ln[:, :2], axis=1, keepdims=True)).T
    near = np.argmin(np.abs(d_old), axis=1)
    idx = np.arange(len(p_u))
    return d_new[idx, near] - d_old[idx, near]


def _displace(mask: np.ndarray, shift_of: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """The mask whose edge moved outwards by `shift_of(boundary_px)` px at each boundary
    pixel (every pixel follows its nearest boundary pixel)."""
    import cv2

    m8 = mask.astype(np.uint8)
    inner = cv2.erode(m8, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                      borderValue=1)
    boundary = mask & (inner == 0)
    rows, cols = np.nonzero(boundary)
    if len(rows) == 0:
        return mask
    shift = shift_of(np.column_stack([cols, rows]).astype(np.float64))
    _, labels = cv2.distanceTransformWithLabels((~boundary).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(int(labels.max()) + 1)
    lut[labels[rows, cols]] = shift
    return _edge_distance(mask) < lut[labels]


def noisy_masks(mask_head: np.ndarray, mask_shaft: np.ndarray | None, T_cam_head: np.ndarray,
                T_cam_shaft: np.ndarray, radius: float, K: np.ndarray, dist: np.ndarray | None,
                noise: Any, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
    """Exact probe masks with the segmentation noise of thesis 3.4.1 on their boundaries.

    Args:
        mask_head, mask_shaft: (H, W) bool exact masks (mask_shaft None: hidden shaft).
        T_cam_head, T_cam_shaft: (4, 4) GT poses (the head's z from the articulation to the
            tip, origin at the tip centre; the shaft's z along it, origin at the articulation).
        radius: probe radius, m. K: (3, 3). dist: OpenCV distortion of the images or None.
        noise: `algorithms.lup.noise.SegmentationNoise`, its pixel figures at this image.
        rng: the generator of the draws.

    Returns:
        (head, shaft) (H, W) bool; the shaft loses the pixels the head grew into.
    """
    import cv2

    from algorithms.lup.contour import undistort_pixels
    from algorithms.lup.noise import perturb_plane_normals, tip_pixel_offsets
    from algorithms.spherocylinder import project_points, tangent_plane_normals

    def lines_only(T: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        planes = tangent_plane_normals(T[:3, 3], T[:3, 2], radius)
        # Oriented so that the axis is on the + side: (-m-, -m+).
        m = np.zeros((0, 3)) if planes is None else -np.array(planes[::-1])
        m_new = perturb_plane_normals(m, noise, rng)

        def shift(px: np.ndarray) -> np.ndarray:
            if len(m) == 0:
                return np.zeros(len(px))
            return _line_shift(undistort_pixels(px, K, dist), m, m_new, K)
        return shift

    head_lines = lines_only(T_cam_head)
    c = T_cam_head[:3, 3]
    tip_px, back_px = project_points(np.array([c, c - 0.01 * T_cam_head[:3, 2]]), K)
    axis_px = tip_px - back_px
    axis_px /= max(float(np.linalg.norm(axis_px)), 1e-12)

    def head_shift(px: np.ndarray) -> np.ndarray:
        d = head_lines(px)
        cap = (undistort_pixels(px, K, dist) - tip_px) @ axis_px > 0
        draws = np.sort(tip_pixel_offsets((int(cap.sum()),), noise, rng))
        # The thesis' per-pixel distances, arranged along the cap by the ranks of a smooth
        # field: a mask's edge is the envelope of its pixels' shifts, so independent
        # shifts would move it by their local maximum rather than by their mean.
        field = cv2.GaussianBlur(rng.standard_normal(mask_head.shape).astype(np.float32),
                                 (0, 0), _CAP_CORRELATION_PX)
        cols, rows = px[cap].astype(int).T
        d[cap] = draws[np.argsort(np.argsort(field[rows, cols], kind="stable"))]
        return d

    head = _displace(np.asarray(mask_head, bool), head_shift)
    shaft = None
    if mask_shaft is not None:
        grown = head & ~np.asarray(mask_head, bool)  # the head now covers these pixels
        shaft = _displace(np.asarray(mask_shaft, bool), lines_only(T_cam_shaft)) & ~grown
    return head, shaft


def scaled_noise(gain: float, focal_px: float):
    """The thesis 3.4.1 `SegmentationNoise` times `gain`, its pixel figures (given at the
    thesis' 1920x1080, f = 1235 px) scaled to an image of focal length `focal_px`."""
    from algorithms.lup.noise import SegmentationNoise

    d = SegmentationNoise()
    k = focal_px / _THESIS_FOCAL_PX
    return dataclasses.replace(d, gain=gain, tip_mean_px=d.tip_mean_px * k,
                               tip_sd_px=d.tip_sd_px * k)


def noisy_image(img: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
    """uint8 `img` plus zero-mean Gaussian noise of `std` grey levels, rounded and clipped
    to 0-255; `img` itself (nothing drawn) when `std` is 0."""
    if not std:
        return img
    noisy = img + rng.normal(0.0, std, img.shape)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


class EstimationLoop:
    """One episode's sensors (`[sensors]`) and estimator: what it sees of each frame.

    The mask noise, the RGB noise, the lever noise and (unless `estimator_rng` is given)
    the estimator's own generator are spawned from `seed` (the episode's "sensors" seed),
    so each is the same whatever the others do.

    Args:
        scenario: the episode's scenario.
        config: the twin's `SceneConfig` (intrinsics, probe radius).
        seed: the episode's sensors seed.
        factory: the estimator factory (docs/regress.md), or None: no estimator.
        estimator_rng: the estimator's generator (regress: one per case).
        description: what ran, for episode.json (default: from `[estimators]`).
    """

    def __init__(self, scenario: Scenario, config: Any, seed: int,
                 factory: Callable[..., Any] | None,
                 estimator_rng: np.random.Generator | None = None,
                 description: str | None = None) -> None:
        rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)]
        self._rng_masks, self._rng_rgb, self._rng_levers = rngs[:3]
        self.spec = scenario.sensors
        self.show_shaft = scenario.scene.show_shaft
        intr = config.intrinsics
        self.K, self.dist = np.asarray(intr.K, float), np.asarray(intr.dist, float)
        self.radius = config.probe.radius
        self.noise = scaled_noise(self.spec.mask_noise_gain, float(self.K[0, 0]))
        self.estimator = (None if factory is None else
                          factory(self.K, self.dist,
                                  rng=estimator_rng if estimator_rng is not None else rngs[3]))
        est = scenario.estimators
        self.description = description or (est.entry_point if est.entry_point
                                            else est.stack.value)
        if self.spec.joint_readings and self.estimator is not None:
            params = inspect.signature(self.estimator.update).parameters
            if "levers" not in params and not any(
                    p.kind is p.VAR_KEYWORD for p in params.values()):
                raise ValueError(f"[sensors] joint_readings: {self.description}'s update() "
                                 "takes no `levers` keyword (docs/regress.md)")

    @property
    def estimates(self) -> bool:
        """Whether an estimator runs."""
        return self.estimator is not None

    @property
    def needs_rgb(self) -> bool:
        """Whether the estimator's masks come from the RGB (segmentation)."""
        return self.spec.masks is MaskSource.SEGMENTATION

    def sense_rgb(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB as sensed: with N(0, rgb_noise_sigma) grey levels added."""
        return noisy_image(rgb, self.spec.rgb_noise_sigma, self._rng_rgb)

    def masks(self, twin: Any, rgb: np.ndarray | None, mask_head: np.ndarray,
              mask_shaft: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The (head, shaft) masks the estimator sees (shaft None when hidden)."""
        src = self.spec.masks
        if src is MaskSource.SEGMENTATION:
            from algorithms.segmentation import segment

            if rgb is None:
                raise ValueError("segmentation needs the RGB frame")
            seg = segment(rgb, self.spec.model)
            head, shaft = seg.head, seg.shaft
        elif src is MaskSource.NOISY:
            head, shaft = noisy_masks(mask_head, mask_shaft, twin.T_cam_head(),
                                      twin.T_cam_shaft(), self.radius, self.K, self.dist,
                                      self.noise, self._rng_masks)
        else:
            head, shaft = mask_head, mask_shaft
        return head, (shaft if self.show_shaft else None)

    def levers(self, twin: Any) -> np.ndarray:
        """(2,) lever readings l1, l2 (rad) with N(0, lever_noise_deg) noise."""
        sd = math.radians(self.spec.lever_noise_deg)
        lv = np.asarray(twin.levers(), dtype=float)
        return lv + self._rng_levers.normal(0.0, sd, 2) if sd > 0 else lv

    def update(self, twin: Any, rgb: np.ndarray | None, mask_head: np.ndarray,
               mask_shaft: np.ndarray) -> Any:
        """The estimator's result for the current frame (`rgb` as sensed)."""
        if self.estimator is None:
            raise ValueError("no estimator runs in this episode")
        head, shaft = self.masks(twin, rgb, mask_head, mask_shaft)
        kw = {"levers": self.levers(twin)} if self.spec.joint_readings else {}
        return self.estimator.update(head, shaft, twin.time, **kw)


# -------------------------------------------------------------------- estimators
def load_estimator(spec: str, what: str = "--estimator") -> Callable[..., Any]:
    """The factory named `module:callable` (imported here, only when named)."""
    module, sep, attr = spec.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"{what} {spec!r}: expected 'module:callable'")
    try:
        obj = importlib.import_module(module)
    except ImportError as err:
        raise ValueError(f"{what} {spec!r}: cannot import {module!r} ({err})") from None
    for part in attr.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise ValueError(f"{what} {spec!r}: {module!r} has no {attr!r}")
    if not callable(obj):
        raise ValueError(f"{what} {spec!r} is not callable")
    return obj


class _ShaftWithheld:
    """The tracker without the shaft mask: MSPDR gives the sixth DoF (`sixth_dof = mspdr`)."""

    def __init__(self, tracker: Any) -> None:
        self.tracker = tracker

    def update(self, mask_head: np.ndarray, mask_shaft: np.ndarray | None,
               timestamp: float) -> Any:
        return self.tracker.update(mask_head, None, timestamp)


def make_tracker(spec: EstimatorSpec, K: np.ndarray, dist: np.ndarray | None,
                 rng: np.random.Generator | None = None) -> Any:
    """`algorithms.tracking.ProbeTracker` with the `[estimators]` options (the defaults
    give `ProbeTracker(K, dist, rng=rng)`)."""
    from algorithms.tracking import MspdrFilter, ProbeTracker, TrackerOptions

    o = TrackerOptions()
    window = spec.mspdr_window if spec.mspdr_window is not None else o.mspdr.window
    min_poses = (spec.mspdr_min_poses if spec.mspdr_min_poses is not None
                 else min(o.mspdr.min_poses, window))
    opts = dataclasses.replace(
        o, mspdr=dataclasses.replace(o.mspdr, window=window, min_poses=min_poses),
        use_mspdr=spec.sixth_dof is not SixthDof.LARLUS,
        filter=spec.filter is not FilterKind.NONE,
        mspdr_filter=MspdrFilter.ISAM2 if spec.filter is FilterKind.ISAM2 else MspdrFilter.UKF,
        tau=spec.tau if spec.tau is not None else o.tau)
    tracker = ProbeTracker(K, dist, opts, rng=rng)
    return _ShaftWithheld(tracker) if spec.sixth_dof is SixthDof.MSPDR else tracker


def estimator_factory(spec: EstimatorSpec) -> Callable[..., Any] | None:
    """The factory of the scenario's `[estimators]`, or None for stack = 'none'. A user's
    entry point is imported here, because the scenario names it."""
    if spec.stack is EstimatorStack.TRACKER:
        return functools.partial(make_tracker, spec)
    if spec.stack is EstimatorStack.ENTRY_POINT:
        assert spec.entry_point is not None
        return load_estimator(spec.entry_point, what="[estimators] entry_point")
    return None
