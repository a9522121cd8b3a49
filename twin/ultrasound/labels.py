"""Exact label images of the deformed liver in the ultrasound plane.

The liver is the union of the deformed tets; the plane section of their
boundary (`VolumeMesh.boundary_faces` over the deformed nodes) is exactly the
section of that union for a mesh without inverted tets. Tumours and vessels are
the plane sections of their surface meshes whose vertices follow the
deformation through their tet embeddings: the very meshes the GT record
publishes (`tumours_cam`, `vessels_cam`), so a label image and the GT meshes
never disagree by more than the pixel grid. Each pixel also gets its
undeformed `preop` point through its tet's barycentric coordinates (exact, the
deformation is linear per tet), which anchors the speckle to the tissue.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from twin.ultrasound.slicing import section_band, section_contours, section_mask, tet_section


class Label(IntEnum):
    """Values of the label image; vessel i of `Patient.vessels` is `VESSEL + i`."""

    BACKGROUND = 0  # outside the liver (no tissue modelled)
    PARENCHYMA = 1
    TUMOUR = 2
    VESSEL = 3


@dataclass(frozen=True, slots=True)
class LabelSlice:
    """Labels of one plane, the tumour annotation, and the tissue coordinates.

    Attributes:
        labels: (h, w) uint8 `Label` values (vessel i is `Label.VESSEL + i`).
        tumour_ids: (h, w) int8 index of the tumour at each pixel, -1 elsewhere.
        tumour_contours: exact section polygons, one (K, 2) float array of (u, v)
            pixels per loop.
        contour_tumour: (L,) int64 tumour index of each contour.
        preop: (h_s, w_s, 3) float32 preop point (m) of each sub-grid pixel inside
            the liver (stride `stride`), NaN elsewhere.
        stride: sub-sampling of `preop`.
    """

    labels: np.ndarray
    tumour_ids: np.ndarray
    tumour_contours: list[np.ndarray]
    contour_tumour: np.ndarray
    preop: np.ndarray
    stride: int

    def __post_init__(self) -> None:
        if self.labels.dtype != np.uint8 or self.labels.ndim != 2:
            raise ValueError("labels must be a (h, w) uint8 image")
        if self.tumour_ids.shape != self.labels.shape:
            raise ValueError("tumour_ids must match labels in shape")
        if len(self.contour_tumour) != len(self.tumour_contours):
            raise ValueError("one tumour index per contour")

    @property
    def liver_mask(self) -> np.ndarray:
        """(h, w) bool pixels inside the liver (tumours and vessels included)."""
        return self.labels != Label.BACKGROUND

    @property
    def tumour_mask(self) -> np.ndarray:
        """(h, w) bool pixels inside any tumour."""
        return self.labels == Label.TUMOUR


def to_plane_px(T_us_world: np.ndarray, scale: np.ndarray, X_world: np.ndarray) -> np.ndarray:
    """(N, 3) points as (u px, v px, z m) of the image plane.

    Args:
        T_us_world: (4, 4) world -> us.
        scale: (2,) (s_x, s_y), m/px.
        X_world: (N, 3) points, m, world.
    """
    p = X_world @ T_us_world[:3, :3].T + T_us_world[:3, 3]
    p[:, 0] /= scale[0]
    p[:, 1] /= scale[1]
    return p


def _crosses(p: np.ndarray, shape: tuple[int, int]) -> bool:
    """Whether a point cloud in plane coordinates can have a section inside the image."""
    h, w = shape
    return bool(
        p[:, 2].min() <= 0 <= p[:, 2].max()
        and p[:, 0].max() >= 0 and p[:, 0].min() <= w - 1
        and p[:, 1].max() >= 0 and p[:, 1].min() <= h - 1
    )


def slice_labels(
    T_us_world: np.ndarray,
    scale: np.ndarray,
    shape: tuple[int, int],
    nodes_world: np.ndarray,
    nodes_preop: np.ndarray,
    tets: np.ndarray,
    boundary_faces: np.ndarray,
    tumours_world: list[tuple[np.ndarray, np.ndarray]],
    vessels_world: list[tuple[np.ndarray, np.ndarray]],
    stride: int = 2,
) -> LabelSlice:
    """Exact labels of the plane z_us = 0 over the image grid.

    Args:
        T_us_world: (4, 4) world -> us.
        scale: (2,) (s_x, s_y), m/px.
        shape: (h, w) image size.
        nodes_world: (N, 3) deformed tet nodes, world, m.
        nodes_preop: (N, 3) the same nodes undeformed, preop, m.
        tets: (T, 4) int64 tets.
        boundary_faces: (B, 3) outward boundary faces of the tet mesh.
        tumours_world: per tumour, ((V, 3) deformed vertices in world, (F, 3) faces).
        vessels_world: per vessel, likewise.
        stride: sub-sampling of the preop coordinates (labels are full resolution).

    Returns:
        The label slice. A plane that misses the liver gives all-background labels.
    """
    h, w = shape
    labels = np.zeros(shape, np.uint8)
    tumour_ids = np.full(shape, -1, np.int8)
    hs, ws = -(-h // stride), -(-w // stride)
    preop = np.full((hs, ws, 3), np.nan, np.float32)
    nodes_px = to_plane_px(T_us_world, scale, nodes_world)
    contours: list[np.ndarray] = []
    owner: list[int] = []
    if _crosses(nodes_px, shape):
        liver = section_mask(nodes_px, boundary_faces, shape)
        labels = liver.astype(np.uint8)  # Label.PARENCHYMA == 1 inside, BACKGROUND outside
        for i, (v, f) in enumerate(vessels_world):
            p = to_plane_px(T_us_world, scale, v)
            if _crosses(p, shape):
                r0, band = section_band(p, f, shape)
                rows = slice(r0, r0 + len(band))
                labels[rows][band & liver[rows]] = Label.VESSEL + i
        for i, (v, f) in enumerate(tumours_world):
            p = to_plane_px(T_us_world, scale, v)
            if _crosses(p, shape):
                r0, band = section_band(p, f, shape)
                rows = slice(r0, r0 + len(band))
                m = band & liver[rows]
                labels[rows][m] = Label.TUMOUR
                tumour_ids[rows][m] = i
                loops = section_contours(p, f)
                contours += loops
                owner += [i] * len(loops)
        flat, tet, bary = tet_section(nodes_px, tets, shape, stride)
        X = np.einsum("pk,pkj->pj", bary, nodes_preop[tets[tet]])
        preop.reshape(-1, 3)[flat] = X
    return LabelSlice(labels, tumour_ids, contours, np.asarray(owner, np.int64), preop, stride)
