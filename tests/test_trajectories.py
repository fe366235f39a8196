"""Desired trajectories: derivatives by finite differences, the compiled circle against its Python form."""

import numpy as np
import pytest

from hybrid_impedance.trajectories import Circle, Polyline


def _circle():
    return Circle([0.3, 0.1, 0.4], 0.05, 0.2, axes=[[1, 0, 0.2], [0, 1, 0]], phase=0.3, ramp=1.0)


def _reference(c: Circle, t: float):
    """:meth:`Circle.__call__` by its Python form (what a subclass overriding ``_angle`` gets)."""
    c.__dict__["_fast"] = False
    try:
        return c(t)
    finally:
        c.__dict__["_fast"] = True


@pytest.mark.parametrize("make", [_circle, lambda: Polyline([[0, 0, 0], [0.1, 0.2, 0], [0.1, 0.2, 0.3]], [0.7, 1.1],
                                                              start=0.2)])
def test_velocity_and_acceleration_are_the_derivatives(make):
    traj = make()
    h = 1e-6
    for t in np.linspace(0.05, 2.4, 40):
        _, v, a = traj(t)
        pp, vp, _ = traj(t + h)
        pm, vm, _ = traj(t - h)
        np.testing.assert_allclose((pp - pm) / (2 * h), v, atol=1e-7)
        np.testing.assert_allclose((vp - vm) / (2 * h), a, atol=1e-5)


def test_compiled_circle_equals_its_python_form():
    c = _circle()
    for t in np.linspace(-0.5, 3.0, 701):  # before, in and after the ramp
        for got, want in zip(c(t), _reference(c, t), strict=True):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    assert np.linalg.norm(c(5.0)[0] - c.center) == pytest.approx(0.05)


def test_circle_fields_assigned_later_are_used():
    c = _circle()
    c.radius = 0.1
    c.frequency = 0.5
    c.center = np.array([0.0, 0.0, 1.0])
    p, v, _ = c(3.0)
    assert np.linalg.norm(p - c.center) == pytest.approx(0.1)
    assert np.linalg.norm(v) == pytest.approx(2 * np.pi * 0.5 * 0.1)
    for got, want in zip(c(3.0), _reference(c, 3.0), strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)


def test_helix_derivatives_match_finite_differences_and_it_stays_on_its_cylinder():
    from hybrid_impedance.trajectories import Helix

    h = Helix(center=(0.2, 0.1, 0.0), axis=(1.0, 0.2, 0.0), start_direction=(0.0, 0.0, 1.0), radius=0.1,
              length=0.08, angle=np.pi / 4, duration=3.0, start=0.5)
    eps = 1e-6
    for t in np.linspace(0.0, 4.0, 17):
        p, v, a = h(t)
        pp, vp, _ = h(t + eps)
        pm, vm, _ = h(t - eps)
        np.testing.assert_allclose(v, (pp - pm) / (2 * eps), atol=1e-8)
        np.testing.assert_allclose(a, (vp - vm) / (2 * eps), atol=1e-6)
        d = p - h.center
        assert abs(np.linalg.norm(d - h.axis * (h.axis @ d)) - 0.1) < 1e-14  # on the mantle
    p0, p1 = h(0.0)[0], h(4.0)[0]
    assert h.axis @ (p1 - p0) == pytest.approx(0.08)  # advanced L along the axis, turned Θ
    r0, r1 = p0 - h.center, p1 - h.center - 0.08 * h.axis
    assert np.arccos(r0 @ r1 / 0.01) == pytest.approx(np.pi / 4)
