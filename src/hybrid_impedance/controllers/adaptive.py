r"""Adaptive AHIC in Slotine–Li form (docs/theory.md §7, Patel & Shadpey §4.3.4).

.. math::
    \tau = Y_{SL}(q,\dot q,\dot q_r,\ddot q_r)\,\hat a - K_D s + J_e^T F_e + J_c^T F_{ze},\qquad
    \dot{\hat a} = -\Gamma Y_{SL}^T s\ \ (-\ \sigma\Gamma(\hat a - a_0)),

with :math:`Y_{SL}` from Pinocchio's joint-torque regressor by polarisation
(:meth:`~hybrid_impedance.model.RobotState.slotine_li_regressor`), the same
references q̇_r, q̈_r and sliding variable s as :class:`AHICSelfMotion`, and
the estimates projected after each update onto the physically consistent set
(positive mass, positive-definite pseudo-inertia) and kept within per-body bounds of the
nominal model (:class:`EstimateBounds`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .._validation import as_gain, positive
from ..errors import InvalidParameter
from ..linalg import fit_arena, symmetrize_upper
from ..model import RobotModel, RobotState
from ..model.kernels import slotine_li_sum, slotine_li_velocity_part
from . import _adaptive_kernel
from .self_motion import AHICSelfMotion, References

__all__ = ["AdaptiveAHIC", "EstimateBounds", "project_consistent"]


@dataclass(frozen=True)
class EstimateBounds:
    """Per-body bounds on :class:`AdaptiveAHIC`'s estimates, relative to the nominal model (docs/theory.md §7.4):
    a bounded part of the physically consistent set, so that no sequence of states can make them diverge.
    The defaults are a wide safety net, not a prior: a transient of the law on a model 30 % off reached 0.71–1.34
    m₀, 0.105 m and 0.08–2.2 × the nominal second moment (planar 3R), all inside them; a bound that binds is
    a projection that is not orthogonal in the Γ⁻¹ metric and can break the law's passivity (§7.4).

    Attributes:
        mass: (low, high) factors of each body's nominal mass m₀ (the low bound at least 1e-6 kg).
        com: radius [m] around the nominal centre of mass within which the estimate's stays.
        inertia: (low, high) factors of the extreme eigenvalues of the nominal second moment about the centre
            of mass, Σ_c = ½ tr(I_c) 𝟙 − I_c, within which the estimate's eigenvalues stay (the low bound at
            least 5e-9 kg·m², half the consistency projection's floor, which already implies Σ_c ⪰ 1e-8: the
            pseudo-inertia stays positive definite and the two never contend).
    """

    mass: tuple[float, float] = (0.2, 5.0)
    com: float = 0.25
    inertia: tuple[float, float] = (0.01, 100.0)

    def __post_init__(self) -> None:
        for name, (lo, hi) in (("mass", self.mass), ("inertia", self.inertia)):
            if not (0.0 < lo <= 1.0 <= hi < np.inf):
                raise InvalidParameter(f"EstimateBounds.{name}", (lo, hi), "factors 0 < low <= 1 <= high < inf")
        positive("EstimateBounds.com", self.com)

    def table(self, a0: np.ndarray) -> np.ndarray:
        """The (nb, 8) rows m_lo, m_hi, c₀ (3), ρ, s_lo, s_hi of ``_adaptive_kernel.bound_bodies`` for the nominal
        body parameters a0 (10 nb,)."""
        m, c, S_c = _adaptive_kernel.centroidal_moments(np.ascontiguousarray(a0, dtype=float))
        out = np.empty((m.size, 8))
        for b in range(m.size):
            m0, c0, w = m[b], c[b], np.linalg.eigvalsh(S_c[b])
            m_lo = max(self.mass[0] * m0, 1e-6)
            s_lo = max(self.inertia[0] * w.min(), 0.5 * _EPS_CONSISTENT)
            out[b] = (m_lo, max(self.mass[1] * m0, m_lo), *c0, self.com, s_lo, max(self.inertia[1] * w.max(), s_lo))
        return out


def project_consistent(pi: np.ndarray, *, eps: float = 1e-8) -> np.ndarray:
    r"""Project 10·nb body parameters onto the physically consistent set (docs/theory.md §7.4).

    Each body's pseudo-inertia :math:`\mathcal J = \begin{bmatrix}\Sigma & h\\ h^T & m\end{bmatrix}`
    (Σ = ½ tr(I) 𝟙 − I, h = m c) is positive definite exactly when the mass is
    positive and the inertia about the centre of mass satisfies the triangle
    inequalities strictly; its eigenvalues are clipped at ``eps`` [kg·m²] and the
    parameters rebuilt. Consistent parameters are returned unchanged.
    """
    out = np.array(pi, dtype=float)
    nb = out.size // 10
    ok = np.empty(nb, dtype=np.bool_)
    _adaptive_kernel.pseudo_inertia_above(out, float(eps), ok)  # the bodies clearly inside the set stay as they are
    _adaptive_kernel.project_bodies(out, ok, float(eps))
    return out


#: The pseudo-inertia floor of the projection [kg·m²] (``project_consistent``'s default).
_EPS_CONSISTENT = 1e-8


class AdaptiveAHIC(AHICSelfMotion):
    r"""Adaptive AHIC: Slotine–Li law with online parameter estimates (docs/theory.md §7).

    Args:
        robot: the controller's model (its inertial parameters are the initial
            estimate a₀; its kinematics must be the arm's).
        main, tasks, K_D, reference_gain, damping, metric, limits, reference: as
            :class:`AHICSelfMotion` (the stack's metric uses the nominal model's H).
        gamma: adaptation gain Γ: a scalar γ (then Γ = γ·diag(a₀² + 10⁻²), so every
            parameter adapts at a similar relative rate), a (p,) diagonal or (p, p) PD matrix.
        friction: also estimate viscous and Coulomb friction per joint (2 nv extra
            parameters, initial 0; f(q̇) = F_v q̇ + F_c sign(q̇)).
        sigma: σ-modification leakage σ ≥ 0 [1/s] towards a₀ (robustness to force-sensor
            noise: bounds the estimates; 0 turns it off).
        dead_zone: no adaptation while ‖s‖ < dead_zone [rad/s] (0 turns it off).
        bounds: :class:`EstimateBounds` (default: mass 0.2–5 m₀, centre of mass within 0.25 m, second
            moment 0.01–100 × the nominal's), kept after each update; ``None``: the consistent set only.

    Estimates: ``estimates`` (p,), logged each step as ``extras["a_hat"]``; the
    masses as ``extras["masses"]``. Updated by explicit Euler at the control rate,
    then projected with :func:`project_consistent` and into ``bounds``. The update pauses (no
    change) on a step that follows one whose torque was saturated to τ_max, and in safe mode (no
    law runs): the saturated torque is not the law's, so its error must not be learnt from.
    """

    def __init__(self, robot: RobotModel, main, tasks=(), *, gamma: object = 1.0, friction: bool = False,
                 sigma: float = 0.0, dead_zone: float = 0.0, bounds: EstimateBounds | None = EstimateBounds(),
                 **kw) -> None:
        super().__init__(robot, main, tasks, **kw)
        self.a0 = robot.dynamic_parameters()
        if bounds is not None and not isinstance(bounds, EstimateBounds):
            raise TypeError(f"bounds must be a hi.EstimateBounds or None, got {type(bounds).__name__}")
        self.bounds = bounds
        self._bounds_table = bounds.table(self.a0) if bounds is not None else np.zeros((0, 8))
        self.estimate_friction = bool(friction)
        p = self.a0.size + (2 * robot.nv if friction else 0)
        a0 = np.concatenate([self.a0, np.zeros(p - self.a0.size)])
        g = np.asarray(gamma, dtype=float)
        self.Gamma = float(g) * np.diag(a0**2 + 1e-2) if g.ndim == 0 else as_gain("gamma", g, p)
        self.sigma = positive("sigma", sigma, allow_zero=True)
        self.dead_zone = positive("dead_zone", dead_zone, allow_zero=True)
        self._a0_full = a0
        # a copy of the model holding the current estimates: H(â), g(â), C(â) by CRBA/RNEA
        self._model_hat = pin.Model(robot.model)
        self._data_hat = self._model_hat.createData()
        self._hat_values: bytes | None = None
        self._zero = np.zeros(robot.nv)
        # the regressors of the law, on copies of the kinematics with gravity 0 and 4g: Y_SL(q̇_r, 0) =
        # ¼[Y_4g(q̇ + q̇_r, 0) − Y_0(q̇ − q̇_r, 0)] (polarisation, docs/theory.md §7.2) in 2 calls
        self._model_g0, self._model_g4 = robot.regressor_models
        self._data_g0, self._data_g4 = self._model_g0.createData(), self._model_g4.createData()
        self._pol: tuple | None = None
        self._ok_buf = np.empty(self.a0.size // 10, dtype=np.bool_)
        self._gamma_src: np.ndarray | None = None
        self._S_buf = np.empty((robot.nv, self.a0.size))  # Y_SL(q̇_r, 0) of the compiled step
        self._no_gamma = np.zeros((0, 0))  # a diagonal Γ (adapt_estimates' law)
        cls = type(self)
        self._own_model = all(getattr(cls, k) is getattr(AdaptiveAHIC, k) for k in (
            "_torque_affine", "_law", "_adapt", "_damping", "_friction", "_polarisation", "_hat", "regressor"))
        self.reset()

    def reset(self) -> None:
        super().reset()
        if hasattr(self, "_a0_full"):
            self.estimates = self._a0_full.copy()
        self._t_adapt: float | None = None
        self._saturated = False  # the last step's torque was clipped to τ_max: the next update pauses

    def _limit(self, t: float, tau: np.ndarray, events: list[str]) -> np.ndarray:
        """:meth:`ControllerBase._limit`, noting whether it saturated (the next update then pauses)."""
        before = len(events)
        out = super()._limit(t, tau, events)
        was = self._saturated
        self._saturated = any(e.startswith("torque saturated") for e in events[before:])
        if self._saturated and not was:
            events.append(f"adaptation paused at t = {t:.4f} s while the torque is saturated")
        elif was and not self._saturated:
            events.append(f"adaptation resumed at t = {t:.4f} s")
        return out

    def _hat(self) -> tuple[pin.Model, pin.Data]:
        """The model with the body estimates â as its inertias (updated when they change)."""
        a = self.estimates[: self.a0.size]
        key = a.tobytes()  # the values as they are (cheaper to compare than np.array_equal)
        if key != self._hat_values:
            model = self._model_hat
            inertias, make = model.inertias, pin.Inertia.FromDynamicParameters  # (each model.inertias read costs)
            for i in range(1, model.njoints):
                inertias[i] = make(a[10 * (i - 1) : 10 * i])
            self._hat_values = key
        return self._model_hat, self._data_hat

    def _torque_affine(self, st: RobotState, qd_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """τ = Y_SL(q̇_r, q̈_r) â − K_D s + Jᵀ F is affine in q̈_r with the *estimated* inertia:
        G = H(â) by CRBA on the model holding â (Y(q, 0, a) â − g(â) = H(â) a, linear in the
        parameters), c = Y_SL(q̇_r, 0) â − K_D s + Jᵀ F. Y_SL(q̇_r, 0) comes from
        :meth:`_polarisation` and is kept for :meth:`_law`, where Y_SL(q̇_r, q̈_r) =
        Y_SL(q̇_r, 0) + Y_0(0, q̈_r) needs one more regressor (3 in all, where the plain
        polarisation of ``RobotState.slotine_li_regressor`` takes 5). :meth:`_torque_affine_reference`
        is the all-regressor form."""
        model, data = self._hat()
        S = self._polarisation(st, qd_r)
        a = self.estimates
        nb = self.a0.size
        c = S @ a[:nb]
        if self.estimate_friction:
            n = self.robot.nv
            c = c + a[nb : nb + n] * st.v + a[nb + n :] * np.sign(st.v)
        H_hat = symmetrize_upper(pin.crba(model, data, st.q))  # crba fills the upper triangle: mirror it
        c = c - self._damping(st, st.v - qd_r) + self._ff
        return H_hat, c

    def _polarisation(self, st: RobotState, qd_r: np.ndarray) -> np.ndarray:
        r"""Y_SL(q̇_r, 0) (nv, 10·nb) = Y(0, 0) + ¼[N(q̇ + q̇_r) − N(q̇ − q̇_r)] (N: the velocity part of the
        regressor, docs/theory.md §7.2) as ¼[Y_4g(q̇ + q̇_r, 0) − Y_0(q̇ − q̇_r, 0)]: gravity enters the
        regressor linearly, so a model with gravity 4g carries the 4 Y(0, 0) (remembered for :meth:`_law`)."""
        q, v, zero = st.q, st.v, self._zero
        reg = pin.computeJointTorqueRegressor
        Y4 = reg(self._model_g4, self._data_g4, q, v + qd_r, zero)
        S = slotine_li_velocity_part(Y4, reg(self._model_g0, self._data_g0, q, v - qd_r, zero), np.empty_like(Y4))
        self._pol = (st, qd_r, S)
        return S

    def _torque_affine_reference(self, st: RobotState, qd_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """τ = Y_SL(q̇_r, q̈_r) â − K_D s + Jᵀ F is affine in q̈_r with the *estimated* inertia:
        G = H(â) (columns Y(q, 0, e_i) â − g(â)), c = Y_SL(q̇_r, 0) â − K_D s + Jᵀ F."""
        n = self.robot.nv
        zero = np.zeros(n)
        Y0 = self.regressor(st, References(qd_r=qd_r, qdd_r=zero))
        nb = self.a0.size
        a = self.estimates
        g_hat = st.regressor(zero, zero) @ a[:nb]
        H_hat = np.column_stack([st.regressor(zero, e) @ a[:nb] - g_hat for e in np.eye(n)])
        H_hat = 0.5 * (H_hat + H_hat.T)
        c = Y0 @ a - self._damping(st, st.v - qd_r) + self._ff
        return H_hat, c

    def regressor(self, st: RobotState, ref: References) -> np.ndarray:
        """(nv, p) Y_SL with friction columns [diag(q̇), diag(sign q̇)] when estimated."""
        Y = st.slotine_li_regressor(ref.qd_r, ref.qdd_r)
        if self.estimate_friction:
            Y = np.hstack([Y, np.diag(st.v), np.diag(np.sign(st.v))])
        return Y

    def _law(self, st: RobotState, ref: References, s: np.ndarray) -> np.ndarray:
        pol = self._pol
        if pol is not None and pol[0] is st and pol[1] is ref.qd_r:
            # Y_SL(q̇_r, q̈_r) = Y(0, q̈_r) + ½P, as RobotState.slotine_li_regressor forms it
            Yq = pin.computeJointTorqueRegressor(self._model_g0, self._data_g0, st.q, self._zero,
                                                 np.asarray(ref.qdd_r, float))
            Y = slotine_li_sum(Yq, pol[2], np.empty_like(pol[2]))
            if self.estimate_friction:
                Y = np.hstack([Y, np.diag(st.v), np.diag(np.sign(st.v))])
        else:
            Y = self.regressor(st, ref)
        self._pol = None
        tau = Y @ self.estimates - self._damping(st, s) + self._ff
        self._adapt(Y, s)
        return tau

    def _adapt(self, Y: np.ndarray, s: np.ndarray) -> None:
        """One step of the update law (docs/theory.md §7.3, §7.5) with the regressor Y (nv, p) and s (nv,):
        ``_adaptive_kernel.adapt_estimates`` (any Γ), then the projection onto consistent bodies."""
        new = np.empty(self._a0_full.size)
        if not _adaptive_kernel.adapt_estimates(self.estimates, np.ascontiguousarray(Y, dtype=float),
                                                np.ascontiguousarray(s, dtype=float), self._law_params(),
                                                self.a0.size // 10, new, self._ok_buf):
            return  # never let one bad step poison the estimates
        _adaptive_kernel.project_bodies(new[: self.a0.size], self._ok_buf, _EPS_CONSISTENT)
        _adaptive_kernel.bound_bodies(new[: self.a0.size], self._bounds_table)
        self.estimates = new

    def _law_params(self) -> tuple:
        """The ``law`` bundle of ``_adaptive_kernel.adapt_estimates`` for this step (its dt from the last update)."""
        t = self._t_now
        dt = 0.0 if self._t_adapt is None or self._saturated else max(t - self._t_adapt, 0.0)
        self._t_adapt = t
        gd = self._gamma_diagonal()
        full = self._no_gamma if gd is not None else np.ascontiguousarray(self.Gamma, dtype=float)
        return (gd if gd is not None else self._a0_full, full, float(self.sigma), self._a0_full, float(dt),
                float(self.dead_zone), _EPS_CONSISTENT)

    def _gamma_diagonal(self) -> np.ndarray | None:
        """diag(Γ) (p,) when Γ is diagonal (Γ x = diag(Γ) * x exactly), else ``None``."""
        if self.Gamma is not self._gamma_src:
            G = self.Gamma
            self._gamma_src = G
            self._gamma_diag = np.diag(G).copy() if np.count_nonzero(G - np.diag(np.diag(G))) == 0 else None
        return self._gamma_diag

    # -- the compiled step (docs/theory.md §11) -------------------------------

    def _fused_needs_state(self) -> bool:
        # the own torque model and law take arrays; a subclass's, or a full Γ, take the RobotState route
        return not (self._own_model and self._gamma_diagonal() is not None)

    def _fused_stage(self, st, q, v, C, qd_r, front, stage):
        """:meth:`_torque_affine` and the acceleration stage in one compiled call (``_adaptive_kernel.adaptive_stage``):
        G = H(â) by CRBA, c from S = Y_SL(q̇_r, 0) (two regressors, kept for :meth:`_fused_law`), τ."""
        if st is not None:
            return super()._fused_stage(st, q, v, C, qd_r, front, stage)
        has_L, prev, has_box, tau_hi, has_tau, qdd_r, V, qp = stage
        model, data = self._hat()
        H_hat = pin.crba(model, data, q)
        reg = pin.computeJointTorqueRegressor
        zero = self._zero
        Y4 = reg(self._model_g4, self._data_g4, q, v + qd_r, zero)
        Y0 = reg(self._model_g0, self._data_g0, q, v - qd_r, zero)
        K_D, kd = (self._no_gain, self._kd_inertia) if self.K_D is None else (self.K_D, 0.0)
        S, tau = self._S_buf, np.empty(self.robot.nv)
        status = _adaptive_kernel.adaptive_stage(
            front, qd_r, (has_L, C), (prev, self._sm_params), self._acc_solver.kernel_params(), has_box,
            (H_hat, Y4, Y0, self.estimates, self.estimate_friction), (v, K_D, kd), (tau_hi, has_tau),
            (S, qdd_r, tau, V, qp[1]), (self._caches, self._arena), qp[0])
        return status, tau

    def _fused_law(self, st, q, v, qd_r, qdd_r, solution, s, tau):
        """The adaptation after :meth:`_fused_stage` (``_adaptive_kernel.adaptive_update``: :meth:`_adapt` with
        Y = Y_0(0, q̈_r) + S and the friction columns, then the projection); τ as that stage gave it."""
        if st is not None:
            return super()._fused_law(st, q, v, qd_r, qdd_r, solution, s, tau)
        Yq = pin.computeJointTorqueRegressor(self._model_g0, self._data_g0, q, self._zero, qdd_r)
        new = np.empty(self._a0_full.size)
        if _adaptive_kernel.adaptive_update(self.estimates, Yq, self._S_buf, v, s, self._law_params(),
                                            self.estimate_friction, self._bounds_table, (new, self._ok_buf),
                                            self._arena):
            self.estimates = new  # (never let one bad step poison the estimates)
        if self._arena[1] > self._arena.shape[0]:
            self._arena = fit_arena(self._arena)
        return tau

    def _extend_extras(self, extras: dict) -> None:
        extras["a_hat"] = self.estimates.copy()
        extras["masses"] = self.estimates[: self.a0.size : 10].copy()

    def _packed_extras(self) -> tuple[tuple[str, int], ...]:
        return (("a_hat", self.estimates.size), ("masses", self.a0.size // 10))

    def _fill_packed_extras(self, values: np.ndarray, more: dict[str, int]) -> None:
        est, a, m = self.estimates, more["a_hat"], more["masses"]
        values[a : a + est.size] = est
        values[m : m + self.a0.size // 10] = est[: self.a0.size : 10]
