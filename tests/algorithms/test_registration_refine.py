"""Algorithm 5 (refine.register): reports for degenerate inputs, and a run without a tumour."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from algorithms.registration import terms
from algorithms.registration.base import BaseOptions, ImageAnnotations
from algorithms.registration.geometry import enclosed_volume, head_pose, xi_from_axis
from algorithms.registration.model import DeformableModel, PreopModel
from algorithms.registration.refine import (
    ProbeModel,
    RefineOptions,
    UltrasoundObservation,
    _best_theta,
    _contact_mm,
    _lup_branch,
    _Problem,
    register,
    theta_of,
    tumour_mismatch,
)
from algorithms.spherocylinder import silhouette_contour
from twin.anatomy import default_patient, tetrahedralize
from twin.annotations import liver_silhouette, stacked_meshes, visible_polyline

K = np.array([[617.5, 0.0, 479.5], [0.0, 617.5, 269.5], [0.0, 0.0, 1.0]])
SIZE = (960, 540)
T_NOMINAL = np.eye(4)
T_NOMINAL[:3, :3] = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # proper: det +1
T_NOMINAL[:3, 3] = [0.0, 0.0, 0.25]
T_HEAD_US0 = np.array([[0.0, 1, 0, 0.005], [0, 0, -1, 0], [-1, 0, 0, -0.001], [0, 0, 0, 1]])
FAST = RefineOptions(max_rounds=1, gn_iterations=3,
                     base=BaseOptions(rigid_iterations=5, deform_iterations=3))


@pytest.fixture(scope="module")
def setup():
    p = default_patient()
    vol = tetrahedralize(p.liver, target_nodes=1600)
    pre = PreopModel(p.liver.vertices, p.liver.faces, vol.nodes, vol.tets,
                     p.tumours[0].vertices, p.tumours[0].faces, dict(p.landmarks),
                     *stacked_meshes([v.mesh for v in p.vessels]))
    model = DeformableModel(pre, n_controls=200)
    V = p.liver.vertices @ T_NOMINAL[:3, :3].T + T_NOMINAL[:3, 3]
    marks = {k: v @ T_NOMINAL[:3, :3].T + T_NOMINAL[:3, 3] for k, v in p.landmarks.items()}
    ann = ImageAnnotations(liver_silhouette(V, p.liver.faces, K, SIZE),
                           visible_polyline(marks["falciform"], V, p.liver.faces, K, SIZE),
                           visible_polyline(marks["ridge"], V, p.liver.faces, K, SIZE))
    # A probe lying 1 mm above the liver's nearest point, along the image x axis.
    k = int(np.argmin(V[:, 2]))
    tip = V[k] + np.array([0.0, 0.0, -0.006])
    xi = xi_from_axis(tip, np.array([1.0, 0.0, 0.0]))
    sil = silhouette_contour(tip, head_pose(xi, 0.0)[:3, 2], 0.005, 0.030, K)
    return model, ann, xi, sil.outline


def test_failed_base_is_reported(setup) -> None:
    model, ann, xi, contour = setup
    us = UltrasoundObservation(np.zeros((0, 2)), np.array([1e-4, 1e-4]), T_HEAD_US0)
    res = register(model, ImageAnnotations(), K, T_NOMINAL, contour, xi, us, options=FAST)
    assert not res.ok and res.reason == "base: no_silhouette"
    assert not res.show_ar
    np.testing.assert_array_equal(res.pose.T(), T_NOMINAL)


def test_no_ultrasound_tumour_is_flagged_and_theta_faces_the_liver(setup) -> None:
    model, ann, xi, contour = setup
    us = UltrasoundObservation(np.zeros((0, 2)), np.array([1e-4, 1e-4]), T_HEAD_US0)
    res = register(model, ann, K, T_NOMINAL, contour, xi, us, ProbeModel(), FAST)
    assert res.ok and "no_us_tumour" in res.flags
    assert res.e == 0.0
    # The transducer (+x of the head) faces the liver, which lies at +z (away from the camera).
    x_head = head_pose(res.xi, res.theta)[:3, 0]
    assert x_head[2] > 0.9
    back = theta_of(head_pose(res.xi, res.theta), res.xi)
    assert np.cos(back - res.theta) == pytest.approx(1.0, abs=1e-12)
    assert -np.pi <= res.theta <= np.pi
    assert set(res.rounds[0]) == {"C1", "C2", "C3", "C4", "C5", "C6"}
    assert res.rounds[0]["C3"] < 0.1  # the contour is the model's own outline
    assert res.tumour_cam.shape == model.preop.tumour_vertices.shape
    assert res.volume_ratio == pytest.approx(1.0, abs=RefineOptions().mismatch_volume)



def test_lup_branch_keeps_the_pose_whose_probe_touches_the_liver(setup) -> None:
    # A head tilted towards the camera, lying on the liver. C3 has a valley along tilts about
    # m = tip x h (LUP's ambiguity); a pose down the valley, off the liver, must be brought
    # back to the touching one, and the touching one kept.
    model, ann, _, _ = setup
    pose = model.rest_pose(T_NOMINAL)
    V = model.surface(pose)
    axis = np.array([1.0, 0.0, 0.6]) / np.linalg.norm([1.0, 0.0, 0.6])  # tip deepest
    probe = ProbeModel()
    gt = xi_from_axis(V[int(np.argmin(V[:, 2]))] + [0.0, 0.0, -0.0055], axis)
    us = UltrasoundObservation(np.zeros((0, 2)), np.array([1e-4, 1e-4]), T_HEAD_US0)
    contour = silhouette_contour(gt[2:], axis, probe.radius, probe.head_length, K).outline
    o = RefineOptions()
    prob = _Problem(model, ann, K, contour, us, probe, o)

    def gap_mm(xi: np.ndarray) -> float:
        return _contact_mm(prob, pose, xi, _best_theta(prob, pose, xi))

    g0 = gap_mm(gt)
    loose = 0.5  # px: the exact contour's valley rises faster than a noisy one's
    far = _lup_branch(prob, pose, gt, RefineOptions(contact_gap=1e-3 * g0 + 0.004,
                                                    lup_c3_tol_px=loose))
    assert prob.c3_mean_px(far) < prob.c3_mean_px(gt) + loose
    assert gap_mm(far) > g0 + 2.0  # down the valley, off the liver
    for start in (far, gt):
        back = _lup_branch(prob, pose, start, RefineOptions(contact_gap=1e-3 * g0,
                                                            lup_c3_tol_px=loose))
        ang = np.degrees(np.arccos(np.clip(head_pose(back, 0.0)[:3, 2] @ axis, -1.0, 1.0)))
        assert ang < 3.0 and np.linalg.norm(back[2:] - gt[2:]) < 0.0015


def test_a_probe_pose_that_does_not_fit_its_contour_is_not_used(setup) -> None:
    model, ann, xi, contour = setup
    us = UltrasoundObservation(np.zeros((0, 2)), np.array([1e-4, 1e-4]), T_HEAD_US0)
    res = register(model, ann, K, T_NOMINAL, contour + [25.0, 0.0], xi, us, ProbeModel(), FAST)
    assert res.ok and "probe_unreliable" in res.flags
    assert res.rounds[0]["C3"] > FAST.max_c3_px
    np.testing.assert_array_equal(res.pose.U, res.base_pose.U)


AXIS_X = np.array([1.0, 0.0, 0.0])


def _probe_through(c: np.ndarray) -> np.ndarray:
    """xi of a probe along the camera's x whose US plane (theta = 0, e = 0) passes through c,
    10 mm deep (the head's x, the transducer's depth, and z, its axis, span the plane)."""
    R = head_pose(xi_from_axis(np.zeros(3), AXIS_X), 0.0)[:3, :3]
    return xi_from_axis(c - R @ np.array([0.005 + 0.010, 0.0, -0.012]), AXIS_X)


def _observation(sl: terms.TumourSlice) -> UltrasoundObservation:
    """The US observation of a section: its samples in order around it, as the outline of a
    US mask is, at 0.1 mm per pixel."""
    d = sl.points - sl.points.mean(0)
    outline = sl.points[np.argsort(np.arctan2(d[:, 1], d[:, 0]))]
    scale_px = np.array([1e-4, 1e-4])
    return UltrasoundObservation(outline / scale_px, scale_px, T_HEAD_US0)


def _us_problem(setup, e_true: float, scale: float = 1.0, options: RefineOptions | None = None):
    """A probe whose US plane cuts the model tumour 10 mm deep; the US profile is the section
    of the (optionally scaled) tumour by the plane placed with the true extrinsic e_true."""
    model, ann, _, _ = setup
    pose = model.rest_pose(T_NOMINAL)
    tum = model.tumour(pose)
    c = tum.mean(0)
    xi = _probe_through(c)
    big = c + scale * (tum - c)
    sl = terms.slice_tumour(big, model.preop.tumour_faces, terms.T_cam_us(xi, 0.0, e_true,
                                                                           T_HEAD_US0))
    us = _observation(sl)
    contour = silhouette_contour(xi[2:], AXIS_X, 0.005, 0.030, K).outline
    prob = _Problem(model, ann, K, contour, us, ProbeModel(), options or RefineOptions())
    return prob, pose, xi


THESIS_DE = {"de_lambda7": 1.0, "de_lambda8": 0.0, "de_lambda9": 0.0}  # C7 + lambda3 C3
SECTION_DE = {"de_lambda7": 1.0, "de_lambda8": 3.0, "de_lambda9": 0.0}  # + 3 C8


def test_c9_or_c8_in_the_differential_evolution_recovers_the_extrinsic(setup) -> None:
    from algorithms.registration.refine import _de_step

    prob, pose, xi = _us_problem(setup, 0.002)
    for terms_ in ({}, SECTION_DE):
        _, _, e = _de_step(prob, pose, xi, 0.0, 0.0, RefineOptions(de_maxiter=15, **terms_),
                           seed=0)
        assert abs(e - 0.002) < 5e-4
    # The thesis objective (C7 + lambda3 C3) does not see e: C7 is centred in the plane.
    o7 = RefineOptions(de_maxiter=15, **THESIS_DE)
    _, _, e7 = _de_step(prob, pose, xi, 0.0, 0.0, o7, seed=0)
    assert abs(e7 - 0.002) > 1e-3


def test_c9_in_the_differential_evolution_corrects_a_biased_theta_more_than_c8(setup) -> None:
    # The demo's case in small: the US image cuts the true tumour 5 mm deep, the model tumour
    # lies 2 mm deeper in the image, and the DE starts from theta 8 deg off (C6's bias there).
    # C8 (in-plane centroids) is met by turning the plane to where the model tumour's section
    # lies; C9 (the profile's 3D distance to the model tumour) turns it back nearer the truth.
    from algorithms.registration.refine import _de_step

    model, ann, _, _ = setup
    rest = model.rest_pose(T_NOMINAL)
    tum = model.tumour(rest)
    c = tum.mean(0)
    xi = _probe_through(c)
    T = terms.T_cam_us(xi, 0.0, 0.0, T_HEAD_US0)
    n, v = T[:3, 2], T[:3, 1]
    cut = float(((c - tum) @ n).max()) - 0.005  # the true tumour's offset across the plane

    def shifted(offset: np.ndarray):
        T_s = T_NOMINAL.copy()
        T_s[:3, 3] += offset
        return model.rest_pose(T_s)

    sl = terms.slice_tumour(model.tumour(shifted(cut * n)), model.preop.tumour_faces, T)
    us = _observation(sl)
    contour = silhouette_contour(xi[2:], AXIS_X, 0.005, 0.030, K).outline
    pose = shifted(cut * n + 0.002 * v)

    def profile_off_mm(terms_: dict) -> float:
        """Mean distance of the profile placed at the DE's pose from its true place, mm."""
        o = RefineOptions(de_maxiter=15, **terms_)
        prob = _Problem(model, ann, K, contour, us, ProbeModel(), o)
        x, th, e = _de_step(prob, pose, xi, np.radians(8.0), 0.0, o, seed=0)
        moved = prob.profile_cam(x, th, e) - prob.profile_cam(xi, 0.0, 0.0)
        return 1e3 * float(np.linalg.norm(moved, axis=1).mean())

    assert profile_off_mm({}) < 2.0 < profile_off_mm(SECTION_DE)


def test_a_grown_tumour_is_flagged_by_its_depth_extent(setup) -> None:
    o = RefineOptions()
    for scale, flagged in ((1.0, False), (1.4, True)):
        prob, pose, xi = _us_problem(setup, 0.0, scale)
        ratio = prob.depth_ratio(prob.model.tumour(pose), xi, 0.0, 0.0)
        assert ratio == pytest.approx(scale, rel=0.1)
        # the size test alone (C7 below its threshold, as for a tumour the border cuts)
        assert bool(tumour_mismatch(0.0, ratio, o)) == flagged
    assert not tumour_mismatch(0.5, None, o) and tumour_mismatch(2.0, None, o)
    # A 3 mm wide strip of the profile (a tumour the lateral border cuts) spans its whole
    # depth but is too narrow to be sized.
    u = prob.profile[:, 0]
    prob.profile = prob.profile[np.abs(u - np.median(u)) < 0.0015]
    assert np.ptp(prob.profile[:, 1]) > o.mismatch_min_extent
    assert prob.depth_ratio(prob.model.tumour(pose), xi, 0.0, 0.0) is None
    assert not prob.sized
    # Its volume is not tested (None), its growth still is.
    assert not tumour_mismatch(0.0, None, o, None) and tumour_mismatch(0.0, None, o, None, 1.3)


def test_a_grown_tumour_is_deeper_than_every_cut_of_the_preop_tumour(setup) -> None:
    o = RefineOptions()
    for scale in (1.0, 1.4):
        prob, pose, xi = _us_problem(setup, 0.0, scale)
        tum = prob.model.tumour(pose)
        # The plane cuts the tumour through its centre, near its deepest cut.
        assert prob.section_ratio(tum, xi, 0.0, 0.0) == pytest.approx(scale, rel=0.05)
        # A registration that inflated the model tumour to fit does not hide the growth:
        # the ratio is to the preop tumour's shape, placed where the registered one is.
        c = tum.mean(0)
        assert prob.section_ratio(c + scale * (tum - c), xi, 0.0, 0.0) == pytest.approx(
            prob.section_ratio(tum, xi, 0.0, 0.0), rel=1e-6)
        assert tumour_mismatch(0.0, None, o, None, prob.section_ratio(tum, xi, 0.0, 0.0)) == (
            scale > 1.0)
    # Where the registered plane cuts the tumour does not matter, only its orientation: a
    # plane 5 mm off, or one that misses the tumour, gives the same ratio.
    for off in (0.005, 0.05):
        moved = xi.copy()
        moved[2:] += off * terms.T_cam_us(xi, 0.0, 0.0, T_HEAD_US0)[:3, 2]
        assert prob.section_ratio(tum, moved, 0.0, 0.0) == pytest.approx(
            prob.section_ratio(tum, xi, 0.0, 0.0), rel=1e-3)


def test_without_the_refinement_loop_no_tumour_mismatch_is_claimed(setup) -> None:
    # Lines 1-4 never fit the ultrasound, so they cannot tell a grown tumour from the
    # start's misalignment: the depth ratio is reported, the flag is not raised.
    model, ann, _, _ = setup
    prob, _, xi = _us_problem(setup, 0.0, scale=1.4)
    # (this synthetic probe lies inside the liver: let the contact step run anyway)
    o = RefineOptions(max_rounds=0, lup_tilts_deg=0.0, max_penetration=1.0)
    res = register(model, ann, K, T_NOMINAL, prob.contour, xi, prob.us, ProbeModel(),
                   options=o)
    assert res.ok and res.depth_ratio is not None and res.depth_ratio > 1.25
    assert "tumour_mismatch" not in res.flags
    # The same numbers after a refinement would be flagged.
    assert tumour_mismatch(res.rounds[-1]["C7"], res.depth_ratio, o)


def test_a_theta_from_the_shaft_replaces_c6_and_the_lup_branch(setup) -> None:
    model, ann, xi, contour = setup
    us = UltrasoundObservation(np.zeros((0, 2)), np.array([1e-4, 1e-4]), T_HEAD_US0)
    o = RefineOptions(max_rounds=0, lup_tilts_deg=12.0, contact_gap=0.004,
                      base=BaseOptions(rigid_iterations=5, deform_iterations=3))
    c6 = register(model, ann, K, T_NOMINAL, contour, xi, us, ProbeModel(), o)
    given = c6.theta + 0.3
    res = register(model, ann, K, T_NOMINAL, contour, xi, us, ProbeModel(), o, theta0=given)
    assert res.ok and res.theta == pytest.approx(given)
    assert not np.allclose(c6.xi, xi)  # line 2.5 moves LUP's pose ...
    np.testing.assert_array_equal(res.xi, xi)  # ... and is left out with LUP*'s
    # C6 is still reported, and it is worse away from its own minimum.
    assert res.rounds[-1]["C6"] > c6.rounds[-1]["C6"]


def test_c4_tolerates_an_indentation_up_to_indent_tol(setup) -> None:
    model, ann, xi, contour = setup
    pose = model.rest_pose(T_NOMINAL)
    us = UltrasoundObservation(np.zeros((0, 2)), np.array([1e-4, 1e-4]), T_HEAD_US0)
    deeper = xi.copy()
    deeper[4] += 0.004  # the probe, 1 mm above the liver, now 3 mm into it
    for tol, pushed in ((0.0, True), (0.005, False)):
        prob = _Problem(model, ann, K, contour, us, ProbeModel(), RefineOptions(indent_tol=tol))
        theta = _best_theta(prob, pose, deeper)
        assert -4.0 < _contact_mm(prob, pose, deeper, theta) < -2.0
        r4 = prob.contact_blocks(deeper, theta, 0.0, False)(pose, False)[0].r
        assert bool(r4.max() > 1e-4) == pushed  # m


def test_a_probe_deep_in_the_base_model_is_not_used(setup) -> None:
    model, ann, xi, contour = setup
    us = UltrasoundObservation(np.zeros((0, 2)), np.array([1e-4, 1e-4]), T_HEAD_US0)
    deep = xi.copy()
    deep[4] += 0.015
    o = RefineOptions(max_rounds=1, gn_iterations=3, lup_tilts_deg=0.0,
                      base=BaseOptions(rigid_iterations=5, deform_iterations=3))
    tip = deep[2:]
    c = silhouette_contour(tip, head_pose(deep, 0.0)[:3, 2], 0.005, 0.030, K).outline
    res = register(model, ann, K, T_NOMINAL, c, deep, us, ProbeModel(), o)
    assert res.ok and "probe_unreliable" in res.flags
    np.testing.assert_array_equal(res.pose.U, res.base_pose.U)


def test_e_keeps_the_aperture_on_the_head() -> None:
    from algorithms.registration.refine import e_range

    probe = ProbeModel(radius=0.005, head_length=0.030, transducer_length=0.028, us_start=0.001)
    # 28 mm image on the 30 mm head from 1 mm behind the tip: e in [-1, +1] mm
    lo, hi = e_range(probe, np.array([0.028, 0.06]), (-0.005, 0.005))
    assert lo == pytest.approx(-0.001) and hi == pytest.approx(0.001)
    lo, hi = e_range(probe, np.array([0.024, 0.06]), (-0.005, 0.005))
    assert lo == pytest.approx(-0.001) and hi == pytest.approx(0.005)
    assert e_range(probe, None, (-0.005, 0.005)) == (-0.005, 0.005)


def test_c9_brings_back_a_tumour_displaced_across_the_us_plane(setup) -> None:
    # The US plane cuts the true tumour through its centre; the model tumour lies 3 mm off
    # the plane. C8 (in-plane centroids) cannot see that; C9 pulls the tumour back onto the
    # plane through its centre.
    from algorithms.registration.solver import levenberg_marquardt

    prob, pose, xi = _us_problem(setup, 0.0)
    n = terms.T_cam_us(xi, 0.0, 0.0, T_HEAD_US0)[:3, 2]
    c_true = prob.model.tumour(pose).mean(0)
    T_off = T_NOMINAL.copy()
    T_off[:3, 3] += 0.003 * n
    start = prob.model.rest_pose(T_off)

    def offset_mm(p) -> float:
        return 1e3 * float(n @ (prob.model.tumour(p).mean(0) - c_true))

    assert offset_mm(start) == pytest.approx(3.0, abs=1e-6)
    c8 = prob.contact_blocks(xi, 0.0, 0.0, with_tumour=True)
    after8, _ = levenberg_marquardt(prob.model, start, lambda p, j=True: c8(p, j)[2:],
                                    w1=100.0, free="deform", max_iter=8)
    assert abs(offset_mm(after8)) > 2.5
    c9 = prob.c9_blocks(xi, 0.0, 0.0, 3.0 / len(prob.profile))
    after9, _ = levenberg_marquardt(prob.model, start, c9, w1=100.0, free="deform", max_iter=8)
    assert abs(offset_mm(after9)) < 1.5  # the rest is taken up by deforming the tumour
    assert prob.costs(after9, xi, 0.0, 0.0)["C9"] < 0.1


def test_a_tumour_the_refinement_had_to_inflate_is_flagged(setup) -> None:
    # C9 fits the model tumour's surface to the US profile; for a grown tumour (1.4x) the
    # deformation inflates the model tumour, which the near-incompressible liver does not.
    from algorithms.registration.solver import levenberg_marquardt

    o = RefineOptions()
    ratios = {}
    for scale in (1.0, 1.4):
        prob, pose, xi = _us_problem(setup, 0.0, scale)
        c9 = prob.c9_blocks(xi, 0.0, 0.0, o.lambda9 / len(prob.profile))
        fitted, _ = levenberg_marquardt(prob.model, pose, c9, w1=100.0, free="deform",
                                        max_iter=8)
        F = prob.tfaces
        ratios[scale] = (enclosed_volume(prob.model.tumour(fitted), F)
                         / enclosed_volume(prob.model.preop.tumour_vertices, F))
    assert abs(ratios[1.0] - 1.0) < o.mismatch_volume < ratios[1.4] - 1.0
    assert not tumour_mismatch(0.0, None, o, ratios[1.0])
    assert tumour_mismatch(0.0, None, o, ratios[1.4])
    assert tumour_mismatch(0.0, None, o, 1.0 - 2 * o.mismatch_volume)


def _cava_walls(setup, e_true: float):
    """A probe whose US plane (theta = 0) cuts the model's vena cava (vessel 0, a straight
    tube crossing the plane at right angles), and the section's wall at 0.1 mm per pixel,
    as the image made with the true extrinsic e_true shows it."""
    model, ann, _, _ = setup
    pose = model.rest_pose(T_NOMINAL)
    pre = model.preop
    faces = pre.vessel_faces[pre.vessel_of_face == 0]
    V = model.vessels(pose)
    xi = _probe_through(V[np.unique(faces)].mean(0))
    sl = terms.slice_tumour(V, faces, terms.T_cam_us(xi, 0.0, e_true, T_HEAD_US0))
    us = _observation(sl)
    return model, ann, pose, xi, UltrasoundObservation(np.zeros((0, 2)), us.scale, T_HEAD_US0,
                                                        vessel_walls_px=((0, us.profile_px),))


def test_c10_is_the_distance_of_the_vessel_walls_to_their_model_vessel(setup) -> None:
    model, ann, pose, xi, us = _cava_walls(setup, 0.0)
    contour = silhouette_contour(xi[2:], AXIS_X, 0.005, 0.030, K).outline
    prob = _Problem(model, ann, K, contour, us, ProbeModel(), RefineOptions())
    assert prob.has_vessels and not prob.has_tumour
    assert np.ptp(prob.walls[0][2], axis=0).min() > 0.015  # the cava's ~21 mm section
    surfaces = prob.vessel_surfaces(pose)
    assert prob.c10_mm(surfaces, xi, 0.0, 0.0) < 0.1
    # e shifts the section 2 mm along the head axis, in the plane: the circle's points then
    # lie (2 / pi) 2 mm from the tube on average.
    assert prob.c10_mm(surfaces, xi, 0.0, 0.002) == pytest.approx(4.0 / np.pi, abs=0.15)
    assert prob.costs(pose, xi, 0.0, 0.0)["C10"] < 0.1
    # Named as another vessel, the wall lies far from it: C10 leaves it out.
    wrong = UltrasoundObservation(us.profile_px, us.scale, T_HEAD_US0,
                                  vessel_walls_px=((2, us.vessel_walls_px[0][1]),))
    prob2 = _Problem(model, ann, K, contour, wrong, ProbeModel(), RefineOptions())
    assert prob2.drop_far_vessels(pose, xi, 0.0, 0.0, gate_mm=20.0) == [2]
    assert not prob2.has_vessels and prob.drop_far_vessels(pose, xi, 0.0, 0.0, 20.0) == []


def test_c10_brings_back_a_vessel_displaced_in_the_us_plane(setup) -> None:
    # The model lies 2 mm off the cava's wall, along the image's depth: the LM on C10 (the
    # Jacobians through the model's deformation) brings the model's cava back onto it.
    from algorithms.registration.solver import levenberg_marquardt

    model, ann, pose, xi, us = _cava_walls(setup, 0.0)
    contour = silhouette_contour(xi[2:], AXIS_X, 0.005, 0.030, K).outline
    prob = _Problem(model, ann, K, contour, us, ProbeModel(), RefineOptions())
    T_off = T_NOMINAL.copy()
    T_off[:3, 3] += 0.002 * terms.T_cam_us(xi, 0.0, 0.0, T_HEAD_US0)[:3, 1]
    start = model.rest_pose(T_off)
    c10 = prob.c10_blocks(xi, 0.0, 0.0, 1.0 / prob.n_wall)
    before = prob.c10_mm(prob.vessel_surfaces(start), xi, 0.0, 0.0)
    after, _ = levenberg_marquardt(model, start, c10, w1=100.0, free="deform", max_iter=8)
    assert before > 1.0 and prob.c10_mm(prob.vessel_surfaces(after), xi, 0.0, 0.0) < 0.2


def test_a_vessel_far_from_its_model_is_left_out_and_flagged(setup) -> None:
    model, ann, xi, contour = setup
    circle = 30.0 * np.c_[np.cos(np.arange(0, 6.28, 0.05)), np.sin(np.arange(0, 6.28, 0.05))]
    us = UltrasoundObservation(np.zeros((0, 2)), np.array([1e-4, 1e-4]), T_HEAD_US0,
                               vessel_walls_px=((3, circle + [0.0, 100.0]),))
    res = register(model, ann, K, T_NOMINAL, contour, xi, us, ProbeModel(), FAST)
    assert res.ok and {"no_us_tumour", "vessel_far"} <= set(res.flags)
    assert "C10" not in res.rounds[-1]


def test_blocks_of_one_name_add_up_in_the_solver_cost(setup) -> None:
    from algorithms.registration.solver import Block, _evaluate

    model = setup[0]
    blocks = [Block("C10", 2.0, np.array([1.0, 1.0]), None), Block("C10", 1.0, np.array([3.0]),
                                                                      None)]
    total, costs, _ = _evaluate(model, model.rest_pose(T_NOMINAL), lambda p, j: blocks, 0.0)
    assert costs["C10"] == total == 2.0 * 2 + 9.0


def test_the_observation_checks_its_coupled_columns() -> None:
    with pytest.raises(ValueError, match="coupled_columns"):
        UltrasoundObservation(np.zeros((0, 2)), np.array([1e-4, 1e-4]), T_HEAD_US0, (20, 30),
                              coupled_columns=np.ones(19, bool))
    us = UltrasoundObservation(np.zeros((0, 2)), np.array([1e-4, 1e-4]), T_HEAD_US0, (20, 30),
                               coupled_columns=np.arange(20) < 10)
    assert us.fov.contains(np.array([[5e-4, 1e-3], [1.5e-3, 1e-3]])).tolist() == [True, False]


def test_the_preop_model_checks_its_vessels(setup) -> None:
    pre = setup[0].preop
    with pytest.raises(ValueError, match="vessel_of_face"):
        PreopModel(pre.liver_vertices, pre.liver_faces, pre.tet_nodes, pre.tets,
                   pre.tumour_vertices, pre.tumour_faces, pre.landmarks, pre.vessel_vertices,
                   pre.vessel_faces, pre.vessel_of_face[:-1])


def test_round_one_tries_the_tumour_on_the_other_side_of_the_us_plane(setup) -> None:
    # The US plane cuts the true tumour (the model at rest, 32 mm across) 6 mm off its
    # centre. A model tumour deformed onto the other side matches the profile nearly as
    # well: line 9 (C2 + C9, on a soft model that lets the tumour move) stays there.
    # Mirrored back across the plane it needs less deformation, and its line-9 cost is lower.
    from algorithms.registration.base import c2_blocks
    from algorithms.registration.refine import _other_side, _shift_tumour
    from algorithms.registration.solver import levenberg_marquardt

    model, ann, _, _ = setup
    rest = model.rest_pose(T_NOMINAL)
    c = model.tumour(rest).mean(0)
    n = terms.T_cam_us(_probe_through(c), 0.0, 0.0, T_HEAD_US0)[:3, 2]
    xi = _probe_through(c + 0.006 * n)
    T = terms.T_cam_us(xi, 0.0, 0.0, T_HEAD_US0)
    us = _observation(terms.slice_tumour(model.tumour(rest), model.preop.tumour_faces, T))
    contour = silhouette_contour(xi[2:], AXIS_X, 0.005, 0.030, K).outline
    o = RefineOptions()
    o = replace(o, base=replace(o.base, c1_weight=1.0))
    prob = _Problem(model, ann, K, contour, us, ProbeModel(), o)
    fn = prob.combined(c2_blocks(model, ann, K, o.lambda2, o.base.px_scale)[0],
                       prob.c9_blocks(xi, 0.0, 0.0, o.lambda9 / len(prob.profile)))

    def offset_mm(p) -> float:
        return 1e3 * float(n @ (model.tumour(p).mean(0) - T[:3, 3]))

    def line9(start):
        return levenberg_marquardt(model, start, fn, w1=o.base.c1_weight,
                                   max_iter=o.gn_iterations)

    assert offset_mm(rest) == pytest.approx(-6.0, abs=1e-6)
    wrong, hist = line9(_shift_tumour(model, rest, 0.009 * n))
    assert offset_mm(wrong) > 2.0  # line 9 alone keeps the wrong side
    kept, _, mirrored = _other_side(prob, wrong, xi, 0.0, 0.0, fn, o, hist)
    assert mirrored and offset_mm(kept) < -4.0
    # From the true side, the mirrored start loses.
    right, hist = line9(rest)
    kept, _, mirrored = _other_side(prob, right, xi, 0.0, 0.0, fn, o, hist)
    assert not mirrored and offset_mm(kept) < -4.0
    # A tumour near the plane has no other side to try.
    near = replace(o, mirror_min_mm=10.0)
    assert _other_side(prob, right, xi, 0.0, 0.0, fn, near, hist)[0] is right


def test_shifting_the_tumour_controls_moves_the_tumour_rigidly(setup) -> None:
    from algorithms.registration.refine import _shift_tumour

    model = setup[0]
    rest = model.rest_pose(T_NOMINAL)
    shift = np.array([0.002, -0.003, 0.001])
    moved = _shift_tumour(model, rest, shift)
    np.testing.assert_allclose(model.tumour(moved) - model.tumour(rest),
                               np.broadcast_to(shift, (len(model.preop.tumour_vertices), 3)),
                               atol=1e-12)
    # The tissue about it follows less, the rest of the liver not at all.
    d = np.linalg.norm(model.surface(moved) - model.surface(rest), axis=1)
    assert d.max() <= np.linalg.norm(shift) + 1e-12 and np.mean(d == 0.0) > 0.25
