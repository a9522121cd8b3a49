"""Configuration of a twin scene: options structs with documented defaults."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from twin.camera import CameraIntrinsics


class DeformationPreset(Enum):
    """Start-up deformation that makes the intraoperative liver differ from the preop model."""

    NONE = "none"
    # Insufflation lifts the abdominal wall and the liver sags posteriorly and caudally,
    # the left lobe (free, thin) more than the right: a smooth body-force field.
    PNEUMOPERITONEUM = "pneumoperitoneum"


@dataclass(frozen=True, slots=True)
class LiverMaterial:
    """Linear-elastic liver parenchyma (MuJoCo flex elasticity, 3D).

    Defaults: in-vivo human liver measures E ~ 2-10 kPa by elastography; linear tets
    with Poisson ratio near 0.5 lock, so we take 0.45 and E = 6 kPa, inside the
    measured range. Damping is MuJoCo's stiffness-proportional (Rayleigh) coefficient
    in seconds, enough to kill elastic ringing within a few tenths of a second.
    Density: 1,060 kg/m^3 (liver tissue).
    """

    young: float = 6000.0
    poisson: float = 0.45
    damping: float = 0.005
    density: float = 1060.0
    friction: float = 0.2

    def __post_init__(self) -> None:
        if not self.young > 0:
            raise ValueError(f"young must be > 0 Pa, got {self.young}")
        if not 0.0 <= self.poisson < 0.5:
            raise ValueError(f"poisson must be in [0, 0.5), got {self.poisson}")
        if self.damping < 0 or self.density <= 0 or self.friction < 0:
            raise ValueError("damping and friction must be >= 0, density > 0")


@dataclass(frozen=True, slots=True)
class ProbeGeometry:
    """LUS probe: a shaft through a trocar and an articulated spherocylinder head.

    Attributes:
        radius: head (and shaft) radius, m (thesis 4.5.1: 5 mm).
        head_length: distance from the articulation to the tip centre, m; with the
            hemispherical cap the head is `head_length + radius` long (35 mm).
        shaft_length: shaft length from the trocar side to the articulation, m.
        transducer_length: linear transducer length along the head, m.
    """

    radius: float = 0.005
    head_length: float = 0.030
    shaft_length: float = 0.32
    transducer_length: float = 0.028

    def __post_init__(self) -> None:
        if not (0 < self.radius < 0.02 and 0 < self.head_length < 0.1 and self.shaft_length > 0):
            raise ValueError(f"implausible probe geometry: {self}")
        if self.transducer_length > self.head_length:
            raise ValueError(
                f"transducer ({self.transducer_length} m) is longer than the head "
                f"({self.head_length} m)"
            )


@dataclass(frozen=True, slots=True)
class Trocar:
    """A port in the abdominal wall: its position and the direction it points into.

    Tools move through it with two pivot angles (about the port's x and y axes),
    an insertion along its z axis and a roll about the tool axis.
    """

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)


@dataclass(frozen=True, slots=True)
class SceneConfig:
    """Everything that defines a compiled twin scene.

    World frame: the patient lies supine; +x is the patient's right, +y caudal,
    +z up (anterior). The preop frame maps into it by `T_world_preop`.
    """

    material: LiverMaterial = field(default_factory=LiverMaterial)
    probe: ProbeGeometry = field(default_factory=ProbeGeometry)
    intrinsics: CameraIntrinsics = field(default_factory=CameraIntrinsics.laparoscope)
    deformation: DeformationPreset = DeformationPreset.NONE
    deformation_strength: float = 1.0
    timestep: float = 0.02
    solver_iterations: int = 30
    liver_centre_world: tuple[float, float, float] = (0.0, 0.0, 0.10)
    laparoscope_trocar: Trocar = Trocar(position=(0.0, 0.17, 0.30), target=(0.02, 0.0, 0.12))
    probe_trocar: Trocar = Trocar(position=(0.17, 0.10, 0.28), target=(0.0, 0.0, 0.14))
    fov_mask_radius: float | None = None
    # Tumour evolution (thesis 5.4.2, patient P4): intraoperative / preop tumour size about
    # each tumour's centroid, one factor for all tumours or one per tumour.
    tumour_scale: float | tuple[float, ...] = 1.0
    tet_nodes: int = 1600
    max_speed: float = 5.0

    def __post_init__(self) -> None:
        if not 1e-4 <= self.timestep <= 0.05:
            raise ValueError(f"timestep must be in [1e-4, 0.05] s, got {self.timestep}")
        if self.solver_iterations < 1:
            raise ValueError("solver_iterations must be >= 1")
        if self.fov_mask_radius is not None and not 0 < self.fov_mask_radius <= 1.5:
            raise ValueError("fov_mask_radius is a fraction of the half diagonal in (0, 1.5]")
        scales = np.atleast_1d(np.asarray(self.tumour_scale, dtype=float))
        if scales.ndim != 1 or not np.all(np.isfinite(scales)) or np.any(scales <= 0):
            raise ValueError(f"tumour_scale must be > 0 (one or one per tumour), "
                             f"got {self.tumour_scale}")
        if self.deformation_strength < 0:
            raise ValueError("deformation_strength must be >= 0")
        if not isinstance(self.deformation, DeformationPreset):
            raise TypeError(
                f"deformation must be a DeformationPreset, one of "
                f"{[p.value for p in DeformationPreset]}"
            )

    @property
    def T_world_preop(self) -> np.ndarray:
        """(4, 4) preop -> world: preop +y (anterior) is world +z, preop +z (cranial) is -y."""
        T = np.eye(4)
        T[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
        T[:3, 3] = self.liver_centre_world
        return T
