"""Virtual ultrasound of the twin: exact labels of the deformed liver, coupling, B-mode."""

from __future__ import annotations

import numpy as np
import pytest
import pyvista as pv
from hypothesis import Phase, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from scenarios.policies import ContactSweep
from twin.anatomy import SurfaceMesh, VolumeMesh, embed, signed_distance
from twin.config import SceneConfig
from twin.gt import ultrasound_ground_truth
from twin.sim import Twin
from twin.transforms import apply_T, make_T
from twin.ultrasound import (
    Label,
    TissueModel,
    TumourEchogenicity,
    UltrasoundGeometry,
    UltrasoundProbe,
)


def _sweep(twin: Twin, seconds: float) -> None:
    # A loop over the right lobe that crosses a hepatic vein (not the demo's tumour loop).
    policy = ContactSweep(twin, centre_xz=(0.025, -0.015), radii_xz=(0.025, 0.015))
    for _ in range(round(seconds / twin.config.timestep)):
        twin.set_probe(policy(twin.time, twin.contact()[1], twin.config.timestep))
        twin.step(1)


@pytest.fixture(scope="module")
def probe(twin: Twin) -> UltrasoundProbe:
    """The probe pressed on the right lobe over a hepatic vein (ContactSweep, 4 s)."""
    twin.reset()
    _sweep(twin, 4.0)
    return UltrasoundProbe(twin, seed=7)


def _pixels_world(T_world_us: np.ndarray, scale: np.ndarray, j: np.ndarray, i: np.ndarray):
    return apply_T(T_world_us, np.column_stack([i * scale[0], j * scale[1], np.zeros(len(i))]))


def _plane_through(point: np.ndarray, rotation: np.ndarray, g: UltrasoundGeometry,
                   uv: tuple[float, float], offset: float) -> np.ndarray:
    s = g.scale
    return make_T(rotation, point - rotation @ np.array([uv[0] * s[0], uv[1] * s[1], offset]))


def _polygon_area(loop: np.ndarray) -> float:
    x, y = loop[:, 0], loop[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))


def test_frame_shapes_types_and_determinism(probe: UltrasoundProbe) -> None:
    f = probe.frame()
    g = probe.geometry
    assert f.labels.shape == f.bmode.shape == f.tumour_mask.shape == g.shape == (384, 256)
    assert f.labels.dtype == np.uint8 and f.bmode.dtype == np.uint8
    assert f.tumour_mask.dtype == bool
    assert f.coupled and 0.5 < f.coupled_fraction <= 1.0
    np.testing.assert_array_equal(f.scale, g.scale)
    np.testing.assert_allclose(f.T_world_us, probe.twin.T_world_head() @ f.T_head_us)
    present = set(np.unique(f.labels).tolist())
    assert Label.PARENCHYMA in present and present <= set(probe.label_names)
    assert any(v >= Label.VESSEL for v in present)  # the sweep images a vessel here
    # A still probe sees the same speckle; the same seed gives the same image.
    np.testing.assert_array_equal(probe.frame().bmode, f.bmode)
    np.testing.assert_array_equal(UltrasoundProbe(probe.twin, seed=7).frame().bmode, f.bmode)
    other = UltrasoundProbe(probe.twin, seed=8).frame()
    np.testing.assert_array_equal(other.labels, f.labels)
    assert np.mean(other.bmode != f.bmode) > 0.5
    gt = ultrasound_ground_truth(f)
    assert set(gt) == {"T_head_us", "us_scale", "us_labels", "us_tumour_mask", "coupled"}
    assert gt["coupled"] is True and gt["us_labels"] is f.labels


def test_bmode_shows_dark_lumens_and_a_bright_capsule(probe: UltrasoundProbe) -> None:
    f = probe.frame()
    parenchyma = f.bmode[f.labels == Label.PARENCHYMA].mean()
    lumen = f.bmode[f.labels >= Label.VESSEL].mean()
    assert lumen < 0.5 * parenchyma
    liver = f.labels != Label.BACKGROUND
    first = np.argmax(liver, axis=0)  # capsule row under each coupled element
    cols = np.flatnonzero(f.coupled_elements & liver.any(axis=0))
    capsule = f.bmode[first[cols], cols].astype(float)
    assert capsule.mean() > parenchyma + 30


@settings(max_examples=6, deadline=None, phases=(Phase.explicit, Phase.reuse, Phase.generate))
@given(seed=st.integers(0, 2**31 - 1), which=st.integers(0, 2), offset=st.floats(-0.6, 0.6))
def test_random_planes_label_the_deformed_tumours_exactly(
    probe: UltrasoundProbe, seed: int, which: int, offset: float
) -> None:
    rng = np.random.default_rng(seed)
    g = probe.geometry
    verts = probe.twin.tumours_world()[which]
    faces = probe.twin.tumours_intraop[which].faces
    mesh = SurfaceMesh(verts, faces)
    radius = np.linalg.norm(verts - verts.mean(axis=0), axis=1).min()
    R = Rotation.random(random_state=seed).as_matrix()
    uv = (g.n_u * rng.uniform(0.45, 0.55), g.n_v * rng.uniform(0.35, 0.65))
    T = _plane_through(mesh.centroid(), R, g, uv, offset * radius)
    sl = probe.slice(T)
    mine = sl.tumour_ids == which
    assert mine.sum() > 100
    # Exact both ways at every pixel centre near the tumour (the deformed GT mesh).
    j, i = np.nonzero(mine)
    box = np.s_[max(j.min() - 4, 0) : min(j.max() + 5, g.n_v),
                max(i.min() - 4, 0) : min(i.max() + 5, g.n_u)]
    jj, ii = np.mgrid[box]
    jj, ii = jj[::2, ::2], ii[::2, ::2]  # every other pixel keeps the test quick
    sd = signed_distance(_pixels_world(T, g.scale, jj.ravel(), ii.ravel()), mesh)
    clear = np.abs(sd) > 1e-9
    np.testing.assert_array_equal(mine[jj, ii].ravel()[clear], (sd < 0)[clear])
    # Area against VTK's independent plane cut of the same deformed mesh.
    faces_pv = np.hstack([np.full((len(faces), 1), 3), faces]).ravel()
    cut = pv.PolyData(verts, faces_pv).slice(normal=T[:3, 2], origin=T[:3, 3]).strip(join=True)
    area_vtk = 0.0
    for k in range(cut.n_lines):
        ids = cut.get_cell(k).point_ids
        p = (cut.points[ids] - T[:3, 3]) @ T[:3, :2]
        area_vtk += _polygon_area(p)
    # The exact contours agree with VTK to rounding.
    loops = [c for c, t in zip(sl.tumour_contours, sl.contour_tumour, strict=True) if t == which]
    area_loops = sum(_polygon_area(c * g.scale) for c in loops)
    assert area_loops == pytest.approx(area_vtk, rel=1e-6)
    # Pixel count vs area where the section lies wholly in the image (the largest
    # tumour, ~30 mm, is wider than the 28 mm image and is cut by its edges).
    if all(np.all((c >= 0) & (c <= [g.n_u - 1, g.n_v - 1])) for c in loops):
        area_px = mine.sum() * g.scale[0] * g.scale[1]
        assert area_px == pytest.approx(area_vtk, rel=0.03)
    else:
        assert which == 0


def test_a_plane_that_misses_the_liver_is_empty_and_uncoupled(probe: UltrasoundProbe) -> None:
    g = probe.geometry
    sl = probe.slice(make_T(np.eye(3), np.array([1.0, 1.0, 1.0])))
    assert not sl.labels.any() and sl.tumour_contours == []
    assert np.isnan(sl.preop).all()
    twin = Twin(seed=0)  # at start-up the probe hangs in the air above the liver
    f = UltrasoundProbe(twin, g).frame()
    assert not f.coupled and f.coupled_fraction == 0.0
    assert not f.coupled_elements.any()
    assert np.percentile(f.bmode, 99) < 20  # dark: nothing is transmitted in air
    assert ultrasound_ground_truth(f)["coupled"] is False


def test_tumour_evolution_scales_the_imaged_tumour(probe: UltrasoundProbe) -> None:
    twin, g = probe.twin, probe.geometry
    grown_twin = Twin(config=SceneConfig(tumour_scale=1.25))
    grown = UltrasoundProbe(grown_twin, g)
    c = twin.tumours_world()[2].mean(axis=0)  # the smallest (14 mm): fits in the image
    T = _plane_through(c, Rotation.from_euler("xyz", [0.3, -0.2, 0.5]).as_matrix(), g,
                       (128, 192), 0.0)
    a0 = (probe.slice(T).tumour_ids == 2).sum()
    a1 = (grown.slice(T).tumour_ids == 2).sum()
    # Scaling about the preop centroid: the section through it grows by ~1.25^2.
    assert a1 / a0 == pytest.approx(1.25**2, rel=0.08)
    # The GT tumours are the evolved ones; the preop model keeps its size.
    for pre, intra in zip(grown_twin.patient.tumours, grown_twin.tumours_intraop, strict=True):
        ratio = np.ptp(intra.vertices, axis=0) / np.ptp(pre.vertices, axis=0)
        np.testing.assert_allclose(ratio, 1.25, rtol=1e-9)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="tumour_scale"):
            SceneConfig(tumour_scale=bad)
    with pytest.raises(ValueError, match="tumour_scale"):
        Twin(config=SceneConfig(tumour_scale=(1.0, 2.0)))


def test_probe_refuses_an_image_it_cannot_make(probe: UltrasoundProbe) -> None:
    with pytest.raises(ValueError, match="transducer"):
        UltrasoundProbe(probe.twin, UltrasoundGeometry(width=0.029))
    with pytest.raises(ValueError, match="stride"):
        UltrasoundProbe(probe.twin, stride=0)


def test_pressing_changes_the_slice_consistently_with_the_deformed_mesh(
    probe: UltrasoundProbe,
) -> None:
    twin, g = probe.twin, probe.geometry
    T = probe.T_world_us()  # a plane fixed in the world
    before = probe.slice(T)
    f0 = probe.frame()
    cmd = twin.probe_joints()
    from twin.sim import ProbeCommand

    twin.set_probe(ProbeCommand(*cmd[:2], cmd[2] + 0.006, *cmd[3:]))
    twin.step(80)
    after = probe.slice(T)
    f1 = probe.frame()
    # The tissue moved through the fixed plane: the vessel section moved.
    assert np.mean(before.labels != after.labels) > 0.005
    # Pressing harder leaves the transducer at least as well coupled.
    assert f1.coupled_fraction >= f0.coupled_fraction - 1e-9
    # Independent point location in the deformed tets (k-d tree + barycentric solve):
    # the same pixels lie in the liver, with the same preop points.
    vol = twin.volume
    deformed = VolumeMesh(twin.liver_nodes_world(), vol.tets, vol.boundary_faces)
    s = after.stride
    jj, ii = np.mgrid[0 : g.n_v : 4 * s, 0 : g.n_u : 4 * s]
    X = _pixels_world(T, g.scale, jj.ravel(), ii.ravel())
    e = embed(X, deformed)
    inside = e.bary.min(axis=1) > 1e-7
    outside = e.bary.min(axis=1) < -1e-7
    liver = after.liver_mask[jj.ravel(), ii.ravel()]
    assert np.all(liver[inside]) and not np.any(liver[outside])
    preop = after.preop[jj.ravel() // s, ii.ravel() // s]
    np.testing.assert_allclose(preop[inside], e.apply(vol.nodes, vol.tets)[inside], atol=1e-6)


@pytest.mark.parametrize("appearance", list(TumourEchogenicity))
def test_tumour_appearance_and_shadowing(probe: UltrasoundProbe, appearance) -> None:
    twin, g = probe.twin, probe.geometry
    c = probe.twin.tumours_world()[0].mean(axis=0)
    # A probe-like plane through the tumour: v (into tissue) towards -z of the world.
    R = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    T = _plane_through(c, R, g, (128, 150), 0.0)
    us = UltrasoundProbe(twin, g, TissueModel(tumour=appearance), seed=1)
    sl = us.slice(T)
    img = us._bmode.render(sl.labels, us._preop_full(sl, T), np.ones(g.n_u, bool))
    tum = sl.tumour_ids == 0
    par = sl.labels == Label.PARENCHYMA
    ratio = img[tum].mean() / img[par].mean()
    cols = np.flatnonzero(tum.any(axis=0))
    last = g.n_v - 1 - np.argmax(tum[::-1], axis=0)
    below = np.zeros_like(tum)
    for k in cols[len(cols) // 4 : -len(cols) // 4]:
        below[last[k] + 8 : last[k] + 60, k] = True
    below &= par
    behind = img[below].mean() / img[par & ~below & (np.arange(g.n_v)[:, None] < 150)].mean()
    if appearance is TumourEchogenicity.HYPOECHOIC:
        assert ratio < 0.85
    elif appearance is TumourEchogenicity.HYPERECHOIC:
        assert ratio > 1.1 and behind < 0.85  # attenuating: an acoustic shadow behind it
    else:
        assert ratio == pytest.approx(1.0, abs=0.2)  # the rim brightens its edge a little
