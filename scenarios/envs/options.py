"""Options of the lustwin gymnasium environments (one frozen struct, enums for modes)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from twin.camera import CameraIntrinsics
from twin.config import DeformationPreset
from twin.ultrasound import UltrasoundGeometry


class ActionMode(Enum):
    """How an action in [-1, 1]^6 drives the probe's six joint targets.

    Order: pivot x, pivot y, insertion, roll, lever l1, lever l2 (as `ProbeCommand`).
    """

    # Rates, as a person moves the handle: target += action * max_rates * dt.
    RATE = "rate"
    # Absolute targets for scripted controllers: -1 and 1 are the joint's limits.
    TARGET_POSE = "target_pose"


class GTMode(Enum):
    """What `info["gt"]` holds."""

    # The whole DESIGN.md record, with the laparoscope masks and depth (a second render pass).
    FULL = "full"
    # Every field except `mask_head`, `mask_shaft` and `depth`: skips the mask and depth pass.
    NO_LAPAROSCOPE_IMAGES = "no_laparoscope_images"


def _default_intrinsics() -> CameraIntrinsics:
    # 1/15 of the 1920x1080 laparoscope: 128x72, small enough for learning from pixels.
    return CameraIntrinsics.laparoscope(scale=1 / 15)


@dataclass(frozen=True, slots=True)
class EnvOptions:
    """Everything an env is built from; pass it whole or override fields as keyword
    arguments of `gymnasium.make` (strings are accepted for the enums).

    Attributes:
        intrinsics: laparoscope intrinsics; the RGB observation has this size.
        us_geometry: the simulated ultrasound image (GT labels have its size).
        us_obs_shape: (h, w) of the B-mode observation (area-downsampled).
        observe_laparoscope, observe_ultrasound, observe_joints, observe_force: which
            sensors the observation holds (RGB, B-mode, 6 joint encoders, probe force N).
        obs_gt: also put fixed-size GT arrays in the observation under "gt" (for
            privileged learning); off by default, the GT lives in `info["gt"]`.
        gt: what `info["gt"]` holds.
        action_mode: rates or absolute target poses.
        frame_skip: physics steps per env step (20 ms each by default).
        max_rates: joint rates at action 1 in RATE mode: rad/s, rad/s, m/s, rad/s, rad/s, rad/s.
        force_soft: contact force above which rewards are penalised, N.
        force_limit: contact force that ends the episode (terminated), N.
        force_penalty: reward per newton above `force_soft`, per step.
        limit_penalty: reward given once when `force_limit` is exceeded.
        start_aim_jitter: half-width of the uniform jitter of the probe's start aim point, m.
        start_gap: (min, max) retraction of the start insertion from first contact, m.
        laparoscope_jitter: half-widths of the laparoscope's pivot (rad), insertion (m)
            and roll (rad) jitter at reset.
        target_tumour: index of the task's tumour; None: the one nearest the right
            lobe's front (the one `scenarios.policies.ContactSweep` scans).
        breathing_accel: cranio-caudal peak acceleration of the breathing stand-in, m/s^2;
            None: the task's default (Track: 4, others: 0).
        breathing_period: breathing period, s (jittered by +-10 % at reset).
        sweep_radius: radius of the liver-surface region that Sweep must cover, m.
        sweep_goal: covered fraction of the region that ends a Sweep (terminated).
        deformation: start-up deformation preset of the scene.
        twin_seed: texture seed of the scene (fixed per env instance).
        us_seed: speckle seed of the ultrasound (fixed per env instance).
        patient_seed: None for the shipped default patient, else the seed of a
            generated one (`twin.anatomy.generator.generate_patient`).
        laparoscope_actions: append four laparoscope actions (pivot x, pivot y,
            insertion, roll through its trocar) to the probe's six: rates in RATE mode,
            absolute targets within `laparoscope_limits` in TARGET_POSE mode.
        laparoscope_max_rates: laparoscope rates at action 1: rad/s, rad/s, m/s, rad/s.
        laparoscope_limits: (lo, hi) of the laparoscope's pivots (rad), insertion (m)
            and roll (rad).
        rgb_noise_std: standard deviation of the zero-mean Gaussian noise added to the
            laparoscope observation, grey levels (then rounded and clipped to 0-255).
        us_noise_std: the same for the B-mode observation (after downsampling).
        joint_noise_std: standard deviations of the joint readings' noise, in the joints'
            units (rad, rad, m, rad, rad, rad; the order of `max_rates`).
        force_noise_std: standard deviation of the force reading's noise, N.
            Sensor noise touches the observation only: rewards, terminations and
            `info` use the true values. Noise is drawn from `np_random` (so a seeded
            reset repeats it) and only for a non-zero standard deviation.
    """

    intrinsics: CameraIntrinsics = field(default_factory=_default_intrinsics)
    us_geometry: UltrasoundGeometry = field(default_factory=UltrasoundGeometry)
    us_obs_shape: tuple[int, int] = (96, 64)
    observe_laparoscope: bool = True
    observe_ultrasound: bool = True
    observe_joints: bool = True
    observe_force: bool = True
    obs_gt: bool = False
    gt: GTMode = GTMode.FULL
    action_mode: ActionMode = ActionMode.RATE
    frame_skip: int = 2
    max_rates: tuple[float, float, float, float, float, float] = (0.25, 0.25, 0.03, 1.0, 1.0, 1.0)
    force_soft: float = 2.0
    force_limit: float = 4.0
    force_penalty: float = 1.0
    limit_penalty: float = 10.0
    start_aim_jitter: float = 0.01
    start_gap: tuple[float, float] = (0.008, 0.02)
    laparoscope_jitter: tuple[float, float, float] = (0.03, 0.01, 0.05)
    target_tumour: int | None = None
    breathing_accel: float | None = None
    breathing_period: float = 4.0
    sweep_radius: float = 0.03
    sweep_goal: float = 0.9
    deformation: DeformationPreset = DeformationPreset.NONE
    twin_seed: int = 0
    us_seed: int = 0
    patient_seed: int | None = None
    laparoscope_actions: bool = False
    laparoscope_max_rates: tuple[float, float, float, float] = (0.1, 0.1, 0.02, 0.5)
    laparoscope_limits: tuple[tuple[float, float], ...] = (
        (-0.3, 0.3), (-0.3, 0.3), (0.06, 0.16), (-0.6, 0.6))
    rgb_noise_std: float = 0.0
    us_noise_std: float = 0.0
    joint_noise_std: tuple[float, float, float, float, float, float] = (0.0,) * 6
    force_noise_std: float = 0.0

    def __post_init__(self) -> None:
        # Enum fields accept their string values (gymnasium.make kwargs, CLI, scenario files).
        for name, enum in (("gt", GTMode), ("action_mode", ActionMode),
                           ("deformation", DeformationPreset)):
            value = getattr(self, name)
            if not isinstance(value, enum):
                try:
                    object.__setattr__(self, name, enum(value))
                except ValueError:
                    raise ValueError(f"{name}={value!r}: one of "
                                     f"{[m.value for m in enum]}") from None
        if not (isinstance(self.frame_skip, int) and self.frame_skip >= 1):
            raise ValueError(f"frame_skip must be an integer >= 1, got {self.frame_skip}")
        h, w = self.us_obs_shape
        if not (h >= 2 and w >= 2):
            raise ValueError(f"us_obs_shape (h, w) must be >= 2 pixels each, got {(h, w)}")
        rates = np.asarray(self.max_rates, dtype=float)
        if rates.shape != (6,) or not np.all(rates > 0):
            raise ValueError(f"max_rates: six positive rates, got {self.max_rates}")
        if not 0 <= self.force_soft <= self.force_limit:
            raise ValueError("need 0 <= force_soft <= force_limit (N)")
        lo, hi = self.start_gap
        if not 0 <= lo <= hi:
            raise ValueError(f"start_gap (min, max) in m, 0 <= min <= max; got {self.start_gap}")
        if self.breathing_accel is not None and self.breathing_accel < 0:
            raise ValueError("breathing_accel must be >= 0 m/s^2")
        if not self.breathing_period > 0:
            raise ValueError("breathing_period must be > 0 s")
        lim = np.asarray(self.laparoscope_limits, dtype=float)
        if lim.shape != (4, 2) or not np.all(lim[:, 0] < lim[:, 1]):
            raise ValueError("laparoscope_limits: four (lo, hi) pairs with lo < hi")
        lrates = np.asarray(self.laparoscope_max_rates, dtype=float)
        if lrates.shape != (4,) or not np.all(lrates > 0):
            raise ValueError("laparoscope_max_rates: four positive rates")
        if self.patient_seed is not None and not (isinstance(self.patient_seed, int)
                                                  and self.patient_seed >= 0):
            raise ValueError(f"patient_seed: None or an integer >= 0, got {self.patient_seed}")
        for name in ("rgb_noise_std", "us_noise_std", "force_noise_std"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        jn = np.asarray(self.joint_noise_std, dtype=float)
        if jn.shape != (6,) or not np.all(jn >= 0):
            raise ValueError(f"joint_noise_std: six standard deviations >= 0 (rad, rad, m, "
                             f"rad, rad, rad), got {self.joint_noise_std}")
        if not 0 < self.sweep_goal <= 1 or not self.sweep_radius > 0:
            raise ValueError("sweep_goal in (0, 1], sweep_radius > 0 m")
