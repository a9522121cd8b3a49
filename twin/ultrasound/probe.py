"""The virtual LUS probe: one ultrasound frame of the twin's current state.

`UltrasoundProbe` binds an image geometry, a tissue model and a speckle seed to a
`Twin`; every `frame()` slices the deformed liver in the head's x-z plane and
returns the exact labels, the tumour annotation (mask and sub-pixel contours),
the coupling and the B-mode image.

Tumour evolution (thesis 5.4.2, patient P4): `tumour_scale` scales each preop
tumour about its own centroid before it is embedded in the tets, so the
intraoperative tumour the probe images is larger or smaller than the preop model
that registration is given; `tumours_world()` returns these imaged tumours.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from twin.sim import Twin
from twin.transforms import apply_T, inv_T
from twin.ultrasound.bmode import BModeSynthesizer, TissueModel
from twin.ultrasound.coupling import coupled_fraction, element_coupling
from twin.ultrasound.geometry import UltrasoundGeometry
from twin.ultrasound.labels import Label, LabelSlice, slice_labels


@dataclass(frozen=True, slots=True)
class UltrasoundFrame:
    """One ultrasound frame with its exact ground truth.

    Attributes:
        labels: (h, w) uint8 `Label` values (vessel i is `Label.VESSEL + i`).
        bmode: (h, w) uint8 B-mode image.
        tumour_mask: (h, w) bool pixels inside a tumour.
        tumour_ids: (h, w) int8 tumour index per pixel, -1 elsewhere.
        tumour_contours: exact tumour section polygons, (K, 2) float (u, v) pixels each.
        contour_tumour: (L,) int64 tumour index of each contour.
        coupled: the transducer is in acoustic contact (`coupled_fraction` at least
            `UltrasoundGeometry.min_coupled_fraction`).
        coupled_fraction: fraction of the aperture in contact, 0-1.
        coupled_elements: (w,) bool per image column.
        T_head_us: (4, 4) us -> head.
        T_world_us: (4, 4) us -> world at capture.
        scale: (2,) (s_x, s_y) m/px.
        time: simulation time of the frame, s.
    """

    labels: np.ndarray
    bmode: np.ndarray
    tumour_mask: np.ndarray
    tumour_ids: np.ndarray
    tumour_contours: list[np.ndarray]
    contour_tumour: np.ndarray
    coupled: bool
    coupled_fraction: float
    coupled_elements: np.ndarray
    T_head_us: np.ndarray
    T_world_us: np.ndarray
    scale: np.ndarray
    time: float

    def __post_init__(self) -> None:
        shape = self.labels.shape
        if self.labels.dtype != np.uint8 or self.bmode.dtype != np.uint8:
            raise ValueError("labels and bmode must be uint8")
        if self.bmode.shape != shape or self.tumour_mask.shape != shape:
            raise ValueError("labels, bmode and tumour_mask must share a shape")
        if self.T_head_us.shape != (4, 4) or self.T_world_us.shape != (4, 4):
            raise ValueError("T_head_us and T_world_us must be (4, 4)")
        if self.scale.shape != (2,) or self.coupled_elements.shape != (shape[1],):
            raise ValueError("scale must be (2,), coupled_elements (w,)")

    @property
    def seen_tumour_ids(self) -> np.ndarray:
        """(h, w) `tumour_ids` where the image shows them: in the coupled columns (an
        uncoupled element images nothing), -1 elsewhere."""
        return np.where(self.coupled_elements[None, :], self.tumour_ids, -1).astype(np.int8)


def speckle_key(seed: int | np.random.Generator) -> int:
    """A 64-bit speckle key from a seed or a generator (one draw)."""
    if isinstance(seed, np.random.Generator):
        return int(seed.integers(0, 2**63, dtype=np.int64))
    state = np.random.SeedSequence(int(seed)).generate_state(2, np.uint32)
    return (int(state[0]) << 32) | int(state[1])


class UltrasoundProbe:
    """Virtual ultrasound of a twin's LUS probe.

    Args:
        twin: the scene; its `config.probe` must be able to make the image.
        geometry: image geometry (ValueError if the probe cannot make it).
        tissue: the B-mode model.
        seed: speckle seed or generator (the scatterer field is fixed by it).
        stride: sub-sampling of the exact preop coordinates that anchor the speckle
            (bilinear in between); labels are always exact at full resolution.
    """

    def __init__(self, twin: Twin, geometry: UltrasoundGeometry | None = None,
                 tissue: TissueModel | None = None, seed: int | np.random.Generator = 0,
                 stride: int = 4) -> None:
        self.twin = twin
        self.geometry = g = geometry or UltrasoundGeometry()
        self.tissue = tissue or TissueModel()
        g.check_probe(twin.config.probe)
        if not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be an integer >= 1, got {stride}")
        self.stride = stride
        n_vessels = len(twin.patient.vessels)
        self.T_head_us = g.T_head_us(twin.config.probe)
        self._bmode = BModeSynthesizer(g.shape, g.scale, n_vessels, self.tissue,
                                       speckle_key(seed))
        self._T_preop_world = inv_T(twin.config.T_world_preop)

    @property
    def label_names(self) -> dict[int, str]:
        """Label value -> name (vessels by their patient names)."""
        names = {Label.BACKGROUND.value: "background", Label.PARENCHYMA.value: "parenchyma",
                 Label.TUMOUR.value: "tumour"}
        for i, v in enumerate(self.twin.patient.vessels):
            names[Label.VESSEL + i] = v.name
        return names

    def T_world_us(self) -> np.ndarray:
        """(4, 4) us -> world for the current head pose."""
        return self.twin.T_world_head() @ self.T_head_us

    def slice(self, T_world_us: np.ndarray | None = None) -> LabelSlice:
        """Exact labels of the current state, for the probe's plane or any `T_world_us`."""
        T = self.T_world_us() if T_world_us is None else np.asarray(T_world_us, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError("T_world_us must be a finite (4, 4) transform")
        twin, vol = self.twin, self.twin.volume
        nodes = twin.liver_nodes_world()
        tum = [(v, m.faces) for v, m in zip(twin.tumours_world(), twin.tumours_intraop,
                                            strict=True)]
        ves = [(v, vessel.mesh.faces) for v, vessel in zip(twin.vessels_world(),
                                                            twin.patient.vessels, strict=True)]
        return slice_labels(inv_T(T), self.geometry.scale, self.geometry.shape, nodes,
                            vol.nodes, vol.tets, vol.boundary_faces, tum, ves, self.stride)

    def _preop_full(self, sl: LabelSlice, T_world_us: np.ndarray) -> np.ndarray:
        """(h, w, 3) float32 preop point per pixel: exact on the sub-grid, bilinear between."""
        h, w = self.geometry.shape
        p = sl.preop
        if self.stride == 1:
            return p
        hole = ~np.isfinite(p[..., 0])
        if hole.any():
            # Sub-grid samples just outside the liver: the rigid preop map is enough
            # for the speckle of the full-resolution pixels next to them.
            j, i = np.nonzero(hole)
            s = self.geometry.scale * self.stride
            X_us = np.column_stack([i * s[0], j * s[1], np.zeros(len(i))])
            p = p.copy()
            p[j, i] = apply_T(self._T_preop_world @ T_world_us, X_us)
        # Sub-grid pixel k is full pixel stride * k: map with an explicit affine warp.
        M = np.array([[1.0 / self.stride, 0, 0], [0, 1.0 / self.stride, 0]])
        return cv2.warpAffine(p, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)

    def frame(self) -> UltrasoundFrame:
        """The ultrasound frame of the twin's current state."""
        g = self.geometry
        T_world_us = self.T_world_us()
        sl = self.slice(T_world_us)
        cols = element_coupling(sl.liver_mask, g)
        frac = coupled_fraction(cols)
        bmode = self._bmode.render(sl.labels, self._preop_full(sl, T_world_us), cols)
        return UltrasoundFrame(
            labels=sl.labels, bmode=bmode, tumour_mask=sl.tumour_mask,
            tumour_ids=sl.tumour_ids, tumour_contours=sl.tumour_contours,
            contour_tumour=sl.contour_tumour, coupled=bool(frac >= g.min_coupled_fraction),
            coupled_fraction=frac, coupled_elements=cols, T_head_us=self.T_head_us.copy(),
            T_world_us=T_world_us, scale=g.scale, time=self.twin.time,
        )


def render_ultrasound(twin: Twin, geometry: UltrasoundGeometry | None = None,
                      seed: int | np.random.Generator = 0, **kwargs) -> UltrasoundFrame:
    """One frame from a fresh `UltrasoundProbe` (for many frames, keep a probe: its set-up
    embeds the tumours and vessels, ~0.1 s)."""
    return UltrasoundProbe(twin, geometry, seed=seed, **kwargs).frame()
