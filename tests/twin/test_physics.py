"""Physics of the twin: contact deformation, embedding, start-up preset, stability guards."""

from __future__ import annotations

import numpy as np
import pytest

from twin.config import DeformationPreset, LiverMaterial, ProbeGeometry, SceneConfig
from twin.sim import ProbeCommand, SimulationUnstable, Twin
from twin.transforms import apply_T

PRESS = ProbeCommand(pivot_y=0.15, insertion=0.225, lever_l1=0.1)


def _press(twin: Twin, cmd: ProbeCommand = PRESS, steps: int = 120) -> None:
    twin.set_probe(cmd)
    twin.step(steps)


def test_pressing_moves_near_surface_and_leaves_far_surface_still(fresh):
    before = fresh.liver_surface_world()
    _press(fresh)
    in_contact, force, _ = fresh.contact()
    assert in_contact and 0.05 < force < 20.0
    after = fresh.liver_surface_world()
    moved = np.linalg.norm(after - before, axis=1)
    T = fresh.T_world_head()
    hl = fresh.config.probe.head_length
    s = np.clip((before - T[:3, 3]) @ T[:3, 2], -hl, 0.0)
    d_head = np.linalg.norm(before - (T[:3, 3] + s[:, None] * T[:3, 2]), axis=1)
    near, far = d_head < 0.012, d_head > 0.09
    assert near.any() and far.any()
    assert moved[near].max() > 2e-3
    # The organ is held by its posterior attachment and the floor only, so it yields a
    # little as a whole; far from the probe the surface moves an order of magnitude less.
    assert np.median(moved[far]) < 0.15 * moved[near].max()


def test_tumours_follow_their_tetrahedra(fresh):
    tumours_before = fresh.tumours_world()
    _press(fresh)
    nodes = fresh.liver_nodes_world()
    for emb, t_before, t_after in zip(fresh._tumour_embeddings, tumours_before,
                                      fresh.tumours_world(), strict=True):
        # Exactly the barycentric interpolation of the simulated nodes...
        expect = np.einsum("pk,pkj->pj", emb.bary, nodes[fresh.volume.tets[emb.tet]])
        np.testing.assert_allclose(t_after, expect, atol=1e-12)
        # ...and bounded by the motion of the nodes around them.
        node_move = np.linalg.norm(nodes - fresh._initial_nodes, axis=1)
        assert np.linalg.norm(t_after - t_before, axis=1).max() <= node_move.max() + 1e-12
    moved = max(np.linalg.norm(a - b, axis=1).max()
                for a, b in zip(fresh.tumours_world(), tumours_before, strict=True))
    assert moved > 1e-5


def test_contact_force_grows_with_indentation(fresh):
    forces = []
    for ins in (0.17, 0.215, 0.23):
        fresh.reset()
        _press(fresh, ProbeCommand(pivot_y=0.15, insertion=ins, lever_l1=0.1))
        forces.append(fresh.contact()[1])
    assert forces[0] == 0.0
    assert 0.0 < forces[1] < forces[2]


def test_reset_restores_the_settled_state(fresh):
    x0 = fresh.liver_nodes_world()
    _press(fresh)
    assert not np.allclose(fresh.liver_nodes_world(), x0)
    fresh.reset()
    np.testing.assert_array_equal(fresh.liver_nodes_world(), x0)
    assert fresh.time == 0.0


def test_without_preset_the_liver_starts_in_its_preop_shape(twin):
    preop_world = apply_T(twin.config.T_world_preop, twin.patient.liver.vertices)
    np.testing.assert_allclose(twin._initial_surface, preop_world, atol=1e-4)


def test_pneumoperitoneum_preset_deforms_the_liver():
    t = Twin(config=SceneConfig(deformation=DeformationPreset.PNEUMOPERITONEUM))
    preop_world = apply_T(t.config.T_world_preop, t.patient.liver.vertices)
    d = np.linalg.norm(t.liver_surface_world() - preop_world, axis=1)
    assert 2e-3 < d.mean() < 3e-2 and d.max() < 6e-2
    # Settled: the start-up state is at rest.
    t.step(20)
    np.testing.assert_allclose(t.liver_surface_world(), t._initial_surface, atol=5e-4)


def test_divergence_raises_a_clear_error(fresh):
    fresh.data.qvel[fresh._flex_dofs[:3]] = 50.0
    with pytest.raises(SimulationUnstable, match="timestep"):
        fresh.step()
    fresh.reset()
    fresh.data.qvel[fresh._flex_dofs[0]] = np.nan
    with pytest.raises(SimulationUnstable, match="SceneConfig.timestep"):
        fresh.step()
    fresh.reset()


@pytest.mark.parametrize(
    "make",
    [
        lambda: LiverMaterial(young=-1.0),
        lambda: LiverMaterial(poisson=0.5),
        lambda: ProbeGeometry(transducer_length=0.05),
        lambda: SceneConfig(timestep=0.0),
        lambda: SceneConfig(deformation="pneumoperitoneum"),
    ],
)
def test_bad_configuration_is_refused(make):
    with pytest.raises((ValueError, TypeError)):
        make()


def test_out_of_range_probe_command_is_refused(fresh):
    with pytest.raises(ValueError, match="probe_insertion"):
        fresh.set_probe(ProbeCommand(insertion=0.5))
    with pytest.raises(ValueError, match="T_world_cam"):
        fresh.set_laparoscope_pose(np.full((4, 4), np.nan))


@pytest.mark.slow
def test_a_generated_patient_builds_steps_and_renders(tmp_path, monkeypatch):
    """A new patient is meshed (pytetwild, ~10-40 s), cached, simulated and rendered."""
    from twin.anatomy import generate_patient
    from twin.render import LaparoscopeRenderer

    monkeypatch.setenv("LUSTWIN_CACHE", str(tmp_path))
    t = Twin(patient=generate_patient(11))
    assert t.model.nflexvert >= 1000
    t.set_probe(PRESS)
    t.step(100)
    with LaparoscopeRenderer(t) as r:
        frame = r.render()
    assert frame.mask_head.any() and np.isfinite(frame.depth).any()
    assert any(tmp_path.iterdir())  # the tet mesh was cached


def test_gt_accessors_describe_one_state_after_stepping(fresh):
    """Poses, levers and liver nodes all belong to the state qpos describes."""
    import mujoco

    fresh.set_probe(PRESS)
    fresh.step(7)
    head, nodes, levers = fresh.T_world_head(), fresh.liver_nodes_world(), fresh.levers()
    mujoco.mj_forward(fresh.model, fresh.data)  # positions recomputed from qpos alone
    np.testing.assert_allclose(fresh.T_world_head(), head, atol=1e-12)
    np.testing.assert_allclose(fresh.liver_nodes_world(), nodes, atol=1e-12)
    np.testing.assert_allclose(fresh.levers(), levers, atol=0)


def test_external_acceleration_pulls_the_liver_and_reset_clears_it(fresh):
    before = fresh.liver_surface_world()
    fresh.set_external_acceleration(np.array([0.0, 4.0, 0.0]))
    fresh.step(50)
    np.testing.assert_array_equal(fresh.external_acceleration(), [0.0, 4.0, 0.0])
    shift = (fresh.liver_surface_world() - before)[:, 1]
    assert np.median(shift) > 1e-3  # caudal (+y world)
    fresh.reset()
    np.testing.assert_array_equal(fresh.external_acceleration(), np.zeros(3))
    fresh.step(20)
    np.testing.assert_allclose(fresh.liver_surface_world(), before, atol=5e-4)
    with pytest.raises(ValueError, match="a_world"):
        fresh.set_external_acceleration(np.array([np.nan, 0.0, 0.0]))

