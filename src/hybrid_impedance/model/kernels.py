r"""Compiled (numba) kinematics of the model layer, for the Python paths and the compiled loops alike."""

from __future__ import annotations

from numba import njit

from ..linalg import cholesky_lower, take2

__all__ = ["inertia_rate", "manipulability", "point_jacobian", "slotine_li_sum", "slotine_li_velocity_part"]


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
