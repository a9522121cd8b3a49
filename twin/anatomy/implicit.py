"""An implicit, seeded liver shape and its polygonisation.

The liver is the zero level set of ``f(p)`` (negative inside, roughly a signed
distance in metres near the surface), built from smoothly blended ellipsoids:

* a large right lobe (towards +x) and a tapering, flatter left lobe (-x),
* a cut by a tilted half-space that makes the inferior (visceral) face flat and
  leaves a sharp anterior-inferior ridge where it meets the anterior face,
* a groove on the anterior face along the falciform ligament,
* a posterior channel that the vena cava lies in.

Frame (``preop``, right-handed): +x to the patient's right, +y anterior, +z cranial;
metres. (+x to the left with +y anterior and +z cranial would be left-handed and
give a mirror-image liver.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyvista as pv

from twin.anatomy.surface import SurfaceMesh, is_consistently_oriented, is_watertight


@dataclass(frozen=True, slots=True)
class LiverShape:
    """Parameters of the implicit liver, all lengths in metres.

    Attributes:
        right_centre: (3,) centre of the right-lobe ellipsoid.
        right_axes: (3,) its semi-axes (x, y, z).
        left_centre: (3,) centre of the left-lobe ellipsoid.
        left_axes: (3,) its semi-axes at its centre.
        left_taper: relative shrink of the left lobe's y/z axes towards its tip (0..1).
        blend: smooth-union radius between the lobes.
        ridge_normal: (3,) unit outward normal of the visceral cut plane.
        ridge_offset: plane offset over the right lobe (inside where ``n . p < offset(x)``).
        ridge_tilt: how fast the offset falls towards the left lobe, so the cut
            (and the ridge) follows the higher, thinner left lobe.
        right_exponent: superellipsoid exponent of the right lobe (2 = ellipsoid;
            larger is boxier, with a steeper anterior face and so a sharper ridge).
        groove_x: x of the falciform groove at z = 0.
        groove_slope: dx/dz of the groove line.
        groove_depth: indentation depth of the groove.
        groove_width: Gaussian half-width of the groove.
        cava_x: x of the vena cava axis.
        cava_y: y of the vena cava axis (behind the posterior face).
        cava_radius: radius of the channel (equal to the vena cava radius).
    """

    right_centre: np.ndarray
    right_axes: np.ndarray
    left_centre: np.ndarray
    left_axes: np.ndarray
    left_taper: float
    blend: float
    ridge_normal: np.ndarray
    ridge_offset: float
    ridge_tilt: float
    right_exponent: float
    groove_x: float
    groove_slope: float
    groove_depth: float
    groove_width: float
    cava_x: float
    cava_y: float
    cava_radius: float

    def __post_init__(self) -> None:
        for name in ("right_centre", "right_axes", "left_centre", "left_axes", "ridge_normal"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != (3,):
                raise ValueError(f"{name} must have shape (3,), got {a.shape}")
            object.__setattr__(self, name, a)
        n = self.ridge_normal
        object.__setattr__(self, "ridge_normal", n / np.linalg.norm(n))

    def ridge_offset_at(self, x: np.ndarray) -> np.ndarray:
        """Offset of the visceral cut at ``x``: constant on the right, falling to the left."""
        w = 0.02
        t = (self.groove_x + 0.01 - np.asarray(x)) / w
        return self.ridge_offset - self.ridge_tilt * w * np.logaddexp(0.0, t)

    def groove_line_x(self, z: np.ndarray) -> np.ndarray:
        """x of the falciform groove centre at height ``z`` (m)."""
        return self.groove_x + self.groove_slope * np.asarray(z)


def sample_liver_shape(rng: np.random.Generator) -> LiverShape:
    """Draw a plausible adult liver (about 20 x 10 x 15 cm in x, y, z).

    Args:
        rng: the generator every random choice comes from.

    Returns:
        The shape parameters.
    """
    u = rng.uniform
    right_axes = np.array([u(0.064, 0.074), u(0.052, 0.060), u(0.070, 0.082)])
    right_centre = np.array([0.030 + u(-0.005, 0.005), 0.0, -0.005 + u(-0.006, 0.006)])
    left_axes = np.array([u(0.055, 0.070), u(0.028, 0.036), u(0.040, 0.052)])
    left_centre = np.array(
        [-0.040 + u(-0.006, 0.006), 0.012 + u(-0.004, 0.004), 0.022 + u(-0.006, 0.006)]
    )
    # Visceral face tilts so its outward normal points inferior and posterior;
    # a steeper tilt gives a sharper anterior-inferior ridge.
    tilt = np.deg2rad(u(45.0, 58.0))
    ridge_normal = np.array([u(-0.08, 0.08), -np.sin(tilt), -np.cos(tilt)])
    return LiverShape(
        right_centre=right_centre,
        right_axes=right_axes,
        left_centre=left_centre,
        left_axes=left_axes,
        left_taper=u(0.35, 0.6),
        blend=u(0.025, 0.04),
        ridge_normal=ridge_normal,
        ridge_offset=u(0.030, 0.042),
        ridge_tilt=u(0.55, 0.75),
        right_exponent=u(2.3, 2.8),
        groove_x=u(-0.02, -0.005),
        groove_slope=u(-0.15, 0.15),
        groove_depth=u(0.005, 0.009),
        groove_width=u(0.005, 0.008),
        cava_x=u(0.010, 0.025),
        cava_y=-(right_axes[1] - u(0.012, 0.018)),
        cava_radius=u(0.010, 0.013),
    )


def _ellipsoid_sdf(q: np.ndarray, axes: np.ndarray, exponent: float = 2.0) -> np.ndarray:
    """Approximate signed distance of an origin-centred superellipsoid.

    ``g = (sum |q_i / a_i|^n)^(1/n) - 1`` divided by ``|grad g|``: exact on the
    surface to first order, which is all the groove depth and margins rely on.
    """
    r = np.abs(q) / axes
    n = exponent
    k0 = np.maximum((r**n).sum(axis=-1), 1e-30) ** (1.0 / n)
    grad = (r / k0[..., None]) ** (n - 1.0) / axes
    return (k0 - 1.0) / np.maximum(np.linalg.norm(grad, axis=-1), 1e-12)


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (blended union) with blend radius ``k``."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _smooth_max(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    return -_smooth_min(-a, -b, k)


def liver_blob(shape: LiverShape, p: np.ndarray) -> np.ndarray:
    """The two blended lobes before the visceral cut, groove and cava channel.

    Args:
        shape: parameters.
        p: (..., 3) points, metres.

    Returns:
        (...,) implicit values, negative inside.
    """
    right = _ellipsoid_sdf(p - shape.right_centre, shape.right_axes, shape.right_exponent)
    q = p - shape.left_centre
    # Taper: the left lobe thins towards its tip (-x), as the real one does.
    s = np.clip(-q[..., 0] / shape.left_axes[0], -1.0, 1.0)
    scale = np.clip(1.0 - shape.left_taper * (0.5 * (s + 1.0)) ** 1.5, 0.25, 1.0)
    q = np.stack([q[..., 0], q[..., 1] / scale, q[..., 2] / scale], axis=-1)
    left = _ellipsoid_sdf(q, shape.left_axes) * scale
    return _smooth_min(right, left, shape.blend)


def visceral_plane(shape: LiverShape, p: np.ndarray) -> np.ndarray:
    """Signed distance-like value of the tilted cut (negative on the liver side)."""
    return p @ shape.ridge_normal - shape.ridge_offset_at(p[..., 0])


def liver_sdf(shape: LiverShape, p: np.ndarray) -> np.ndarray:
    """The liver's implicit function, negative inside, about a signed distance (m).

    Args:
        shape: parameters.
        p: (..., 3) points, metres, ``preop`` frame.

    Returns:
        (...,) implicit values.
    """
    f = liver_blob(shape, p)
    # A small blend keeps the ridge sharp (an edge of a few mm radius) yet meshable.
    f = _smooth_max(f, visceral_plane(shape, p), 0.004)
    # Falciform groove: push the surface in along a near-sagittal line, on the
    # anterior face only (weight rises over the front half of the liver).
    dx = p[..., 0] - shape.groove_line_x(p[..., 2])
    anterior = 1.0 / (1.0 + np.exp(-(p[..., 1] - 0.005) / 0.006))
    f = f + shape.groove_depth * np.exp(-0.5 * (dx / shape.groove_width) ** 2) * anterior
    # Channel for the vena cava, so the vessel lies partly embedded in the posterior face.
    r = np.hypot(p[..., 0] - shape.cava_x, p[..., 1] - shape.cava_y)
    return _smooth_max(f, shape.cava_radius - r, 0.003)


def polygonise(shape: LiverShape, spacing: float = 0.0022, target_faces: int = 8000) -> SurfaceMesh:
    """Marching cubes of the implicit liver, decimated and lightly smoothed.

    Args:
        shape: parameters.
        spacing: grid step, metres (finer captures the ridge better).
        target_faces: approximate face count after decimation (~target/2 vertices).

    Returns:
        A closed, outward-oriented surface.

    Raises:
        RuntimeError: if the result is not a closed, consistently oriented surface.
    """
    lo = np.array([-0.16, -0.10, -0.13])
    hi = np.array([0.16, 0.10, 0.13])
    dims = np.ceil((hi - lo) / spacing).astype(int) + 1
    grid = pv.ImageData(dimensions=tuple(dims), spacing=(spacing,) * 3, origin=tuple(lo))
    grid.point_data["f"] = liver_sdf(shape, np.asarray(grid.points))
    surf = grid.contour([0.0], scalars="f", method="marching_cubes")
    surf = (
        surf.connectivity("largest")
        .extract_surface(algorithm="dataset_surface")
        .triangulate()
        .clean()
    )
    reduction = max(0.0, 1.0 - target_faces / surf.n_cells)
    surf = surf.decimate(reduction, volume_preservation=True)
    surf = surf.smooth_taubin(n_iter=20, pass_band=0.1).clean()
    faces = surf.faces.reshape(-1, 4)[:, 1:].astype(np.int64)
    mesh = SurfaceMesh(np.asarray(surf.points, dtype=np.float64), faces)
    if mesh.volume() < 0:
        mesh = SurfaceMesh(mesh.vertices, mesh.faces[:, ::-1])
    if not (is_watertight(mesh) and is_consistently_oriented(mesh.faces)):
        raise RuntimeError("polygonised liver is not a closed, oriented surface")
    return mesh
