"""The shipped default patient (``scenes/patients/default.npz``, seed 0)."""

from __future__ import annotations

import warnings

from twin.anatomy.generator import generate_patient
from twin.anatomy.patient import Patient, PatientError
from twin.anatomy.volume import SHIPPED_DIR, VolumeMesh, cache_key, mesh_liver, save_volume

DEFAULT_SEED = 0
DEFAULT_NAME = "default"
DEFAULT_PATIENT_PATH = SHIPPED_DIR / "default.npz"
DEFAULT_TETS_PATH = SHIPPED_DIR / "default_tets.npz"


def default_patient() -> Patient:
    """The default patient: loaded from ``scenes/patients/default.npz``.

    When the file is missing or unreadable it is regenerated (deterministically,
    seed 0) and written back if the folder is writable.

    Returns:
        The default patient, ``preop`` frame, metres.
    """
    try:
        return Patient.load(DEFAULT_PATIENT_PATH)
    except PatientError:
        pass
    patient = generate_patient(DEFAULT_SEED, name=DEFAULT_NAME)
    try:
        patient.save(DEFAULT_PATIENT_PATH)
    except OSError as err:
        warnings.warn(
            f"could not write {DEFAULT_PATIENT_PATH} ({err}); it will be regenerated on every call",
            stacklevel=2,
        )
    return patient


def write_default_files(target_nodes: int = 1600) -> tuple[Patient, VolumeMesh]:
    """Regenerate ``default.npz`` and mesh ``default_tets.npz`` (maintainers only).

    Run ``python -m twin.anatomy`` after changing the generator or the
    meshing parameters, and commit both files.
    """
    patient = generate_patient(DEFAULT_SEED, name=DEFAULT_NAME)
    patient.save(DEFAULT_PATIENT_PATH)
    patient = Patient.load(DEFAULT_PATIENT_PATH)
    vol = mesh_liver(patient.liver, target_nodes)
    save_volume(vol, DEFAULT_TETS_PATH, cache_key(patient.liver, target_nodes))
    return patient, vol
