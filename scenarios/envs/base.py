"""The common gymnasium env of lustwin: the probe through its trocar over the twin's liver.

The env senses what a real set-up senses (laparoscope RGB, ultrasound B-mode, joint
encoders, the probe's force sensor) and keeps the exact GT in `info["gt"]` (DESIGN.md
field names). A task subclass owns the reward and the termination (`_task_reset`,
`_task_step`); the twin is compiled once per env and `reset()` returns it to its
settled start state, then randomises the probe start and the laparoscope with
`self.np_random`.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from scenarios.envs.options import ActionMode, EnvOptions, GTMode
from scenarios.sensors import noisy_image
from twin.config import SceneConfig
from twin.gt import ground_truth, ultrasound_ground_truth
from twin.mjcf import PROBE_JOINTS, PROBE_RANGES
from twin.render import LaparoscopeFrame, LaparoscopeRenderer
from twin.sim import (
    LaparoscopeCommand,
    ProbeCommand,
    SimulationUnstable,
    Twin,
    trocar_pivots_towards,
    trocar_tool_pose,
)
from twin.ultrasound import UltrasoundProbe
from twin.ultrasound.probe import UltrasoundFrame

# Lever l1 bends the head up to lie along the anterior surface (as ContactSweep does).
_START_LEVER_L1 = -0.5
# Stands in for the mask/depth images that GTMode.NO_LAPAROSCOPE_IMAGES leaves out;
# its fields are dropped from the record.
_NO_IMAGES = LaparoscopeFrame(np.zeros((0, 0, 3), np.uint8), np.zeros((0, 0), bool),
                              np.zeros((0, 0), bool), np.zeros((0, 0), np.float32))
_IMAGE_FIELDS = ("mask_head", "mask_shaft", "depth")
# Full scale of the probe's force sensor, N (readings saturate there); well above any
# force a surgeon presses a LUS probe with (about 1 N) and the default force_limit.
FORCE_RANGE = 20.0


def default_target_tumour(twin: Twin) -> int:
    """Index of the tumour nearest the right lobe's front (preop x, z = 25 mm, 0)."""
    c = np.array([t.vertices.mean(axis=0)[[0, 2]] for t in twin.patient.tumours])
    return int(np.argmin(np.linalg.norm(c - np.array([0.025, 0.0]), axis=1)))


def surface_vertex_above(twin: Twin, point_preop: np.ndarray) -> int:
    """Index of the most anterior preop liver-surface vertex within 10 mm (preop x, z)
    of `point_preop` (the surface a probe meets coming from the front)."""
    v = twin.patient.liver.vertices
    d = np.hypot(v[:, 0] - point_preop[0], v[:, 2] - point_preop[2])
    near = np.nonzero(d < 0.01)[0]
    if len(near) == 0:
        near = np.array([int(np.argmin(d))])
    return int(near[np.argmax(v[near, 1])])


class LusEnv(gym.Env):
    """Laparoscopic ultrasound over the twin's liver; subclasses are the tasks.

    Args:
        render_mode: None or "rgb_array" (laparoscope RGB beside the B-mode image).
        options: the env's options; keyword `overrides` replace single fields.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}
    # Breathing acceleration (m/s^2) of this task when `EnvOptions.breathing_accel` is None.
    default_breathing_accel = 0.0

    def __init__(self, render_mode: str | None = None, options: EnvOptions | None = None,
                 **overrides: Any) -> None:
        opts = options or EnvOptions()
        if overrides:
            opts = dataclasses.replace(opts, **overrides)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: None or 'rgb_array'")
        self.options = opts
        self.render_mode = render_mode
        scene = SceneConfig(intrinsics=opts.intrinsics, deformation=opts.deformation)
        patient = None
        if opts.patient_seed is not None:
            from twin.anatomy.generator import generate_patient

            patient = generate_patient(opts.patient_seed)
        self.twin = Twin(patient=patient, config=scene, seed=opts.twin_seed)
        self.us_probe = UltrasoundProbe(self.twin, opts.us_geometry, seed=opts.us_seed)
        self.dt = opts.frame_skip * scene.timestep
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.dt)}
        self._lo = np.array([PROBE_RANGES[j][0] for j in PROBE_JOINTS])
        self._hi = np.array([PROBE_RANGES[j][1] for j in PROBE_JOINTS])
        self._rates = np.asarray(opts.max_rates, dtype=float)
        n = len(self.twin.patient.tumours)
        self.target_tumour = (default_target_tumour(self.twin) if opts.target_tumour is None
                              else int(opts.target_tumour))
        if not 0 <= self.target_tumour < n:
            raise ValueError(f"target_tumour {opts.target_tumour}: the patient has {n} tumours")
        self.breathing_accel = (self.default_breathing_accel if opts.breathing_accel is None
                                else float(opts.breathing_accel))
        self._lap_lo, self._lap_hi = np.asarray(opts.laparoscope_limits, dtype=float).T
        self._lap_rates = np.asarray(opts.laparoscope_max_rates, dtype=float)
        self._lap = np.array(dataclasses.astuple(LaparoscopeCommand()), dtype=float)
        n_act = 10 if opts.laparoscope_actions else 6
        self.action_space = spaces.Box(-1.0, 1.0, (n_act,), np.float32)
        self.observation_space = self._observation_space()
        # The renderer's GL context is made on first use, in the process that steps the
        # env: AsyncVectorEnv builds a dummy env in the parent before it forks.
        self._renderer: LaparoscopeRenderer | None = None
        self._target = ProbeCommand().as_array()
        self._breath = (0.0, opts.breathing_period)
        self._last_obs: dict[str, np.ndarray] | None = None
        self._last_rgb: np.ndarray | None = None
        self._last_us: UltrasoundFrame | None = None
        self._aim_vertex = surface_vertex_above(
            self.twin, self.twin.tumours_intraop[self.target_tumour].centroid())
        self._contact_insertion = self._first_contact_insertion(self._nominal_command(0.0))
        self._task_init()

    # ----------------------------------------------------------------- spaces
    def _observation_space(self) -> spaces.Dict:
        o, intr = self.options, self.options.intrinsics
        h, w = o.us_obs_shape
        obs: dict[str, spaces.Space] = {}
        if o.observe_laparoscope:
            obs["laparoscope"] = spaces.Box(0, 255, (intr.height, intr.width, 3), np.uint8)
        if o.observe_ultrasound:
            # A trailing channel axis, so image policies (e.g. stable-baselines3) take it.
            obs["ultrasound"] = spaces.Box(0, 255, (h, w, 1), np.uint8)
        if o.observe_joints:
            obs["joints"] = spaces.Box(self._lo.astype(np.float32), self._hi.astype(np.float32),
                                       dtype=np.float32)
        if o.observe_force:
            obs["force"] = spaces.Box(0.0, FORCE_RANGE, (1,), np.float32)
        if o.obs_gt:
            # Rotation entries are in [-1, 1]; translations within a metre of the camera.
            pose = spaces.Box(-1.0, 1.0, (4, 4), np.float32)
            gt = {"T_cam_head": pose, "T_cam_shaft": pose,
                  "levers": spaces.Box(self._lo[4:].astype(np.float32),
                                       self._hi[4:].astype(np.float32), dtype=np.float32),
                  "contact_force": spaces.Box(0.0, FORCE_RANGE, (1,), np.float32),
                  "us_labels": spaces.Box(0, 255, (h, w), np.uint8)}
            if o.observe_laparoscope:
                gt["mask_head"] = spaces.Box(0, 1, (intr.height, intr.width), np.uint8)
            obs["gt"] = spaces.Dict(gt)
        if not obs:
            raise ValueError("the observation is empty: enable at least one sensor or obs_gt")
        return spaces.Dict(obs)

    # --------------------------------------------------------------- helpers
    @property
    def probe_target(self) -> np.ndarray:
        """(6,) the probe's current joint targets (`ProbeCommand` order)."""
        return self._target.copy()

    def normalise_pose(self, cmd: ProbeCommand) -> np.ndarray:
        """(6,) float32 TARGET_POSE action for the joint targets of `cmd`."""
        a = 2.0 * (cmd.as_array() - self._lo) / (self._hi - self._lo) - 1.0
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def normalise_laparoscope(self, cmd: LaparoscopeCommand) -> np.ndarray:
        """(4,) float32 TARGET_POSE laparoscope action (the last four of ten) for `cmd`."""
        q = np.array(dataclasses.astuple(cmd), dtype=float)
        a = 2.0 * (q - self._lap_lo) / (self._lap_hi - self._lap_lo) - 1.0
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    @property
    def laparoscope_target(self) -> LaparoscopeCommand:
        """The laparoscope's current pose through its trocar."""
        return LaparoscopeCommand(*(float(q) for q in self._lap))

    def aim_point_world(self) -> np.ndarray:
        """(3,) the liver-surface point above the target tumour, world, current state."""
        return self.twin.liver_surface_world()[self._aim_vertex]

    def _nominal_command(self, insertion: float, aim: np.ndarray | None = None,
                         lever_l1: float = _START_LEVER_L1) -> ProbeCommand:
        trocar = self.twin.config.probe_trocar
        aim = self.aim_point_world() if aim is None else aim
        pivot_x, pivot_y = trocar_pivots_towards(trocar, aim)
        # Roll the transducer (+x of the tool) towards the patient's back (world -z).
        R = trocar_tool_pose(trocar, pivot_x, pivot_y, insertion, 0.0)[:3, :3]
        roll = float(np.arctan2(-R[2, 1], -R[2, 0]))
        return ProbeCommand(pivot_x, pivot_y, insertion, roll, lever_l1, 0.0)

    def _first_contact_insertion(self, cmd: ProbeCommand) -> float:
        """Smallest insertion (1 mm) at which `cmd`'s pose touches the settled liver."""
        twin = self.twin

        def touches(ins: float) -> bool:
            twin.set_probe(dataclasses.replace(cmd, insertion=float(ins)), teleport=True)
            return twin.contact()[0]

        lo, hi = PROBE_RANGES["probe_insertion"]
        # 5 mm steps: shallow enough that the first touching step is still a contact.
        steps = np.arange(0.10, hi, 0.005)
        hit = next((float(s) for s in steps if touches(s)), None)
        twin.reset()
        if hit is None:
            raise RuntimeError("the probe cannot reach the liver from its trocar")
        a, b = hit - 0.005, hit
        while b - a > 1e-3:
            m = 0.5 * (a + b)
            a, b = (a, m) if touches(m) else (m, b)
        twin.reset()
        return b

    def _get_renderer(self) -> LaparoscopeRenderer:
        if self._renderer is None:
            self._renderer = LaparoscopeRenderer(self.twin)
        return self._renderer

    # ------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        rng, o, twin = self.np_random, self.options, self.twin
        twin.reset()
        jp, ji, jr = o.laparoscope_jitter
        lap = LaparoscopeCommand(
            pivot_x=float(rng.uniform(-jp, jp)), pivot_y=float(rng.uniform(-jp, jp)),
            insertion=LaparoscopeCommand().insertion + float(rng.uniform(-ji, ji)),
            roll=float(rng.uniform(-jr, jr)))
        self._lap = np.clip(np.array(dataclasses.astuple(lap), dtype=float), self._lap_lo,
                            self._lap_hi)
        twin.set_laparoscope(self.laparoscope_target)
        aim = self.aim_point_world()
        aim[:2] += rng.uniform(-o.start_aim_jitter, o.start_aim_jitter, 2)
        gap = float(rng.uniform(*o.start_gap))
        l1 = _START_LEVER_L1 + float(rng.uniform(-0.15, 0.15))
        cmd = self._nominal_command(self._contact_insertion - gap, aim, l1)
        twin.set_probe(cmd, teleport=True)
        # A jittered aim can meet a higher part of the surface: back off until clear.
        for _ in range(4):
            if not twin.contact()[0]:
                break
            cmd = dataclasses.replace(cmd, insertion=cmd.insertion - 0.005)
            twin.set_probe(cmd, teleport=True)
        self._target = cmd.as_array()
        self._breath = (self.breathing_accel * float(rng.uniform(0.9, 1.1)),
                        o.breathing_period * float(rng.uniform(0.9, 1.1)))
        self._task_reset(rng)
        obs, info = self._observe()
        self._task_step(info, first=True)
        return obs, info

    def step(self, action: np.ndarray
             ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self._last_obs is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must be {self.action_space.shape}, got {a.shape}")
        rate = self.options.action_mode is ActionMode.RATE
        a, a_lap = a[:6], a[6:]
        if rate:
            target = self._target + a * self._rates * self.dt
        else:
            target = self._lo + 0.5 * (a + 1.0) * (self._hi - self._lo)
        self._target = np.clip(target, self._lo, self._hi)
        twin = self.twin
        twin.set_probe(ProbeCommand(*(float(q) for q in self._target)))
        if a_lap.size:
            lap = (self._lap + a_lap * self._lap_rates * self.dt if rate else
                   self._lap_lo + 0.5 * (a_lap + 1.0) * (self._lap_hi - self._lap_lo))
            self._lap = np.clip(lap, self._lap_lo, self._lap_hi)
            twin.set_laparoscope(self.laparoscope_target)
        try:
            twin.set_external_acceleration(self._breathing(twin.time))
            twin.step(self.options.frame_skip)
        except SimulationUnstable as e:
            # The state is no longer physical: end the episode (truncated, not a task
            # outcome) with the last valid observation; reset() restores the twin.
            obs = copy.deepcopy(self._last_obs)
            self._last_obs = None
            return obs, 0.0, False, True, {"unstable": True, "unstable_reason": str(e)}
        obs, info = self._observe()
        reward, terminated = self._task_step(info)
        return obs, float(reward), bool(terminated), False, info

    def render(self) -> np.ndarray | None:
        """(H, W + w', 3) uint8: the laparoscope RGB beside the B-mode scaled to height H."""
        if self.render_mode != "rgb_array":
            return None
        if self._last_us is None:
            raise RuntimeError("call reset() before render()")
        rgb = self._last_rgb
        if rgb is None:
            rgb = self._get_renderer().render_rgb()
        bmode = self._last_us.bmode
        h = rgb.shape[0]
        w = max(1, round(bmode.shape[1] * h / bmode.shape[0]))
        us = cv2.resize(bmode, (w, h), interpolation=cv2.INTER_AREA)
        return np.concatenate([rgb, np.repeat(us[..., None], 3, axis=2)], axis=1)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()

    # ----------------------------------------------------------- internals
    def _breathing(self, t: float) -> np.ndarray:
        """(3,) breathing stand-in at time t: a caudal (+y world) pull that starts from
        rest and rises and falls once per period, as the diaphragm pushes the liver."""
        amp, period = self._breath
        return np.array([0.0, amp * 0.5 * (1.0 - np.cos(2 * np.pi * t / period)), 0.0])

    def _observe(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        o, twin = self.options, self.twin
        us = self.us_probe.frame()
        frame = None
        rgb = None
        if o.gt is GTMode.FULL:
            frame = self._get_renderer().render()
            rgb = frame.rgb
        elif o.observe_laparoscope:
            rgb = self._get_renderer().render_rgb()
        gt = ground_truth(twin, frame if frame is not None else _NO_IMAGES)
        if frame is None:
            for k in _IMAGE_FIELDS:
                del gt[k]
        gt |= ultrasound_ground_truth(us)
        gt["us_tumour_ids"] = us.tumour_ids
        gt["external_acceleration"] = twin.external_acceleration()
        h, w = o.us_obs_shape
        obs: dict[str, Any] = {}
        rng = self.np_random
        if o.observe_laparoscope:
            obs["laparoscope"] = noisy_image(rgb, o.rgb_noise_std, rng)
        if o.observe_ultrasound:
            bmode = cv2.resize(us.bmode, (w, h), interpolation=cv2.INTER_AREA)
            obs["ultrasound"] = noisy_image(bmode, o.us_noise_std, rng)[..., None]
        if o.observe_joints:
            joints = twin.probe_joints()
            if any(o.joint_noise_std):
                joints = joints + rng.normal(0.0, o.joint_noise_std)
            # Joint limits are soft constraints: clip the small overshoot into the space.
            obs["joints"] = np.clip(joints, self._lo, self._hi).astype(np.float32)
        force = np.array([min(gt["contact_force"], FORCE_RANGE)], dtype=np.float32)
        if o.observe_force:
            sensed = force
            if o.force_noise_std:
                sensed = np.clip(force + rng.normal(0.0, o.force_noise_std), 0.0, FORCE_RANGE
                                 ).astype(np.float32)
            obs["force"] = sensed
        if o.obs_gt:
            g = {"T_cam_head": np.clip(gt["T_cam_head"], -1, 1).astype(np.float32),
                 "T_cam_shaft": np.clip(gt["T_cam_shaft"], -1, 1).astype(np.float32),
                 "levers": np.clip(gt["levers"], self._lo[4:], self._hi[4:]).astype(np.float32),
                 "contact_force": force,
                 "us_labels": cv2.resize(us.labels, (w, h), interpolation=cv2.INTER_NEAREST)}
            if o.observe_laparoscope:
                mask = frame.mask_head if frame is not None else self._get_renderer(
                ).render_masks_depth()[0]
                g["mask_head"] = mask.astype(np.uint8)
            obs["gt"] = g
        self._last_obs, self._last_rgb, self._last_us = obs, rgb, us
        info = {"gt": gt, "unstable": False, "contact_force": float(gt["contact_force"]),
                "coupled": bool(us.coupled)}
        return obs, info

    def _force_terms(self, force: float) -> tuple[float, bool]:
        """(penalty, exceeded): the shared force part of every task's reward."""
        o = self.options
        if force > o.force_limit:
            return -o.limit_penalty, True
        return -o.force_penalty * max(0.0, force - o.force_soft), False

    # --------------------------------------------------------- task hooks
    def _task_init(self) -> None:
        """Once, after the twin is built (precompute what the task needs)."""

    def _task_reset(self, rng: np.random.Generator) -> None:
        """At each reset, before the first observation."""

    def _task_step(self, info: dict[str, Any], first: bool = False) -> tuple[float, bool]:
        """(reward, terminated) of the state just observed; adds the task's figures to
        `info`. On `first` (reset), only `info` matters."""
        raise NotImplementedError
