"""The registration study and bench: table formatting, case perturbation, a slow end-to-end run."""

from __future__ import annotations

import numpy as np
import pytest

from scenarios.studies.registration import CASES, CaseSpec, _perturbed, format_table


def _row(name: str, base: float, contact: float, full: float, evolution: bool = False) -> dict:
    scores = {"theta_err_deg": 4.0, "e_err_mm": 0.5}
    return {"case": name, "evolution": evolution, "seconds": 12.0,
            "base": {"centroid_mm": base}, "contact": {"centroid_mm": contact, **scores},
            "all": {"centroid_mm": full, **scores}}


def test_table_gives_changes_from_the_base_and_excludes_evolution_from_the_mean() -> None:
    rows = [_row("a", 10.0, 8.0, 5.0), _row("b", 20.0, 20.0, 10.0),
            _row("evo", 10.0, 30.0, 30.0, evolution=True), {"case": "failed", "base": {}}]
    t = format_table(rows)
    lines = t.splitlines()
    assert "failed" not in lines[0] and "evo" in lines[0]
    assert lines[1].split()[-1] == "15.00"  # the mean base TRE of a and b only
    assert lines[2].split()[2:] == ["-20%", "+0%", "+200%", "-7%"]  # "+ Contact" is 2 words
    assert lines[3].split()[2:] == ["-50%", "-50%", "+200%", "-50%"]
    assert not any(line.startswith("+ All (C6)") for line in lines)
    for r, full in zip(rows[:3], (4.0, 16.0, 10.0), strict=True):
        r["thesis"] = {"centroid_mm": full, "theta_err_deg": 1.0, "e_err_mm": 0.5}
    lines = format_table(rows).splitlines()
    row = next(line for line in lines if line.startswith("+ All (C6)"))
    assert row.split()[3:] == ["-60%", "-20%", "+0%", "-33%"]
    assert not any(line.startswith("+ Traced") for line in lines)
    for r, traced in zip(rows[:3], (5.0, 12.0, 30.0), strict=True):
        r["traced"] = {"centroid_mm": traced}
    lines = format_table(rows).splitlines()
    row = next(line for line in lines if line.startswith("+ Traced"))
    assert row.split()[2:] == ["-50%", "-40%", "+200%", "-43%"]
    assert next(line for line in lines if line.startswith("Traced (mm)")).split()[-1] == "8.50"
    rows[0]["all"]["flags"] = ["tumour_mismatch", "mirrored"]
    lines = format_table(rows).splitlines()
    assert next(line for line in lines if line.startswith("flags")).split() == [
        "flags", "M,R", "-", "-"]
    assert "M tumour_mismatch" in lines[-1] and "R mirrored" in lines[-1]


def test_cases_cover_the_issue_and_perturbation_has_the_asked_size() -> None:
    assert any(c.evolution for c in CASES) and any(c.patient_seed for c in CASES)
    assert any(c.init_error_mm > 0 for c in CASES)
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.2]
    spec = CaseSpec("x", init_error_mm=8.0, init_error_deg=6.0)
    P = _perturbed(T, spec, np.random.default_rng(0))
    assert np.linalg.norm(P[:3, 3] - T[:3, 3]) == pytest.approx(0.008)
    angle = np.degrees(np.arccos((np.trace(P[:3, :3]) - 1) / 2))
    assert angle == pytest.approx(6.0)
    assert _perturbed(T, CaseSpec("y"), np.random.default_rng(0)) is T


@pytest.mark.slow
def test_quick_study_runs_end_to_end(tmp_path) -> None:
    from scenarios.studies.registration import study_registration

    r = study_registration(tmp_path, quick=True, seed=0)
    assert len(r["cases"]) == 2
    assert all("all" in c and "traced" in c for c in r["cases"])
    assert (tmp_path / "p0_pneumo_ar.png").exists()
    assert r["mean"]["base_centroid_mm"] < 10.0
    assert r["mean"]["seconds"] < 60.0


def test_ultrasound_input_carries_the_image_field_of_view() -> None:
    from types import SimpleNamespace

    from scenarios.studies.registration import us_observation
    from twin.ultrasound.geometry import UltrasoundGeometry

    g = UltrasoundGeometry()
    case = SimpleNamespace(us_profile_px=np.zeros((0, 2)), us_scale=g.scale,
                           T_head_us0=np.eye(4), us_image_size=(g.n_u, g.n_v),
                           us_vessel_walls_px=((1, np.ones((4, 2))),),
                           us_coupled_columns=np.arange(g.n_u) < 100)
    us = us_observation(case)
    np.testing.assert_allclose([us.fov.width, us.fov.depth], [g.width, g.depth])
    np.testing.assert_array_equal(us.fov.columns, case.us_coupled_columns)
    assert us.vessel_walls_px == case.us_vessel_walls_px


def test_cases_have_a_true_extrinsic_the_nominal_does_not_meet() -> None:
    from scenarios.studies.registration import us_geometry
    from twin.config import ProbeGeometry

    used = [c for c in CASES if not c.evolution]
    # e = 0 (the registration's start) would miss the 1 mm target on its own.
    assert np.mean([abs(c.us_e_mm) for c in used]) > 1.5
    assert any(c.us_e_mm < 0 for c in CASES) and any(c.us_e_mm > 0 for c in CASES)
    for c in CASES:
        g = us_geometry(1e-3 * c.us_e_mm)
        g.check_probe(ProbeGeometry())  # the shifted aperture stays on the head
        assert g.extrinsic_e == pytest.approx(1e-3 * c.us_e_mm)


def test_probe_start_takes_lup_stars_pose_and_falls_back_to_lups() -> None:
    from types import SimpleNamespace

    from algorithms.registration.refine import theta_of, xi_from_lup
    from algorithms.tracking.synthetic import look_at_head, probe_masks
    from scenarios.studies.registration import probe_start

    K = np.array([[617.5, 0.0, 480.0], [0.0, 617.5, 270.0], [0.0, 0.0, 1.0]])
    h = np.array([0.8, 0.3, 0.5])
    T = look_at_head(np.array([0.005, 0.0, 0.11]), h / np.linalg.norm(h), np.array([0, 1.0, 0]))
    head, shaft = probe_masks(T, -0.5, K, None, (960, 540))  # the twin's convex bend
    case = SimpleNamespace(mask_head=head, mask_shaft=shaft, K=K, dist=np.zeros(5),
                           probe_radius=0.005, head_length=0.030)
    lup, xi, theta, est = probe_start(case)
    assert est.ok and theta is not None
    assert abs(np.degrees(np.angle(np.exp(1j * (theta - theta_of(T, xi)))))) < 3.0
    assert np.linalg.norm(xi[2:] - T[:3, 3]) < 0.002
    # Without the shaft: LUP's 5 DoF, theta left to C6.
    assert np.linalg.norm(lup.tip - T[:3, 3]) < 0.002  # the shaft told the tip from the back
    lup, xi, theta, est = probe_start(SimpleNamespace(**{**vars(case), "mask_shaft": None}))
    np.testing.assert_array_equal(xi, xi_from_lup(lup.tip, lup.axis))
    assert theta is None and est.reason == "shaft: no_shaft_mask"
    assert probe_start(case, use_shaft=False)[3] is None
