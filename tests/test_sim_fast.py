"""The simulator's hot path gives the same numbers as the straightforward code it replaced."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import hybrid_impedance as hi
from hybrid_impedance.model import skew
from hybrid_impedance.sim import ContactResult
from hybrid_impedance.sim.log import LogRecorder


def reference_contact_forces(sim, q, v, t):
    """``Simulator.contact_forces`` as first written: one point, one surface at a time."""
    model, data = sim.robot.model, sim.data
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    k = len(sim.contact_points)
    F = np.zeros((k, 3))
    tau_ext = np.zeros(sim.robot.nv)
    for i in range(k):
        fid, off = sim._point_frames[i], sim._point_offsets[i]
        pose = data.oMf[fid]
        x = pose.translation + pose.rotation @ off
        Jp = None
        for s in sim.contacts:
            if s.points is not None and i not in s.points:
                continue
            if s.geometry(x, t)[0] >= 0.0:
                continue
            if Jp is None:
                J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
                Jp = J[:3] if not off.any() else J[:3] - skew(data.oMf[fid].rotation @ off) @ J[3:]
            F[i] += s.contact(x, Jp @ v, t).force
        if Jp is not None and F[i].any():
            tau_ext -= Jp.T @ F[i]
    return F, tau_ext


class Sticky(hi.Plane):
    """A surface with its own ``contact`` (the simulator must call it)."""

    def contact(self, x, xdot, t):
        res = super().contact(x, xdot, t)
        return ContactResult(res.penetration, res.normal, res.normal_force, 1.5 * res.force)


class Bowl(hi.Sphere):
    """A surface with its own ``geometry`` and the standard force law."""

    def geometry(self, x, t):
        d, n, u = super().geometry(x, t)
        return d - 0.001, n, u


def surfaces_around(robot, q0, rng):
    st = robot.state(q0)
    tip = st.tip_position
    up = np.array([0.0, 1.0, 0.0]) if robot.planar else np.array([0.0, 0.0, 1.0])
    side = np.array([1.0, 0.0, 0.0])
    return [
        hi.Plane(point=tip + 0.004 * up, normal=up, stiffness=5e4, damping=30.0, friction=0.4, name="table"),
        hi.Sphere(center=tip + 0.05 * side, radius=0.052, stiffness=2e4, damping=10.0, velocity=0.1 * up,
                  friction=0.2, points=(0, 1)),
        Sticky(point=tip - 0.003 * side, normal=side, stiffness=1e4, points=(1,)),
        Bowl(center=tip - 0.08 * up, radius=0.07, stiffness=1e4, damping=5.0, points=(0,)),
        hi.Plane(point=tip + 0.002 * up, normal=up + 0.3 * side, stiffness=3e4, points=(1,)),
    ]


@pytest.mark.parametrize("name", ["planar_3r", "panda"])
def test_contact_forces_match_reference(name, rng):
    robot = hi.load_robot(name)
    q0 = np.deg2rad([60, -90, -30.0]) if robot.planar else np.array([0, 0.3, 0, -2.2, 0, 2.5, 0.785])
    link = robot.model.frames[robot.model.frames[robot.tip_id].parentFrame].name
    points = [hi.ContactPoint(), hi.ContactPoint(offset=(0.01, -0.02, 0.0)), hi.ContactPoint(link, (0.0, 0.01, 0.0))]
    sim = hi.Simulator(robot, surfaces_around(robot, q0, rng), contact_points=points)
    touched = 0
    for _ in range(300):
        q = q0 + rng.normal(0, 0.01, robot.nq)
        v = rng.normal(0, 0.5, robot.nv)
        t = rng.uniform(0, 0.05)
        F, tau = sim.contact_forces(q, v, t)
        F_ref, tau_ref = reference_contact_forces(sim, q, v, t)
        np.testing.assert_array_equal(F, F_ref)
        np.testing.assert_array_equal(tau, tau_ref)
        touched += bool(F.any())
    assert touched > 100  # the sample touches (most of the time)
    # surfaces changed after the first call are picked up
    sim.contacts.pop(0)
    F, tau = sim.contact_forces(q0, np.zeros(robot.nv), 0.0)
    F_ref, tau_ref = reference_contact_forces(sim, q0, np.zeros(robot.nv), 0.0)
    np.testing.assert_array_equal(F, F_ref)
    np.testing.assert_array_equal(tau, tau_ref)


def test_no_surfaces_gives_zero_force(planar):
    sim = hi.Simulator(planar)
    F, tau = sim.contact_forces(np.zeros(3), np.ones(3), 0.0)
    assert F.shape == (1, 3) and not F.any() and tau.shape == (3,) and not tau.any()
