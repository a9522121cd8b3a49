"""Acoustic coupling of the transducer: which elements touch tissue.

An element couples when tissue (the deformed liver, i.e. the union of its tets)
starts within `UltrasoundGeometry.coupling_gap` of the transducer face along its
beam. The image rows begin on the face (the head capsule's surface at x = r), so
this reads the first rows of each column of the exact liver mask: a pressed
liver (penetrating the face) and a liver resting within the contact margin both
couple, a liver behind an air gap does not. The element's beam is the only path
sound takes, so the image plane is where contact matters.
"""

from __future__ import annotations

import numpy as np

from twin.ultrasound.geometry import UltrasoundGeometry


def element_coupling(liver_mask: np.ndarray, geometry: UltrasoundGeometry) -> np.ndarray:
    """(w,) bool: elements with tissue within the coupling gap of the face.

    Args:
        liver_mask: (h, w) bool pixels inside the liver.
        geometry: the image geometry (rows are `s_y` apart from the face).
    """
    if liver_mask.shape != geometry.shape:
        raise ValueError(f"liver_mask must be {geometry.shape}, got {liver_mask.shape}")
    rows = int(np.floor(geometry.coupling_gap / geometry.scale[1])) + 1
    return liver_mask[:rows].any(axis=0)


def coupled_fraction(columns: np.ndarray) -> float:
    """Fraction of the aperture in contact (elements are evenly spaced)."""
    return float(np.mean(columns)) if len(columns) else 0.0
