"""The patient: liver, tumours, vessels and landmarks in the ``preop`` frame.

Frame (``preop``, right-handed, metres): origin near the liver's centroid, +x to
the patient's right (towards the big right lobe), +y anterior (towards the
abdominal wall and laparoscope), +z cranial.

A patient is stored as one ``.npz`` of plain arrays, readable with
``allow_pickle=False``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np

from twin.anatomy.surface import SurfaceMesh

FORMAT_VERSION = 1


def _narrow(a: np.ndarray) -> np.ndarray:
    """The smallest of float32/int32 that holds ``a`` exactly, else ``a``."""
    if a.dtype == np.float64:
        b = a.astype(np.float32)
        return b if np.array_equal(b.astype(np.float64), a) else a
    if a.dtype == np.int64 and (a.size == 0 or np.abs(a).max() < 2**31):
        return a.astype(np.int32)
    return a


def quantise(a: np.ndarray) -> np.ndarray:
    """Round to float32 precision (sub-micrometre at liver scale), kept as float64.

    Generated geometry is quantised so it saves to small float32 files and
    loads back bit-identical.
    """
    return np.asarray(a, dtype=np.float64).astype(np.float32).astype(np.float64)


class PatientError(ValueError):
    """A patient (or patient file) that the twin cannot use; the message says why and what to do."""


@dataclass(frozen=True, slots=True)
class Vessel:
    """A vessel as a tube.

    Attributes:
        name: e.g. ``"vena_cava"``, ``"portal_1"``, ``"hepatic_2"``.
        centerline: (K, 3) points along the axis, metres, ``preop`` frame.
        radius: (K,) radius at each centerline point, metres.
        mesh: the closed tube surface.
    """

    name: str
    centerline: np.ndarray
    radius: np.ndarray
    mesh: SurfaceMesh

    def __post_init__(self) -> None:
        c = np.ascontiguousarray(self.centerline, dtype=np.float64)
        r = np.ascontiguousarray(self.radius, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != 3 or len(c) < 2:
            raise ValueError(f"vessel {self.name!r}: centerline must be (K>=2, 3), got {c.shape}")
        if r.shape != (len(c),):
            raise ValueError(f"vessel {self.name!r}: radius must be ({len(c)},), got {r.shape}")
        c.flags.writeable = False
        r.flags.writeable = False
        object.__setattr__(self, "centerline", c)
        object.__setattr__(self, "radius", r)


@dataclass(frozen=True, slots=True)
class Patient:
    """A preoperative patient model.

    Attributes:
        name: a label.
        liver: closed, outward-oriented liver surface.
        tumours: tumour surfaces, each fully inside the liver.
        vessels: the vena cava and portal/hepatic branches.
        landmarks: polylines on the liver surface, (K, 3) each; the generator
            gives ``"falciform"`` (falciform ligament) and ``"ridge"`` (the lower,
            anterior-inferior edge), as in thesis 5.3.1.
    """

    name: str
    liver: SurfaceMesh
    tumours: tuple[SurfaceMesh, ...] = ()
    vessels: tuple[Vessel, ...] = ()
    landmarks: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tumours", tuple(self.tumours))
        object.__setattr__(self, "vessels", tuple(self.vessels))
        marks = {}
        for key, line in self.landmarks.items():
            a = np.ascontiguousarray(line, dtype=np.float64)
            if a.ndim != 2 or a.shape[1] != 3 or len(a) < 2:
                raise ValueError(f"landmark {key!r} must have shape (K>=2, 3), got {a.shape}")
            a.flags.writeable = False
            marks[str(key)] = a
        object.__setattr__(self, "landmarks", marks)

    def vessel(self, name: str) -> Vessel:
        """The vessel called ``name``; KeyError if there is none."""
        for v in self.vessels:
            if v.name == name:
                return v
        raise KeyError(f"no vessel {name!r}; have {[v.name for v in self.vessels]}")

    def _arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {
            "format_version": np.array(FORMAT_VERSION),
            "name": np.array(self.name),
            "liver_vertices": self.liver.vertices,
            "liver_faces": self.liver.faces,
            "n_tumours": np.array(len(self.tumours)),
            "n_vessels": np.array(len(self.vessels)),
            "landmark_names": np.array(sorted(self.landmarks), dtype=str),
        }
        for i, t in enumerate(self.tumours):
            out[f"tumour_{i}_vertices"] = t.vertices
            out[f"tumour_{i}_faces"] = t.faces
        for i, v in enumerate(self.vessels):
            out[f"vessel_{i}_name"] = np.array(v.name)
            out[f"vessel_{i}_centerline"] = v.centerline
            out[f"vessel_{i}_radius"] = v.radius
            out[f"vessel_{i}_vertices"] = v.mesh.vertices
            out[f"vessel_{i}_faces"] = v.mesh.faces
        for key in sorted(self.landmarks):
            out[f"landmark_{key}"] = self.landmarks[key]
        return out

    def save(self, path: str | PathLike[str]) -> None:
        """Write the patient to one compressed ``.npz`` of plain arrays (no pickle).

        Arrays are narrowed (float64 to float32, int64 to int32) only where that
        is lossless, so :meth:`load` gives back identical arrays.
        """
        arrays = {k: _narrow(a) for k, a in self._arrays().items()}
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as fh:
            np.savez_compressed(fh, **arrays)

    @classmethod
    def load(cls, path: str | PathLike[str]) -> Patient:
        """Read a patient written by :meth:`save`.

        Raises:
            PatientError: if the file is missing, not a patient file, or of a newer format.
        """
        path = Path(path)
        try:
            data = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise PatientError(f"{path}: cannot read a patient .npz ({err})") from err
        with data:
            try:
                version = int(data["format_version"])
                if version > FORMAT_VERSION:
                    raise PatientError(
                        f"{path}: patient format {version} is newer than this lustwin "
                        f"({FORMAT_VERSION}); upgrade lustwin"
                    )

                def f64(key: str) -> np.ndarray:
                    return data[key].astype(np.float64)

                liver = SurfaceMesh(f64("liver_vertices"), data["liver_faces"].astype(np.int64))
                tumours = tuple(
                    SurfaceMesh(
                        f64(f"tumour_{i}_vertices"), data[f"tumour_{i}_faces"].astype(np.int64)
                    )
                    for i in range(int(data["n_tumours"]))
                )
                vessels = tuple(
                    Vessel(
                        str(data[f"vessel_{i}_name"]),
                        f64(f"vessel_{i}_centerline"),
                        f64(f"vessel_{i}_radius"),
                        SurfaceMesh(
                            f64(f"vessel_{i}_vertices"), data[f"vessel_{i}_faces"].astype(np.int64)
                        ),
                    )
                    for i in range(int(data["n_vessels"]))
                )
                landmarks = {str(k): f64(f"landmark_{k}") for k in data["landmark_names"]}
                name = str(data["name"])
            except KeyError as err:
                raise PatientError(f"{path}: not a lustwin patient file (missing {err})") from err
        return cls(name, liver, tumours, vessels, landmarks)

    def content_hash(self) -> str:
        """sha256 hex digest of every geometry array (as saved), in a fixed order."""
        h = hashlib.sha256()
        for key, a in sorted(self._arrays().items()):
            if key == "name":
                continue
            h.update(key.encode())
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()
