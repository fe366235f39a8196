r"""Inverse kinematics by damped least squares, for placing scenarios (not for control)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from .._validation import as_vector
from ..errors import HybridImpedanceError
from .robot import RobotModel

__all__ = ["IKError", "solve_ik"]


class IKError(HybridImpedanceError, ValueError):
    """The target cannot be reached within the joint limits."""


def solve_ik(
    robot: RobotModel,
    target: object,
    q_init: object,
    *,
    rows: Sequence[int] = (0, 1, 2),
    rotation: object = None,
    posture_weight: float = 1e-3,
    tol: float = 1e-10,
    max_iter: int = 500,
) -> np.ndarray:
    r"""Find q with the tip at ``target`` (and orientation ``rotation`` if given).

    Damped least-squares steps :math:`\Delta q = J^T (J J^T + \mu I)^{-1} e` on the
    task rows (position rows of the LWA Jacobian; with ``rotation`` also the
    angular rows, error = log₃(R_d Rᵀ)), clipped to the joint limits, with a small
    pull towards ``q_init`` in the null space (``posture_weight``).

    Args:
        target: (3,) tip position [m] (planar arms: z ignored unless in ``rows``).
        q_init: (nq,) start and null-space reference.
        rows: position rows to satisfy (planar: (0, 1)).

    Raises:
        IKError: not converged (the message gives the remaining error).
    """
    p = np.asarray(target, dtype=float)
    if p.shape == (2,):
        p = np.array([p[0], p[1], 0.0])
    p = as_vector("target", p, 3)
    q0 = robot.check_configuration(q_init, "q_init")
    q = np.clip(q0.copy(), robot.q_min, robot.q_max)
    model, data = robot.model, robot.create_data()
    R_d = None if rotation is None else np.asarray(rotation, dtype=float)
    pos_rows = list(rows)
    err_norm = np.inf
    for _ in range(max_iter):
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        pose = data.oMf[robot.tip_id]
        J6 = pin.getFrameJacobian(model, data, robot.tip_id, pin.LOCAL_WORLD_ALIGNED)
        e = (p - pose.translation)[pos_rows]
        J = J6[pos_rows]
        if R_d is not None:
            e = np.concatenate([e, pin.log3(R_d @ pose.rotation.T)])
            J = np.vstack([J, J6[3:]])
        err_norm = float(np.linalg.norm(e))
        if err_norm < tol:
            return q
        mu = 1e-6 + 1e-2 * err_norm**2
        dq = J.T @ np.linalg.solve(J @ J.T + mu * np.eye(J.shape[0]), e)
        null = (np.eye(robot.nv) - np.linalg.pinv(J) @ J) @ robot.difference(q, q0)  # q0 ⊖ q
        q = pin.integrate(model, q, np.clip(dq + posture_weight * null, -0.3, 0.3))
        q = np.clip(q, robot.q_min, robot.q_max)
    raise IKError(f"inverse kinematics did not reach the target {p.tolist()} "
                  f"(remaining error {err_norm:.3g}) within the joint limits")
