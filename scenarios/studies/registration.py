"""`lustwin study registration`: thesis Tables 5.1-5.2 on twin cases.

Each case is a twin scene (patient, pneumoperitoneum strength, tumour evolution, initial
placement error) with the probe swept onto the liver (`ContactSweep`) until the
ultrasound images the target tumour. The registration gets what a real system has (the
annotations of `twin.annotations`, with pixel noise and gaps; LUP on the head mask; the
US tumour mask and vessel walls in the coupled columns) and is scored against the GT: base
method (Algorithm 5 line 1), + contact (lines 1-4), + all terms (Algorithm 5). A
full-tumour AR image is written per case.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from algorithms.ar import render_tumour_overlay
from algorithms.lup import LupResult, estimate_pose
from algorithms.registration.base import BaseResult, ImageAnnotations, reg_prp_to_lap
from algorithms.registration.geometry import xi_theta_from_pose
from algorithms.registration.metrics import landmark_error_px, tre_us_contour_mm, true_tre_mm
from algorithms.registration.model import DeformableModel, PreopModel
from algorithms.registration.refine import (
    ProbeModel,
    RefineOptions,
    RefineResult,
    UltrasoundObservation,
    register,
    theta_of,
    xi_from_lup,
)
from algorithms.registration.terms import T_cam_us, us_points_cam
from algorithms.spherocylinder import project_points
from algorithms.tracking.larlus import (
    LarlusOptions,
    SixDofEstimate,
    larlus_pose,
    pose_on_shaft,
)
from algorithms.tracking.shaft import fit_shaft_lines
from algorithms.tracking.tracker import mask_centroid
from scenarios.policies import ContactSweep
from twin.annotations import (
    AnnotationNoise,
    OutlineNoise,
    RegistrationCase,
    registration_case,
)
from twin.config import DeformationPreset, SceneConfig
from twin.mjcf import PROBE_RANGES
from twin.render import LaparoscopeRenderer
from twin.sim import LaparoscopeCommand, Twin
from twin.ultrasound.geometry import UltrasoundGeometry
from twin.ultrasound.probe import UltrasoundProbe

NOISE = AnnotationNoise(sigma_px=1.0, gap_fraction=0.1, n_gaps=2)
# The US tumour profile and vessel walls as traced, for the study's second run of Algorithm
# 5: about 0.4 mm RMS off the label's boundary (0.11 x 0.16 mm pixels), varying over about
# 2 mm of the outline.
US_NOISE = OutlineNoise(sigma_px=3.0, correlation_px=15.0)
LAPAROSCOPE = LaparoscopeCommand(insertion=0.07)  # the whole anterior liver in view


@dataclass(frozen=True)
class CaseSpec:
    """One study case: patient seed (None: the default), deformation strength, tumour
    scale (evolution), the initial placement error (mm, deg) of the base method, and the
    true ultrasound extrinsic e (mm; the registration starts from the nominal e = 0)."""

    name: str
    patient_seed: int | None = None
    strength: float = 1.0
    tumour_scale: float = 1.0
    init_error_mm: float = 0.0
    init_error_deg: float = 0.0
    us_e_mm: float = 0.0

    @property
    def evolution(self) -> bool:
        return self.tumour_scale != 1.0


# The true extrinsics are calibration errors of a few mm (thesis e MAE 1.2 mm), both signs;
# the nominal e = 0 is 2 mm off on average, so an e error below 1 mm must be estimated.
CASES = (
    CaseSpec("p0_pneumo", us_e_mm=2.0),
    CaseSpec("p0_strong", strength=2.0, us_e_mm=-1.0),
    CaseSpec("p0_far_off", init_error_mm=8.0, init_error_deg=6.0, us_e_mm=3.0),
    CaseSpec("p1_pneumo", patient_seed=1, strength=1.5, us_e_mm=1.5),
    CaseSpec("p0_evolution", tumour_scale=1.4, us_e_mm=2.5),
    CaseSpec("p2_pneumo", patient_seed=2, us_e_mm=-0.5),
    CaseSpec("p6_pneumo", patient_seed=6, strength=1.2, us_e_mm=2.5),
    CaseSpec("p11_pneumo", patient_seed=11, us_e_mm=1.0),
    CaseSpec("p12_far_off", patient_seed=12, init_error_mm=8.0, init_error_deg=6.0,
             us_e_mm=2.0),
)
# The study's ultrasound image: 24 mm of the 28 mm transducer at the default pixel pitch,
# so that the aperture can shift by e in [-1, +5] mm and stay on the 30 mm head
# (`UltrasoundGeometry.check_probe`); the default 28 mm image allows only |e| <= 1 mm.
US_WIDTH = 0.024
US_N_U = 220


def us_geometry(e: float = 0.0) -> UltrasoundGeometry:
    """The study's ultrasound geometry with the true extrinsic `e` (m)."""
    return UltrasoundGeometry(width=US_WIDTH, n_u=US_N_U, extrinsic_e=e)


QUICK = ("p0_pneumo", "p0_far_off")


def make_case(spec: CaseSpec, seed: int, max_steps: int = 900
              ) -> tuple[RegistrationCase, np.ndarray, RegistrationCase]:
    """The registration case of `spec` (the US outlines exactly the labels'), its
    laparoscopic RGB image, and the same case with the US outlines traced (`US_NOISE`; the
    laparoscopic annotations the same)."""
    from twin.anatomy import generate_patient

    patient = None if spec.patient_seed is None else generate_patient(spec.patient_seed)
    cfg = SceneConfig(deformation=DeformationPreset.PNEUMOPERITONEUM,
                      deformation_strength=spec.strength, tumour_scale=spec.tumour_scale)
    twin = Twin(patient, cfg, seed=seed)
    twin.set_laparoscope(LAPAROSCOPE)
    # The most anterior tumour (preop +y), under the surface the probe sweeps, in a small
    # loop over it so that the ultrasound plane cuts it.
    target = int(np.argmax([t.centroid()[1] for t in twin.tumours_intraop]))
    c = twin.tumours_intraop[target].centroid()
    policy = ContactSweep(twin, centre_xz=(float(c[0]), float(c[2])), radii_xz=(0.006, 0.004))
    geometry = us_geometry(1e-3 * spec.us_e_mm)
    probe = UltrasoundProbe(twin, geometry, seed=seed)
    for i in range(max_steps):
        twin.set_probe(policy(twin.time, twin.contact()[1], cfg.timestep))
        twin.step()
        if i % 5 == 4:
            us = probe.frame()
            # A frame a sonographer keeps: 400 pixels of the target, 90 % of its section under
            # coupled elements (an uncoupled element images nothing).
            shown = (us.seen_tumour_ids == target).sum()
            if us.coupled and shown > 400 and shown >= 0.9 * (us.tumour_ids == target).sum():
                break
    us = probe.frame()
    seen = us.seen_tumour_ids
    ids, counts = np.unique(seen[seen >= 0], return_counts=True)
    if (seen == target).sum() <= 400 and len(ids):
        # The sweep did not bring the target into the image (p1: the probe rides onto the
        # other tumour): register the tumour the ultrasound shows most.
        target = int(ids[np.argmax(counts)])
    with LaparoscopeRenderer(twin) as r:
        frame = r.render()
    seeds = np.random.SeedSequence([seed, len(spec.name)])
    exact, traced = (registration_case(twin, frame, us, target, geometry, noise=NOISE,
                                       rng=np.random.default_rng(seeds), us_noise=u)
                     for u in (None, US_NOISE))
    return exact, frame.rgb, traced


def preop_model(case: RegistrationCase) -> PreopModel:
    """The registration's preoperative model of a case: liver, volume, the imaged tumour,
    landmarks and vessels."""
    return PreopModel(case.liver_vertices, case.liver_faces, case.tet_nodes, case.tets,
                      case.tumour_vertices, case.tumour_faces, case.landmarks,
                      case.vessel_vertices, case.vessel_faces, case.vessel_of_face)


def us_observation(case: RegistrationCase) -> UltrasoundObservation:
    """The registration's ultrasound input of a case: its tumour profile, scales, nominal
    extrinsic, image size (`case.us_image_size`), coupled columns and vessel walls."""
    return UltrasoundObservation(case.us_profile_px, case.us_scale, case.T_head_us0,
                                 image_size=case.us_image_size,
                                 vessel_walls_px=case.us_vessel_walls_px,
                                 coupled_columns=case.us_coupled_columns)


def _perturbed(T: np.ndarray, spec: CaseSpec, rng: np.random.Generator) -> np.ndarray:
    if spec.init_error_mm == 0 and spec.init_error_deg == 0:
        return T
    d = rng.normal(size=3)
    a = rng.normal(size=3)
    P = np.eye(4)
    P[:3, :3] = Rotation.from_rotvec(np.radians(spec.init_error_deg) * a / np.linalg.norm(a)
                                     ).as_matrix()
    out = P @ T
    out[:3, 3] = T[:3, 3] + spec.init_error_mm * 1e-3 * d / np.linalg.norm(d)
    return out


def _scores(case: RegistrationCase, model: DeformableModel, res: RefineResult | None,
            pose, ann: ImageAnnotations, us: UltrasoundObservation) -> dict:
    tum = model.tumour(pose)
    out = true_tre_mm(tum, case.gt_tumour_vertices)
    marks = {k: model.landmark(k, pose) for k in case.landmarks}
    out["landmark_px"] = landmark_error_px(
        marks, {k: ann.points(k) for k in ("falciform", "ridge")}, case.K)
    if res is not None:
        th_gt = theta_of(case.gt_T_cam_head, res.xi)
        out["theta_err_deg"] = float(abs(np.degrees(np.angle(np.exp(1j * (res.theta - th_gt))))))
        out["e_err_mm"] = float(abs(res.e - case.gt_e) * 1e3)
        if len(us.profile_px):
            T = T_cam_us(res.xi, res.theta, res.e, us.T_head_us0)
            X = us_points_cam(us.profile_px * us.scale, T)
            out["tre_icp_mm"] = tre_us_contour_mm(X, tum, case.tumour_faces)["tre_mm"]
        out["flags"] = list(res.flags)
        out["volume_ratio"] = res.volume_ratio
        out["section_ratio"] = res.section_ratio
    return out


def shaft_pose(case: RegistrationCase, lup: LupResult) -> SixDofEstimate:
    """LUP* (thesis 4.3.1) on the case's probe image: LUP's head pose refined so that the
    articulation lies on the shaft's axis, and the sixth DoF from the plane of head and shaft
    (lever l2 at rest). When LUP's head makes a bend with the shaft that the lever cannot
    (beyond the twin's l1 range), the head pose is searched on the shaft instead
    (`pose_on_shaft`: LUP misled by a partly occluded head, p0_strong)."""
    if case.mask_shaft is None:
        return SixDofEstimate(False, "shaft: no_shaft_mask")
    shaft = fit_shaft_lines(case.mask_shaft, case.K, case.dist, occluder=case.mask_head)
    o = LarlusOptions(radius=case.probe_radius, head_length=case.head_length,
                      max_bend_deg=float(np.degrees(PROBE_RANGES["probe_lever_l1"][1])))
    est = larlus_pose(lup, shaft, case.K, o)
    if est.reason == "bend_beyond_lever":
        return pose_on_shaft(case.mask_head, shaft, case.K, case.dist, o)
    return est


def probe_start(case: RegistrationCase, use_shaft: bool = True
                ) -> tuple[LupResult, np.ndarray, float | None, SixDofEstimate | None]:
    """The probe pose Algorithm 5 starts from: (LUP's result, xi0, theta0, LUP*'s estimate).

    LUP runs on the head mask alone. With `use_shaft`, the shaft tells the tip from the back
    (the head's capsule alone does not): when LUP's tip projects nearer the shaft mask's
    centroid than its back, LUP runs again with that centroid as the articulation side; and
    where LUP* gives a pose (`shaft_pose`), xi0 and theta0 are LUP*'s. Else xi0 is LUP's and
    theta0 None: line 2.5 and C6 give them, as in the thesis."""
    lup = estimate_pose(case.mask_head, case.K, case.dist, radius=case.probe_radius)
    xi0 = xi_from_lup(lup.tip, lup.axis) if lup.ok else np.full(5, np.nan)
    if not use_shaft:
        return lup, xi0, None, None
    hint = mask_centroid(case.mask_shaft)
    if lup.ok and hint is not None:
        ends = project_points(np.stack([lup.tip, lup.tip - case.head_length * lup.axis]),
                              case.K, case.dist)
        if np.linalg.norm(ends[0] - hint) < np.linalg.norm(ends[1] - hint):
            lup = estimate_pose(case.mask_head, case.K, case.dist, radius=case.probe_radius,
                                back_hint_px=hint)
    est = shaft_pose(case, lup)
    if not est.ok:
        return probe_start(case, use_shaft=False)[:3] + (est,)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = est.R, est.tip
    xi, theta = xi_theta_from_pose(T)
    return lup, xi, theta, est


@dataclass
class Registration:
    """The registrations of one case: Algorithm 5 line 1 (base), lines 1-4 (contact), all
    of it (full), each from the probe pose of `probe_start` (LUP* where the shaft gives
    it, see `sixdof`; xi0, theta0: that pose), and all of it from the thesis' probe pose,
    LUP + line 2.5 + C6's theta (thesis; None when not asked for or when `full` already
    started from it)."""

    model: DeformableModel
    ann: ImageAnnotations
    us: UltrasoundObservation
    lup: LupResult
    base: BaseResult
    contact: RefineResult | None = None
    full: RefineResult | None = None
    sixdof: SixDofEstimate | None = None
    thesis: RefineResult | None = None
    xi0: np.ndarray | None = None
    theta0: float | None = None

    @property
    def reason(self) -> str:
        """Why only the base method ran ('' when the refinement ran)."""
        return "" if self.contact is not None else (self.lup.reason or self.base.reason)

    @property
    def pose_source(self) -> str:
        """Where the probe pose of `contact` and `full` came from: 'LUP*' or 'LUP + C6'."""
        return "LUP*" if self.sixdof is not None and self.sixdof.ok else "LUP + C6"


def register_case(case: RegistrationCase, T0: np.ndarray, seed: int,
                  full: bool = True, options: RefineOptions | None = None,
                  use_shaft: bool = True, thesis: bool = False,
                  like: Registration | None = None) -> Registration:
    """Register `case` from the initial placement `T0` (camera <- preop): the base method,
    then (when LUP and the base succeed) lines 1-4, then, if `full`, Algorithm 5
    (`options`: its settings, default `RefineOptions(seed=seed)`; lines 1-4 use the same
    with max_rounds = 0), from the probe pose of `probe_start(use_shaft)`; and, if
    `thesis` too, Algorithm 5 from the thesis' probe pose (LUP + line 2.5 + C6).

    `like`: a registration of this case with other US annotations (the traced ones); its
    model, base method and probe pose, which do not use the ultrasound, are reused."""
    us = us_observation(case)
    probe = ProbeModel(case.probe_radius, case.head_length, case.transducer_length,
                       case.us_start)
    o = options or RefineOptions(seed=seed)
    if like is None:
        model = DeformableModel(preop_model(case))
        ann = ImageAnnotations(case.silhouette, case.falciform, case.ridge)
        lup, xi0, theta0, sixdof = probe_start(case, use_shaft)
        base = reg_prp_to_lap(model, ann, case.K, T0, o.base)
    else:
        model, ann, lup, sixdof, base = like.model, like.ann, like.lup, like.sixdof, like.base
        xi0, theta0 = like.xi0, like.theta0
    reg = Registration(model, ann, us, lup, base, sixdof=sixdof, xi0=xi0, theta0=theta0)
    if not lup.ok or not reg.base.ok:
        return reg

    def run(lup: LupResult, xi: np.ndarray, theta: float | None, rounds: int | None = None
            ) -> RefineResult:
        oo = o if rounds is None else replace(o, max_rounds=rounds)
        return register(model, ann, case.K, T0, lup.silhouette_points, xi, us, probe, oo,
                        reg.base, theta0=theta)

    reg.contact = run(lup, xi0, theta0, rounds=0)
    if full:
        reg.full = run(lup, xi0, theta0)
        if thesis and theta0 is not None:
            reg.thesis = run(*probe_start(case, use_shaft=False)[:3])
    return reg


def run_case(spec: CaseSpec, seed: int, out: Path) -> dict:
    """Make one case, register it (`register_case`, with the thesis' probe pose as well),
    score, write its AR image."""
    t0 = time.perf_counter()
    case, rgb, traced = make_case(spec, seed)
    t_case = time.perf_counter() - t0
    T0 = _perturbed(case.T_cam_preop_nominal, spec,
                    np.random.default_rng(np.random.SeedSequence([seed, 7, len(spec.name)])))
    t1 = time.perf_counter()
    reg = register_case(case, T0, seed, thesis=True)
    model, ann, us, base = reg.model, reg.ann, reg.us, reg.base
    row: dict = {"case": spec.name, "evolution": spec.evolution, "lup_ok": reg.lup.ok,
                 "us_tumour": bool(len(case.us_profile_px)),
                 "us_vessels": sorted({i for i, _ in case.us_vessel_walls_px}),
                 "case_seconds": t_case, "gt_e_mm": 1e3 * case.gt_e}
    row["base"] = {**_scores(case, model, None, base.pose, ann, us), "ok": base.ok,
                   "seconds": base.seconds}
    if reg.full is None:
        row["reason"] = reg.reason
        return row
    full = reg.full
    row["contact"] = _scores(case, model, reg.contact, reg.contact.pose, ann, us)
    row["all"] = {**_scores(case, model, full, full.pose, ann, us),
                  "rounds": full.rounds, "show_ar": full.show_ar}
    row["pose_source"] = reg.pose_source
    if reg.sixdof is not None and not reg.sixdof.ok:
        row["lup_star_reason"] = reg.sixdof.reason
    thesis = reg.thesis or full  # the same registration when LUP* gave no pose
    row["thesis"] = {**_scores(case, model, thesis, thesis.pose, ann, us),
                     "show_ar": thesis.show_ar, "seconds": thesis.seconds}
    row["seconds"] = time.perf_counter() - t1
    row["all"]["seconds"] = full.seconds
    tr = register_case(traced, T0, seed, like=reg)
    if tr.full is not None:
        row["traced"] = {**_scores(traced, tr.model, tr.full, tr.full.pose, tr.ann, tr.us),
                         "seconds": tr.full.seconds}
    colour = (60, 220, 60) if full.show_ar else (220, 60, 60)
    ar = render_tumour_overlay(rgb, full.tumour_cam, case.tumour_faces, case.K, case.dist,
                               colour, outline_of=case.gt_tumour_vertices)
    cv2.imwrite(str(out / f"{spec.name}_ar.png"), cv2.cvtColor(ar, cv2.COLOR_RGB2BGR))
    return row


def _in_mean(row: dict) -> bool:
    """Means are over the cases without tumour evolution whose US image shows the tumour."""
    return not row["evolution"] and row.get("us_tumour", True)


def _pct(a: float, b: float) -> str:
    return f"{100.0 * (b - a) / a:+.0f}%" if a > 0 else "n/a"


# One letter per flag of `RefineResult.flags` in the table (its footer spells them out).
_SHORT = {"tumour_mismatch": "M", "not_converged": "N", "vessel_far": "V", "mirrored": "R",
          "probe_unreliable": "P", "no_us_tumour": "T"}


def format_table(rows: list[dict]) -> str:
    """Rows as thesis Table 5.1: base true TRE (centroid, mm), then % change per variant."""
    ok = [r for r in rows if "all" in r]
    head = "".ljust(12) + "".join(r["case"][:12].rjust(14) for r in ok) + "mean*".rjust(10)
    lines = [head]
    mean_rows = [r for r in ok if _in_mean(r)]

    def mean(key: str, field: str = "centroid_mm") -> float:
        v = [r[key][field] for r in mean_rows if field in r[key]]
        return float(np.mean(v)) if v else float("nan")

    lines.append("Base (mm)".ljust(12) + "".join(f"{r['base']['centroid_mm']:14.2f}" for r in ok)
                 + f"{mean('base'):10.2f}")
    for key, label in (("contact", "+ Contact"), ("all", "+ All")):
        lines.append(label.ljust(12) + "".join(
            _pct(r["base"]["centroid_mm"], r[key]["centroid_mm"]).rjust(14) for r in ok)
            + _pct(mean("base"), mean(key)).rjust(10))
    lines.append("All (mm)".ljust(12) + "".join(f"{r['all']['centroid_mm']:14.2f}" for r in ok)
                 + f"{mean('all'):10.2f}")
    th = "".join(f"{r['all']['theta_err_deg']:14.1f}" for r in ok)
    lines.append("theta (deg)".ljust(12) + th + f"{mean('all', 'theta_err_deg'):10.1f}")
    lines.append("e (mm)".ljust(12) + "".join(f"{r['all']['e_err_mm']:14.2f}" for r in ok)
                 + f"{mean('all', 'e_err_mm'):10.2f}")
    if ok and all("traced" in r for r in ok):
        # Algorithm 5 on the same cases with the US outlines traced (`US_NOISE`).
        lines.append("+ Traced".ljust(12) + "".join(
            _pct(r["base"]["centroid_mm"], r["traced"]["centroid_mm"]).rjust(14) for r in ok)
            + _pct(mean("base"), mean("traced")).rjust(10))
        lines.append("Traced (mm)".ljust(12)
                     + "".join(f"{r['traced']['centroid_mm']:14.2f}" for r in ok)
                     + f"{mean('traced'):10.2f}")
    if ok and all("thesis" in r for r in ok):
        # Algorithm 5 from the thesis' probe pose (LUP + line 2.5 + C6's theta).
        lines.append("+ All (C6)".ljust(12) + "".join(
            _pct(r["base"]["centroid_mm"], r["thesis"]["centroid_mm"]).rjust(14) for r in ok)
            + _pct(mean("base"), mean("thesis")).rjust(10))
        for label, f, fmt in (("C6 (mm)", "centroid_mm", ".2f"),
                              ("theta C6", "theta_err_deg", ".1f"),
                              ("e C6 (mm)", "e_err_mm", ".2f")):
            lines.append(label.ljust(12) + "".join(f"{r['thesis'][f]:14{fmt}}" for r in ok)
                         + f"{mean('thesis', f):10{fmt}}")
    if ok and all("pose_source" in r for r in ok):
        lines.append("probe pose".ljust(12) + "".join(r["pose_source"].rjust(14) for r in ok))
    if all("gt_e_mm" in r for r in ok):
        lines.append("true e (mm)".ljust(12) + "".join(f"{r['gt_e_mm']:14.2f}" for r in ok))
    lines.append("flags".ljust(12) + "".join(
        (",".join(_SHORT.get(f, f) for f in r["all"].get("flags", [])) or "-").rjust(14)
        for r in ok))
    lines.append("time (s)".ljust(12)
                 + "".join(f"{r['all'].get('seconds', r['seconds']):14.1f}" for r in ok))
    lines.append("* mean over the cases without tumour evolution and with the tumour in the US "
                 "image; TRE = true centroid distance; time = one full registration (Algorithm 5);"
                 " probe pose of All: LUP* (head and shaft) where it gives one, else LUP + C6;"
                 " Traced: the US outlines traced (about 0.4 mm RMS);"
                 " (C6): the thesis' LUP + line 2.5 + C6 throughout; flags: "
                 + ", ".join(f"{c} {f}" for f, c in _SHORT.items()))
    return "\n".join(lines)


def study_registration(out: Path, quick: bool = False, seed: int = 0) -> dict:
    """Run the registration study; write `registration_study.json`, the table and AR images.

    Args:
        out: output folder (created). quick: the two cases of `QUICK` instead of all of
            `CASES`.
        seed: textures, speckle, annotation noise, initial-error and DE seeds.

    Returns:
        {"cases": per-case rows (true TRE centroid / surface mm, landmark px, theta and e
        errors, ICP TRE, flags, costs per round, times), "mean": the means over the cases
        without tumour evolution, "table": the formatted table}.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    specs = [c for c in CASES if not quick or c.name in QUICK]
    rows = [run_case(s, seed, out) for s in specs]
    good = [r for r in rows if "all" in r and _in_mean(r)]
    mean = {}
    for key in ("base", "contact", "all", "thesis", "traced"):
        for f in ("centroid_mm", "surface_mm", "theta_err_deg", "e_err_mm", "tre_icp_mm"):
            v = [r[key][f] for r in good if key in r and f in r[key]]
            if v:
                mean[f"{key}_{f}"] = float(np.mean(v))
    if good:
        mean["seconds"] = float(np.mean([r["seconds"] for r in good]))
        mean["nominal_e_err_mm"] = float(np.mean([abs(r["gt_e_mm"]) for r in good]))
        # theta and e of the cases whose probe pose was used (not flagged probe_unreliable)
        for key in ("all", "thesis"):
            used = [r for r in good if key in r
                    and "probe_unreliable" not in r[key].get("flags", [])]
            for f in ("theta_err_deg", "e_err_mm"):
                if used:
                    mean[f"{key}_{f}_probe_used"] = float(np.mean([r[key][f] for r in used]))
    table = format_table(rows)
    result = {"cases": rows, "mean": mean, "table": table, "seed": seed, "quick": quick}
    (out / "registration_study.json").write_text(json.dumps(result, indent=2, default=float))
    (out / "registration_table.txt").write_text(table + "\n")
    print(table)
    return result
