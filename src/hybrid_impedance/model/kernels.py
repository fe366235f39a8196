r"""Compiled (numba) kinematics of the model layer, for the Python paths and the compiled loops alike."""

from __future__ import annotations

import math

from numba import njit

from ..linalg import cholesky_lower, take2

__all__ = [
    "PAIR_BODY1",
    "PAIR_BODY2",
    "PAIR_OBSTACLE",
    "PAIR_RHO1",
    "PAIR_RHO2",
    "PAIR_ROUND",
    "REF_D",
    "REF_POSE",
    "distance_bounds",
    "distance_rows",
    "distance_terms",
    "inertia_rate",
    "manipulability",
    "near_bound_rows",
    "point_jacobian",
    "rate_bounds",
    "refresh_references",
    "slotine_li_sum",
    "slotine_li_velocity_part",
]


@njit(cache=True, nogil=True)
def point_jacobian(Jv, Jw, r, out):
    r"""out (3, nv) ← :math:`J_v - [r]_\times J_\omega`: the linear Jacobian of a point at r (3,) [m] from its
    frame's origin (world axes), from the frame's LOCAL_WORLD_ALIGNED blocks J_v, J_ω (3, nv)
    (docs/theory.md §0.2). Returns ``out``, which may be ``Jv`` itself. The one definition:
    :meth:`~hybrid_impedance.RobotState.point` (J_p and, twice, J̇_p) and the simulator's contact
    points call it."""
    for j in range(Jv.shape[1]):
        a = Jv[0, j] - (r[1] * Jw[2, j] - r[2] * Jw[1, j])
        b = Jv[1, j] - (r[2] * Jw[0, j] - r[0] * Jw[2, j])
        c = Jv[2, j] - (r[0] * Jw[1, j] - r[1] * Jw[0, j])
        out[0, j], out[1, j], out[2, j] = a, b, c
    return out


@njit(cache=True, nogil=True)
def manipulability(J, rows, ar=None):
    r"""Yoshikawa's manipulability :math:`w = \sqrt{\det(J_r J_r^T)}` of the rows ``rows`` (int64) of J (m, n)
    (docs/theory.md §0.6), as the product of the diagonal of the Cholesky factor of :math:`J_r J_r^T`:
    0 where that Gram matrix is not numerically positive definite (at a singularity). The one
    definition: :meth:`~hybrid_impedance.RobotState.manipulability` and the ExHIC step call it."""
    nm = rows.shape[0]
    n = J.shape[1]
    G = take2(ar, nm, nm)
    for i in range(nm):
        for j in range(i, nm):
            s = 0.0
            for col in range(n):
                s += J[rows[i], col] * J[rows[j], col]
            G[i, j] = s
            G[j, i] = s
    L, ok = cholesky_lower(G, ar)
    w = 0.0
    if ok:
        w = 1.0
        for i in range(nm):
            w *= L[i, i]
    return w


@njit(cache=True, nogil=True)
def inertia_rate(C, out):
    r"""out (n, n) ← :math:`\dot H = C + C^T` from the Christoffel Coriolis matrix C (n, n) (docs/theory.md §0.4);
    returns ``out``. The one definition: :attr:`~hybrid_impedance.RobotState.H_dot` and the compiled
    steps' metric rate Ẇ = Ḣ call it."""
    n = C.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = C[i, j] + C[j, i]
    return out


@njit(cache=True, nogil=True)
def slotine_li_velocity_part(Y4, Y0, out):
    r"""out (nv, p) ← :math:`Y_{SL}(\dot q_r, 0)
    = \tfrac14[\mathcal Y_{4g}(q, \dot q + \dot q_r, 0) - \mathcal Y_0(q, \dot q - \dot q_r, 0)]`
    (docs/theory.md §7.2) from the two regressors on the models with gravity 4g and 0
    (:attr:`~hybrid_impedance.RobotModel.regressor_models`). With :func:`slotine_li_sum`, the one
    definition of :math:`Y_{SL}`: ``RobotState.slotine_li_regressor`` and AdaptiveAHIC's steps call
    them. Returns ``out``."""
    for i in range(Y4.shape[0]):
        for j in range(Y4.shape[1]):
            out[i, j] = (Y4[i, j] - Y0[i, j]) * 0.25
    return out


@njit(cache=True, nogil=True)
def slotine_li_sum(Yq, S, out):
    r"""out (nv, p) ← :math:`Y_{SL}(\dot q_r, \ddot q_r) = \mathcal Y_0(q, 0, \ddot q_r) + Y_{SL}(\dot q_r, 0)`
    (docs/theory.md §7.2) from Yq = :math:`\mathcal Y_0(q, 0, \ddot q_r)` and S of
    :func:`slotine_li_velocity_part`. Returns ``out``."""
    for i in range(Yq.shape[0]):
        for j in range(Yq.shape[1]):
            out[i, j] = Yq[i, j] + S[i, j]
    return out


#: Columns of a collision model's per-pair constants (:func:`distance_bounds`, :func:`distance_terms`) after the nv
#: reach weights: the pair's obstacle (−1: a self pair), the two shapes' radii, 1.0 where both are round, the two
#: bodies (a joint index, or nj + i for obstacle i).
PAIR_OBSTACLE, PAIR_RHO1, PAIR_RHO2, PAIR_ROUND, PAIR_BODY1, PAIR_BODY2 = range(6)
#: Columns of a pair's reference after the nv joint coordinates: its distance, then its obstacle's pose (12).
REF_D, REF_POSE = 0, 1


@njit(cache=True, nogil=True)
def _body_point(b, c, motion, v, Jc, vel, acc):
    r"""The centre point c (3,) held fixed in body b: its linear Jacobian Jc (3, nv), velocity vel (3,) and
    acceleration at q̈ = 0 acc (3,) (world frame), for a joint body (b < nj) from the world-frame Jacobian
    and its derivative restricted to b's supporting columns, :math:`J_c = J_v + J_\omega\times c`,
    :math:`a_c = (\dot J_v + \dot J_\omega\times c)\dot q + \omega\times v_c`; for obstacle b − nj from its
    origin O, velocity V, angular velocity W and their rates A, α (``obstacles`` row [O V W A α]):
    :math:`v_c = V + W\times r`, :math:`a_c = A + \alpha\times r + W\times(W\times r)`, r = c − O, J_c = 0."""
    support, Jw, dJw, obstacles = motion
    nj, nv = support.shape
    if b >= nj:
        o = obstacles[b - nj]
        r0, r1, r2 = c[0] - o[0], c[1] - o[1], c[2] - o[2]
        w0, w1, w2 = o[6], o[7], o[8]
        vel[0] = o[3] + w1 * r2 - w2 * r1
        vel[1] = o[4] + w2 * r0 - w0 * r2
        vel[2] = o[5] + w0 * r1 - w1 * r0
        wr0, wr1, wr2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0
        acc[0] = o[9] + (o[13] * r2 - o[14] * r1) + (w1 * wr2 - w2 * wr1)
        acc[1] = o[10] + (o[14] * r0 - o[12] * r2) + (w2 * wr0 - w0 * wr2)
        acc[2] = o[11] + (o[12] * r1 - o[13] * r0) + (w0 * wr1 - w1 * wr0)
        for j in range(nv):
            Jc[0, j] = Jc[1, j] = Jc[2, j] = 0.0
        return
    w0 = w1 = w2 = 0.0
    a0 = a1 = a2 = 0.0
    vel[0] = vel[1] = vel[2] = 0.0
    for j in range(nv):
        if support[b, j] == 0.0:
            Jc[0, j] = Jc[1, j] = Jc[2, j] = 0.0
            continue
        x, y, z = Jw[3, j], Jw[4, j], Jw[5, j]
        Jc[0, j] = Jw[0, j] + (y * c[2] - z * c[1])
        Jc[1, j] = Jw[1, j] + (z * c[0] - x * c[2])
        Jc[2, j] = Jw[2, j] + (x * c[1] - y * c[0])
        vj = v[j]
        vel[0] += Jc[0, j] * vj
        vel[1] += Jc[1, j] * vj
        vel[2] += Jc[2, j] * vj
        w0 += x * vj
        w1 += y * vj
        w2 += z * vj
        x, y, z = dJw[3, j], dJw[4, j], dJw[5, j]
        a0 += (dJw[0, j] + (y * c[2] - z * c[1])) * vj
        a1 += (dJw[1, j] + (z * c[0] - x * c[2])) * vj
        a2 += (dJw[2, j] + (x * c[1] - y * c[0])) * vj
    acc[0] = a0 + (w1 * vel[2] - w2 * vel[1])
    acc[1] = a1 + (w2 * vel[0] - w0 * vel[2])
    acc[2] = a2 + (w0 * vel[1] - w1 * vel[0])


@njit(cache=True, nogil=True)
def distance_terms(idx, d, witness, consts, motion, v, out, scratch):
    r"""The distance Jacobian, rate and drift of the pairs ``idx`` from their witness points (docs/theory.md §5.5,
    §9.2; the one definition, behind :meth:`~hybrid_impedance.model.CollisionModel.distances` and ``near``).

    With the centre points :math:`c_1 = p_1 - \rho_1 n`, :math:`c_2 = p_2 + \rho_2 n` held fixed in their bodies
    (ρ: a sphere's or a capsule's radius, 0 for the other shapes):
    :math:`J = n^{\mathsf T}(J_{c_2} - J_{c_1})`, :math:`\dot d = n^{\mathsf T}(\dot c_2 - \dot c_1)` and
    :math:`h = n^{\mathsf T}(\ddot c_2 - \ddot c_1)|_{\ddot q = 0}
    + (\|\dot c_2 - \dot c_1\|^2 - \dot d^2)/\|c_2 - c_1\|`, the last term
    (ṅᵀ(ċ₂ − ċ₁)) only when both shapes are round, 0 when one is flat-faced.

    Args:
        idx: (k,) int64 the pairs; d: (k,) their signed distances [m]; witness: (p1, p2) (k, 3) their witness
            points (world frame [m]).
        consts: (P, nv + 6) the model's per-pair constants (the ``PAIR_*`` columns after the nv weights).
        motion: (support, Jw, dJw, obstacles): support (nj, nv) 1.0 where velocity column j moves joint body b;
            Jw, dJw (6, nv) the world-frame joint Jacobian and its time derivative (``pin.computeJointJacobians
            TimeVariation``, rows linear then angular); obstacles (m, 15) each obstacle's [O V W A α] (world
            frame: origin [m], linear and angular velocity, their rates).
        v: (nv,) q̇ [rad/s].
        out: (J (k, nv), d_dot (k,), drift (k,), n (k, 3)): filled; n, the unit normal from p₁ to p₂, is read
            where its first entry is finite (coal's, for close or penetrating pairs), set to (p₂ − p₁)/d elsewhere.
        scratch: (6 nv + 18,) float64 work space.
    """
    p1, p2 = witness
    J, d_dot, drift, n = out
    nv = v.shape[0]
    c0 = consts.shape[1] - 6
    Jc1 = scratch[: 3 * nv].reshape(3, nv)
    Jc2 = scratch[3 * nv : 6 * nv].reshape(3, nv)
    vecs = scratch[6 * nv : 6 * nv + 18].reshape(6, 3)
    c1, c2, v1, v2, a1, a2 = vecs[0], vecs[1], vecs[2], vecs[3], vecs[4], vecs[5]
    for a in range(idx.shape[0]):
        k = idx[a]
        rho1, rho2 = consts[k, c0 + PAIR_RHO1], consts[k, c0 + PAIR_RHO2]
        if not math.isfinite(n[a, 0]):
            for i in range(3):
                n[a, i] = (p2[a, i] - p1[a, i]) / d[a]
        for i in range(3):
            c1[i] = p1[a, i] - rho1 * n[a, i]
            c2[i] = p2[a, i] + rho2 * n[a, i]
        _body_point(int(consts[k, c0 + PAIR_BODY1]), c1, motion, v, Jc1, v1, a1)
        _body_point(int(consts[k, c0 + PAIR_BODY2]), c2, motion, v, Jc2, v2, a2)
        for j in range(nv):
            J[a, j] = n[a, 0] * (Jc2[0, j] - Jc1[0, j]) + n[a, 1] * (Jc2[1, j] - Jc1[1, j]) \
                + n[a, 2] * (Jc2[2, j] - Jc1[2, j])
        r0, r1, r2 = v2[0] - v1[0], v2[1] - v1[1], v2[2] - v1[2]
        dd = n[a, 0] * r0 + n[a, 1] * r1 + n[a, 2] * r2
        d_dot[a] = dd
        h = n[a, 0] * (a2[0] - a1[0]) + n[a, 1] * (a2[1] - a1[1]) + n[a, 2] * (a2[2] - a1[2])
        gap = d[a] + rho1 + rho2
        if consts[k, c0 + PAIR_ROUND] != 0.0 and gap > 1e-9:
            h += (r0 * r0 + r1 * r1 + r2 * r2 - dd * dd) / gap
        drift[a] = h
    return out


@njit(cache=True, nogil=True)
def distance_bounds(qj, poses, refs, consts, radius, threshold, active, out):
    r"""The broad phase of :meth:`~hybrid_impedance.model.CollisionModel.near`: which pairs may be closer than
    ``threshold`` [m]. Each pair's signed distance is bounded from below by the last one computed for it,
    :math:`d \ge d_{\mathrm{ref}} - \sum_i w_i|q_i - q_{\mathrm{ref},i}| - \|O - O_{\mathrm{ref}}\|
    - r\|R - R_{\mathrm{ref}}\|_F` (the distance is 1-Lipschitz in the points' displacements; a point of a body
    moves at most w_i per unit of joint i, a joint that moves both bodies changes nothing; a point of an obstacle
    within r of its origin moves at most ‖ΔO‖ + r‖ΔR‖); a pair never computed is a candidate.

    Args:
        qj: (nv,) joint coordinates (``RobotModel.joint_positions``); poses: (m, 12) each obstacle's [O, R
            row-major] now.
        refs: (P, nv + 13) each pair's [q_ref | d_ref | its obstacle's pose] when last computed (d_ref = −inf:
            never); consts: (P, nv + 6) the per-pair constants (the nv weights w, then the ``PAIR_*`` columns);
            radius: (m,) each obstacle's reach about its origin [m] (inf: a half-space).
        active: (P,) bool the pairs coal computes, updated in place to the candidates.
        out: (2, P) int64: row 0 the candidates, row 1 the pairs whose ``active`` changed.

    Returns:
        (the number of candidates, the number of changed pairs).
    """
    P = refs.shape[0]
    nv = qj.shape[0]
    nc = nt = 0
    for k in range(P):
        b = refs[k, nv + REF_D]
        if b != -math.inf:
            for i in range(nv):
                w = consts[k, i]
                if w != 0.0:
                    b -= w * abs(qj[i] - refs[k, i])
            o = int(consts[k, nv + PAIR_OBSTACLE])
            if o >= 0:
                x = poses[o]
                r0 = nv + REF_POSE
                e0, e1, e2 = x[0] - refs[k, r0], x[1] - refs[k, r0 + 1], x[2] - refs[k, r0 + 2]
                b -= math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
                sq = 0.0
                for i in range(3, 12):
                    sq += (x[i] - refs[k, r0 + i]) ** 2
                if sq > 0.0:
                    b -= radius[o] * math.sqrt(sq)
        near = b < threshold
        if near:
            out[0, nc] = k
            nc += 1
        if near != active[k]:
            active[k] = near
            out[1, nt] = k
            nt += 1
    return nc, nt


@njit(cache=True, nogil=True)
def refresh_references(cand, d, qj, poses, refs, consts):
    """Record the distances d (c,) coal computed for the pairs ``cand`` (c,) int64 at the joint coordinates qj and
    the obstacle poses (m, 12) as their references of :func:`distance_bounds` (``refs`` (P, nv + 13), in place;
    ``consts`` names each pair's obstacle)."""
    nv = qj.shape[0]
    for a in range(cand.shape[0]):
        p = cand[a]
        for i in range(nv):
            refs[p, i] = qj[i]
        refs[p, nv + REF_D] = d[a]
        o = int(consts[p, nv + PAIR_OBSTACLE])
        if o >= 0:
            for i in range(12):
                refs[p, nv + REF_POSE + i] = poses[o, i]


@njit(cache=True, nogil=True)
def distance_rows(cand, found, state, pairs, threshold, out, scratch):
    r"""The narrow phase's bookkeeping and rows of :meth:`~hybrid_impedance.model.CollisionModel.near`: record the
    distances coal computed for the candidates as their references (:func:`distance_bounds`), keep those closer
    than ``threshold`` [m] and compute their :func:`distance_terms`.

    Args:
        cand: (c,) int64 the candidates; found: (d (c,), points (2c, 3), normals (c, 3)) coal's distances, witness
            points (p₁ then p₂ of each candidate) and, where d ≤ 1 mm, normals (read there only; (p₂ − p₁)/d
            elsewhere).
        state: (qj (nv,), poses (m, 12), v (nv,), motion of :func:`distance_terms`).
        pairs: (refs, consts) as :func:`distance_bounds` (refs updated in place).
        out: (idx (c,) int64, d (c,), p1, p2, n (c, 3), J (c, nv), d_dot (c,), drift (c,)), their first k rows
            filled with the pairs kept; scratch: :func:`distance_terms`'.

    Returns:
        k, the number of pairs kept.
    """
    d_all, points, normals = found
    qj, poses, v, motion = state
    refs, consts = pairs
    idx, d, p1, p2, n, J, d_dot, drift = out
    c = cand.shape[0]
    refresh_references(cand, d_all, qj, poses, refs, consts)
    k = 0
    for a in range(c):
        p = cand[a]
        if d_all[a] < threshold:
            idx[k] = p
            d[k] = d_all[a]
            for i in range(3):
                p1[k, i] = points[2 * a, i]
                p2[k, i] = points[2 * a + 1, i]
                n[k, i] = normals[a, i] if d_all[a] <= 1e-3 else math.nan
            k += 1
    distance_terms(idx[:k], d[:k], (p1[:k], p2[:k]), consts, motion, v, (J[:k], d_dot[:k], drift[:k], n[:k]),
                   scratch)
    return k


@njit(cache=True, nogil=True)
def rate_bounds(k, dk, v, consts, shared, motion, radius):
    r"""The bounds of a pair's distance rate and drift (:func:`distance_terms`' ḋ and h) without their witness
    points, from the broad phase's weights: with W = Σ_i w_i abs(q̇_i) and S = Σ_{i: w_i ≠ 0} abs(q̇_i) over the
    joints that move one body and not the other, S_c = Σ abs(q̇_i) over the revolute joints that move both (the common
    ancestor's rotation Ω, ‖Ω‖ ≤ S_c), and for an obstacle pair s_o = ‖V‖ + ‖ω‖ r, a_o = ‖A‖ + (‖α‖ + ‖ω‖²) r
    (r its reach about its origin):

    .. math::
        |\dot d| \le W + s_o,\qquad |h| \le 2SW + 2S_cW + S_c^2 g + a_o + [\text{round}]\,(W + s_o + S_c g)^2/g,

    g = d + ρ₁ + ρ₂. (In the common ancestor's frame a body point's acceleration at q̈ = 0 is at most S·W per
    body; Coriolis 2Ω×v and centripetal Ω×(Ω×r) add the S_c terms, and r ∥ n removes Ω̇×r; docs/theory.md §9.2.)

    Pair k at distance dk [m]; v (nv,) q̇; consts (P, nv + 6), shared (P, nv) 1.0 where a revolute joint moves
    both bodies; motion (m, 15) [O V W A α] and radius (m,) of the obstacles. Returns (rate [m/s], drift [m/s²]).
    """
    nv = v.shape[0]
    S = W = Sc = 0.0
    for i in range(nv):
        s = abs(v[i])
        w = consts[k, i]
        if w != 0.0:
            S += s
            W += w * s
        if shared[k, i] != 0.0:
            Sc += s
    so = ao = 0.0
    o = int(consts[k, nv + PAIR_OBSTACLE])
    if o >= 0:
        x = motion[o]
        r = radius[o]
        lin = math.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5])
        om = math.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8])
        acc = math.sqrt(x[9] * x[9] + x[10] * x[10] + x[11] * x[11])
        al = math.sqrt(x[12] * x[12] + x[13] * x[13] + x[14] * x[14])
        so = lin + (om * r if om != 0.0 else 0.0)
        ao = acc + ((al + om * om) * r if al + om != 0.0 else 0.0)
    g = dk + consts[k, nv + PAIR_RHO1] + consts[k, nv + PAIR_RHO2]
    h = 2.0 * S * W + 2.0 * Sc * W + Sc * Sc * abs(g) + ao
    if consts[k, nv + PAIR_ROUND] != 0.0 and g > 1e-9:
        u = W + so + Sc * g
        h += u * u / g
    return W + so, h


@njit(cache=True, nogil=True)
def near_bound_rows(cand, d_all, state, pairs, threshold, out):
    r"""The narrow phase of :meth:`~hybrid_impedance.model.CollisionModel.near_bounds`: record the distances coal
    computed for the candidates as their references (:func:`refresh_references`), keep those closer than
    ``threshold`` [m] with their weights and :func:`rate_bounds`.

    Args:
        cand: (c,) int64 the candidates; d_all: (c,) their distances [m].
        state: (qj (nv,), poses (m, 12), v (nv,), motion (m, 15), radius (m,)).
        pairs: (refs, consts, shared) of :func:`distance_bounds` and :func:`rate_bounds` (refs updated).
        out: (idx (c,) int64, d (c,), W (c, nv), rate (c,), drift (c,)), their first k rows filled.

    Returns:
        k, the number of pairs kept.
    """
    qj, poses, v, motion, radius = state
    refs, consts, shared = pairs
    idx, d, W, rate, drift = out
    nv = qj.shape[0]
    refresh_references(cand, d_all, qj, poses, refs, consts)
    k = 0
    for a in range(cand.shape[0]):
        if d_all[a] < threshold:
            p = cand[a]
            idx[k] = p
            d[k] = d_all[a]
            for i in range(nv):
                W[k, i] = consts[p, i]
            rate[k], drift[k] = rate_bounds(p, d_all[a], v, consts, shared, motion, radius)
            k += 1
    return k
