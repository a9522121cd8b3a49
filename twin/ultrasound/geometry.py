"""Geometry of the linear LUS transducer's image: the `us` frame, pixel scales, extrinsic e.

Frames (DESIGN.md): `head` has its origin at the tip-hemisphere centre, +z along the
head axis towards the tip, +x towards the transducer; the image plane is head x-z.
`us` (metric, m): origin at pixel (0, 0), the centre of the first element of the
array on the transducer face; +x along the transducer *from the tip towards the
articulation* (head -z), +y into the tissue (head +x), +z = head -y (right-handed).
A pixel (u, v) lies at `T_head_us @ [u * s_x, v * s_y, 0, 1]` in `head`.

The first element sits `tip_offset + e` behind the tip centre along the head axis
(thesis 5.3.1: the extrinsic e shifts the image along the head axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.config import ProbeGeometry

# us axes expressed in head (columns): x_us = -z_head, y_us = +x_head, z_us = -y_head.
R_HEAD_US = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])


@dataclass(frozen=True, slots=True)
class UltrasoundGeometry:
    """Image geometry of a linear LUS array.

    Pixel centres span the aperture and the depth end to end, so the scales are
    `s_x = width / (n_u - 1)` and `s_y = depth / (n_v - 1)` (m/px).

    The default width is the default probe's 28 mm transducer, not the 40 mm of a
    long LUS array: a linear array images only beneath its aperture, and a 40 mm
    aperture does not fit on the default 30 mm head. Build a longer head
    (`ProbeGeometry(head_length=0.045, transducer_length=0.04)`) for a 40 mm image.

    Attributes:
        width: image extent along the transducer, m.
        depth: image extent into the tissue from the transducer face, m.
        n_u: pixels along the transducer (image columns).
        n_v: pixels in depth (image rows).
        tip_offset: distance along the head axis from the tip centre to the first
            element (pixel column 0) for e = 0, m.
        extrinsic_e: the calibration extrinsic e (thesis 5.3.1): an extra shift of the
            image along the head axis, m; positive moves it towards the articulation.
        coupling_gap: an element is coupled when tissue starts within this distance of
            the transducer face along its beam, m (the flex contact radius is 0.5 mm).
        min_coupled_fraction: the frame is `coupled` when at least this fraction of
            the elements are.
    """

    width: float = 0.028
    depth: float = 0.060
    n_u: int = 256
    n_v: int = 384
    tip_offset: float = 0.001
    extrinsic_e: float = 0.0
    coupling_gap: float = 0.001
    min_coupled_fraction: float = 0.1

    def __post_init__(self) -> None:
        for name in ("width", "depth", "tip_offset", "extrinsic_e", "coupling_gap"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"UltrasoundGeometry.{name} must be finite")
        if not self.width > 0:
            raise ValueError(f"image width must be > 0 m, got {self.width}")
        if not self.depth > 0:
            raise ValueError(f"image depth must be > 0 m, got {self.depth}")
        if self.depth > 0.3:
            raise ValueError(f"image depth {self.depth} m: LUS images a few cm; is it in mm?")
        for name in ("n_u", "n_v"):
            n = getattr(self, name)
            if not isinstance(n, int | np.integer) or n < 2:
                raise ValueError(f"UltrasoundGeometry.{name} must be an integer >= 2, got {n}")
        if self.coupling_gap < 0:
            raise ValueError(f"coupling_gap must be >= 0 m, got {self.coupling_gap}")
        if not 0.0 < self.min_coupled_fraction <= 1.0:
            raise ValueError("min_coupled_fraction must be in (0, 1]")

    @property
    def shape(self) -> tuple[int, int]:
        """(h, w) = (n_v, n_u) of the images."""
        return (self.n_v, self.n_u)

    @property
    def scale(self) -> np.ndarray:
        """(2,) pixel scales (s_x, s_y), m/px."""
        return np.array([self.width / (self.n_u - 1), self.depth / (self.n_v - 1)])

    def T_head_us(self, probe: ProbeGeometry) -> np.ndarray:
        """(4, 4) `us` -> `head` for a probe of this head radius (transducer face at x = r)."""
        T = np.eye(4)
        T[:3, :3] = R_HEAD_US
        T[:3, 3] = (probe.radius, 0.0, -(self.tip_offset + self.extrinsic_e))
        return T

    def check_probe(self, probe: ProbeGeometry) -> None:
        """Refuse an image that this probe cannot make (ValueError naming the fix).

        The aperture must be no longer than the transducer and the head, and lie on
        the cylindrical part of the head (between the tip centre and the articulation).
        """
        if self.width > probe.head_length:
            raise ValueError(
                f"image width {self.width * 1e3:.1f} mm is longer than the probe head "
                f"({probe.head_length * 1e3:.1f} mm from articulation to tip): a linear array "
                f"cannot be longer than the head; shorten UltrasoundGeometry.width"
            )
        if self.width > probe.transducer_length + 1e-12:
            raise ValueError(
                f"image width {self.width * 1e3:.1f} mm exceeds the transducer "
                f"({probe.transducer_length * 1e3:.1f} mm): a linear array images only "
                f"beneath its aperture; use width <= ProbeGeometry.transducer_length"
            )
        start = self.tip_offset + self.extrinsic_e
        if start < 0 or start + self.width > probe.head_length + 1e-12:
            raise ValueError(
                f"the aperture [{start * 1e3:.1f}, {(start + self.width) * 1e3:.1f}] mm behind "
                f"the tip centre leaves the head's cylinder [0, {probe.head_length * 1e3:.1f}] "
                f"mm; adjust tip_offset or extrinsic_e"
            )
