"""MJCF of the twin scene: deformable liver flex, articulated LUS probe, laparoscope.

Names here are the interface between the MJCF and `twin.sim`; nothing outside
`twin` relies on them.
"""

from __future__ import annotations

import numpy as np

from twin.camera import RenderCanvas
from twin.config import SceneConfig, Trocar
from twin.transforms import look_at, mat_to_quat

PROBE_JOINTS = (
    "probe_pivot_x",
    "probe_pivot_y",
    "probe_insertion",
    "probe_roll",
    "probe_lever_l1",
    "probe_lever_l2",
)
# Collision bits: the liver (flex, contype=conaffinity=1) touches the probe (2/1) and
# the floor (4/1); the probe touches neither the floor nor itself.
# Position-servo gains (discrete integration keeps them stable at 20 ms): stiff enough
# that pressing 2 N on the liver deflects the head by well under a millimetre.
_PROBE_GAINS = {
    "probe_pivot_x": (800.0, 40.0),
    "probe_pivot_y": (800.0, 40.0),
    "probe_insertion": (8000.0, 200.0),
    "probe_roll": (40.0, 2.0),
    "probe_lever_l1": (40.0, 1.0),
    "probe_lever_l2": (40.0, 1.0),
}
PROBE_RANGES = {
    "probe_pivot_x": (-0.8, 0.8),
    "probe_pivot_y": (-0.8, 0.8),
    "probe_insertion": (0.0, 0.32),
    "probe_roll": (-np.pi, np.pi),
    "probe_lever_l1": (-1.1, 1.1),
    "probe_lever_l2": (-0.8, 0.8),
}
GEOM_GROUP_LIVER, GEOM_GROUP_HEAD, GEOM_GROUP_SHAFT, GEOM_GROUP_BACKGROUND = 0, 1, 2, 3


def _vec(a) -> str:
    return " ".join(f"{x:.9g}" for x in np.ravel(a))


def trocar_frame(trocar: Trocar) -> tuple[np.ndarray, np.ndarray]:
    """World position and wxyz quaternion of a trocar frame (+z points inwards)."""
    R = look_at(np.array(trocar.position), np.array(trocar.target), np.array(trocar.up))
    return np.array(trocar.position, float), mat_to_quat(R)


def build_mjcf(
    cfg: SceneConfig,
    nodes_world: np.ndarray,
    tets: np.ndarray,
    pinned: np.ndarray,
    texcoord: np.ndarray,
    canvas: RenderCanvas,
    liver_mass: float,
) -> str:
    """MJCF text of the scene.

    Args:
        cfg: scene configuration.
        nodes_world: (N, 3) tet nodes of the liver in world, metres.
        tets: (T, 4) positively oriented tetrahedra.
        pinned: (P,) indices of the nodes held fixed (posterior attachment, vena cava).
        texcoord: (N, 2) texture coordinates of the nodes.
        canvas: the pinhole canvas the laparoscope renders.
        liver_mass: total liver mass, kg.
    """
    intr, probe, mat = cfg.intrinsics, cfg.probe, cfg.material
    p_pos, p_quat = trocar_frame(cfg.probe_trocar)
    # MuJoCo's principal-point offset is measured from the image centre, in pixel units,
    # with the sign convention checked by tests/twin/test_camera_model.py.
    ppx = canvas.width / 2 - 0.5 - canvas.cx
    ppy = canvas.height / 2 - 0.5 - canvas.cy
    pixel = 1e-5  # sensor pixel pitch; only the ratio focal/pitch matters
    r, hl, sl = probe.radius, probe.head_length, probe.shaft_length
    # The liver rests on the posterior abdominal wall; the floor supports it from below.
    floor_z = float(nodes_world[:, 2].min()) - 0.001
    actuators = "\n".join(
        f'    <position name="{j}" joint="{j}" kp="{kp}" kv="{kv}" '
        f'ctrlrange="{PROBE_RANGES[j][0]} {PROBE_RANGES[j][1]}"/>'
        for j, (kp, kv) in _PROBE_GAINS.items()
    )
    ranges = {j: f'range="{lo} {hi}"' for j, (lo, hi) in PROBE_RANGES.items()}
    return f"""<mujoco model="lustwin">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep}" integrator="discrete" solver="CG"
          iterations="{cfg.solver_iterations}" gravity="0 0 -9.81">
    <!-- A diverged state must reach twin.sim's check, not be silently reset. -->
    <flag autoreset="disable"/>
  </option>
  <statistic extent="1" center="0 0 0.1"/>
  <visual>
    <global offwidth="{canvas.width}" offheight="{canvas.height}"/>
    <quality shadowsize="2048" offsamples="4" numslices="64" numstacks="32"/>
    <map znear="0.002" zfar="3"/>
    <headlight ambient="0.08 0.07 0.07" diffuse="0.25 0.25 0.25" specular="0.1 0.1 0.1"/>
  </visual>
  <asset>
    <texture name="liver_tex" type="2d" file="liver.png"/>
    <material name="liver_mat" texture="liver_tex" texrepeat="1 1" specular="0.6"
              shininess="0.7" reflectance="0"/>
    <texture name="cavity_tex" type="2d" file="cavity.png"/>
    <material name="cavity_mat" texture="cavity_tex" texrepeat="3 3" specular="0.3"
              shininess="0.4"/>
    <material name="probe_mat" rgba="0.12 0.12 0.13 1" specular="0.8" shininess="0.9"/>
    <material name="head_mat" rgba="0.5 0.52 0.55 1" specular="0.5" shininess="0.6"/>
  </asset>
  <worldbody>
    <geom name="cavity_floor" type="plane" size="0.5 0.5 0.01" pos="0 0 {floor_z}"
          material="cavity_mat" contype="4" conaffinity="1" group="{GEOM_GROUP_BACKGROUND}"
          solref="0.02 1" friction="0.5"/>
    <geom name="bowel_1" type="ellipsoid" size="0.06 0.045 0.03" pos="0.06 0.15 0.06"
          material="cavity_mat" contype="0" conaffinity="0" group="{GEOM_GROUP_BACKGROUND}"/>
    <geom name="bowel_2" type="ellipsoid" size="0.05 0.05 0.03" pos="-0.08 0.16 0.055"
          material="cavity_mat" contype="0" conaffinity="0" group="{GEOM_GROUP_BACKGROUND}"/>
    <body name="laparoscope" mocap="true">
      <camera name="laparoscope" quat="0 1 0 0" resolution="{canvas.width} {canvas.height}"
              focalpixel="{intr.fx} {intr.fy}" principalpixel="{ppx} {ppy}"
              sensorsize="{canvas.width * pixel} {canvas.height * pixel}"/>
      <light name="laparoscope_light" mode="fixed" pos="0 0 0" dir="0 0 1" directional="false"
             cutoff="70" exponent="2" attenuation="1 2 6" diffuse="1 0.97 0.92"
             specular="0.6 0.6 0.6" castshadow="false"/>
    </body>
    <body name="probe_trocar" pos="{_vec(p_pos)}" quat="{_vec(p_quat)}" gravcomp="1">
      <joint name="probe_pivot_x" type="hinge" axis="1 0 0" {ranges["probe_pivot_x"]}
             armature="0.01"/>
      <joint name="probe_pivot_y" type="hinge" axis="0 1 0" {ranges["probe_pivot_y"]}
             armature="0.01"/>
      <inertial pos="0 0 0" mass="0.01" diaginertia="1e-5 1e-5 1e-5"/>
      <body name="probe_shaft" gravcomp="1">
        <joint name="probe_insertion" type="slide" axis="0 0 1" {ranges["probe_insertion"]}
               armature="0.05"/>
        <joint name="probe_roll" type="hinge" axis="0 0 1" {ranges["probe_roll"]}
               armature="0.001"/>
        <geom name="probe_shaft" type="capsule" fromto="0 0 {-sl} 0 0 {-1.2 * r}" size="{r}"
              material="probe_mat" mass="0.15" group="{GEOM_GROUP_SHAFT}" condim="3"
              contype="2" conaffinity="1"
              friction="{mat.friction}"/>
        <body name="probe_l1" gravcomp="1">
          <joint name="probe_lever_l1" type="hinge" axis="0 1 0" {ranges["probe_lever_l1"]}
                 armature="0.0005"/>
          <inertial pos="0 0 0" mass="0.005" diaginertia="1e-7 1e-7 1e-7"/>
          <body name="probe_l2" gravcomp="1">
            <joint name="probe_lever_l2" type="hinge" axis="1 0 0" {ranges["probe_lever_l2"]}
                   armature="0.0005"/>
            <inertial pos="0 0 0" mass="0.005" diaginertia="1e-7 1e-7 1e-7"/>
            <body name="probe_head" pos="0 0 {hl}" gravcomp="1">
              <geom name="probe_head" type="capsule" fromto="0 0 {-hl} 0 0 0" size="{r}"
                    material="head_mat" mass="0.03" group="{GEOM_GROUP_HEAD}" condim="3"
                    contype="2" conaffinity="1"
                    friction="{mat.friction}"/>
              <site name="probe_tip" pos="0 0 0" size="0.001"/>
            </body>
          </body>
        </body>
      </body>
    </body>
    <flexcomp name="liver" type="direct" dim="3" radius="0.0005" mass="{liver_mass}"
              material="liver_mat" group="{GEOM_GROUP_LIVER}"
              point="{_vec(nodes_world)}" element="{_vec(tets)}" texcoord="{_vec(texcoord)}">
      <contact condim="3" selfcollide="none" friction="{mat.friction}"
               solref="0.01 1" solimp="0.95 0.99 0.001"/>
      <edge equality="false"/>
      <elasticity young="{mat.young}" poisson="{mat.poisson}" damping="{mat.damping}"/>
      <pin id="{_vec(pinned)}"/>
    </flexcomp>
  </worldbody>
  <actuator>
{actuators}
  </actuator>
</mujoco>
"""
