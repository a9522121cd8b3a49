"""Patient anatomy: procedural and user-supplied patients, tet meshing and embedding.

Everything is in the ``preop`` frame: right-handed, metres, origin near the
liver's centroid, +x to the patient's right, +y anterior, +z cranial.
"""

from twin.anatomy.defaults import DEFAULT_PATIENT_PATH, DEFAULT_TETS_PATH, default_patient
from twin.anatomy.embedding import Embedding, embed, pinned_nodes
from twin.anatomy.generator import generate_patient
from twin.anatomy.loading import Units, load_patient_files
from twin.anatomy.patient import Patient, PatientError, Vessel
from twin.anatomy.surface import SurfaceMesh, signed_distance
from twin.anatomy.volume import VolumeMesh, tetrahedralize

__all__ = [
    "DEFAULT_PATIENT_PATH",
    "DEFAULT_TETS_PATH",
    "Embedding",
    "Patient",
    "PatientError",
    "SurfaceMesh",
    "Units",
    "Vessel",
    "VolumeMesh",
    "default_patient",
    "embed",
    "generate_patient",
    "load_patient_files",
    "pinned_nodes",
    "signed_distance",
    "tetrahedralize",
]
