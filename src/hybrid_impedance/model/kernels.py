r"""Compiled (numba) kinematics of the model layer, for the Python paths and the compiled loops alike."""

from __future__ import annotations

from numba import njit

__all__ = ["point_jacobian"]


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
