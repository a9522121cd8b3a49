"""Ultrasound image geometry and the exact mesh sections, on synthetic meshes (no twin)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from twin.anatomy import VolumeMesh, signed_distance
from twin.anatomy.primitives import ellipsoid_mesh
from twin.anatomy.volume import boundary_faces
from twin.config import ProbeGeometry
from twin.transforms import apply_T, inv_T, make_T
from twin.ultrasound import UltrasoundGeometry
from twin.ultrasound.labels import to_plane_px
from twin.ultrasound.slicing import section_band, section_contours, section_mask, tet_section


def test_T_head_us_frames_and_scales() -> None:
    g = UltrasoundGeometry(extrinsic_e=0.002)
    probe = ProbeGeometry()
    T = g.T_head_us(probe)
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # Pixel (0, 0) on the transducer face, tip_offset + e behind the tip centre.
    np.testing.assert_allclose(T[:3, 3], [probe.radius, 0.0, -0.003])
    # u runs from the tip towards the articulation (head -z), v into tissue (head +x),
    # and the plane is the head's x-z plane (normal +-y).
    np.testing.assert_allclose(R[:, 0], [0, 0, -1])
    np.testing.assert_allclose(R[:, 1], [1, 0, 0])
    assert abs(R[1, 2]) == 1.0
    s = g.scale
    np.testing.assert_allclose(s, [0.028 / 255, 0.060 / 383])
    last = T @ np.array([(g.n_u - 1) * s[0], (g.n_v - 1) * s[1], 0.0, 1.0])
    np.testing.assert_allclose(last[:3], [probe.radius + 0.060, 0.0, -0.003 - 0.028])
    UltrasoundGeometry().check_probe(ProbeGeometry())  # the defaults fit the default probe


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"depth": 0.0}, "depth must be > 0"),
        ({"width": -0.01}, "width must be > 0"),
        ({"depth": 60.0}, "in mm"),
        ({"n_u": 1}, "integer >= 2"),
        ({"n_v": 10.5}, "integer >= 2"),
        ({"coupling_gap": -1e-3}, "coupling_gap"),
        ({"width": float("nan")}, "finite"),
    ],
)
def test_bad_geometry_refused(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        UltrasoundGeometry(**kwargs)


@pytest.mark.parametrize(
    ("geometry", "match"),
    [
        (UltrasoundGeometry(width=0.040), "longer than the probe head"),
        (UltrasoundGeometry(width=0.029), "exceeds the transducer"),
        (UltrasoundGeometry(extrinsic_e=-0.002), "leaves the head"),
        (UltrasoundGeometry(extrinsic_e=0.0015), "leaves the head"),
    ],
)
def test_geometry_the_probe_cannot_make_is_refused(geometry, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        geometry.check_probe(ProbeGeometry())


def test_a_40mm_image_needs_a_long_head() -> None:
    UltrasoundGeometry(width=0.040).check_probe(
        ProbeGeometry(head_length=0.045, transducer_length=0.040))


def _random_plane(rng: np.random.Generator, centre: np.ndarray, shape, scale, offset: float):
    R = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
    uv0 = np.array([shape[1] * rng.uniform(0.3, 0.7), shape[0] * rng.uniform(0.3, 0.7)])
    p_us = np.array([uv0[0] * scale[0], uv0[1] * scale[1], offset])
    return make_T(R, centre - R @ p_us)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), offset=st.floats(-0.8, 0.8))
def test_section_mask_is_exact_at_pixel_centres(seed: int, offset: float) -> None:
    rng = np.random.default_rng(seed)
    axes = rng.uniform(0.004, 0.012, 3)
    mesh = ellipsoid_mesh(np.zeros(3), axes, Rotation.random(random_state=seed).as_matrix())
    shape, scale = (90, 70), np.array([3e-4, 4e-4])
    T_world_us = _random_plane(rng, np.zeros(3), shape, scale, offset * axes.min())
    pts = to_plane_px(inv_T(T_world_us), scale, mesh.vertices)
    mask = section_mask(pts, mesh.faces, shape)
    j, i = np.mgrid[: shape[0], : shape[1]]
    X = apply_T(T_world_us, np.column_stack([i.ravel() * scale[0], j.ravel() * scale[1],
                                             np.zeros(i.size)]))
    sd = signed_distance(X, mesh).reshape(shape)
    clear = np.abs(sd) > 1e-9  # pixel centres on the surface may go either way
    np.testing.assert_array_equal(mask[clear], (sd < 0)[clear])
    # The exact contours enclose the same area as the mask, to the grid's resolution.
    loops = section_contours(pts, mesh.faces)
    area = sum(0.5 * abs(np.dot(c[:, 0], np.roll(c[:, 1], 1))
                         - np.dot(c[:, 1], np.roll(c[:, 0], 1))) for c in loops)
    inside_image = all(np.all((c >= 0) & (c <= np.array(shape[::-1]) - 1)) for c in loops)
    if mask.sum() > 200 and inside_image:
        assert mask.sum() == pytest.approx(area, rel=0.1)


@pytest.mark.parametrize("seed", range(4))
def test_section_band_is_the_mask_on_the_rows_it_spans(seed: int) -> None:
    rng = np.random.default_rng(seed)
    axes = rng.uniform(0.004, 0.012, 3)
    mesh = ellipsoid_mesh(np.zeros(3), axes, Rotation.random(random_state=seed).as_matrix())
    shape, scale = (90, 70), np.array([3e-4, 4e-4])
    T_world_us = _random_plane(rng, np.zeros(3), shape, scale, 0.3 * axes.min())
    pts = to_plane_px(inv_T(T_world_us), scale, mesh.vertices)
    mask = section_mask(pts, mesh.faces, shape)
    r0, band = section_band(pts, mesh.faces, shape)
    rows = np.flatnonzero(mask.any(axis=1))
    assert band.shape[1] == shape[1] and len(rows) > 0
    assert r0 <= rows[0] and rows[-1] < r0 + len(band)
    np.testing.assert_array_equal(mask[r0 : r0 + len(band)], band)
    assert not mask[:r0].any() and not mask[r0 + len(band) :].any()
    # A plane beside the mesh: an empty band, an empty mask.
    far = pts + np.array([0.0, 0.0, 1.0])
    assert len(section_band(far, mesh.faces, shape)[1]) == 0
    assert not section_mask(far, mesh.faces, shape).any()


def test_tet_section_finds_the_containing_tet() -> None:
    rng = np.random.default_rng(3)
    # A cube of 6 tets (Kuhn triangulation), slightly sheared.
    c = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) * 0.01
    c += rng.normal(0, 5e-4, c.shape)
    kuhn = [(0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7)]
    tets = np.array(kuhn)
    vol6 = np.einsum("ij,ij->i", c[tets[:, 1]] - c[tets[:, 0]],
                     np.cross(c[tets[:, 2]] - c[tets[:, 0]], c[tets[:, 3]] - c[tets[:, 0]]))
    tets[vol6 < 0] = tets[vol6 < 0][:, [0, 2, 1, 3]]
    shape, scale = (60, 50), np.array([3e-4, 3e-4])
    T_world_us = _random_plane(rng, c.mean(axis=0), shape, scale, 0.0)
    for stride in (1, 3):
        flat, tet, bary = tet_section(to_plane_px(inv_T(T_world_us), scale, c), tets, shape,
                                      stride)
        ws = -(-shape[1] // stride)
        j, i = np.divmod(flat, ws)
        X = apply_T(T_world_us, np.column_stack([i * stride * scale[0], j * stride * scale[1],
                                                 np.zeros(len(i))]))
        np.testing.assert_allclose(np.einsum("pk,pkj->pj", bary, c[tets[tet]]), X, atol=1e-12)
        assert bary.min() >= -1e-8
        # Every sub-grid pixel inside the cube is found (the cube is convex).
        hs = -(-shape[0] // stride)
        jj, ii = np.mgrid[:hs, :ws]
        Y = apply_T(T_world_us, np.column_stack([ii.ravel() * stride * scale[0],
                                                 jj.ravel() * stride * scale[1],
                                                 np.zeros(ii.size)]))
        vol = VolumeMesh(c, tets, boundary_faces(tets))
        sd = signed_distance(Y, vol.surface())
        found = np.zeros(hs * ws, bool)
        found[flat] = True
        clear = np.abs(sd) > 1e-9
        np.testing.assert_array_equal(found[clear], (sd < 0)[clear])

