"""Curved surfaces given as φ(x) with gradient and Hessian (issue 21, point 3; docs/theory.md §2.1): plane, sphere
(moving), cylinder and a user's own φ, each checked by finite differences — ∇φ against φ, ∇²φ against ∇φ, the
normal's rate ṅ against n̂ along a moving point — and their nearest points against the optimality conditions."""

from __future__ import annotations

import numpy as np
import pytest

import hybrid_impedance as hi
from hybrid_impedance.errors import InvalidParameter
from hybrid_impedance.geometry import Surface

A_ELL = np.diag([1 / 0.3**2, 1 / 0.2**2, 1 / 0.25**2])
C_ELL = np.array([0.1, -0.2, 0.3])


def _ellipsoid() -> hi.ImplicitSurface:
    """A user's φ = (x − c)ᵀA(x − c) − 1 (not a distance: the simulator's penetration is first-order)."""
    return hi.ImplicitSurface(phi_of=lambda x: float((x - C_ELL) @ A_ELL @ (x - C_ELL)) - 1.0,
                              gradient_of=lambda x: 2.0 * A_ELL @ (x - C_ELL), hessian_of=lambda x: 2.0 * A_ELL,
                              name="ellipsoid")


SURFACES = {
    "plane": lambda: hi.Plane(point=(0.1, 0.2, 0.3), normal=(0.3, -0.2, 1.0)),
    "moving sphere": lambda: hi.Sphere(center=(0.2, 0.0, 0.1), radius=0.25, velocity=(0.05, -0.02, 0.01)),
    "cylinder": lambda: hi.Cylinder(point=(0.0, 0.1, 0.2), axis=(1.0, 0.4, -0.2), radius=0.1),
    "user's ellipsoid": _ellipsoid,
}


def _near(sf: Surface, rng: np.random.Generator, t: float) -> np.ndarray:
    """A point near the surface (a few cm off it)."""
    x = rng.standard_normal(3) * 0.3
    x = Surface.closest_point(sf, x, t) if not isinstance(sf, hi.Plane) else sf.closest_point(x, t)
    return x + 0.03 * rng.standard_normal(3)


@pytest.mark.parametrize("name", list(SURFACES))
def test_gradient_hessian_and_normal_rate_match_finite_differences(name, rng):
    sf = SURFACES[name]()
    eps = 1e-6
    for _ in range(5):
        t = float(rng.uniform(0.0, 1.0))
        x = _near(sf, rng, t)
        xdot = rng.standard_normal(3)
        I3 = np.eye(3)
        fd_g = np.array([(sf.phi(x + eps * e, t) - sf.phi(x - eps * e, t)) / (2 * eps) for e in I3])
        np.testing.assert_allclose(sf.gradient(x, t), fd_g, rtol=1e-6, atol=1e-7)
        fd_H = np.array([(sf.gradient(x + eps * e, t) - sf.gradient(x - eps * e, t)) / (2 * eps) for e in I3]).T
        np.testing.assert_allclose(sf.hessian(x, t), fd_H, rtol=1e-6, atol=1e-6)
        # n̂ along x(s) = x + s ẋ at t + s (the surface moving too), against the analytic ṅ
        n, n_dot = sf.normal_rate(x, xdot, t)
        n_plus = sf.normal_rate(x + eps * xdot, xdot, t + eps)[0]
        n_minus = sf.normal_rate(x - eps * xdot, xdot, t - eps)[0]
        np.testing.assert_allclose(n_dot, (n_plus - n_minus) / (2 * eps), rtol=1e-6, atol=1e-7)
        g = sf.gradient(x, t)
        np.testing.assert_allclose(n, g / np.linalg.norm(g), atol=1e-14)
        np.testing.assert_allclose(sf.geometry(x, t)[1], n, atol=1e-14)  # the simulator's normal is the same
        # and the generic law ṅ = (I − n̂n̂ᵀ)∇²φ(ẋ − u)/‖∇φ‖ that a user's φ gets gives the same rate
        np.testing.assert_allclose(Surface.normal_rate(sf, x, xdot, t)[1], n_dot, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("name", list(SURFACES))
def test_closest_point_is_on_the_surface_and_along_the_normal(name, rng):
    sf = SURFACES[name]()
    for _ in range(5):
        t = float(rng.uniform(0.0, 1.0))
        p = _near(sf, rng, t)
        x = sf.closest_point(p, t)
        assert abs(sf.geometry(x, t)[0]) < 1e-10  # on φ = 0
        n = sf.normal_rate(x, np.zeros(3), t)[0]
        assert np.linalg.norm((p - x) - n * (n @ (p - x))) < 1e-9  # p − x along the normal
        np.testing.assert_allclose(Surface.closest_point(sf, p, t), x, atol=1e-9)  # generic = closed form


def test_cylinder_geometry_is_the_distance_to_its_mantle():
    cyl = hi.Cylinder(point=(0, 0, 0.0), axis=(1.0, 0, 0), radius=0.1)
    dist, n, u = cyl.geometry(np.array([0.7, 0.0, 0.25]), 0.0)
    assert dist == pytest.approx(0.15) and np.allclose(n, [0, 0, 1]) and not u.any()
    assert cyl.contact(np.array([2.0, 0.0, -0.099]), np.zeros(3), 0.0).normal_force == pytest.approx(1e5 * 1e-3)
    with pytest.raises(InvalidParameter):
        hi.Cylinder(axis=(0, 0, 0))
    with pytest.raises(InvalidParameter):
        hi.ImplicitSurface(phi_of=lambda x: 0.0, gradient_of=None, hessian_of=lambda x: np.zeros((3, 3)))
    ell = hi.ImplicitSurface(phi_of=lambda x: 0.0, gradient_of=lambda x: np.ones(4), hessian_of=lambda x: 0.0)
    with pytest.raises(hi.errors.DimensionError):
        ell.normal_rate(np.zeros(3), np.zeros(3), 0.0)


@pytest.mark.slow
@pytest.mark.parametrize("mu", [0.0, 0.3])
def test_panda_cylinder_wipe_meets_its_criteria(mu):
    """Scenario panda_cylinder_wipe (issue 21, point 3): 10 N along a helix on a horizontal cylinder of radius
    0.1 m, with and without friction: force RMS ≤ 0.5 N, path ≤ 2 mm; the normal turns by 45° on the way."""
    sc = hi.scenarios.build("panda_cylinder_wipe")
    if mu:
        hi.scenarios.with_friction(sc, mu)
    res = hi.scenarios.run(sc, progress=False)
    crit = {c.name: c.value for c in res.criteria}
    assert crit["force_rms_error"] <= 0.5 and crit["path_error_max"] <= 2.0 and crit["contact_losses"] == 0
    assert res.passed, res.summary()
    cyl = sc.contacts[0]
    n0, n1 = (cyl.geometry(res.log.tip_position[i], 0.0)[1] for i in (0, -1))
    assert np.degrees(np.arccos(n0 @ n1)) > 40.0
    if mu:  # the mantle really drags: a tangential force of μ f_n
        F = res.log.force_true[:, 0]
        normals = np.array([cyl.geometry(x, 0.0)[1] for x in res.log.tip_position])
        Ft = F - normals * np.einsum("ij,ij->i", F, normals)[:, None]
        assert np.max(np.linalg.norm(Ft, axis=1)) > 0.25 * 10.0
