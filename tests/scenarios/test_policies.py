"""Scripted policies and the trocar kinematics they use."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from scenarios.policies import ContactSweep
from twin.config import Trocar
from twin.sim import Twin, trocar_pivots_towards, trocar_tool_pose

TROCAR = Trocar(position=(0.17, 0.10, 0.28), target=(0.0, 0.0, 0.14))


@given(st.floats(-0.06, 0.06), st.floats(-0.06, 0.06), st.floats(0.08, 0.16))
def test_pivots_aim_the_tool_axis_through_the_point(x, y, z):
    p = np.array([x, y, z])
    a, b = trocar_pivots_towards(TROCAR, p)
    T = trocar_tool_pose(TROCAR, a, b, 0.0, 0.0)
    d = p - T[:3, 3]
    np.testing.assert_allclose(np.cross(T[:3, 2], d / np.linalg.norm(d)), 0.0, atol=1e-12)
    assert T[:3, 2] @ d > 0


def test_contact_sweep_holds_the_probe_on_the_liver():
    twin = Twin()
    policy = ContactSweep(twin)
    forces = []
    for _ in range(300):
        twin.set_probe(policy(twin.time, twin.contact()[1], twin.config.timestep))
        twin.step()
        forces.append(twin.contact()[1])
    late = np.array(forces[100:])
    assert (late > 0).mean() > 0.9
    assert 0.2 < np.median(late) < 2.0
