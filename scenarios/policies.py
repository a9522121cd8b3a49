"""Scripted probe policies (closed loop on what a real set-up senses)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from twin.mjcf import PROBE_RANGES
from twin.sim import ProbeCommand, Twin, trocar_pivots_towards, trocar_tool_pose
from twin.transforms import apply_T


class SweepRoll(Enum):
    """Where `ContactSweep` rolls the transducer (+x of the head).

    SURFACE: into the liver, along minus the local surface normal of the path (the
        imaging plane then contains that normal and the sweep direction across it, as
        in a real LUS sweep and as MSPDR assumes).
    DOWN: towards world -z (the patient's back), whatever the surface's slope.
    """

    SURFACE = "surface"
    DOWN = "down"


@dataclass(slots=True)
class ContactSweep:
    """Sweep the probe head over the anterior liver surface holding a contact force.

    The head follows a closed path across the anterior surface of the preoperative
    model (known before surgery), around the tumour nearest the right lobe's front:
    the shaft aims through its trocar at the path point plus an offset that an
    integral controller adjusts until the head's midpoint (from the probe tracking,
    here the GT pose) lies over the point, since the bent head does not end where
    the shaft points. Insertion
    is an integral force controller on the measured probe-liver force (a force
    sensor on the probe), so the head stays coupled where the surface has moved
    or curves away. As in LUS scanning, the shaft rolls so that the transducer
    (+x of the head) faces into the surface (`SweepRoll.SURFACE`: along minus the
    local surface normal, smoothed over `normal_radius`, so the imaging plane contains
    the normal) and lever l1 bends the head up to lie along the surface, rocking
    gently; lever l2 stays at rest.

    Attributes:
        force_target: contact force to hold, N.
        period: duration of one loop of the path, s.
        approach_speed: insertion speed while out of contact, m/s.
        gain: insertion speed per newton of force error, m/(N s).
        insertion: the current insertion command, m.
        track_gain: rate at which the aim offset closes the head's horizontal error, 1/s.
        centre_xz: centre of the loop in preop (x, z), m; None: over the tumour nearest
            the right lobe's front.
        radii_xz: half-extents of the loop in preop x and z, m.
        roll: SweepRoll, what the transducer faces.
        normal_radius: radius of the preop surface patch whose area-weighted vertex
            normals are averaged into the path's surface normal, m.
        rock_amplitude: l1 rocking about the bend that lays the head flat (SURFACE), rad.
    """

    twin: Twin
    force_target: float = 0.8
    period: float = 10.0
    approach_speed: float = 0.03
    gain: float = 0.02
    insertion: float = 0.20
    track_gain: float = 2.0
    centre_xz: tuple[float, float] | None = None
    radii_xz: tuple[float, float] = (0.02, 0.012)
    roll: SweepRoll = SweepRoll.SURFACE
    normal_radius: float = 0.015
    rock_amplitude: float = 0.05
    _path: np.ndarray = field(init=False)
    _normals: np.ndarray = field(init=False)
    _offset: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        # A loop on the anterior face in the preop frame (+x right, +y anterior,
        # +z cranial), lifted to the surface's height there; by default around the
        # tumour nearest the right lobe's front (what a surgeon scans for; the
        # preoperative model shows where it is).
        centre = np.array([0.025, 0.0])
        if self.centre_xz is not None:
            centre = np.asarray(self.centre_xz, dtype=float)
        elif self.twin.patient.tumours:
            c = np.array([t.vertices.mean(axis=0)[[0, 2]] for t in self.twin.patient.tumours])
            centre = c[np.argmin(np.linalg.norm(c - centre, axis=1))]
        s = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)
        xz = centre + np.column_stack([self.radii_xz[0] * np.cos(s),
                                       self.radii_xz[1] * np.sin(s)])
        liver = self.twin.patient.liver
        v = liver.vertices
        vn = liver.vertex_normals()
        pts, normals = [], []
        for x, z in xz:
            near = np.hypot(v[:, 0] - x, v[:, 2] - z) < 0.01
            y = v[near, 1].max() if near.any() else v[:, 1].max()
            pts.append([x, y, z])
            # Anterior-facing vertices of the patch around the path point (the posterior
            # face lies within the radius where the liver is thin).
            patch = (np.linalg.norm(v - [x, y, z], axis=1) < self.normal_radius) & (vn[:, 1] > 0)
            n = vn[patch].sum(axis=0) if patch.any() else np.array([0.0, 1.0, 0.0])
            normals.append(n / np.linalg.norm(n))
        T = self.twin.config.T_world_preop
        self._path = apply_T(T, np.array(pts))
        self._normals = np.array(normals) @ np.asarray(T)[:3, :3].T
        self._offset = np.zeros(3)

    def _along_path(self, a: np.ndarray, t: float) -> np.ndarray:
        u = (t / self.period % 1.0) * len(a)
        i = int(u)
        f = u - i
        return (1 - f) * a[i] + f * a[(i + 1) % len(a)]

    def aim_point(self, t: float) -> np.ndarray:
        """(3,) world point the shaft aims at, at time `t`, interpolated along the path."""
        return self._along_path(self._path, t)

    def surface_normal(self, t: float) -> np.ndarray:
        """(3,) unit outward surface normal (world, preop surface) at the path point of `t`."""
        n = self._along_path(self._normals, t)
        return n / np.linalg.norm(n)

    def __call__(self, t: float, force: float, dt: float) -> ProbeCommand:
        """Next command from the time `t` (s), the measured contact force (N) and the
        time since the last command `dt` (s)."""
        if force == 0.0:
            self.insertion += self.approach_speed * dt
        else:
            self.insertion += self.gain * (self.force_target - force) * dt
        lo, hi = PROBE_RANGES["probe_insertion"]
        self.insertion = float(np.clip(self.insertion, lo, hi))
        target = self.aim_point(t)
        T = self.twin.T_world_head()
        mid = T[:3, 3] - 0.5 * self.twin.config.probe.head_length * T[:3, 2]
        err = target - mid
        err[2] = 0.0  # horizontal only: the force controller owns the depth
        self._offset = np.clip(self._offset + self.track_gain * err * dt, -0.05, 0.05)
        trocar = self.twin.config.probe_trocar
        pivot_x, pivot_y = trocar_pivots_towards(trocar, target + self._offset)
        # Roll the tool's +x towards -N (x(roll) = cos(roll) X + sin(roll) Y): the head's
        # +x (the transducer) stays in the tool's x-z plane for any l1, so its y is then
        # perpendicular to N.
        N = self.surface_normal(t) if self.roll is SweepRoll.SURFACE else np.array([0, 0, 1.0])
        R = trocar_tool_pose(trocar, pivot_x, pivot_y, self.insertion, 0.0)[:3, :3]
        roll = float(np.arctan2(-N @ R[:, 1], -N @ R[:, 0]))
        w = 2 * np.pi / self.period
        rock = np.sin(1.7 * w * t)
        if self.roll is SweepRoll.SURFACE:
            # h = sin(l1) X + cos(l1) Z (head in tool frame) lies in the surface, h . N = 0,
            # for l1 = asin(Z . N) once X is along -N: the shaft's elevation, bent back.
            lo, hi = PROBE_RANGES["probe_lever_l1"]
            l1 = float(np.clip(np.arcsin(np.clip(N @ R[:, 2], -1.0, 1.0)), lo, -0.15))
            l1 += self.rock_amplitude * rock
        else:
            l1 = -0.5 + 0.1 * rock
        return ProbeCommand(pivot_x=pivot_x, pivot_y=pivot_y, insertion=self.insertion,
                            roll=roll, lever_l1=l1, lever_l2=0.0)
