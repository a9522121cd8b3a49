"""`lustwin regress [SUITE]`: the estimation stack on simulated surgeries against baselines.

A suite (`scenes/regress/SUITE.toml`, data only) lists cases: a shipped scenario (or a
scenario file) with a shorter duration, image size and frame rate, and the stored
baseline of each metric. Each case runs the scenario's scripted surgery in the twin and
feeds every laparoscope frame's head and shaft masks, as the scenario's `[sensors]` say
(exact by default, noisy, or segmented from the RGB), to the scenario's `[estimators]`
(by default `algorithms.tracking.ProbeTracker`: LUP for 5 DoF, LARLUS or MSPDR for the
sixth, UKFs; `--estimator` overrides), then scores its poses against the GT with
`algorithms.metrics.pose_errors`. The sensors and the estimator of one episode
(`scenarios.sensors.EstimationLoop`) are shared with `lustwin record`, which writes the
estimates next to the GT.

Metrics per case: `pose_rate` and `six_dof_rate` (fractions of frames with a pose, with a
6-DoF pose; higher is better) and the mean absolute errors of thesis Sec. 2.4.1,
`*_mm` / `*_deg` (lower is better; `self_rot_deg` over the 6-DoF frames only). A rate
regresses when it falls below `baseline - rate_abs`; an error when it exceeds
`baseline * (1 + error_rel) + error_abs_mm` (or `_deg`); improvements always pass.

Estimator interface (`--estimator module:callable`, or `[estimators] entry_point` in the
scenario; imported only when named there):

    factory(K, dist, rng=rng) -> estimator
        K: (3, 3) intrinsics; dist: (5,) OpenCV distortion of the laparoscope images;
        rng: a numpy Generator (seeded per case).
    estimator.update(mask_head, mask_shaft, timestamp[, levers=levers]) -> result
        mask_head: (H, W) bool; mask_shaft: (H, W) bool, or None when the scenario hides
        the shaft; timestamp: s, increasing; levers: (2,) lever readings l1, l2 in rad
        (with `[sensors] lever_noise_deg` noise), passed only when `[sensors]
        joint_readings = true`.
    result.T_cam_head: (4, 4) head pose in the laparoscope frame (OpenCV), or None.
    result.num_dof: 5 (self-rotation unknown) or 6; 6 when absent.
    result.method, result.reason: optional; recorded as strings by `lustwin record`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scenarios.scenario import (
    PHYSICS_TIMESTEP,
    ScenarioError,
    load_scenario,
    read_toml,
)
from scenarios.sensors import EstimationLoop, estimator_factory, load_estimator

REGRESS_DIR = Path(__file__).resolve().parent.parent / "scenes" / "regress"
DEFAULT_ESTIMATOR = "algorithms.tracking:ProbeTracker"
RATE_METRICS = ("pose_rate", "six_dof_rate")
ERROR_METRICS = ("out_of_plane_mm", "in_plane_lateral_mm", "in_plane_depth_mm",
                 "in_plane_rot_deg", "out_of_plane_rot_deg", "self_rot_deg")
METRICS = RATE_METRICS + ERROR_METRICS
_ERRORS = ("out_of_plane", "in_plane_lateral", "in_plane_depth", "in_plane_rot",
           "out_of_plane_rot", "self_rot")


@dataclass(frozen=True, slots=True)
class Tolerance:
    """Attributes: error_rel (fraction), error_abs_mm, error_abs_deg, rate_abs (fraction)."""

    error_rel: float = 0.25
    error_abs_mm: float = 0.5
    error_abs_deg: float = 0.5
    rate_abs: float = 0.05


@dataclass(frozen=True, slots=True)
class Case:
    """One scenario run: `duration` s at `frame_rate` Hz and `image_scale` of 1920x1080;
    `baseline` maps metric names to stored values (empty before `--update`)."""

    scenario: str
    duration: float
    image_scale: float
    frame_rate: float
    baseline: Mapping[str, float]


@dataclass(frozen=True, slots=True)
class Suite:
    """A validated suite file."""

    name: str
    path: Path
    description: str
    tolerance: Tolerance
    cases: tuple[Case, ...]


# ----------------------------------------------------------------- suite files
def _num(where: str, v: Any, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not (lo < v <= hi):
        raise ScenarioError(f"{where}: must be a number in ({lo:g}, {hi:g}], got {v!r}")
    return float(v)


def _check_keys(where: str, data: Mapping, allowed: tuple[str, ...]) -> None:
    for k in data:
        if k not in allowed:
            raise ScenarioError(f"{where} {k}: unknown key; allowed keys: {', '.join(allowed)}")


def load_suite(name_or_path: str | Path) -> Suite:
    """Read and validate a suite: a shipped name (`scenes/regress/NAME.toml`) or a path.

    Raises:
        ScenarioError: naming the bad key (the file is data: parsed, never evaluated).
    """
    path = Path(name_or_path)
    if not path.is_file():
        path = REGRESS_DIR / f"{name_or_path}.toml"
        if not path.is_file():
            names = sorted(p.stem for p in REGRESS_DIR.glob("*.toml"))
            raise ScenarioError(f"no suite {str(name_or_path)!r}; shipped suites: "
                                f"{', '.join(names)}")
    data = read_toml(path)
    _check_keys(str(path), data, ("description", "tolerance", "case"))
    tol = data.get("tolerance", {})
    _check_keys(f"{path}: [tolerance]", tol, Tolerance.__slots__)
    tolerance = Tolerance(**{k: _num(f"{path}: [tolerance] {k}", v, -1e-12, 1e3)
                             for k, v in tol.items()})
    cases = []
    for i, c in enumerate(data.get("case", [])):
        where = f"{path}: [[case]] {i}"
        _check_keys(where, c, ("scenario", "duration", "image_scale", "frame_rate",
                               "baseline"))
        if not isinstance(c.get("scenario"), str):
            raise ScenarioError(f"{where} scenario: a shipped scenario name or a file")
        load_scenario(c["scenario"])  # refuses an unknown or invalid scenario now
        rate = _num(f"{where} frame_rate", c.get("frame_rate", 12.5), 0, 50)
        steps = 1.0 / (rate * PHYSICS_TIMESTEP)
        if abs(steps - round(steps)) > 1e-6:
            raise ScenarioError(f"{where} frame_rate: frames must fall on whole physics "
                                f"steps (50, 25, 12.5, 10, ... Hz), got {rate:g}")
        base = c.get("baseline", {})
        _check_keys(f"{where} baseline", base, METRICS)
        for k, v in base.items():
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ScenarioError(f"{where} baseline {k}: must be a number, got {v!r}")
        cases.append(Case(c["scenario"], _num(f"{where} duration", c.get("duration", 2.0),
                                              0, 600),
                          _num(f"{where} image_scale", c.get("image_scale", 0.25), 0, 1),
                          rate, {k: float(v) for k, v in base.items()}))
    if not cases:
        raise ScenarioError(f"{path}: a suite needs at least one [[case]]")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise ScenarioError(f"{path} description: must be a string")
    return Suite(path.stem, path, desc, tolerance, tuple(cases))


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return repr(round(float(v), 4))


def write_suite(suite: Suite) -> None:
    """Rewrite `suite.path` from `suite` (the leading comment lines are kept)."""
    old = suite.path.read_text(encoding="utf-8").splitlines() if suite.path.exists() else []
    lines = []
    for line in old:
        if not line.startswith("#"):
            break
        lines.append(line)
    lines.append(f"description = {_toml_value(suite.description)}")
    lines += ["", "[tolerance]"]
    lines += [f"{k} = {_toml_value(getattr(suite.tolerance, k))}"
              for k in Tolerance.__slots__]
    for c in suite.cases:
        lines += ["", "[[case]]", f"scenario = {_toml_value(c.scenario)}",
                  f"duration = {_toml_value(c.duration)}",
                  f"image_scale = {_toml_value(c.image_scale)}",
                  f"frame_rate = {_toml_value(c.frame_rate)}", "", "[case.baseline]"]
        lines += [f"{k} = {_toml_value(c.baseline[k])}" for k in METRICS if k in c.baseline]
    tmp = suite.path.with_name(suite.path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    tmp.replace(suite.path)


# ------------------------------------------------------------------- running
def run_case(case: Case, factory: Callable[..., Any] | None = None, seed: int = 0
             ) -> dict[str, float]:
    """Run one case; returns its metrics (NaN where no frame qualifies).

    Args:
        case: the case.
        factory: an estimator factory that overrides the scenario's `[estimators]`; None:
            the scenario's, or the default tracker when it names none.
        seed: the twin's seed (textures) and the estimator's generator.
    """
    from algorithms.metrics import pose_errors
    from scenarios.record import (
        advance,
        episode_seeds,
        randomised_scenario,
        scenario_patient,
        scene_config,
        sweep_policy,
    )
    from twin.render import LaparoscopeRenderer
    from twin.sim import Twin

    sc = load_scenario(case.scenario)
    patient = scenario_patient(sc.patient.seed)
    seeds = episode_seeds(sc, 0)
    sc, _ = randomised_scenario(sc, seeds["randomise"], patient)
    sc = dataclasses.replace(sc, scene=dataclasses.replace(sc.scene,
                                                           image_scale=case.image_scale))
    cfg = scene_config(sc)
    twin = Twin(patient=patient, config=cfg, seed=seed)
    policy = sweep_policy(twin, sc)
    if factory is None:
        factory = estimator_factory(sc.estimators) or load_estimator(DEFAULT_ESTIMATOR)
    loop = EstimationLoop(sc, cfg, seeds["sensors"], factory,
                          estimator_rng=np.random.default_rng(seed))
    steps = round(1.0 / (case.frame_rate * cfg.timestep))
    n_frames = max(1, round(case.duration * case.frame_rate))
    errs, dofs = [], []
    twin.set_laparoscope(sc.laparoscope.command(twin.time))
    with LaparoscopeRenderer(twin, show_shaft=sc.scene.show_shaft) as renderer:
        for _ in range(n_frames):
            advance(twin, policy, sc, steps)
            if loop.needs_rgb:
                frame = renderer.render()
                rgb, mask_head, mask_shaft = (loop.sense_rgb(frame.rgb), frame.mask_head,
                                              frame.mask_shaft)
            else:
                rgb = None
                mask_head, mask_shaft, _ = renderer.render_masks_depth()
            res = loop.update(twin, rgb, mask_head, mask_shaft)
            T_est = getattr(res, "T_cam_head", None)
            dof = int(getattr(res, "num_dof", 6)) if T_est is not None else 0
            dofs.append(dof)
            if T_est is None:
                continue
            T_est = np.asarray(T_est, dtype=float)
            T_gt = twin.T_cam_head()
            six = dof == 6
            e = pose_errors(T_est[:3, 3], T_est[:3, 2], T_gt[:3, 3], T_gt[:3, 2],
                            R_est=T_est[:3, :3] if six else None,
                            R_gt=T_gt[:3, :3] if six else None)
            errs.append([float(getattr(e, k)) for k in _ERRORS[:5]]
                        + [float(e.self_rot) if six else math.nan])
    dofs_a = np.array(dofs)
    out = {"pose_rate": float(np.mean(dofs_a > 0)), "six_dof_rate": float(np.mean(dofs_a == 6))}
    e = np.abs(np.array(errs, dtype=float).reshape(-1, 6))
    scale = [1e3] * 3 + [180.0 / math.pi] * 3
    for j, name in enumerate(ERROR_METRICS):
        col = e[:, j][np.isfinite(e[:, j])]
        out[name] = float(col.mean() * scale[j]) if col.size else math.nan
    return out


@dataclass(frozen=True, slots=True)
class Check:
    """One metric of one case against its baseline."""

    case: str
    metric: str
    baseline: float | None
    value: float
    limit: float | None
    ok: bool


def compare(case: Case, metrics: Mapping[str, float], tol: Tolerance) -> list[Check]:
    """Each metric against its baseline (a metric without a baseline passes, unjudged)."""
    out = []
    for k in METRICS:
        v, b = metrics[k], case.baseline.get(k)
        if b is None or math.isnan(b):
            # No stored value (or none possible, e.g. no 6-DoF frame): nothing to regress from.
            out.append(Check(case.scenario, k, b, v, None, True))
            continue
        if k in RATE_METRICS:
            limit = b - tol.rate_abs
            ok = not math.isnan(v) and v >= limit
        else:
            slack = tol.error_abs_mm if k.endswith("_mm") else tol.error_abs_deg
            limit = b * (1.0 + tol.error_rel) + slack
            ok = not math.isnan(v) and v <= limit
        out.append(Check(case.scenario, k, b, v, limit, ok))
    return out


def run_suite(suite: Suite, factory: Callable[..., Any] | None = None, progress: bool = False
              ) -> list[dict[str, float]]:
    """Metrics of each case of `suite`, in order (`factory`: as `run_case`)."""
    results = []
    for i, case in enumerate(suite.cases):
        if progress:
            print(f"[{i + 1}/{len(suite.cases)}] {case.scenario} ({case.duration:g} s)",
                  file=sys.stderr, flush=True)
        results.append(run_case(case, factory, seed=i))
    return results


def _fmt(v: float | None) -> str:
    return "-" if v is None else ("n/a" if math.isnan(v) else f"{v:.3f}")


def format_table(checks: list[Check]) -> str:
    """The checks as an aligned text table."""
    rows = [("case", "metric", "baseline", "value", "limit", "verdict")]
    for c in checks:
        verdict = ("new" if c.baseline is None else "ok") if c.ok else "REGRESSION"
        rows.append((c.case, c.metric, _fmt(c.baseline), _fmt(c.value), _fmt(c.limit),
                     verdict))
    widths = [max(len(r[j]) for r in rows) for j in range(6)]
    return "\n".join("  ".join(x.ljust(w) for x, w in zip(r, widths, strict=True)).rstrip()
                     for r in rows)


# ------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `lustwin regress`."""
    parser.add_argument("suite", nargs="?", default="quick",
                        help="a shipped suite name (scenes/regress/) or a suite .toml "
                             "(default: quick)")
    parser.add_argument("--estimator", default=None, metavar="MODULE:CALLABLE",
                        help="estimator factory for every case (default: each case's "
                             f"scenario [estimators], else {DEFAULT_ESTIMATOR}); see "
                             "docs/regress.md for the interface")
    parser.add_argument("--update", action="store_true",
                        help="rewrite the suite's baselines with this run's metrics")
    parser.add_argument("--json", action="store_true", help="print the checks as JSON")


def run(args: argparse.Namespace) -> int:
    """Exit 0 when every metric is within tolerance, 1 on a regression, 2 on bad input."""
    try:
        suite = load_suite(args.suite)
        # None: each case's scenario says ([estimators]; the default tracker if none).
        factory = load_estimator(args.estimator) if args.estimator else None
        t0 = time.perf_counter()
        results = run_suite(suite, factory, progress=not args.json)
    except (ScenarioError, ValueError) as e:
        print(f"lustwin regress: {e}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - t0
    if args.update:
        cases = tuple(dataclasses.replace(c, baseline=dict(m))
                      for c, m in zip(suite.cases, results, strict=True))
        suite = dataclasses.replace(suite, cases=cases)
        write_suite(suite)
    checks = [ch for c, m in zip(suite.cases, results, strict=True)
              for ch in compare(c, m, suite.tolerance)]
    failed = [c for c in checks if not c.ok]
    if args.json:
        print(json.dumps({"suite": suite.name, "wall_s": round(wall, 1),
                          "regressions": len(failed),
                          "checks": [dataclasses.asdict(c) for c in checks]}, indent=1))
    else:
        print(format_table(checks))
        verdict = (f"{len(failed)} regression(s)" if failed else "no regression")
        updated = f"; baselines written to {suite.path}" if args.update else ""
        print(f"suite {suite.name}: {len(suite.cases)} case(s) in {wall:.1f} s, "
              f"{verdict}{updated}")
    return 1 if failed else 0
