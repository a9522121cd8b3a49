"""Scripted policies and the trocar kinematics they use."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from scenarios.policies import ContactSweep, SweepRoll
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


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin()


def test_contact_sweep_holds_the_probe_on_the_liver(twin: Twin):
    twin.reset()
    policy = ContactSweep(twin)
    forces, y_n, h_n, x_n = [], [], [], []
    for _ in range(300):
        twin.set_probe(policy(twin.time, twin.contact()[1], twin.config.timestep))
        twin.step()
        forces.append(twin.contact()[1])
        R, N = twin.T_world_head()[:3, :3], policy.surface_normal(twin.time)
        y_n.append(R[:, 1] @ N)
        h_n.append(R[:, 2] @ N)
        x_n.append(R[:, 0] @ N)
    late = np.array(forces[100:])
    assert (late > 0).mean() > 0.9
    assert 0.2 < np.median(late) < 2.0
    # SweepRoll.SURFACE: the transducer (+x) faces into the surface, so the imaging plane
    # contains the surface normal (MSPDR's Perpendicularity) and the head lies along it.
    y_n, h_n = (np.abs(np.array(a[100:])) for a in (y_n, h_n))
    assert np.median(y_n) < np.sin(np.radians(1.0))
    assert np.median(h_n) < np.sin(np.radians(10.0))
    assert np.median(x_n[100:]) < -np.cos(np.radians(10.0))  # into the surface, not out
    n = policy.surface_normal(0.0)
    assert abs(np.linalg.norm(n) - 1) < 1e-12 and n[2] > 0.5  # outward, mostly up (anterior)


def test_contact_sweep_can_roll_towards_the_back_instead(twin: Twin):
    twin.reset()
    policy = ContactSweep(twin, roll=SweepRoll.DOWN)
    for _ in range(60):
        twin.set_probe(policy(twin.time, twin.contact()[1], twin.config.timestep))
        twin.step()
    x = twin.T_world_head()[:3, 0]
    # The tool's +x points at world -z; the head's +x is it tilted by l1 (about -0.5 rad).
    assert x[2] < -np.cos(0.7)
    assert twin.levers()[0] == pytest.approx(-0.5, abs=0.15)
