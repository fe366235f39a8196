"""Independent, written-out NumPy versions of the library's equations (docs/theory.md), for tests.

Each oracle is the textbook formula with dense inverses and solves: slow and less accurate near a
singularity, but independent of the library's factorisations, so a test that compares the library
with it checks the equation, not one implementation against a copy of itself.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np


def extended_task_space(J, W, H, V, E_F, N, damping=0.0, consistent=True):
    r"""docs/theory.md §1–§3: J⁺_W, M, J_N, E_F^#, E_P, J_E, J_E⁻¹ and the inertia blocks.

    J (m, n), W and H (n, n), V (n, n − m), E_F (k, m), N (m, m − k); ``consistent``: W is H
    (then Λ_P = NᵀMN, Λ_F = (E_F M⁻¹ E_Fᵀ)⁻¹, Λ_N = VᵀHV; else the blocks of J_E⁻ᵀ H J_E⁻¹).
    """
    m = J.shape[0]
    W_inv = np.linalg.inv(W)
    M_inv = J @ W_inv @ J.T + damping**2 * np.eye(m)
    M = np.linalg.inv(M_inv)
    J_pinv = W_inv @ J.T @ M
    E_F_sharp = M_inv @ E_F.T @ np.linalg.inv(E_F @ M_inv @ E_F.T) if E_F.shape[0] else np.zeros((m, 0))
    E_P = np.linalg.solve(N.T @ M @ N, N.T @ M)
    J_N = np.linalg.solve(V.T @ W @ V, V.T @ W)
    JpN, JpF = J_pinv @ N, J_pinv @ E_F_sharp
    if consistent:
        Lam_P = N.T @ M @ N
        Lam_F = np.linalg.inv(E_F @ M_inv @ E_F.T) if E_F.shape[0] else np.zeros((0, 0))
        Lam_N = V.T @ H @ V
    else:
        Lam_P, Lam_F, Lam_N = JpN.T @ H @ JpN, JpF.T @ H @ JpF, V.T @ H @ V
    return SimpleNamespace(
        J_pinv=J_pinv, M=M, M_inv=M_inv, W_inv_Jt=W_inv @ J.T, J_N=J_N, WV=W @ V, E_P=E_P,
        E_F_sharp=E_F_sharp, J_P=E_P @ J, J_F=E_F @ J, J_E=np.vstack([E_P @ J, E_F @ J, J_N]),
        J_E_inv=np.hstack([JpN, JpF, V]), Lam_P=Lam_P, Lam_F=Lam_F, Lam_N=Lam_N,
    )


def fed_forward_force(F, F_prev, normals, lead):
    r"""docs/theory.md §4.2, eq. (4.2b): F̂ = F + ℓ (I − N_cᵀ(N_cN_cᵀ)⁻¹N_c)(F − F_prev) for the normals N_c (k, 3);
    F itself when k = 0 or there is no previous reading (``F_prev`` None)."""
    normals = np.asarray(normals, dtype=float).reshape(-1, 3)
    if F_prev is None or normals.shape[0] == 0:
        return np.asarray(F, dtype=float)
    P_t = np.eye(3) - normals.T @ np.linalg.inv(normals @ normals.T) @ normals
    return F + lead * P_t @ (np.asarray(F) - np.asarray(F_prev))


def cartesian_target_acceleration(M, B, K, S, X_err, Xdot, Xdot_d, Xddot_d, F_d, F_e):
    r"""The CTA of docs/theory.md §5.2, written out:

    .. math::
        \ddot X_t = S\ddot X_d + M^{-1}\big[B(S\dot X_d - \dot X) + KS(X_d - X) + (I - S)(F_d - F_e)\big]

    with every quantity in the task's (constraint-frame) coordinates; ``X_err`` = X_d − X.
    """
    I = np.eye(S.shape[0])
    return S @ Xddot_d + np.linalg.solve(M, B @ (S @ Xdot_d - Xdot) + K @ S @ X_err + (I - S) @ (F_d - F_e))


_BIG = np.finfo(float).max


def _upper_position_bound(d, v, T):
    """Largest constant a with q + v t + ½ a t² ≤ q_max on [0, T] (d = q_max − q), vectorised:
    the end-of-horizon rule 2(d − vT)/T², or −v²/(2d) when the joint must stop inside the horizon."""
    end = 2.0 * (d - v * T) / (T * T)
    stop = (d > 0.0) & (v > 0.0) & (v * T > 2.0 * d)
    if np.any(stop):
        with np.errstate(divide="ignore", over="ignore"):
            brake = -(v * v) / (2.0 * np.where(stop, d, 1.0))
        end = np.where(stop, np.maximum(brake, -_BIG), end)
    return end


def _viable_upper(d, v, T, a):
    """The viability bound of docs/theory.md §9.2 per element, from the roots numpy finds (companion-matrix
    eigenvalues, not the quadratic formula): max(−v/T, the larger real root of
    T² x² + T(2v + aT) x + v² + 2a(Tv − d)); inf where a or d is inf."""
    out = np.full(np.shape(d), np.inf)
    for i in np.ndindex(out.shape):
        if np.isinf(a[i]) or np.isinf(d[i]):  # no braking bound, or no limit
            continue
        stop = -v[i] / T
        roots = np.roots([T * T, T * (2.0 * v[i] + a[i] * T), v[i] ** 2 + 2.0 * a[i] * (T * v[i] - d[i])])
        real = roots[np.abs(roots.imag) <= 1e-9 * (1.0 + np.abs(roots.real))].real
        out[i] = max(stop, real.max()) if real.size else stop
    return out


def joint_acceleration_bounds(q, v, q_min, q_max, v_max, T, Tv, brake=None):
    """docs/theory.md §9.2 in NumPy (the written-out oracle of ``qp.kernels.joint_bounds``): (lb, ub); ``brake``
    (n,) the viable bounds' braking deceleration (None: the horizon rule alone)."""
    ub_p = _upper_position_bound(q_max - q, v, T)
    lb_p = -_upper_position_bound(q - q_min, -v, T)  # the mirror image of the upper rule
    if brake is not None:
        with np.errstate(invalid="ignore"):
            ub_p = np.minimum(ub_p, _viable_upper(q_max - q, v, T, brake))
            lb_p = np.maximum(lb_p, -_viable_upper(q - q_min, -v, T, brake))
    cross = lb_p > ub_p
    if np.any(cross):
        up = np.where(v != 0.0, v > 0.0, (q_max - q) <= (q - q_min))
        lb_p = np.where(cross & up, ub_p, lb_p)
        ub_p = np.where(cross & ~up, lb_p, ub_p)
    with np.errstate(invalid="ignore"):
        ub_v = (v_max - v) / Tv
        lb_v = (-v_max - v) / Tv
    lb = np.maximum(lb_p, lb_v)
    ub = np.minimum(ub_p, ub_v)
    above = lb_v > ub_p  # position wins over velocity: the position interval's point nearest to it
    below = ub_v < lb_p
    lb = np.where(above, ub_p, np.where(below, lb_p, lb))
    ub = np.where(above, ub_p, np.where(below, lb_p, ub))
    return lb, ub


def adaptation_step(est, Y, s, Gamma, sigma, a0, dt, dead_zone):
    """One explicit-Euler step of the adaptive law (docs/theory.md §7.3, §7.5), before the projection:
    â + dt (−Γ Yᵀ s − σ Γ (â − a₀)), the first term zero while ‖s‖ < dead_zone."""
    rate = np.zeros_like(est) if np.linalg.norm(s) < dead_zone else -(Gamma @ (Y.T @ s))
    if sigma:
        rate = rate - sigma * (Gamma @ (est - a0))
    return est + dt * rate


def collision_distance_terms(cm, q, v, t):
    """(d, J, d_dot, drift) of every pair of the CollisionModel ``cm`` at (q, q̇, t) (docs/theory.md §5.5): coal's
    witness points, then per body Pinocchio's LOCAL_WORLD_ALIGNED joint Jacobians, velocities and classical
    accelerations (not the world-frame Jacobian and its derivative the library uses), written out per pair."""
    import coal
    import pinocchio as pin

    R, model = cm.robot, cm.robot.model
    data, lwa = model.createData(), pin.LOCAL_WORLD_ALIGNED
    gm = cm.geometry.copy()
    obstacles = {o.name: o for o in cm.obstacles}
    for o in cm.obstacles:
        gm.geometryObjects[gm.getGeometryId(o.name)].placement = o.at(t)[0]
    gd = gm.createData()
    for req in gd.distanceRequests:
        req.gjk_tolerance = req.epa_tolerance = 1e-10
    pin.forwardKinematics(model, data, q, v, np.zeros(R.nv))
    pin.computeJointJacobians(model, data, q)
    pin.computeDistances(model, data, gm, gd, q)

    def body(name):
        """(radius or None, point motion (c -> (J (3, nv), velocity, acceleration at q̈ = 0)))."""
        go = gm.geometryObjects[gm.getGeometryId(name)]
        shape = go.geometry
        rho = float(shape.radius) if isinstance(shape, coal.Sphere | coal.Capsule) else None
        if name in obstacles:
            M, tw, rate = obstacles[name].at(t)
            O, V, W, A, AL = M.translation, tw[:3], tw[3:], rate[:3], rate[3:]
            Jl = Ja = np.zeros((3, R.nv))
        else:
            j = go.parentJoint
            O = data.oMi[j].translation
            vel, acc = pin.getVelocity(model, data, j, lwa), pin.getClassicalAcceleration(model, data, j, lwa)
            V, W, A, AL = vel.linear, vel.angular, acc.linear, acc.angular
            Jj = pin.getJointJacobian(model, data, j, lwa)
            Jl, Ja = Jj[:3], Jj[3:]

        def motion(c):
            r = c - O
            return (Jl - pin.skew(r) @ Ja, V + np.cross(W, r),
                    A + np.cross(AL, r) + np.cross(W, np.cross(W, r)))
        return rho, motion

    P = len(cm.pairs)
    d, J, d_dot, drift = np.empty(P), np.empty((P, R.nv)), np.empty(P), np.empty(P)
    for k, (a, b) in enumerate(cm.pairs):
        res = gd.distanceResults[k]
        d[k], n = res.min_distance, np.asarray(res.normal)
        p1, p2 = np.asarray(res.getNearestPoint1()), np.asarray(res.getNearestPoint2())
        (rho1, m1), (rho2, m2) = body(a), body(b)
        c1, c2 = p1 - (rho1 or 0.0) * n, p2 + (rho2 or 0.0) * n
        (J1, v1, a1), (J2, v2, a2) = m1(c1), m2(c2)
        J[k] = n @ (J2 - J1)
        rel = v2 - v1
        d_dot[k] = n @ rel
        drift[k] = n @ (a2 - a1)
        gap = d[k] + (rho1 or 0.0) + (rho2 or 0.0)
        if rho1 is not None and rho2 is not None and gap > 1e-9:
            drift[k] += (rel @ rel - d_dot[k] ** 2) / gap  # ṅᵀ(ċ₂ − ċ₁), ṅ = (I − nnᵀ)(ċ₂ − ċ₁)/|c₂ − c₁|
    return d, J, d_dot, drift


def fd_extended_drift(robot, q, v, t, rows, force_rows, previous, eps=1e-6):
    """Central finite difference of J_E(t) q̇ along q(t) = q + t q̇ (docs/theory.md §4.3), the bases transported
    from ``previous`` (an ExtendedTaskSpace: its V and N) and W = H: the drift h_E = J̇_E q̇ independently of the
    analytic one. ``force_rows(x, t)`` gives E_F (k, len(rows)) at the tip position x (3,) and time t."""
    import pinocchio as pin

    from hybrid_impedance.subspaces import (
        Metric,
        compute_extended_task_space,
        compute_motion_basis,
        compute_null_space_basis,
    )

    def J_E_at(e):
        s = robot.state(pin.integrate(robot.model, q, e * v), v)
        J = s.tip_jacobian[rows]
        E = force_rows(s.tip_position, t + e)
        V = compute_null_space_basis(J, previous=previous.V)
        N = compute_motion_basis(E, previous=previous.N)
        Hm = Metric.from_cholesky(s.H_cho)
        return compute_extended_task_space(J, Hm, Hm, V, E, N).J_E

    return (J_E_at(eps) - J_E_at(-eps)) / (2 * eps) @ v
