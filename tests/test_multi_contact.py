"""Several force directions at once (issue 21, point 1): ExHIC with k = 0…3 force rows from several surfaces (a
corner, a groove, a vertex; docs/theory.md §2–§4), their decomposition's identities, closed loop and drifts, the
per-surface contact switching, and ``geometry.project_onto``."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import hybrid_impedance as hi
import oracles
from hybrid_impedance.errors import InvalidParameter
from hybrid_impedance.geometry import project_onto
from oracles import fd_extended_drift

PANDA = hi.load_robot("panda")
Q0 = np.array([0.1, -0.3, 0.2, -2.2, 0.1, 2.0, 0.7])
X0 = PANDA.state(Q0).tip_position
#: Three walls through the tip at Q0: a vertex; the first two are a corner.
NORMALS = np.array([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
PUSHES = np.array([10.0, 6.0, 3.0])


def _walls(k):
    return [hi.Plane(point=X0, normal=n, name=f"wall{c}") for c, n in enumerate(NORMALS[:k])]


def _gains():
    M = np.array([2.0, 2, 2, 0.2, 0.2, 0.2])
    K = np.array([400.0, 400, 400, 40, 40, 40])
    return hi.ExHICGains(M_P=M, K_P=K, B_P=2 * np.sqrt(K * M))


def _controller(surfaces, pushes, **kw):
    return hi.ExHIC(PANDA, task="pose", surface=surfaces or None, force=list(pushes) if surfaces else 0.0,
                    contact=hi.ContactSwitch(mode="force"), gains=_gains(), damping=(0.0, 0.0),
                    safety=hi.Safety(saturate=False), **kw)


@pytest.mark.parametrize("k", [0, 1, 2, 3])
@pytest.mark.parametrize("metric", ["H", "I"])
def test_k_force_rows_identities_closed_loop_and_lambda_F(k, metric, rng):
    """k walls touched at once: E_F holds their normals, the extended task space keeps the identities of
    docs/theory.md §1–§3 (J_E J_E⁻¹ = I, E_F E_F^# = I_k, E_P N = I, Λ_E block-diagonal with W = H,
    Λ_F = (E_F Λ⁻¹ E_Fᵀ)⁻¹), the arm's accelerations give J_E q̈ + h_E = a_E with W = H (not with W = I, §3.3),
    and λ_F reads each wall's push
    whatever the friction along the free directions."""
    ctrl = _controller(_walls(k), PUSHES[:k], metric=metric)
    F_prev = None
    for step in range(3):
        q = Q0 + 0.03 * rng.standard_normal(7)
        v = 0.2 * rng.standard_normal(7)
        free = np.linalg.svd(NORMALS[:k])[2][k:] if k else np.eye(3)
        friction = free.T @ rng.uniform(-3.0, 3.0, 3 - k)  # tangential to every wall in contact
        F = -(PUSHES[:k] @ NORMALS[:k]) + 0.8 * friction + (0.5 * rng.standard_normal(3) if k == 0 else 0.0)
        tau = ctrl.compute(0.01 * step, q, v, F)
        ets, ex = ctrl.decomposition(), ctrl.last.extras
        assert ets.k == k and ets.E_F.shape == (k, 6)
        np.testing.assert_array_equal(ets.E_F[:, :3], NORMALS[:k])
        n = PANDA.nv
        np.testing.assert_allclose(ets.J_E @ ets.J_E_inv, np.eye(n), atol=1e-9)
        np.testing.assert_allclose(ets.E_F @ ets.E_F_sharp, np.eye(k), atol=1e-12)
        np.testing.assert_allclose(ets.E_P @ ets.N, np.eye(6 - k), atol=1e-12)
        np.testing.assert_allclose(ets.E_F @ ets.N, 0.0, atol=1e-14)
        st = PANDA.state(q, v)
        if metric == "H":
            assert ets.coupling() < 1e-9
            Lam = np.linalg.inv(st.tip_jacobian @ np.linalg.solve(st.H, st.tip_jacobian.T))
            if k:
                np.testing.assert_allclose(ets.Lam_F, np.linalg.inv(ets.E_F @ np.linalg.solve(Lam, ets.E_F.T)),
                                           rtol=1e-8)
        else:
            assert ets.coupling() > 1e-6  # W = I keeps the coupling (the test bites)
        # the contact force the law fed forward acts (docs/theory.md §4.2: F̂, the friction led by half its change)
        F_hat = oracles.fed_forward_force(F, F_prev, NORMALS[:k], ctrl.friction_lead)
        F_prev = F
        qdd = pin.aba(PANDA.model, PANDA.create_data(), q, v, tau - st.tip_jacobian[:3].T @ F_hat)
        closed = ets.J_E @ qdd + ex["h_E"] - ex["a_E"]
        if metric == "H":  # decoupled: each target is met
            np.testing.assert_allclose(closed, 0.0, atol=1e-8 * max(1.0, np.abs(ex["a_E"]).max()))
        else:  # W = I: the coupling of §3.3 moves them
            assert np.abs(closed).max() > 1e-3
        lam_F = np.atleast_1d(ex["lambda_F"]) if k else np.zeros(0)
        if k:
            np.testing.assert_allclose(lam_F[:k] if k > 1 else lam_F, -PUSHES[:k], atol=1e-10)
            np.testing.assert_allclose(ctrl.last.force_desired, np.atleast_2d(-(PUSHES[:k] @ NORMALS[:k])),
                                       atol=1e-12)


def test_drifts_of_a_wall_and_a_moving_ball_match_finite_differences(rng):
    """k = 2 with a curved, moving surface (Ė_F ≠ 0 on one row): h_E equals a central finite difference of
    J_E(t) q̇ along q + t q̇ with the ball moving and the bases transported (docs/theory.md §4.3)."""
    q = Q0 + 0.03 * rng.standard_normal(7)
    v = 0.3 * rng.standard_normal(7)
    x = PANDA.state(q).tip_position
    wall = hi.Plane(point=x, normal=(0.0, 0.0, 1.0))
    center = x + np.array([0.25, 0.0, 0.0])
    ball = hi.Sphere(center=center, radius=0.2499, velocity=(0.02, 0.01, 0.0))
    ctrl = hi.ExHIC(PANDA, task="pose", surface=[wall, ball], force=[8.0, 4.0], gains=_gains(), damping=(0, 0),
                    contact=hi.ContactSwitch(mode="force"))
    t = 0.3
    ctrl.compute(t, q, v, np.array([0.0, 0.0, -8.0]))
    ets, h_E = ctrl.decomposition(), ctrl.last.extras["h_E"]

    def force_rows(xe, te):
        c = ball.center_at(te)
        E = np.zeros((2, 6))
        E[0, :3], E[1, :3] = wall.normal, (xe - c) / np.linalg.norm(xe - c)
        return E

    fd = fd_extended_drift(PANDA, q, v, t, list(range(6)), force_rows, ets)
    np.testing.assert_allclose(h_E, fd, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_each_surface_switches_on_its_own_push_and_logs_per_surface():
    """Auto switching per surface (docs/theory.md §4.6): the pushes are the normals' least squares of the tip
    force; errors["force"] and extras["lambda_F"] are (s,) per surface (NaN, 0 off contact)."""
    walls = _walls(2)
    ctrl = hi.ExHIC(PANDA, task="pose", surface=walls, force=[10.0, 4.0], gains=_gains())
    v = np.zeros(7)
    ctrl.compute(0.0, Q0, v, np.zeros(3))
    assert ctrl.contacts == (False, False) and not ctrl.in_contact
    assert np.isnan(ctrl.last.errors["force"]).all() and ctrl.last.errors["force"].shape == (2,)
    ctrl.compute(0.002, Q0, v, 5.0 * np.array([1.0, 0.0, 0.0]))  # pushes wall 0 (normal −x) with 5 N
    assert ctrl.contacts == (True, False)
    assert ctrl.last.events == ("contact wall0 on at t = 0.0020 s",)
    e = ctrl.last.errors["force"]
    assert e[0] == pytest.approx(-10.0 + 5.0) and np.isnan(e[1])
    np.testing.assert_allclose(ctrl.last.extras["lambda_F"], [-5.0, 0.0])
    ctrl.compute(0.004, Q0, v, np.array([5.0, 3.0, 1.0]))  # both, with 1 N of friction along the edge
    assert ctrl.contacts == (True, True) and ctrl.decomposition().k == 2
    np.testing.assert_allclose(ctrl.last.extras["lambda_F"], [-5.0, -3.0], atol=1e-12)
    np.testing.assert_allclose(ctrl.last.errors["force"], [-5.0, -1.0], atol=1e-12)
    log_like = [ctrl.compute(0.006 + 0.002 * i, Q0, v, np.zeros(3)) for i in range(40)]  # both released
    assert len(log_like) == 40 and ctrl.contacts == (False, False)


def test_corner_scenario_like_run_keeps_both_forces():
    """A closed loop in a corner (simulated): the tip slides along the edge of two walls while pushing 10 N into
    each: both normal forces settle at 10 N."""
    x0 = X0
    walls = [hi.Plane(point=x0 + 0.002 * np.array([1.0, 0, 0]), normal=(-1.0, 0, 0), name="a", stiffness=2e4),
             hi.Plane(point=x0 + 0.002 * np.array([0, 1.0, 0]), normal=(0, -1.0, 0), name="b", stiffness=2e4)]
    traj = hi.trajectories.Polyline([x0, x0 + np.array([0.0, 0.0, -0.05])], [1.0])
    ctrl = hi.ExHIC(PANDA, task="pose", surface=walls, force=10.0, gains=_gains(), trajectory=traj,
                    contact=hi.ContactSwitch(mode="force"))
    log = hi.Simulator(PANDA, walls, dt=1e-3, control_rate=500.0).run(ctrl, Q0, duration=1.5,
                                                                               progress=False)
    late = log.t > 1.0
    Ft = log.force_true[late, 0]
    for w in walls:  # the push on each wall, −n̂ᵀF
        np.testing.assert_allclose(-(Ft @ w.normal), 10.0, atol=0.05)
    assert abs(log.tip_position[-1, 2] - (x0[2] - 0.05)) < 2e-3  # and it slid along the edge


def test_several_surfaces_are_validated():
    walls = _walls(3)
    with pytest.raises(InvalidParameter, match="1 to 3 surfaces"):
        hi.ExHIC(PANDA, surface=walls + [walls[0]])
    with pytest.raises(InvalidParameter, match="one push per surface"):
        hi.ExHIC(PANDA, surface=walls, force=[1.0, 2.0])
    with pytest.raises(InvalidParameter):
        hi.ExHIC(PANDA, surface=walls[:2], force=[1.0, -2.0])
    with pytest.raises(TypeError, match=r"hi\.Plane, hi\.Sphere, hi\.Cylinder or hi\.ImplicitSurface"):
        hi.ExHIC(PANDA, surface=[walls[0], "wall"])
    planar = hi.load_robot("planar_3r")
    with pytest.raises(InvalidParameter, match="at most the task's 2 rows"):
        hi.ExHIC(planar, surface=[hi.Plane(normal=(1, 0)), hi.Plane(normal=(0, 1)), hi.Plane(normal=(1, 1))])
    parallel = hi.ExHIC(PANDA, task="pose", surface=[walls[0], hi.Plane(point=X0, normal=(-1.0, 0, 0))],
                        force=1.0, contact=hi.ContactSwitch(mode="force"))
    with pytest.raises(hi.errors.TaskDefinitionError, match="linearly dependent"):
        parallel.compute(0.0, Q0, np.zeros(7), np.zeros(3))


def test_project_onto_finds_the_nearest_point_of_the_intersection(rng):
    """Two planes: the edge's nearest point (closed form); a plane and a ball: on both, and p − p* in the span
    of the normals there (the optimality condition); three planes: the vertex."""
    a = hi.Plane(point=(0.1, 0, 0), normal=(1.0, 0.2, 0))
    b = hi.Plane(point=(0, 0.3, 0.1), normal=(0, 1.0, 1.0))
    for _ in range(5):
        p = rng.standard_normal(3)
        got = project_onto((a, b), p, 0.0)
        Nm = np.array([a.normal, b.normal])
        d = np.array([a.normal @ a.point, b.normal @ b.point])
        np.testing.assert_allclose(got, p - Nm.T @ np.linalg.solve(Nm @ Nm.T, Nm @ p - d), atol=1e-12)
    ball = hi.Sphere(center=(0.0, 0.0, 0.5), radius=0.3, velocity=(0.1, 0.0, 0.0))
    floor = hi.Plane(point=(0, 0, 0.4), normal=(0, 0, 1.0))
    p = np.array([0.4, 0.2, 0.9])
    got = project_onto((floor, ball), p, 1.0)
    assert abs(floor.distance(got, 1.0)) < 1e-12 and abs(ball.distance(got, 1.0)) < 1e-12
    n2 = (got - ball.center_at(1.0)) / np.linalg.norm(got - ball.center_at(1.0))
    Nm = np.array([floor.normal, n2])
    resid = (p - got) - Nm.T @ np.linalg.lstsq(Nm.T, p - got, rcond=None)[0]
    assert np.linalg.norm(resid) < 1e-10
    vertex = project_onto(tuple(_walls(3)), rng.standard_normal(3), 0.0)
    np.testing.assert_allclose(vertex, X0, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["exhic", "ahic"])
@pytest.mark.parametrize("mu", [0.0, 0.3])
def test_panda_corner_keeps_10_N_on_each_wall_while_sliding(controller, mu):
    """Scenario panda_corner (issue 21, point 6): 10 N into the table and into a vertical wall while sliding 10 cm
    along their edge; ExHIC with two force rows, AHIC with S_x = diag(1, 0, 0, 1, 1, 1). The criteria hold with
    and without friction (μ = 0.3 at the physics step that resolves it, ``scenarios.resolve_friction``). With
    friction, each wall's sticking friction acts along the other's normal: AHIC's force axes need a target mass
    no lighter than the tip's apparent mass there (K_F ≤ 1, docs/theory.md §8.6), or the loop oscillates at
    250 Hz (table force RMS 1.37 N with M_x = 2 kg along up, where Λ_n = 4.4 kg)."""
    sc = hi.scenarios.build("panda_corner", controller=controller)
    if mu:
        hi.scenarios.with_friction(sc, mu)
    res = hi.scenarios.run(sc, progress=False)
    crit = {c.name: c for c in res.criteria}
    for wall in ("table", "wall"):
        assert crit[f"{wall}_force_rms_error"].value <= 0.5
        assert crit[f"{wall}_contact_losses"].value == 0.0
    assert crit["path_error_max"].value <= 2.0 and crit["orientation_error_max"].value <= 1.0
    assert crit["slide"].value >= 98.0
    assert res.passed, res.summary()
    if controller == "exhic":
        assert res.log.errors["force"].shape == (len(res.log), 2)  # a force error per wall
    if mu:  # the edge really drags
        F = res.log.force_true[:, 0]
        u = res.scenario.params["_placement"].axes[0]
        assert np.max(np.abs(F @ u)) > 0.25 * 20.0


def test_contact_frame_spans_the_normals_and_keeps_a_planar_arms_plane(rng):
    from hybrid_impedance.tasks import contact_frame

    for k in (1, 2, 3):
        Nm = rng.standard_normal((k, 3))
        R = contact_frame(Nm)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(Nm @ R[:, k:], 0.0, atol=1e-12)  # the first k axes span the normals
    R = contact_frame([[1.0, 1.0, 0.0]])  # a planar arm's wall: in-plane axes first, e_z last
    np.testing.assert_allclose(np.abs(R[:, 2]), [0.0, 0.0, 1.0], atol=1e-15)
    with pytest.raises(hi.errors.TaskDefinitionError, match="depends on"):
        contact_frame([[1.0, 0, 0], [2.0, 0, 0]])
    with pytest.raises(hi.errors.TaskDefinitionError, match="1 to 3"):
        contact_frame(np.eye(4)[:, :3])


@pytest.mark.slow
def test_ahic_pushes_into_a_groove_with_two_force_rows():
    """The AHIC hybrid task with k = 2 force rows from two surfaces at once (issue 21, point 1):
    ``HybridTask.on_surfaces`` in a groove of two planes at 60° to each other (normals not orthogonal), pushing
    8 N and 4 N while sliding 5 cm along the groove: the pushes on each plane (the normals' least squares of the
    tip force) settle at theirs, the path along the groove follows."""
    from hybrid_impedance.scenarios.spatial import place

    pl = place(PANDA)
    u, w = pl.axes
    tilt = np.deg2rad(30.0)
    normals = [np.cos(tilt) * pl.up + s * np.sin(tilt) * w for s in (1.0, -1.0)]
    pushes = np.array([8.0, 4.0])
    Ks = 5e4
    planes = []
    for n, f in zip(normals, pushes, strict=True):  # through the tip, pressed f/K_s so the run starts pushing f
        planes.append(hi.Plane(point=pl.tip + (f / Ks) * n, normal=n, stiffness=Ks))
    path = hi.trajectories.Polyline([pl.tip, pl.tip - 0.05 * u], [1.0], start=0.3)
    M = np.array([2.0, 2.0, 2.0, 0.2, 0.2, 0.2])
    K = 25.0**2 * M
    B = 2 * 25.0 * M
    K[:2] = 0.0
    B[:2] = 2.0 * np.sqrt(Ks * 2.0)
    main = hi.tasks.HybridTask.on_surfaces(PANDA, planes, pushes, kind="pose", trajectory=path,
                                           orientation=pl.rotation, mass=M, damping=B, stiffness=K)
    assert np.array_equal(np.diag(main.S), [0, 0, 1, 1, 1, 1])
    ctrl = hi.AHIC(PANDA, main, [[hi.tasks.PostureTask(pl.q0, gain=20.0, damping=10.0)]])
    log = hi.Simulator(PANDA, planes, dt=1e-3, control_rate=500.0).run(ctrl, pl.q0, duration=1.8, progress=False)
    late = log.t > 1.4
    Nm = np.array(normals)
    f = -np.linalg.solve(Nm @ Nm.T, Nm @ log.force_true[late, 0].T).T  # the push on each plane
    np.testing.assert_allclose(f, np.broadcast_to(pushes, f.shape), atol=0.05)
    assert abs((log.tip_position[-1] - pl.tip) @ u + 0.05) < 5e-4


def test_on_surfaces_is_validated():
    HT = hi.tasks.HybridTask
    walls = _walls(3)
    with pytest.raises(hi.errors.TaskDefinitionError, match=r"hi\.Plane"):
        HT.on_surfaces(PANDA, [walls[0], hi.Sphere(radius=0.1)], 5.0)
    with pytest.raises(hi.errors.TaskDefinitionError, match="do not pass them"):
        HT.on_surfaces(PANDA, walls[:2], 5.0, selection=np.ones(6))
    with pytest.raises(hi.errors.TaskDefinitionError, match=">= 0"):
        HT.on_surfaces(PANDA, walls[:2], [5.0, -1.0])
    planar = hi.load_robot("planar_3r")
    with pytest.raises(hi.errors.TaskDefinitionError, match="3 planes need 3 linear task rows"):
        HT.on_surfaces(planar, [hi.Plane(normal=(1, 0)), hi.Plane(normal=(0, 1)), hi.Plane(normal=(1, 1))], 1.0)
    corner = HT.on_surfaces(planar, [hi.Plane(normal=(-1, 0)), hi.Plane(normal=(0, -1))], [10.0, 5.0])
    assert np.array_equal(np.diag(corner.S), [0, 0])
    np.testing.assert_allclose(corner.frame @ np.r_[corner.force_desired, 0.0], [10.0, 5.0, 0.0], atol=1e-12)
