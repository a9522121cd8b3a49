"""Scripted probe policies (closed loop on what a real set-up senses)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from twin.mjcf import PROBE_RANGES
from twin.sim import ProbeCommand, Twin, trocar_pivots_towards, trocar_tool_pose
from twin.transforms import apply_T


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
    (+x of the head) faces the patient's back and lever l1 bends the head up to lie
    along the surface, rocking gently; lever l2 stays at rest.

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
    _path: np.ndarray = field(init=False)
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
        v = self.twin.patient.liver.vertices
        pts = []
        for x, z in xz:
            near = np.hypot(v[:, 0] - x, v[:, 2] - z) < 0.01
            y = v[near, 1].max() if near.any() else v[:, 1].max()
            pts.append([x, y, z])
        self._path = apply_T(self.twin.config.T_world_preop, np.array(pts))
        self._offset = np.zeros(3)

    def aim_point(self, t: float) -> np.ndarray:
        """(3,) world point the shaft aims at, at time `t`, interpolated along the path."""
        u = (t / self.period % 1.0) * len(self._path)
        i = int(u)
        f = u - i
        return (1 - f) * self._path[i] + f * self._path[(i + 1) % len(self._path)]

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
        # Roll the tool's +x towards world -z (x(roll) = cos(roll) X + sin(roll) Y).
        R = trocar_tool_pose(trocar, pivot_x, pivot_y, self.insertion, 0.0)[:3, :3]
        roll = float(np.arctan2(-R[2, 1], -R[2, 0]))
        w = 2 * np.pi / self.period
        return ProbeCommand(pivot_x=pivot_x, pivot_y=pivot_y, insertion=self.insertion,
                            roll=roll, lever_l1=-0.5 + 0.1 * np.sin(1.7 * w * t),
                            lever_l2=0.0)
