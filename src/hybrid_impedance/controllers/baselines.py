r"""Baseline controllers: gravity compensation (optionally with a force
feed-forward and joint damping) and joint PD with gravity compensation."""

from __future__ import annotations

import numpy as np

from .._validation import as_gain, as_vector
from ..model import RobotModel
from .base import ControllerBase, ControlStep, Safety

__all__ = ["GravityCompensation", "JointPD"]


class GravityCompensation(ControllerBase):
    r"""τ = g(q) + J_tipᵀ F_cmd − D q̇ (``docs/theory.md §0``, force sign as there).

    Args:
        robot: the arm.
        force: (3,) force the tip should exert on the environment (world) [N];
            default zero (pure gravity compensation).
        damping: joint damping D [Nm·s/rad]: scalar, (nv,) or (nv, nv), PSD.

    With the tip pressed against a frictionless surface whose normal is
    along ``force``, the static equilibrium has the measured force equal to ``force``.
    """

    uses_force = False

    def __init__(self, robot: RobotModel, *, force: object = (0.0, 0.0, 0.0), damping: object = 0.0,
                 safety: Safety | None = None):
        super().__init__(robot, safety=safety)
        f = np.asarray(force, dtype=float)
        if f.shape == (2,):
            f = np.array([f[0], f[1], 0.0])
        self.force = as_vector("force", f, 3)
        self.damping = as_gain("damping", damping, robot.nv, definite=False)

    def _compute(self, t: float, q: np.ndarray, v: np.ndarray, forces: np.ndarray) -> np.ndarray:
        st = self._state(q, v)
        tau = st.g - self.damping @ st.v
        if self.force.any():
            tau = tau + st.tip_jacobian[:3].T @ self.force
        fd = np.full((1, 3), np.nan) if not self.force.any() else self.force[None, :].copy()
        force_err = {"force": self.force - forces[0]} if self.force.any() else {}
        self._last = ControlStep(t=t, tau=tau, errors=force_err, force_desired=fd)
        return tau


class JointPD(ControllerBase):
    r"""τ = g(q) + K_p (q_d ⊖ q) − K_d q̇ (q_d ⊖ q = q_d − q when nq = nv).

    Args:
        robot: the arm; q_desired: (nq,) target posture [rad].
        kp: stiffness [Nm/rad], kd: damping [Nm·s/rad] — scalar, (nv,) or (nv, nv); kp PD, kd PSD.
    """

    uses_force = False

    def __init__(self, robot: RobotModel, q_desired: object, *, kp: object = 100.0, kd: object = 20.0,
                 safety: Safety | None = None):
        super().__init__(robot, safety=safety)
        self.q_desired = as_vector("q_desired", q_desired, robot.nq)
        self.kp = as_gain("kp", kp, robot.nv)
        self.kd = as_gain("kd", kd, robot.nv, definite=False)

    def _compute(self, t: float, q: np.ndarray, v: np.ndarray, forces: np.ndarray) -> np.ndarray:
        st = self._state(q, v)
        err = self.robot.difference(st.q, self.q_desired)  # q_d ⊖ q (q_d − q when nq = nv)
        tau = st.g + self.kp @ err - self.kd @ st.v
        self._last = ControlStep(t=t, tau=tau, errors={"joint": err})
        return tau
