"""Virtual laparoscopic ultrasound: exact label slices of the deformed liver and B-mode.

See docs/ultrasound.md for the frames, the label design and the B-mode model.
"""

from twin.ultrasound.bmode import BModeSynthesizer, TissueModel, TumourEchogenicity
from twin.ultrasound.coupling import coupled_fraction, element_coupling
from twin.ultrasound.geometry import R_HEAD_US, UltrasoundGeometry
from twin.ultrasound.labels import Label, LabelSlice, slice_labels
from twin.ultrasound.probe import UltrasoundFrame, UltrasoundProbe, render_ultrasound

__all__ = [
    "R_HEAD_US",
    "BModeSynthesizer",
    "Label",
    "LabelSlice",
    "TissueModel",
    "TumourEchogenicity",
    "UltrasoundFrame",
    "UltrasoundGeometry",
    "UltrasoundProbe",
    "coupled_fraction",
    "element_coupling",
    "render_ultrasound",
    "slice_labels",
]
