"""Laparoscope intrinsics and the lens distortion applied to rendered images.

MuJoCo renders an ideal pinhole image. To give an image with OpenCV distortion
`dist = (k1, k2, p1, p2, k3)` we render the pinhole image on a larger canvas (so
that every distorted pixel has a source) and resample it once per frame with
precomputed maps: for each output pixel, `cv2.undistortPoints` (iterated to convergence) gives the
ideal pinhole pixel it shows.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


def _default_dist() -> np.ndarray:
    # Mild barrel distortion, typical of a laparoscope after its own lens design.
    return np.array([-0.08, 0.02, 0.0, 0.0, 0.0])


@dataclass(frozen=True, slots=True)
class CameraIntrinsics:
    """Intrinsics of the rendered laparoscope image (OpenCV convention).

    Pixel (u, v) = (col, row) has its centre at integer coordinates.

    Attributes:
        width, height: image size in pixels.
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels.
        dist: (5,) OpenCV distortion (k1, k2, p1, p2, k3).
    """

    width: int = 960
    height: int = 540
    fx: float = 617.5
    fy: float = 617.5
    cx: float = 479.5
    cy: float = 269.5
    dist: np.ndarray = field(default_factory=_default_dist)

    def __post_init__(self) -> None:
        dist = np.asarray(self.dist, dtype=float).reshape(-1)
        if dist.shape != (5,):
            raise ValueError(
                f"dist must have 5 coefficients (k1, k2, p1, p2, k3), got {dist.shape}"
            )
        object.__setattr__(self, "dist", dist)
        if self.width < 8 or self.height < 8:
            raise ValueError(f"image size {self.width}x{self.height} is too small (min 8x8)")
        values = [self.fx, self.fy, self.cx, self.cy, *dist]
        if not np.all(np.isfinite(values)):
            raise ValueError("intrinsics contain NaN or inf")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def laparoscope(
        cls, scale: float = 0.5, dist: np.ndarray | None = None, focal: float = 1235.0
    ) -> CameraIntrinsics:
        """The default laparoscope (1920x1080, f = 1235 px, thesis 3.4.1) at `scale`."""
        w, h = round(1920 * scale), round(1080 * scale)
        f = focal * scale
        return cls(
            width=w,
            height=h,
            fx=f,
            fy=f,
            cx=(w - 1) / 2,
            cy=(h - 1) / 2,
            dist=_default_dist() if dist is None else dist,
        )

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project (N, 3) points in `cam` to (N, 2) distorted pixels."""
        pts = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)


@dataclass(frozen=True, slots=True)
class RenderCanvas:
    """The pinhole canvas MuJoCo renders, and the maps that distort it to the output.

    Attributes:
        width, height: canvas size in pixels.
        cx, cy: principal point of the canvas (same focal lengths as the output).
        map_x, map_y: (H, W) float32 canvas coordinates of each output pixel, or None
            when the output has no distortion (the canvas is the output).
    """

    width: int
    height: int
    cx: float
    cy: float
    map_x: np.ndarray | None
    map_y: np.ndarray | None

    def resample(self, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        """Distort a canvas image (H', W', ...) to the output (H, W, ...)."""
        if self.map_x is None:
            return image
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return cv2.remap(image, self.map_x, self.map_y, interp, borderMode=cv2.BORDER_REPLICATE)


def make_canvas(intr: CameraIntrinsics) -> RenderCanvas:
    """Plan the pinhole canvas that covers every pixel of the distorted output."""
    if not intr.distorted:
        return RenderCanvas(intr.width, intr.height, intr.cx, intr.cy, None, None)
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height))
    pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    ideal = cv2.undistortPoints(pix, intr.K, intr.dist, P=intr.K, criteria=criteria).reshape(-1, 2)
    rays = np.column_stack([(ideal[:, 0] - intr.cx) / intr.fx, (ideal[:, 1] - intr.cy) / intr.fy,
                            np.ones(len(ideal))])
    back = intr.project(rays) if np.all(np.isfinite(ideal)) else None
    # A distortion that is not monotonic over the image has no inverse there: the
    # iteration then returns points that do not project back onto their pixels.
    if back is None or np.abs(back - pix.reshape(-1, 2)).max() > 0.01:
        raise ValueError(
            f"distortion {intr.dist} cannot be inverted over the {intr.width}x{intr.height} "
            "image (it folds back within the field of view); use weaker coefficients"
        )
    # Two pixels of slack so that bilinear sampling never reads past the canvas.
    left = max(0, int(np.ceil(-ideal[:, 0].min())) + 2)
    top = max(0, int(np.ceil(-ideal[:, 1].min())) + 2)
    right = max(0, int(np.ceil(ideal[:, 0].max() - (intr.width - 1))) + 2)
    bottom = max(0, int(np.ceil(ideal[:, 1].max() - (intr.height - 1))) + 2)
    width, height = intr.width + left + right, intr.height + top + bottom
    if width > 4 * intr.width or height > 4 * intr.height:
        raise ValueError(
            f"distortion {intr.dist} is too strong: the pinhole canvas would be {width}x{height}"
        )
    map_x = (ideal[:, 0] + left).reshape(intr.height, intr.width).astype(np.float32)
    map_y = (ideal[:, 1] + top).reshape(intr.height, intr.width).astype(np.float32)
    return RenderCanvas(width, height, intr.cx + left, intr.cy + top, map_x, map_y)


def circular_fov_mask(width: int, height: int, radius_frac: float) -> np.ndarray:
    """(H, W) bool: inside a centred circle of radius `radius_frac` x half the diagonal."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    r = radius_frac * 0.5 * np.hypot(width, height)
    return (u - (width - 1) / 2) ** 2 + (v - (height - 1) / 2) ** 2 <= r * r
