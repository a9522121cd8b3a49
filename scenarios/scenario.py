"""Scenario files: TOML data validated into frozen dataclasses (see docs/recording.md).

A scenario says which patient and scene to build, how the probe and the
laparoscope move, what the estimators see (`[sensors]`), which estimators run
(`[estimators]`) and what to record. Files are data: they are parsed with
`tomllib` and checked key by key, never evaluated or unpickled. Every error
names the bad key (`[section] key`) and the values it allows; unknown keys are
refused, so a typo never falls back silently to a default.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

from twin.config import DeformationPreset, SceneConfig
from twin.mjcf import PROBE_RANGES
from twin.sim import LaparoscopeCommand

SHIPPED_DIR = Path(__file__).resolve().parent.parent / "scenes" / "scenarios"
# The physics step of every scenario (SceneConfig's default): frames fall on whole steps.
PHYSICS_TIMESTEP = SceneConfig().timestep


class ScenarioError(ValueError):
    """A scenario file or mapping that does not validate; the message names the key."""


class PolicyKind(Enum):
    """Scripted probe policy."""

    CONTACT_SWEEP = "contact_sweep"  # scenarios.policies.ContactSweep


class LeverMode(Enum):
    """What lever l2 (left-right) does during the sweep."""

    FIXED = "fixed"  # at rest (0 rad): the image plane contains the shaft axis
    MOVED = "moved"  # a sinusoid of `lever_l2_amplitude` and `lever_l2_period`


class LaparoscopeMotion(Enum):
    """How the laparoscope moves through its trocar."""

    STATIC = "static"
    # Both pivots trace a circle of `orbit_amplitude` rad about the set pose, once per
    # `orbit_period` s (a camera assistant's slow drift).
    ORBIT = "orbit"


class Stream(Enum):
    """A recorded data stream (the GT JSON lines are always written)."""

    RGB = "rgb"  # laparoscope RGB, PNG
    MASKS = "masks"  # probe head / shaft masks, one PNG (0 none, 1 head, 2 shaft)
    DEPTH = "depth"  # metric depth, float32 .npz
    ULTRASOUND = "ultrasound"  # B-mode, PNG
    LABELS = "labels"  # exact ultrasound labels and tumour mask, .npz
    GEOMETRY = "geometry"  # deformed liver and tumour vertices in cam, .npz


class MaskSource(Enum):
    """Where the head and shaft masks that the estimators see come from."""

    GT = "gt"  # the renderer's exact masks
    NOISY = "noisy"  # the exact masks with the boundary noise of thesis 3.4.1
    SEGMENTATION = "segmentation"  # an ONNX network on the (noisy) laparoscope RGB


class EstimatorStack(Enum):
    """Which estimation stack runs on each frame."""

    NONE = "none"
    TRACKER = "tracker"  # algorithms.tracking.ProbeTracker with the [estimators] options
    ENTRY_POINT = "entry_point"  # a user's `module:callable` factory (docs/regress.md)


class SixthDof(Enum):
    """Where the tracker takes the sixth DoF from."""

    AUTO = "auto"  # LARLUS when the shaft is usable, else MSPDR (the tracker's default)
    LARLUS = "larlus"  # the shaft only: 5 DoF when it is not usable (use_mspdr off)
    MSPDR = "mspdr"  # the trajectory only: the shaft mask is withheld from the tracker


class FilterKind(Enum):
    """How the tracker filters its 6-DoF poses."""

    UKF = "ukf"  # the quadruplet UKFs (the tracker's default)
    ISAM2 = "isam2"  # the iSAM2 factor graph on MSPDR frames, the UKFs on LARLUS ones
    NONE = "none"  # raw per-frame estimates


class FrameFormat(Enum):
    """How the image streams RGB and B-mode are stored (masks and labels stay lossless)."""

    PNG = "png"  # one lossless PNG per frame
    MP4 = "mp4"  # one H.264 video per stream and episode (lossy, ~20x smaller)


@dataclass(frozen=True, slots=True)
class PatientSpec:
    """Attributes: seed: a `generate_patient` seed, or None for the shipped default."""

    seed: int | None = None


@dataclass(frozen=True, slots=True)
class SceneSpec:
    """Attributes:
    deformation: start-up deformation preset.
    deformation_strength: scale of the preset's body force (1 = as documented).
    tumour_scale: intraoperative / preop tumour size, one factor or one per tumour.
    image_scale: laparoscope image size as a fraction of 1920x1080 (f scales with it).
    show_shaft: render the probe shaft (hide it for head-only sequences).
    """

    deformation: DeformationPreset = DeformationPreset.NONE
    deformation_strength: float = 1.0
    tumour_scale: float | tuple[float, ...] = 1.0
    image_scale: float = 0.5
    show_shaft: bool = True


@dataclass(frozen=True, slots=True)
class ProbeSpec:
    """Attributes:
    policy: the scripted policy.
    force_target: contact force to hold, N.
    period: duration of one loop of the sweep, s.
    centre_xz: loop centre in preop (x, z), m; None: over the tumour nearest the front.
    radii_xz: loop half-extents in preop x and z, m.
    lever_l2: lever l2 fixed at rest or moved.
    lever_l2_amplitude: amplitude of the l2 sinusoid, rad (MOVED only).
    lever_l2_period: period of the l2 sinusoid, s (MOVED only).
    """

    policy: PolicyKind = PolicyKind.CONTACT_SWEEP
    force_target: float = 0.8
    period: float = 10.0
    centre_xz: tuple[float, float] | None = None
    radii_xz: tuple[float, float] = (0.02, 0.012)
    lever_l2: LeverMode = LeverMode.FIXED
    lever_l2_amplitude: float = 0.3
    lever_l2_period: float = 4.0


@dataclass(frozen=True, slots=True)
class LaparoscopeSpec:
    """Attributes: the trocar pose (pivots rad, insertion m, roll rad, as
    `LaparoscopeCommand`) and its motion; `orbit_amplitude` rad, `orbit_period` s."""

    motion: LaparoscopeMotion = LaparoscopeMotion.STATIC
    pivot_x: float = LaparoscopeCommand().pivot_x
    pivot_y: float = LaparoscopeCommand().pivot_y
    insertion: float = LaparoscopeCommand().insertion
    roll: float = LaparoscopeCommand().roll
    orbit_amplitude: float = 0.02
    orbit_period: float = 8.0

    def command(self, t: float) -> LaparoscopeCommand:
        """The laparoscope command at time `t` (s)."""
        dx = dy = 0.0
        if self.motion is LaparoscopeMotion.ORBIT:
            w = 2.0 * math.pi * t / self.orbit_period
            dx, dy = self.orbit_amplitude * math.sin(w), self.orbit_amplitude * math.cos(w)
        return LaparoscopeCommand(self.pivot_x + dx, self.pivot_y + dy, self.insertion,
                                  self.roll)


@dataclass(frozen=True, slots=True)
class RecordSpec:
    """Attributes: duration of an episode (s), laparoscope frame rate (Hz), the streams,
    and how the RGB and B-mode frames are stored."""

    duration: float = 10.0
    frame_rate: float = 25.0
    streams: frozenset[Stream] = frozenset(
        {Stream.RGB, Stream.MASKS, Stream.DEPTH, Stream.ULTRASOUND, Stream.LABELS})
    frames: FrameFormat = FrameFormat.PNG

    @property
    def steps_per_frame(self) -> int:
        """Physics steps between two recorded frames."""
        return round(1.0 / (self.frame_rate * PHYSICS_TIMESTEP))

    @property
    def n_frames(self) -> int:
        """Frames per episode."""
        return max(1, round(self.duration * self.frame_rate))


@dataclass(frozen=True, slots=True)
class RandomiseSpec:
    """Per-episode randomisation, drawn uniformly from each episode's own seed (None:
    not randomised). The values drawn are recorded in the episode and the manifest.

    Attributes:
        force_target: (lo, hi) contact force of the sweep, N.
        period: (lo, hi) duration of one loop of the sweep, s.
        centre_jitter: half-width of a uniform shift of the loop centre in preop x and z, m.
        laparoscope_jitter: half-width of a uniform offset of both laparoscope pivots, rad.
        deformation_strength: (lo, hi) scale of the start-up deformation.
        tumour_scale: (lo, hi) one growth factor for every tumour.
    """

    force_target: tuple[float, float] | None = None
    period: tuple[float, float] | None = None
    centre_jitter: float | None = None
    laparoscope_jitter: float | None = None
    deformation_strength: tuple[float, float] | None = None
    tumour_scale: tuple[float, float] | None = None


@dataclass(frozen=True, slots=True)
class SensorSpec:
    """What the estimators see (the recorded GT is always exact).

    Attributes:
        masks: where the head and shaft masks come from.
        mask_noise_gain: NOISY only: multiplies every sd and the tip mean of the thesis
            3.4.1 noise model (`algorithms.lup.noise.SegmentationNoise`); its pixel figures
            are at 1920x1080 and scale with the image.
        model: SEGMENTATION only: an ONNX model file (its .json beside it), None for the
            shipped network.
        rgb_noise_sigma: sd of Gaussian noise added to every RGB channel, grey levels, before
            segmentation (also in the recorded `rgb` stream: the image as sensed).
        joint_readings: pass the lever readings to the estimator (`update(..., levers=)`).
        lever_noise_deg: sd of Gaussian noise on each lever reading, deg.
    """

    masks: MaskSource = MaskSource.GT
    mask_noise_gain: float = 1.0
    model: str | None = None
    rgb_noise_sigma: float = 0.0
    joint_readings: bool = False
    lever_noise_deg: float = 0.0


@dataclass(frozen=True, slots=True)
class EstimatorSpec:
    """Which estimators run on each frame, and the tracker's settings.

    Attributes:
        stack: none, the tracker, or a user's entry point.
        entry_point: ENTRY_POINT only: "module:callable", imported only when the scenario runs.
        sixth_dof, filter: TRACKER only (see `SixthDof`, `FilterKind`).
        tau: TRACKER only: overlay gate in mm^2 / deg^2; None: `TrackerOptions`' default.
        mspdr_window, mspdr_min_poses: TRACKER only: MSPDR's N and the fewest poses before
            it fits a plane; None: `MspdrOptions`' defaults.
    """

    stack: EstimatorStack = EstimatorStack.NONE
    entry_point: str | None = None
    sixth_dof: SixthDof = SixthDof.AUTO
    filter: FilterKind = FilterKind.UKF
    tau: float | None = None
    mspdr_window: int | None = None
    mspdr_min_poses: int | None = None


@dataclass(frozen=True, slots=True)
class Scenario:
    """A validated scenario.

    Attributes:
        name: identifier (the file stem by default).
        description: one line for people.
        seed: root seed; episode i draws from `SeedSequence(seed, spawn_key=(i,))`.
    """

    name: str
    description: str = ""
    patient: PatientSpec = field(default_factory=PatientSpec)
    scene: SceneSpec = field(default_factory=SceneSpec)
    probe: ProbeSpec = field(default_factory=ProbeSpec)
    laparoscope: LaparoscopeSpec = field(default_factory=LaparoscopeSpec)
    record: RecordSpec = field(default_factory=RecordSpec)
    seed: int = 0
    randomise: RandomiseSpec = field(default_factory=RandomiseSpec)
    sensors: SensorSpec = field(default_factory=SensorSpec)
    estimators: EstimatorSpec = field(default_factory=EstimatorSpec)


# ----------------------------------------------------------------- validation
class _Section:
    """Takes keys out of one TOML table, checking each, and refuses what is left."""

    def __init__(self, data: Any, where: str) -> None:
        if not isinstance(data, Mapping):
            raise ScenarioError(f"{where}: must be a table, got {type(data).__name__}")
        self._data = dict(data)
        self._where = where
        self._allowed: list[str] = []

    def take(self, key: str, default: Any, parse: Callable[[Any], Any], allowed: str) -> Any:
        self._allowed.append(key)
        if key not in self._data:
            return default
        try:
            return parse(self._data.pop(key))
        except (TypeError, ValueError) as err:
            raise ScenarioError(f"{self._where} {key}: must be {allowed}, got "
                                f"{err.args[0] if err.args else ''}") from None

    def enum(self, key: str, default: Enum) -> Any:
        cls = type(default)
        values = [m.value for m in cls]
        return self.take(key, default, lambda v: _enum(cls, v),
                         f"one of {', '.join(repr(v) for v in values)}")

    def number(self, key: str, default: float, lo: float = -math.inf, hi: float = math.inf,
               lo_open: bool = False, unit: str = "") -> float:
        bounds = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        return self.take(key, default, lambda v: _number(v, lo, hi, lo_open),
                         f"a number in {bounds}{' ' + unit if unit else ''}")

    def has(self, key: str) -> bool:
        """Whether the table sets `key` (before it is taken)."""
        return key in self._data

    def error(self, key: str, message: str) -> ScenarioError:
        return ScenarioError(f"{self._where} {key}: {message}")

    def done(self) -> None:
        if self._data:
            key = sorted(self._data)[0]
            raise ScenarioError(f"{self._where} {key}: unknown key; allowed keys: "
                                f"{', '.join(self._allowed)}")


def _enum(cls: type[Enum], v: Any) -> Enum:
    if isinstance(v, cls):
        return v
    try:
        return cls(v)
    except ValueError:
        raise ValueError(repr(v)) from None


def _number(v: Any, lo: float, hi: float, lo_open: bool) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise TypeError(repr(v))
    x = float(v)
    if not math.isfinite(x) or x > hi or x < lo or (lo_open and x == lo):
        raise ValueError(repr(v))
    return x


def _integer(v: Any, lo: int = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ValueError(repr(v))
    return int(v)


def _table(v: Any) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        raise TypeError(repr(v))
    return v


def _boolean(v: Any) -> bool:
    if not isinstance(v, bool):
        raise TypeError(repr(v))
    return v


def _string(v: Any) -> str:
    if not isinstance(v, str):
        raise TypeError(repr(v))
    return v


def _pair(v: Any, lo: float, hi: float, lo_open: bool = False) -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise ValueError(repr(v))
    try:
        return (_number(v[0], lo, hi, lo_open), _number(v[1], lo, hi, lo_open))
    except (TypeError, ValueError):
        raise ValueError(repr(v)) from None


def _interval(v: Any, lo: float, hi: float, lo_open: bool) -> tuple[float, float]:
    a, b = _pair(v, lo, hi, lo_open)
    if a > b:
        raise ValueError(repr(v))
    return (a, b)


def _patient_seed(v: Any) -> int | None:
    if v == "default" or v is None:
        return None
    return _integer(v)


def _tumour_scale(v: Any) -> float | tuple[float, ...]:
    if isinstance(v, list | tuple):
        if not v:
            raise ValueError("[]")
        try:
            return tuple(_number(x, 0.0, 10.0, lo_open=True) for x in v)
        except (TypeError, ValueError):
            raise ValueError(repr(v)) from None
    return _number(v, 0.0, 10.0, lo_open=True)


def _centre(v: Any) -> tuple[float, float] | None:
    if v == "tumour" or v is None:
        return None
    return _pair(v, -0.2, 0.2)


def _streams(v: Any) -> frozenset[Stream]:
    if not isinstance(v, list | tuple) or not v:
        raise ValueError(repr(v))
    out = []
    for s in v:
        try:
            out.append(Stream(s))
        except ValueError:
            raise ValueError(repr(s)) from None
    if len(set(out)) != len(out):
        raise ValueError(f"{v!r} (repeated)")
    return frozenset(out)


def _frame_rate(v: Any) -> float:
    f = _number(v, 0.0, 1.0 / PHYSICS_TIMESTEP, lo_open=True)
    n = 1.0 / (f * PHYSICS_TIMESTEP)
    if abs(n - round(n)) > 1e-6:
        raise ValueError(repr(v))
    return f


def _model_path(v: Any, base: Path | None) -> str | None:
    if v == "shipped" or v is None:
        return None
    if not isinstance(v, str) or not v.endswith(".onnx"):
        raise ValueError(repr(v))
    p = Path(v).expanduser()
    if not p.is_absolute() and base is not None:
        p = base / p
    return str(p)


_ENTRY_POINT = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")


def _entry_point(v: Any) -> str:
    if not isinstance(v, str) or not _ENTRY_POINT.match(v):
        raise ValueError(repr(v))
    return v


def _sensors(data: Any, where: str, base: Path | None) -> SensorSpec:
    se = _Section(data, where)
    masks = se.enum("masks", MaskSource.GT)
    for key, mode in (("mask_noise_gain", MaskSource.NOISY),
                      ("model", MaskSource.SEGMENTATION)):
        if se.has(key) and masks is not mode:
            raise se.error(key, f"only with masks = {mode.value!r}, got masks = "
                                f"{masks.value!r}")
    spec = SensorSpec(
        masks=masks,
        mask_noise_gain=se.number("mask_noise_gain", 1.0, 0.0, 100.0),
        model=se.take("model", None, lambda v: _model_path(v, base),
                      "'shipped' or the path of an .onnx file (its .json beside it)"),
        rgb_noise_sigma=se.number("rgb_noise_sigma", 0.0, 0.0, 100.0, unit="grey levels"),
        joint_readings=se.take("joint_readings", False, _boolean, "true or false"),
        lever_noise_deg=se.number("lever_noise_deg", 0.0, 0.0, 30.0, unit="deg"),
    )
    se.done()
    if spec.lever_noise_deg > 0 and not spec.joint_readings:
        raise se.error("lever_noise_deg", "only with joint_readings = true (no estimator "
                                          "reads the levers otherwise)")
    return spec


# MspdrOptions().window (tests check it), so that scenario.py need not import algorithms.
MSPDR_DEFAULT_WINDOW = 200
_TRACKER_KEYS = ("sixth_dof", "filter", "tau", "mspdr_window", "mspdr_min_poses")


def _estimators(data: Any, where: str) -> EstimatorSpec:
    es = _Section(data, where)
    stack = es.enum("stack", EstimatorStack.NONE)
    for key in _TRACKER_KEYS:
        if es.has(key) and stack is not EstimatorStack.TRACKER:
            raise es.error(key, f"only with stack = 'tracker', got stack = {stack.value!r}")
    if es.has("entry_point") != (stack is EstimatorStack.ENTRY_POINT):
        raise es.error("entry_point", "required with stack = 'entry_point' and only then, "
                                      f"got stack = {stack.value!r}")
    spec = EstimatorSpec(
        stack=stack,
        entry_point=es.take("entry_point", None, _entry_point,
                            "'module:callable' (a factory, docs/regress.md)"),
        sixth_dof=es.enum("sixth_dof", SixthDof.AUTO),
        filter=es.enum("filter", FilterKind.UKF),
        tau=es.take("tau", None, lambda v: _number(v, 0.0, 1e6, lo_open=True),
                    "a number in (0, 1e+06] mm^2 / deg^2"),
        mspdr_window=es.take("mspdr_window", None, lambda v: _integer(v, 3),
                             "an integer >= 3 (poses)"),
        mspdr_min_poses=es.take("mspdr_min_poses", None, lambda v: _integer(v, 3),
                                "an integer >= 3 (poses)"),
    )
    es.done()
    window = spec.mspdr_window if spec.mspdr_window is not None else MSPDR_DEFAULT_WINDOW
    if spec.mspdr_min_poses is not None and spec.mspdr_min_poses > window:
        raise es.error("mspdr_min_poses", f"must be at most mspdr_window ({window}), got "
                                          f"{spec.mspdr_min_poses}")
    return spec


def scenario_from_dict(data: Mapping[str, Any], name: str | None = None,
                       source: str = "scenario", base: Path | None = None) -> Scenario:
    """Validate a scenario mapping (the parsed TOML).

    Args:
        data: the mapping.
        name: the name when `data` has none (a file's stem).
        source: what to call the data in error messages (a file path).
        base: the folder that relative file paths (`[sensors] model`) are relative to
            (the scenario file's); None: the working directory.

    Raises:
        ScenarioError: naming the bad key and the values it allows.
    """
    top = _Section(data, source)
    sname = top.take("name", name, _string, "a string")
    if not sname:
        raise ScenarioError(f"{source} name: a scenario needs a name")
    desc = top.take("description", "", _string, "a string")

    p = _Section(top.take("patient", {}, _table, "a table"), f"{source}: [patient]")
    patient = PatientSpec(p.take("seed", None, _patient_seed, "'default' or an integer >= 0"))
    p.done()

    s = _Section(top.take("scene", {}, _table, "a table"), f"{source}: [scene]")
    scene = SceneSpec(
        deformation=s.enum("deformation", DeformationPreset.NONE),
        deformation_strength=s.number("deformation_strength", 1.0, 0.0, 5.0),
        tumour_scale=s.take("tumour_scale", 1.0, _tumour_scale,
                            "a number in (0, 10] or a list of them (one per tumour)"),
        image_scale=s.number("image_scale", 0.5, 0.0, 1.0, lo_open=True,
                             unit="(fraction of 1920x1080)"),
        show_shaft=s.take("show_shaft", True, _boolean, "true or false"),
    )
    s.done()

    pr = _Section(top.take("probe", {}, _table, "a table"), f"{source}: [probe]")
    l2_hi = PROBE_RANGES["probe_lever_l2"][1]  # the range is symmetric about rest
    probe = ProbeSpec(
        policy=pr.enum("policy", PolicyKind.CONTACT_SWEEP),
        force_target=pr.number("force_target", 0.8, 0.0, 5.0, lo_open=True, unit="N"),
        period=pr.number("period", 10.0, 0.0, 600.0, lo_open=True, unit="s"),
        centre_xz=pr.take("centre_xz", None, _centre,
                          "'tumour' or [x, z] in preop metres within [-0.2, 0.2]"),
        radii_xz=pr.take("radii_xz", (0.02, 0.012), lambda v: _pair(v, 0.0, 0.1),
                         "[rx, rz] in metres within [0, 0.1]"),
        lever_l2=pr.enum("lever_l2", LeverMode.FIXED),
        lever_l2_amplitude=pr.number("lever_l2_amplitude", 0.3, 0.0, l2_hi, unit="rad"),
        lever_l2_period=pr.number("lever_l2_period", 4.0, 0.0, 600.0, lo_open=True,
                                  unit="s"),
    )
    pr.done()

    lp = _Section(top.take("laparoscope", {}, _table, "a table"), f"{source}: [laparoscope]")
    d = LaparoscopeCommand()
    laparoscope = LaparoscopeSpec(
        motion=lp.enum("motion", LaparoscopeMotion.STATIC),
        pivot_x=lp.number("pivot_x", d.pivot_x, -0.5, 0.5, unit="rad"),
        pivot_y=lp.number("pivot_y", d.pivot_y, -0.5, 0.5, unit="rad"),
        insertion=lp.number("insertion", d.insertion, 0.0, 0.25, unit="m"),
        roll=lp.number("roll", d.roll, -math.pi, math.pi, unit="rad"),
        orbit_amplitude=lp.number("orbit_amplitude", 0.02, 0.0, 0.2, unit="rad"),
        orbit_period=lp.number("orbit_period", 8.0, 0.0, 600.0, lo_open=True, unit="s"),
    )
    lp.done()

    r = _Section(top.take("record", {}, _table, "a table"), f"{source}: [record]")
    rate_hint = (f"a rate whose frames fall on whole {PHYSICS_TIMESTEP} s physics steps "
                 f"(1/(n * {PHYSICS_TIMESTEP}) Hz: 50, 25, 12.5, 10, 5, ...)")
    record = RecordSpec(
        duration=r.number("duration", 10.0, 0.0, 3600.0, lo_open=True, unit="s"),
        frame_rate=r.take("frame_rate", 25.0, _frame_rate, rate_hint),
        streams=r.take("streams", RecordSpec().streams, _streams,
                       "a non-empty list of distinct streams from "
                       + ", ".join(repr(x.value) for x in Stream)),
        frames=r.enum("frames", FrameFormat.PNG),
    )
    r.done()

    rz = _Section(top.take("randomise", {}, _table, "a table"), f"{source}: [randomise]")

    def interval(key: str, lo: float, hi: float, unit: str, lo_open: bool = False):
        return rz.take(key, None, lambda v: _interval(v, lo, hi, lo_open),
                       f"[lo, hi] with lo <= hi within [{lo:g}, {hi:g}] {unit}".rstrip())

    randomise = RandomiseSpec(
        force_target=interval("force_target", 0.0, 5.0, "N", lo_open=True),
        period=interval("period", 0.0, 600.0, "s", lo_open=True),
        centre_jitter=rz.take("centre_jitter", None, lambda v: _number(v, 0.0, 0.05, False),
                              "a number in [0, 0.05] m"),
        laparoscope_jitter=rz.take("laparoscope_jitter", None,
                                   lambda v: _number(v, 0.0, 0.2, False),
                                   "a number in [0, 0.2] rad"),
        deformation_strength=interval("deformation_strength", 0.0, 5.0, ""),
        tumour_scale=interval("tumour_scale", 0.0, 10.0, "", lo_open=True),
    )
    rz.done()

    sd = _Section(top.take("seed", {}, _table, "a table"), f"{source}: [seed]")
    seed = sd.take("root", 0, _integer, "an integer >= 0")
    sd.done()
    sensors = _sensors(top.take("sensors", {}, _table, "a table"), f"{source}: [sensors]",
                       base)
    estimators = _estimators(top.take("estimators", {}, _table, "a table"),
                             f"{source}: [estimators]")
    top.done()
    if sensors.joint_readings and estimators.stack is EstimatorStack.TRACKER:
        raise ScenarioError(f"{source}: [sensors] joint_readings: the tracker takes no joint "
                            "readings; only with [estimators] stack = 'entry_point'")
    return Scenario(sname, desc, patient, scene, probe, laparoscope, record, seed,
                    randomise, sensors, estimators)


def scenario_to_dict(scenario: Scenario) -> dict[str, Any]:
    """The scenario as plain TOML/JSON data; `scenario_from_dict` reads it back equal."""
    sc, pr, lp, rc = scenario.scene, scenario.probe, scenario.laparoscope, scenario.record
    ts = sc.tumour_scale
    return {
        "name": scenario.name,
        "description": scenario.description,
        "patient": {"seed": "default" if scenario.patient.seed is None
                    else scenario.patient.seed},
        "scene": {"deformation": sc.deformation.value,
                  "deformation_strength": sc.deformation_strength,
                  "tumour_scale": list(ts) if isinstance(ts, tuple) else ts,
                  "image_scale": sc.image_scale, "show_shaft": sc.show_shaft},
        "probe": {"policy": pr.policy.value, "force_target": pr.force_target,
                  "period": pr.period,
                  "centre_xz": "tumour" if pr.centre_xz is None else list(pr.centre_xz),
                  "radii_xz": list(pr.radii_xz), "lever_l2": pr.lever_l2.value,
                  "lever_l2_amplitude": pr.lever_l2_amplitude,
                  "lever_l2_period": pr.lever_l2_period},
        "laparoscope": {"motion": lp.motion.value, "pivot_x": lp.pivot_x,
                        "pivot_y": lp.pivot_y, "insertion": lp.insertion, "roll": lp.roll,
                        "orbit_amplitude": lp.orbit_amplitude,
                        "orbit_period": lp.orbit_period},
        "record": {"duration": rc.duration, "frame_rate": rc.frame_rate,
                   "streams": sorted(s.value for s in rc.streams), "frames": rc.frames.value},
        "seed": {"root": scenario.seed},
        # Only the randomised keys (TOML has no null).
        "randomise": {k: (list(v) if isinstance(v, tuple) else v)
                      for k in RandomiseSpec.__slots__
                      if (v := getattr(scenario.randomise, k)) is not None},
    } | _optional_sections(scenario)


def _optional_sections(scenario: Scenario) -> dict[str, Any]:
    """[sensors] and [estimators], each only when it differs from the defaults, and in it
    only the keys that differ: a scenario without them gives the same data as before they
    existed (so older datasets' manifests still match)."""
    out: dict[str, Any] = {}
    for key, spec, default in (("sensors", scenario.sensors, SensorSpec()),
                               ("estimators", scenario.estimators, EstimatorSpec())):
        table = {k: (v.value if isinstance(v, Enum) else v)
                 for k in type(spec).__slots__
                 if (v := getattr(spec, k)) != getattr(default, k)}
        if table:
            out[key] = table
    return out


def uses_sensors_or_estimators(scenario: Scenario) -> bool:
    """Whether the scenario sets [sensors] or [estimators] away from their defaults."""
    return bool(_optional_sections(scenario))


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped in `scenes/scenarios/`."""
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.toml"))


def load_scenario(path_or_name: str | Path) -> Scenario:
    """Read and validate a scenario file, or a shipped scenario by name.

    Args:
        path_or_name: a path to a `.toml` file, or the name of a shipped scenario
            (`shipped_scenarios()`).

    Raises:
        ScenarioError: the file does not validate (the message names the key), is not
            TOML, or no file or shipped scenario has that name.
    """
    path = Path(path_or_name)
    if not path.is_file():
        shipped = SHIPPED_DIR / f"{path_or_name}.toml"
        if isinstance(path_or_name, str) and "/" not in path_or_name and shipped.is_file():
            path = shipped
        else:
            raise ScenarioError(f"no scenario file {str(path_or_name)!r}; shipped scenarios: "
                                f"{', '.join(shipped_scenarios())}")
    return scenario_from_dict(read_toml(path), name=path.stem, source=str(path),
                              base=path.resolve().parent)


def read_toml(path: Path) -> dict:
    """A TOML file's data (parsed, never evaluated); ScenarioError naming the file if bad."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: not valid TOML: {err}") from None
