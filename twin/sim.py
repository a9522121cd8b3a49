"""The twin: a compiled MuJoCo scene of the liver, the LUS probe and the laparoscope.

`Twin` owns physics and ground truth, exposed through small named accessors
(dm_control style). It knows nothing of tasks, rewards or estimators.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass

import mujoco
import numpy as np

from twin.anatomy import (
    Patient,
    SurfaceMesh,
    default_patient,
    embed,
    pinned_nodes,
    tetrahedralize,
)
from twin.camera import make_canvas
from twin.config import DeformationPreset, SceneConfig, Trocar
from twin.mjcf import PROBE_JOINTS, PROBE_RANGES, build_mjcf, trocar_frame
from twin.textures import cavity_texture, liver_texture
from twin.transforms import (
    apply_T,
    inv_T,
    make_T,
    mat_to_quat,
    quat_to_mat,
    rot_x,
    rot_y,
    rot_z,
)

log = logging.getLogger(__name__)

# MuJoCo's discrete integrator reports its under-converged qacc_smooth solve for flex
# stiffness (then a "singular inertia") on the first step of every scene. The constraint
# solve that follows absorbs it (static equilibria agree across solver budgets; see
# docs/physics.md), so the twin logs it instead of printing it to every user.
_BENIGN_WARNINGS = (
    "Flex stiffness is too ill-conditioned for the effective-metric",
    "Inertia matrix is too close to singular, or the effective-metric solve",
)


def _mujoco_warning(msg: str) -> None:
    if msg.startswith(_BENIGN_WARNINGS):
        log.info("MuJoCo: %s", msg)
    else:
        print(f"WARNING: {msg}", file=sys.stderr)


mujoco.set_mju_user_warning(_mujoco_warning)


class SimulationUnstable(RuntimeError):
    """The physics diverged; the message names the cause and the parameter to change."""


@dataclass(frozen=True, slots=True)
class ProbeCommand:
    """Probe joint targets: trocar pivots (rad), insertion (m), roll (rad), levers (rad)."""

    pivot_x: float = 0.0
    pivot_y: float = 0.0
    insertion: float = 0.15
    roll: float = 0.0
    lever_l1: float = 0.0
    lever_l2: float = 0.0

    def as_array(self) -> np.ndarray:
        return np.array(
            [self.pivot_x, self.pivot_y, self.insertion, self.roll, self.lever_l1, self.lever_l2]
        )


@dataclass(frozen=True, slots=True)
class LaparoscopeCommand:
    """Laparoscope pose through its trocar: pivots (rad), insertion (m), roll (rad)."""

    pivot_x: float = 0.0
    pivot_y: float = 0.0
    insertion: float = 0.11
    roll: float = 0.0


def trocar_tool_pose(trocar: Trocar, pivot_x: float, pivot_y: float, insertion: float,
                     roll: float) -> np.ndarray:
    """(4, 4) T_world_tool of a tool through `trocar` (tool +z along its axis, inwards)."""
    pos, quat = trocar_frame(trocar)
    R = quat_to_mat(quat) @ rot_x(pivot_x) @ rot_y(pivot_y)
    return make_T(R @ rot_z(roll), pos + R @ np.array([0.0, 0.0, insertion]))


def trocar_pivots_towards(trocar: Trocar, point_world: np.ndarray) -> tuple[float, float]:
    """Pivot angles (pivot_x, pivot_y) that aim a tool through `trocar` at a world point.

    Inverse of `trocar_tool_pose` for the axis direction: the tool's +z is
    Rx(a) Ry(b) e_z = (sin b, -sin a cos b, cos a cos b) in the trocar frame.
    """
    pos, quat = trocar_frame(trocar)
    d = quat_to_mat(quat).T @ (np.asarray(point_world, float) - pos)
    d /= np.linalg.norm(d)
    return float(np.arctan2(-d[1], d[2])), float(np.arcsin(np.clip(d[0], -1.0, 1.0)))


class Twin:
    """The simulated surgical scene.

    Args:
        patient: the preoperative patient; the shipped default patient if None.
        config: scene configuration.
        seed: seeds the procedural textures (the same seed gives the same frames).
    """

    def __init__(self, patient: Patient | None = None, config: SceneConfig | None = None,
                 seed: int = 0) -> None:
        self.config = cfg = config or SceneConfig()
        self.patient = patient or default_patient()
        self.canvas = make_canvas(cfg.intrinsics)
        T_wp = cfg.T_world_preop
        vol = tetrahedralize(self.patient.liver, target_nodes=cfg.tet_nodes)
        self.volume = vol
        self.pinned = np.asarray(pinned_nodes(vol, self.patient), dtype=np.int64)
        nodes_world = apply_T(T_wp, vol.nodes)
        self._surface_embedding = embed(self.patient.liver.vertices, vol)
        self.tumours_intraop = _evolved_tumours(self.patient, cfg.tumour_scale)
        self._tumour_embeddings = [embed(t.vertices, vol) for t in self.tumours_intraop]
        self._vessel_embeddings = [embed(v.mesh.vertices, vol) for v in self.patient.vessels]
        tet_vol = _tet_volumes(vol.nodes, vol.tets)
        liver_mass = float(tet_vol.sum() * cfg.material.density)
        # Planar texture coordinates seen from the front (preop x, z), in ~10 cm tiles.
        texcoord = np.column_stack([vol.nodes[:, 0] / 0.1 + 0.5, vol.nodes[:, 2] / 0.1 + 0.5])
        xml = build_mjcf(cfg, nodes_world, vol.tets, self.pinned, texcoord, self.canvas,
                         liver_mass)
        rng = np.random.default_rng(seed)
        assets = {"liver.png": liver_texture(rng), "cavity.png": cavity_texture(rng)}
        self.model = mujoco.MjModel.from_xml_string(xml, assets=assets)
        self.data = mujoco.MjData(self.model)
        self._index_model()
        # The preop shape is the liver at rest under gravity, carried by the organs and
        # ligaments around it: the twin keeps that support as gravity compensation of the
        # flex vertices, so the liver deforms only by what the scene does to it.
        self.model.body_gravcomp[self._vert_body[self._free_vert]] = 1.0
        self._T_world_cam = np.eye(4)
        self.set_laparoscope(LaparoscopeCommand())
        self.set_probe(ProbeCommand(), teleport=True)
        self._preset_force = self._deformation_field()
        self._external = np.zeros(3)
        self._applied_force = self._preset_force
        self._settle()
        self._initial_state = self._get_state()
        self._initial_nodes = self.liver_nodes_world()
        self._initial_surface = self.liver_surface_world()

    # ------------------------------------------------------------------ set-up
    def _index_model(self) -> None:
        m = self.model
        self._probe_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in PROBE_JOINTS])
        self._probe_dof = np.array([m.jnt_dofadr[m.joint(j).id] for j in PROBE_JOINTS])
        self._probe_act = np.array([m.actuator(j).id for j in PROBE_JOINTS])
        self._head_body = m.body("probe_head").id
        self._shaft_body = m.body("probe_shaft").id
        self.head_geom = m.geom("probe_head").id
        self.shaft_geom = m.geom("probe_shaft").id
        self._lap_mocap = m.body_mocapid[m.body("laparoscope").id]
        self.camera_id = m.camera("laparoscope").id
        self._flex = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, "liver")
        vb = m.flex_vertbodyid[m.flex_vertadr[self._flex]:][: m.flex_vertnum[self._flex]]
        free = vb > 0
        dof = np.full((len(vb), 3), -1, dtype=np.int64)
        dof[free] = m.body_dofadr[vb[free], None] + np.arange(3)
        self._vert_dof = dof
        self._vert_body = vb
        self._free_vert = free
        self._flex_dofs = dof[free].ravel()

    def _deformation_field(self) -> np.ndarray:
        """(nv,) generalised forces of the start-up deformation preset (zero for NONE).

        PNEUMOPERITONEUM: the table is tilted head-up (reverse Trendelenburg, 20 deg) and
        the insufflated abdomen no longer presses on the liver's anterior face; the
        support beneath carries the normal part of the weight but not the caudal part
        (g sin 20 deg = 3.4 m/s^2), and the lobes sag posteriorly (1 m/s^2). Both act
        as a uniform body force against the pinned attachment.
        """
        cfg = self.config
        qfrc = np.zeros(self.model.nv)
        if cfg.deformation is DeformationPreset.NONE or cfg.deformation_strength == 0:
            return qfrc
        accel = cfg.deformation_strength * np.array([0.0, 9.81 * np.sin(np.radians(20.0)), -1.0])
        node_mass = self.model.body_mass[self._vert_body[self._free_vert]]
        qfrc[self._flex_dofs] = (node_mass[:, None] * accel).ravel()
        return qfrc

    def set_external_acceleration(self, a_world: np.ndarray) -> None:
        """Apply a uniform acceleration (3,) m/s^2 (world) to the liver, on top of the preset.

        It acts on every free flex vertex as the force m_i * a, from the next `step` on,
        against the pinned attachment (the liver deforms; it does not fly off): a
        breathing motion, for example. `reset()` sets it back to zero.
        """
        a = np.asarray(a_world, dtype=float)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise ValueError(f"a_world must be a finite (3,) acceleration, got {a_world}")
        force = self._preset_force.copy()
        node_mass = self.model.body_mass[self._vert_body[self._free_vert]]
        force[self._flex_dofs] += (node_mass[:, None] * a).ravel()
        self._applied_force = force
        self._external = a.copy()

    def external_acceleration(self) -> np.ndarray:
        """(3,) the uniform acceleration now applied to the liver, m/s^2 (world)."""
        return self._external.copy()

    def _settle(self, max_seconds: float = 6.0, speed: float = 5e-4) -> None:
        """Step until the liver is at rest (every vertex slower than `speed`, m/s)."""
        dt = self.config.timestep
        for _ in range(int(np.ceil(max_seconds / (10 * dt)))):
            self.step(10)
            if np.abs(self.data.qvel[self._flex_dofs]).max(initial=0.0) < speed:
                break
        self.data.qvel[self._flex_dofs] = 0.0
        self.data.time = 0.0

    def _get_state(self) -> np.ndarray:
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, state, spec)
        return state

    def reset(self) -> None:
        """Return to the settled start-up state (deformation applied, probe at rest)."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        mujoco.mj_setState(self.model, self.data, self._initial_state, spec)
        self._applied_force = self._preset_force
        self._external = np.zeros(3)
        for w in self.data.warning:
            w.number = 0
        mujoco.mj_forward(self.model, self.data)

    # ---------------------------------------------------------------- commands
    def set_probe(self, cmd: ProbeCommand, teleport: bool = False) -> None:
        """Set the probe's joint targets; `teleport` also puts the joints there at rest."""
        q = cmd.as_array()
        lo = np.array([PROBE_RANGES[j][0] for j in PROBE_JOINTS])
        hi = np.array([PROBE_RANGES[j][1] for j in PROBE_JOINTS])
        if np.any(q < lo) or np.any(q > hi):
            bad = [f"{j}={v:.4g} not in [{a}, {b}]"
                   for j, v, a, b in zip(PROBE_JOINTS, q, lo, hi, strict=True) if not a <= v <= b]
            raise ValueError(f"probe command out of range: {', '.join(bad)}")
        self.data.ctrl[self._probe_act] = q
        if teleport:
            self.data.qpos[self._probe_qpos] = q
            self.data.qvel[self._probe_dof] = 0.0
            mujoco.mj_forward(self.model, self.data)

    def set_laparoscope(self, cmd: LaparoscopeCommand) -> None:
        """Place the laparoscope through its trocar (kinematic: it does not touch tissue)."""
        T = trocar_tool_pose(self.config.laparoscope_trocar, cmd.pivot_x, cmd.pivot_y,
                             cmd.insertion, cmd.roll)
        self.set_laparoscope_pose(T)

    def set_laparoscope_pose(self, T_world_cam: np.ndarray) -> None:
        """Place the laparoscope's optical frame (OpenCV convention) at `T_world_cam`."""
        T = np.asarray(T_world_cam, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError("T_world_cam must be a finite (4, 4) transform")
        self._T_world_cam = T.copy()
        self.data.mocap_pos[self._lap_mocap] = T[:3, 3]
        self.data.mocap_quat[self._lap_mocap] = mat_to_quat(T[:3, :3])
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def step(self, n: int = 1) -> None:
        """Advance the physics by `n` timesteps, checking for divergence after each."""
        m, d = self.model, self.data
        for _ in range(n):
            d.qfrc_applied[:] = self._applied_force
            mujoco.mj_step(m, d)
            self._check_stable()
        # mj_step leaves body, camera and flex-vertex positions at the start of its last
        # step while qpos is at its end; recompute them so that every GT accessor and the
        # renderer describe one state (about 1 ms).
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        mujoco.mj_flex(m, d)

    def _check_stable(self) -> None:
        d, cfg = self.data, self.config
        W = mujoco.mjtWarning
        bad = sum(d.warning[w].number
                  for w in (W.mjWARN_BADQACC, W.mjWARN_BADQVEL, W.mjWARN_BADQPOS))
        if bad or not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            raise SimulationUnstable(
                f"non-finite accelerations at t={d.time:.3f} s: the liver flex diverged. "
                f"Reduce SceneConfig.timestep (now {cfg.timestep} s) or raise "
                f"LiverMaterial.damping (now {cfg.material.damping})."
            )
        vmax = float(np.abs(d.qvel[self._flex_dofs]).max(initial=0.0))
        if vmax > cfg.max_speed:
            raise SimulationUnstable(
                f"liver vertex speed {vmax:.3g} m/s exceeds SceneConfig.max_speed "
                f"({cfg.max_speed} m/s) at t={d.time:.3f} s: the flex is unstable. "
                f"Reduce SceneConfig.timestep (now {cfg.timestep} s), lower "
                f"LiverMaterial.young (now {cfg.material.young} Pa) or slow the probe."
            )

    # ------------------------------------------------------------- GT accessors
    @property
    def time(self) -> float:
        return float(self.data.time)

    def T_world_cam(self) -> np.ndarray:
        """(4, 4) laparoscope optical frame (OpenCV convention) in world."""
        return self._T_world_cam.copy()

    def _body_pose(self, body: int) -> np.ndarray:
        return make_T(self.data.xmat[body].reshape(3, 3), self.data.xpos[body])

    def T_world_head(self) -> np.ndarray:
        """(4, 4) probe head: origin at the tip-hemisphere centre, +z towards the tip."""
        return self._body_pose(self._head_body)

    def T_world_shaft(self) -> np.ndarray:
        """(4, 4) probe shaft: origin at the articulation, +z along the shaft, distally."""
        return self._body_pose(self._shaft_body)

    def T_cam_head(self) -> np.ndarray:
        return inv_T(self._T_world_cam) @ self.T_world_head()

    def T_cam_shaft(self) -> np.ndarray:
        return inv_T(self._T_world_cam) @ self.T_world_shaft()

    def probe_joints(self) -> np.ndarray:
        """(6,) probe joint positions in the order of `ProbeCommand`."""
        return self.data.qpos[self._probe_qpos].copy()

    def levers(self) -> np.ndarray:
        """(2,) articulation angles of levers l1 (up-down) and l2 (left-right), rad."""
        return self.data.qpos[self._probe_qpos[4:]].copy()

    def contact(self) -> tuple[bool, float, np.ndarray]:
        """Probe-liver contact: (in contact, |total force| N, (3,) force on the liver, world)."""
        m, d = self.model, self.data
        n = d.ncon
        if n == 0:
            return False, 0.0, np.zeros(3)
        geom = d.contact.geom[:n]
        flex = d.contact.flex[:n]
        probe = np.isin(geom, (self.head_geom, self.shaft_geom)).any(axis=1)
        liver = (flex == self._flex).any(axis=1)
        idx = np.nonzero(probe & liver)[0]
        total = np.zeros(3)
        f6 = np.zeros(6)
        for i in idx:
            mujoco.mj_contactForce(m, d, int(i), f6)
            frame = d.contact.frame[i].reshape(3, 3)
            f = frame.T @ f6[:3]
            # The contact normal points from the first to the second object; report the
            # force the probe exerts on the liver.
            total += f if geom[i, 0] in (self.head_geom, self.shaft_geom) else -f
        return bool(len(idx)), float(np.linalg.norm(total)), total

    def liver_nodes_world(self) -> np.ndarray:
        """(N, 3) deformed tet nodes of the liver in world."""
        f = self._flex
        a = self.model.flex_vertadr[f]
        return self.data.flexvert_xpos[a : a + self.model.flex_vertnum[f]].copy()

    def liver_surface_world(self) -> np.ndarray:
        """(V, 3) deformed preop liver-surface vertices in world (same order as the preop)."""
        return self._surface_embedding.apply(self.liver_nodes_world(), self.volume.tets)

    def tumours_world(self) -> list[np.ndarray]:
        """Deformed intraoperative tumour vertices in world, one (M, 3) array per tumour
        (faces: `tumours_intraop[i].faces`; they differ from the preop tumours when
        `SceneConfig.tumour_scale` != 1)."""
        nodes = self.liver_nodes_world()
        return [e.apply(nodes, self.volume.tets) for e in self._tumour_embeddings]

    def vessels_world(self) -> list[np.ndarray]:
        """Deformed vessel surface vertices in world, one array per vessel."""
        nodes = self.liver_nodes_world()
        return [e.apply(nodes, self.volume.tets) for e in self._vessel_embeddings]


def _evolved_tumours(patient: Patient, tumour_scale: float | tuple[float, ...]
                     ) -> tuple[SurfaceMesh, ...]:
    """The intraoperative tumours (preop frame): each scaled about its centroid."""
    n = len(patient.tumours)
    given = np.atleast_1d(np.asarray(tumour_scale, dtype=float))
    if len(given) not in (1, n):
        raise ValueError(f"tumour_scale: one factor or {n} (one per tumour), got {tumour_scale}")
    out = []
    for m, s in zip(patient.tumours, np.broadcast_to(given, (n,)), strict=True):
        c = m.centroid()
        out.append(m if s == 1.0 else SurfaceMesh(c + s * (m.vertices - c), m.faces))
    return tuple(out)


def _tet_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    a, b, c, d = (nodes[tets[:, i]] for i in range(4))
    return np.abs(np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)) / 6.0
