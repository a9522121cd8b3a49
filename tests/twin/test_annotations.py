"""Image annotations from GT and the registration case gathered from a twin."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from twin.annotations import (
    AnnotationNoise,
    OutlineNoise,
    liver_silhouette,
    offset_outline,
    perturb,
    project_pinhole,
    registration_case,
    tumour_profile,
    vessel_walls,
    visible_polyline,
)
from twin.ultrasound.geometry import UltrasoundGeometry
from twin.ultrasound.labels import Label
from twin.ultrasound.probe import UltrasoundProbe

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
_S = trimesh.creation.icosphere(subdivisions=4)
R, C = 0.04, np.array([0.01, -0.005, 0.25])
V = np.asarray(_S.vertices) * R + C
F = np.asarray(_S.faces, dtype=np.int64)


def test_pinhole_projection() -> None:
    uv = project_pinhole(np.array([[0.1, -0.05, 0.5]]), K)
    np.testing.assert_allclose(uv, [[320 + 120, 240 - 60]])


def test_silhouette_of_a_sphere_is_its_image_circle() -> None:
    lines = liver_silhouette(V, F, K, SIZE, spacing_px=3.0)
    assert len(lines) == 1
    pts = lines[0]
    # Exact image of a sphere: a conic; at this small off-axis angle within 1 px of the
    # circle of radius f tan(asin(R/|C|)) about the image of the centre.
    rad = 600 * np.tan(np.arcsin(R / np.linalg.norm(C)))
    centre = project_pinhole(C[None], K)[0]
    d = np.linalg.norm(pts - centre, axis=1)
    assert np.abs(d - rad).max() < 1.5
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).mean() == pytest.approx(3.0, rel=0.1)


def test_silhouette_drops_the_image_border() -> None:
    moved = V + [0.09, 0.0, 0.0]  # partly out of the image on the right
    lines = liver_silhouette(moved, F, K, SIZE)
    pts = np.vstack(lines)
    assert pts[:, 0].max() < SIZE[0] - 4
    assert len(liver_silhouette(V + [0, 0, -1.0], F, K, SIZE)) == 0  # behind the camera


def test_visible_polyline_front_and_back() -> None:
    a = np.linspace(-1.0, 1.0, 30)
    front = C + R * np.column_stack([np.sin(a), np.zeros(30), -np.cos(a)])  # facing the camera
    back = C + R * np.column_stack([np.sin(a), np.zeros(30), np.cos(a)])
    f = visible_polyline(front, V, F, K, SIZE, spacing_px=2.0)
    assert len(f) == 1 and len(f[0]) > 20
    assert visible_polyline(back, V, F, K, SIZE) == []


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 3.0), st.floats(0.0, 0.5))
def test_perturb_is_seeded_and_has_the_asked_noise_and_gaps(seed: int, sigma: float,
                                                             gaps: float) -> None:
    line = np.column_stack([np.arange(400.0), np.zeros(400)])
    noise = AnnotationNoise(sigma_px=sigma, gap_fraction=gaps, n_gaps=2)
    a = perturb([line], noise, np.random.default_rng(seed))
    b = perturb([line], noise, np.random.default_rng(seed))
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    kept = sum(len(x) for x in a)
    assert 400 * (1 - gaps) - 4 <= kept <= 400
    if sigma > 0.5:
        y = np.concatenate([x[:, 1] for x in a])
        assert np.std(y) == pytest.approx(sigma, rel=0.3)


def test_tumour_profile_of_a_disc() -> None:
    m = np.zeros((100, 120), bool)
    yy, xx = np.mgrid[:100, :120]
    m[(xx - 60) ** 2 + (yy - 40) ** 2 <= 15**2] = True
    p = tumour_profile(m)
    np.testing.assert_allclose(p.mean(0), [60, 40], atol=0.5)
    np.testing.assert_allclose(np.linalg.norm(p - [60, 40], axis=1), 15, atol=1.0)
    assert tumour_profile(np.zeros((10, 10), bool)).shape == (0, 2)


def _disc(shape: tuple[int, int], u: float, v: float, r: float) -> np.ndarray:
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    return (xx - u) ** 2 + (yy - v) ** 2 <= r**2


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.5, 4.0), st.floats(5.0, 40.0))
def test_outline_noise_is_a_smooth_normal_offset_of_the_asked_rms(seed: int, sigma: float,
                                                                  corr: float) -> None:
    exact = tumour_profile(_disc((200, 200), 100, 100, 60))
    noise = OutlineNoise(sigma, corr)
    p = tumour_profile(_disc((200, 200), 100, 100, 60), noise, np.random.default_rng(seed))
    np.testing.assert_array_equal(
        p, offset_outline(exact, noise, np.random.default_rng(seed)))  # seeded
    # Along the normal (the radius, 60 px): the offset from the pixel circle has the asked
    # RMS (the pixel outline's own 0.5 px steps aside).
    d = np.linalg.norm(p - 100, axis=1) - np.linalg.norm(exact - 100, axis=1)
    assert np.sqrt(np.mean(d**2)) == pytest.approx(sigma, rel=0.1)
    # Smooth: neighbours move together, the more so the longer the correlation.
    assert np.sqrt(np.mean(np.diff(d) ** 2)) < 2.5 * sigma / corr
    np.testing.assert_array_equal(tumour_profile(_disc((200, 200), 100, 100, 60)), exact)
    with pytest.raises(ValueError):
        OutlineNoise(-1.0)


def test_outline_noise_leaves_the_image_edge_where_it_is() -> None:
    # A disc cut by the image's left border and by uncoupled columns from 130 on: the mask
    # stops there, and that part of its outline is the image's edge, traced exactly.
    coupled = np.arange(200) < 130
    m = _disc((200, 200), 60, 100, 80) & coupled[None, :]
    exact = tumour_profile(m)
    p = tumour_profile(m, OutlineNoise(3.0), np.random.default_rng(1), coupled)
    edge = (exact[:, 0] == 0) | (exact[:, 0] == 129)
    assert edge.sum() > 100
    np.testing.assert_array_equal(p[edge], exact[edge])
    assert np.sqrt(np.mean(np.sum((p - exact)[~edge] ** 2, axis=1))) > 2.0


def test_vessel_walls_are_the_outline_parts_that_border_parenchyma() -> None:
    lab = np.full((120, 160), Label.PARENCHYMA, np.uint8)
    yy, xx = np.mgrid[:120, :160]

    def disc(u: float, v: float, r: float) -> np.ndarray:
        return (xx - u) ** 2 + (yy - v) ** 2 <= r**2

    lab[disc(40, 30, 10)] = Label.VESSEL  # vessel 0, all inside the liver
    lab[disc(60, 75, 10) & (yy < 80)] = Label.VESSEL + 2  # leaves the liver at row 80
    lab[yy >= 80] = Label.BACKGROUND
    lab[disc(110, 48, 8)] = Label.VESSEL + 1  # runs into a tumour
    lab[disc(110, 30, 12)] = Label.TUMOUR
    lab[disc(150, 10, 2)] = Label.VESSEL  # under min_area_px
    walls = vessel_walls(lab)
    assert sorted(i for i, _ in walls) == [0, 1, 2]
    w = {i: p for i, p in walls}
    # The whole outline of the section inside the liver, on its circle.
    np.testing.assert_allclose(np.linalg.norm(w[0] - [40, 30], axis=1), 10, atol=1.0)
    assert len(w[0]) > 0.9 * len(tumour_profile(disc(40, 30, 10)))
    # Not the liver's boundary, nor the tumour's, but the rest of the circle.
    np.testing.assert_allclose(np.linalg.norm(w[2] - [60, 75], axis=1), 10, atol=1.0)
    assert w[2][:, 1].max() == 78 and w[2][:, 1].min() == 65  # row 79 borders the background
    assert np.linalg.norm(w[1] - [110, 30], axis=1).min() > 12.5
    np.testing.assert_allclose(np.linalg.norm(w[1] - [110, 48], axis=1), 8, atol=1.0)
    assert vessel_walls(np.full((10, 10), Label.PARENCHYMA, np.uint8)) == ()
    # Elements from column 100 on are not coupled: the image shows nothing there, and the
    # walls next to it are not walls either.
    coupled = np.arange(160) < 100
    w2 = dict(vessel_walls(lab, coupled))
    assert sorted(w2) == [0, 2]
    np.testing.assert_array_equal(w2[0], w[0])
    lab[:, 45:] = Label.PARENCHYMA
    lab[disc(40, 30, 10)] = Label.VESSEL
    half = dict(vessel_walls(lab, np.arange(160) < 40))[0]  # a section cut by the coupling
    assert half[:, 0].max() == 38 and len(half) < 0.6 * len(w[0])
    # With outline noise the same wall points are kept, each moved off the circle.
    noisy = dict(vessel_walls(lab, np.arange(160) < 40, noise=OutlineNoise(2.0)))[0]
    assert noisy.shape == half.shape
    r = np.linalg.norm(noisy - [40, 30], axis=1) - np.linalg.norm(half - [40, 30], axis=1)
    assert 0.5 < np.sqrt(np.mean(r**2)) < 4.0


def test_registration_case_from_the_twin(twin, renderer) -> None:
    twin.reset()
    frame = renderer.render()
    us = UltrasoundProbe(twin).frame()
    case = registration_case(twin, frame, us, 0)
    # The default start: probe in the air, so no tumour (nor vessel) in the ultrasound image.
    assert case.us_profile_px.shape == (0, 2) and case.us_vessel_walls_px == ()
    np.testing.assert_array_equal(case.us_coupled_columns, us.coupled_elements)
    assert not us.coupled_elements.any() and (us.seen_tumour_ids == -1).all()
    # The preop vessels as one mesh, each face naming its vessel.
    vessels = twin.patient.vessels
    assert len(case.vessel_of_face) == len(case.vessel_faces) == sum(
        len(v.mesh.faces) for v in vessels)
    for i, v in enumerate(vessels):
        np.testing.assert_array_equal(
            case.vessel_vertices[case.vessel_faces[case.vessel_of_face == i]],
            v.mesh.vertices[v.mesh.faces])
    assert case.mask_head.shape == (case.image_size[1], case.image_size[0])
    assert len(case.silhouette) >= 1
    # Noise-free landmarks lie on the projected GT landmark polylines.
    for name in ("falciform", "ridge"):
        for line in getattr(case, name):
            gt = project_pinhole(case.gt_landmarks[name], case.K)
            d = np.min(np.linalg.norm(line[:, None] - gt[None], axis=2), axis=1)
            seg = np.linalg.norm(np.diff(gt, axis=0), axis=1).max()
            assert d.max() <= seg / 2 + 0.5
    # Silhouette points lie on the image of the GT surface (within the vertex spacing).
    uv = project_pinhole(case.gt_liver_vertices, case.K)
    sil = np.vstack(case.silhouette)
    d = np.min(np.linalg.norm(sil[:, None] - uv[None], axis=2), axis=1)
    assert np.median(d) < 3.0
    # Without deformation the GT surface is the nominal placement of the preop model.
    T = case.T_cam_preop_nominal
    nominal = case.liver_vertices @ T[:3, :3].T + T[:3, 3]
    assert np.linalg.norm(nominal - case.gt_liver_vertices, axis=1).mean() < 2e-3
    # A true extrinsic e: the case keeps the nominal us -> head (e = 0) and gives e as GT.
    g = UltrasoundGeometry(width=0.024, n_u=220, extrinsic_e=0.002)
    shifted = registration_case(twin, frame, UltrasoundProbe(twin, g).frame(), 0, g)
    assert shifted.gt_e == 0.002 and case.gt_e == 0.0
    assert shifted.us_image_size == (220, 384) and case.us_image_size == (256, 384)
    np.testing.assert_allclose(shifted.T_head_us0, case.T_head_us0)
    np.testing.assert_allclose(UltrasoundProbe(twin, g).T_head_us[:3, 3]
                               - shifted.T_head_us0[:3, 3], [0.0, 0.0, -0.002])
    noisy = registration_case(twin, frame, us, 0, noise=AnnotationNoise(2.0, 0.2),
                              rng=np.random.default_rng(1))
    assert sum(map(len, noisy.silhouette)) < sum(map(len, case.silhouette))
