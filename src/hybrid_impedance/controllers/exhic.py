r"""Extended hybrid impedance control (ExHIC), docs/theory.md §4.

Oh, Chung & Youm's law in the inertially decoupled extended task space
:math:`\dot x_E = [\dot r_P; \dot r_F; \dot x_N] = J_E \dot q`:

.. math::
    \tau = J_P^T\Lambda_P(a_P - h_P) + J_F^T\Lambda_F(a_F - h_F) + J_N^T\Lambda_N(a_N - h_N)
         + C\dot q + g + J^T F_{meas}

with the targets (motion: mass–spring–damper; force: mass–damper driven by
the force error; null space: mass–damper in velocity)

.. math::
    a_P = \ddot r_{Pd} + M_P^{-1}(B_P\dot e_P + K_P e_P),\quad
    a_F = M_F^{-1}(K_F e_F - B_F \dot r_F),\quad
    a_N = \ddot x_{Nd} + M_N^{-1} B_N \dot e_N .
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .. import status as status_codes
from .._validation import as_gain, as_vector, positive
from ..errors import DimensionError, InvalidParameter
from ..geometry import Plane, Sphere, Surface
from ..linalg import cholesky, fit_arena, new_arena
from ..model import RobotModel, RobotState, Workspace
from ..model.state import tip_dynamics
from ..subspaces import ExtendedTaskSpace, Metric, NullSpaceBasis, compute_extended_task_space
from ..tasks.kernels import KIND_CODES, KIND_POSE
from ..trajectories import Constant, Trajectory
from ._exhic_kernel import (
    P_THETA_D,
    SURF_PLANE,
    SURF_SPHERE,
    exhic_step,
    out_layout,
    pack_constants,
)
from .base import ControllerBase, ControlStep, DiagnosticsLayout, Safety

__all__ = ["ContactSwitch", "ExHIC", "ExHICGains", "TaskSpace"]

#: Task kinds → rows of the 6-row LOCAL_WORLD_ALIGNED tip quantities.
_TASK_ROWS = {
    "xy": (0, 1),
    "xytheta": (0, 1, 5),
    "position": (0, 1, 2),
    "pose": (0, 1, 2, 3, 4, 5),
}


@dataclass(frozen=True)
class ExHICGains:
    r"""Gains of the ExHIC targets (docs/theory.md §4.5). Scalars multiply the identity.

    Defaults are Oh, Chung & Youm's: B_P = 60, K_F = 0.8, B_F = 100, B_N = 0.03,
    κ = 1, M_P = Λ_P, M_F = Λ_F, M_N = Λ_N (``None`` = that inertia). K_P is not
    legible in the source: the library's default K_P = 2500 N/m (per task axis).
    With M_P = Λ_P and B_P = 60 the motion loop Λ_P ë_P + B_P ė_P + K_P e_P = 0
    has, along an eigenvector of Λ_P with eigenvalue λ, ω = √(K_P/λ) = 50/√(λ/kg)
    rad/s and ζ = B_P/(2√(K_P λ)) = 0.6/√(λ/kg): ζ = 0.6 only at λ = 1 kg (0.36 at
    2.8 kg). On the source's 0.5/0.4/0.3 m arm Λ_P is 0.38–1.03 kg along
    ``exhic_line`` (ζ 0.97–0.59, ω 81–49 rad/s), 1.1–2.1 kg in contact on
    ``exhic_transition`` (ζ 0.58–0.41) and 0.30–5.1 kg before it (ζ 1.09–0.27):
    stiff enough for the sub-millimetre tracking of the source's figures.

    Attributes:
        K_P: motion stiffness [N/m (N·m/rad for angular rows)].
        B_P: motion damping [N·s/m]. K_F: force gain [-]. B_F: force damping [N·s/m].
        B_N: null-space damping [kg·m²/s-like units of Λ_N]. kappa: gradient gain κ.
        M_P, M_F, M_N: target inertias (``None``: Λ_P, Λ_F, Λ_N). M_P is given in task
            space (m × m) like K_P and B_P and projected on the motion directions.

    With M = Λ the loop's bandwidth follows the arm's inertia: fine for the
    source's planar arm, too fast for a light wrist at 500 Hz (e.g. the Panda's
    rotational Λ ~ 0.01 kg·m² gives Λ⁻¹B_P ~ 6000 s⁻¹; the linear eigenvalues of
    its pose-task Λ_P at the ``panda_wipe`` start, 4.6 and 10 kg, give ζ 0.28 and
    0.19). For such arms give M_P explicitly (the Panda scenarios do: M_P = 2 kg /
    0.2 kg·m², K_P = ω²M_P, B_P = 2ωM_P with ω = 25 rad/s, so ζ = 1 whatever Λ_P).
    """

    K_P: object = 2500.0
    B_P: object = 60.0
    K_F: object = 0.8
    B_F: object = 100.0
    B_N: object = 0.03
    kappa: float = 1.0
    M_P: object = None
    M_F: object = None
    M_N: object = None


@dataclass(frozen=True)
class ContactSwitch:
    r"""Motion → force switching with hysteresis (docs/theory.md §4.6).

    Force control starts at the first control instant whose measured normal
    push exceeds ``on`` [N]; it stops only after the push stayed below ``off``
    [N] for ``dwell`` [s]. ``mode``: ``"auto"`` (switch), ``"force"`` (force
    control along the surface normal from the start), ``"motion"`` (never).
    """

    mode: str = "auto"
    on: float = 1.0
    off: float = 0.2
    dwell: float = 0.05


@dataclass
class TaskSpace:
    """Task rows and the per-step task quantities (internal helper of ExHIC)."""

    kind: str
    rows: tuple[int, ...]
    pos_rows: tuple[int, ...] = field(init=False)

    def __post_init__(self) -> None:
        self.pos_rows = tuple(i for i, r in enumerate(self.rows) if r < 3)


class ExHIC(ControllerBase):
    r"""Extended hybrid impedance controller (Oh, Chung & Youm; docs/theory.md §1–§4).

    Args:
        robot: the arm.
        trajectory: desired tip position, ``traj(t) -> (p, ṗ, p̈)`` (3,) each, world
            [m]; default: hold the tip's position at the first step.
        task: ``"xy"`` or ``"xytheta"`` (planar arms), ``"position"`` or ``"pose"``
            (spatial arms); default ``"xy"`` for planar arms and ``"pose"`` else.
            Orientation targets are the tip's orientation at the first step
            (``orientation=`` overrides: a (3, 3) rotation, or an angle [rad] for
            ``"xytheta"``); the orientation error is the SO(3) log of R_d Rᵀ.
        surface: the controller's model of the contact surface (:class:`Plane` or
            :class:`Sphere`); ``None`` for free motion only.
        force: desired normal push f_d ≥ 0 [N] into the surface, or a callable of t;
            in the library's sign convention λ_Fd = −f_d (docs/theory.md §2.3).
        gains: :class:`ExHICGains`.
        null_objective: ``"manipulability"`` (gradient of √det(J Jᵀ) of the task
            rows), ``"posture"`` (gradient of −½‖q_posture ⊖ q‖²), ``None``, or a callable
            ``(state, t) -> ∇w`` (nv,) of your own objective w(q, t) (e.g. a repulsion from an obstacle).
        posture: (nq,) posture for ``"posture"`` (default: q at the first step).
        metric: ``"H"`` (dynamically consistent, default) or ``"I"`` (comparison).
        contact: :class:`ContactSwitch`.
        damping: (σ₀, λ_max) of the singularity-robust inverse: λ is raised
            smoothly when the smallest weighted singular value of J falls below σ₀
            (docs/theory.md §1.3); (0, 0) turns it off.
        diagnostics: also compute the full decomposition (``last.extras["ets"]``, as
            :meth:`decomposition` gives it on request) and the off-diagonal coupling of
            Λ_E (``last.extras["coupling"]``) each step; costs a pure-Python
            decomposition per step.

    Drift terms (how each is computed): h_P = Ė_P ẋ + E_P J̇q̇, h_F = Ė_F ẋ + E_F J̇q̇
    and h_N = J̇_N q̇ are analytic (docs/theory.md §4.3): J̇ is Pinocchio's
    ``getFrameJacobianTimeVariation`` (LWA), Ḣ = C + Cᵀ, Ė_F from the surface
    geometry (zero for a plane), and V̇, Ṅ from parallel transport — no finite
    differences. ẍ_Nd = 0 (docs/theory.md §4.4).
    """

    def __init__(
        self,
        robot: RobotModel,
        *,
        trajectory: Trajectory | Callable | None = None,
        task: str | None = None,
        orientation: object = None,
        surface: Surface | None = None,
        force: float | Callable[[float], float] = 0.0,
        gains: ExHICGains | None = None,
        null_objective: str | None = "manipulability",
        posture: object = None,
        metric: str = "H",
        contact: ContactSwitch | None = None,
        damping: tuple[float, float] = (1e-3, 0.05),
        diagnostics: bool = False,
        safety: Safety | None = None,
    ) -> None:
        super().__init__(robot, safety=safety)
        kind = task or ("xy" if robot.planar else "pose")
        if kind not in _TASK_ROWS:
            raise InvalidParameter("task", kind, f"one of {sorted(_TASK_ROWS)}")
        if robot.planar and kind in ("position", "pose"):
            raise InvalidParameter("task", kind, "'xy' or 'xytheta' for a planar arm")
        if not robot.planar and kind in ("xy", "xytheta"):
            raise InvalidParameter("task", kind, "'position' or 'pose' for a spatial arm")
        self.task = TaskSpace(kind, _TASK_ROWS[kind])
        m = len(self.task.rows)
        if m > robot.nv:
            raise InvalidParameter("task", kind, f"at most {robot.nv} task rows for a {robot.nv}-joint arm")
        self.m = m
        self.trajectory = trajectory
        self._orientation_arg = orientation
        if surface is not None and not isinstance(surface, (Plane, Sphere)):
            raise TypeError(f"surface must be a hi.Plane or hi.Sphere, got {type(surface).__name__}")
        self.surface = surface
        self.force = force if callable(force) else positive("force", force, allow_zero=True)
        self.gains = gains or ExHICGains()
        if not (null_objective in (None, "manipulability", "posture") or callable(null_objective)):
            raise InvalidParameter("null_objective", null_objective,
                                   "'manipulability', 'posture', None or a callable (state, t) -> ∇w (nv,)")
        self.null_objective = null_objective
        self._posture_arg = None if posture is None else as_vector("posture", posture, robot.nq)
        self._flat = robot.nq == robot.nv  # configurations are vectors: q_posture ⊖ q = q_posture − q
        if metric not in ("H", "I"):
            raise InvalidParameter("metric", metric, "'H' or 'I'")
        self.metric = metric
        self.contact = contact or ContactSwitch()
        if self.contact.mode not in ("auto", "force", "motion"):
            raise InvalidParameter("contact.mode", self.contact.mode, "'auto', 'force' or 'motion'")
        if not self.contact.on > self.contact.off >= 0:
            raise InvalidParameter("contact thresholds", (self.contact.on, self.contact.off), "on > off >= 0")
        self.damping = (positive("damping[0]", damping[0], allow_zero=True),
                        positive("damping[1]", damping[1], allow_zero=True))
        self.diagnostics = diagnostics
        g = self.gains
        self._K_P = as_gain("K_P", g.K_P, m, definite=False)
        self._B_P = as_gain("B_P", g.B_P, m, definite=False)
        self._K_F = as_gain("K_F", g.K_F, 1, definite=False)
        self._B_F = as_gain("B_F", g.B_F, 1, definite=False)
        r = robot.nv - m
        self._B_N = as_gain("B_N", g.B_N, r, definite=False)
        self._M = {
            "P": None if g.M_P is None else as_gain("M_P", g.M_P, m),
            "F": None if g.M_F is None else as_gain("M_F", g.M_F, 1),
            "N": None if g.M_N is None else as_gain("M_N", g.M_N, r),
        }
        self.kappa = float(g.kappa)
        self._V = NullSpaceBasis("J")
        self._N = NullSpaceBasis("E_F")
        # per-step constants of the compiled step
        n = robot.nv
        self._r = r
        self._rows = np.array(self.task.rows)
        self._pos_index = np.array(self.task.pos_rows, dtype=np.intp)
        self._pos_src = np.array([self.task.rows[i] for i in self.task.pos_rows], dtype=np.intp)
        self._n_pos = len(self.task.pos_rows)
        self._manip_index = np.array([i for i, row in enumerate(self.task.rows) if not robot.planar or row < 3],
                                     dtype=np.intp)
        self._zeros_0m = np.zeros((0, m))
        self._zeros_n = np.zeros(n)
        self._zero_gain = {"P": np.zeros((m, m)), "F": np.zeros((1, 1)), "N": np.zeros((r, r))}
        self._zeros_3 = np.zeros(3)
        self._auto = self.contact.mode == "auto"
        self._sphere = isinstance(surface, Sphere)
        self._plane = isinstance(surface, Plane)
        self._surf = np.zeros(8)  # the kernel's surface model (SURF_* code, point/normal or centre/radius)
        if isinstance(surface, Plane):
            self._surf[0], self._surf[1:4], self._surf[4:7] = SURF_PLANE, surface.point, surface.normal
        elif isinstance(surface, Sphere):
            self._surf[0], self._surf[1:4], self._surf[4] = SURF_SPHERE, surface.center, surface.radius
        self._kind = KIND_CODES[kind]
        self._metric_H = metric == "H"
        self._layouts = (out_layout(n, m, 0), out_layout(n, m, 1))  # where exhic_step puts what, per k
        self._packs = (self._packed_layout(0), self._packed_layout(1))  # the packed ControlStep, per k
        self._arena = new_arena()  # the compiled step's intermediate arrays (grown to fit by its first step)
        has_M = tuple(self._M[b] is not None for b in "PFN")
        self._idx = pack_constants(self.task.rows, self._pos_index, self._pos_src, self._manip_index, self._kind,
                                   self._metric_H, has_M)
        self._GP = np.ascontiguousarray(np.stack([self._K_P, self._B_P, self._gain_or_zero("P")]))
        self._GN = np.ascontiguousarray(np.stack([self._B_N, self._gain_or_zero("N")]))
        self._par = np.array([self.damping[0], self.damping[1], self.kappa, 0.0, self._K_F[0, 0], self._B_F[0, 0],
                              self._gain_or_zero("F")[0, 0], getattr(self._V, "rank_tol", 0.0)])
        self.reset()

    # -- state ------------------------------------------------------------

    def reset(self) -> None:
        """Forget the targets, the contact mode and the bases (next step re-initialises them)."""
        super().reset()
        self._V.reset()
        self._N.reset()
        self._in_contact = self.contact.mode == "force"
        self._below_since: float | None = None
        self._traj: Trajectory | Callable | None = self.trajectory
        self._R_d: np.ndarray | None = None
        self._theta_d: float | None = None
        self._R_d_arr = np.eye(3)  # the kernel's R_d (a placeholder until initialised)
        self._posture: np.ndarray | None = self._posture_arg
        self._mode_k: int | None = None
        self._inputs: tuple | None = None  # (q, q̇, V, E_F, N, λ) of the last step, for decomposition()
        self._decomposition_ws: Workspace | None = None
        self._ready = False  # targets taken from the first state
        cls = type(self)
        self._own_state = all(getattr(cls, k) is getattr(ExHIC, k) for k in ("_state", "_initialise"))
        self._E_prev = self._zeros_0m[:, :0]

    @property
    def in_contact(self) -> bool:
        """True while the normal direction is force-controlled."""
        return self._in_contact

    def _initialise(self, st: RobotState) -> None:
        if self._traj is None:
            self._traj = Constant(st.tip_position)
        if self.task.kind == "pose" and self._R_d is None:
            R = self._orientation_arg
            self._R_d = st.tip_rotation.copy() if R is None else np.asarray(R, dtype=float)
        if self.task.kind == "xytheta" and self._theta_d is None:
            self._theta_d = st.tip_angle if self._orientation_arg is None else float(self._orientation_arg)
        if self._R_d is not None and self._R_d_arr is not self._R_d:
            self._R_d = self._R_d_arr = np.ascontiguousarray(self._R_d, dtype=float)
        if self._theta_d is not None:
            self._par[P_THETA_D] = float(self._theta_d)
        if self._posture is None:
            self._posture = st.q.copy()
        self._ready = True

    # -- contact geometry -------------------------------------------------

    def _normal(self, x: np.ndarray, xdot: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Outward unit normal n̂ (3,) at the tip x [m] moving at ẋ (3,) [m/s], and its time derivative (3,)."""
        s = self.surface
        if isinstance(s, Plane):
            return s.normal, self._zeros_3
        assert isinstance(s, Sphere)  # validated in __init__
        d = x - s.center_at(t)
        r = float(np.linalg.norm(d))
        n = d / r
        rel = xdot - s.velocity
        return n, (rel - n * (n @ rel)) / r

    def _surface_now(self, t: float) -> np.ndarray:
        """The kernel's (8,) surface model at t (``_exhic_kernel.project``)."""
        s = self.surface
        if isinstance(s, Sphere):
            out = self._surf.copy()
            out[1:4] = s.center_at(t)
            return out
        return self._surf

    def _update_mode(self, t: float, f_normal: float) -> bool:
        """Apply the hysteresis; True when the mode changed."""
        if self.surface is None or self.contact.mode == "motion":
            return False
        if self.contact.mode == "force":
            return False
        was = self._in_contact
        if not self._in_contact:
            if f_normal > self.contact.on:
                self._in_contact = True
                self._below_since = None
        elif f_normal < self.contact.off:
            if self._below_since is None:
                self._below_since = t
            elif t - self._below_since >= self.contact.dwell:
                self._in_contact = False
                self._below_since = None
        else:
            self._below_since = None
        return was != self._in_contact

    # -- control law ------------------------------------------------------

    def _force_desired(self, t: float) -> float:
        return float(self.force(t)) if callable(self.force) else float(self.force)

    def _task_vector(self, v3: np.ndarray) -> np.ndarray:
        """Embed a (3,) linear quantity into the m task rows (zeros on orientation rows)."""
        out = np.zeros(self.m)
        out[self._pos_index] = v3[self._pos_src]
        return out

    def _compute(self, t: float, q: np.ndarray, v: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """Torque (nv,) [Nm] at time t [s] from q (nq,), v (nv,) and the tip force reading forces[0] [N].

        The numerics run compiled (``_exhic_kernel.exhic_step``, the law written out in
        the module docstring); this method gathers the state, the contact geometry
        and the targets, and unpacks what the kernel reports.
        """
        t0 = time.perf_counter()
        st = None
        no = self.null_objective
        if self._ready and self._own_state and (no is None or no == "posture"):  # the Pinocchio terms, no state
            x, R, tip_J, tip_dJ, H, C, g = tip_dynamics(self.robot, self.workspace, q, v)  # H: its upper triangle
        else:
            st = self._state(q, v)
            if not self._ready:
                self._initialise(st)
            x, R, tip_J, tip_dJ, H, C, g = (st.tip_position, st.tip_rotation, st.tip_jacobian, st.tip_jacobian_dot,
                                            st.H, st.C, st.g)
        F = forces[0]
        surface = self.surface

        # contact mode and the normal n̂ (E_F = n̂ᵀ, docs/theory.md §2.1)
        events: tuple[str, ...] = ()
        n_hat = n_dot = self._zeros_3
        if surface is not None:
            n_hat, n_dot = (surface.normal, self._zeros_3) if self._plane else self._normal(x, tip_J[:3] @ v, t)
            if self._auto and self._update_mode(t, -float(n_hat @ F)):
                events = (f"contact {'on' if self._in_contact else 'off'} at t = {t:.4f} s",)
        k = 1 if (self._in_contact and surface is not None) else 0
        if k != self._mode_k:
            self._N.reset()
            self._mode_k = k
        V_basis, N_basis = self._V, self._N
        if V_basis.basis is None:
            V_basis.compute(tip_J[self._rows])
        if N_basis.basis is None:
            E0 = self._zeros_0m if k == 0 else self._task_vector(n_hat)[None, :]
            N_basis.compute(E0)
            self._E_prev = self._zeros_0m[:, :0]  # align the new basis once

        pva = self._desired_pva(t)
        has_grad = self._r > 0 and self.null_objective is not None
        if not has_grad:
            grad = self._zeros_n
        elif st is None:  # the posture objective (the stateless case): q_posture ⊖ q (q_posture − q when nq = nv)
            grad = self._posture - q if self._flat else self.robot.difference(q, self._posture)
        else:
            grad = self._objective_gradient(st, t)
        f = self.force
        f_d = float(f(t)) if callable(f) else float(f)
        lay = self._layouts[k]
        pack, time_at = self._packs[k]
        out, ar = pack.new_values(), self._arena
        status = exhic_step(
            (H, C, g, v, tip_J, tip_dJ, x, R, F), (V_basis.basis, N_basis.basis, self._E_prev),
            (k, self._sphere, n_hat, n_dot, self._surface_now(t) if self._sphere else self._surf, f_d),
            (pva, self._R_d_arr, grad, has_grad),
            (self._idx, self._par, self._GP, self._GN), (out, ar))
        if ar[1] > ar.shape[0]:
            self._arena = fit_arena(ar)
        if status:
            raise _kernel_error(status, float(out[lay.damping]))
        n, r = self.robot.nv, self._r
        m = n - r
        V = out[lay.V].reshape(n, r)
        N = out[lay.N].reshape(m, m - k)
        E_F = out[lay.E_F].reshape(k, m)
        V_basis.advance(V)  # the transported bases (NullSpaceBasis state)
        N_basis.advance(N)
        self._E_prev = E_F
        self._inputs = (q.copy(), v.copy(), V, E_F, N, float(out[lay.damping]))
        tau = out[lay.tau]
        out[time_at] = time.perf_counter() - t0
        step = ControlStep.packed(t, tau, pack, out, out[lay.force_desired].reshape(1, 3), events)
        if self.diagnostics:
            ets, extras = self.decomposition(), step.extras  # (an ordinary step from here on)
            del extras["safe_mode"]  # compute() sets it, after these
            extras["ets"], extras["coupling"] = ets, ets.coupling()
        self._last = step
        return tau

    def _packed_layout(self, k: int) -> tuple[DiagnosticsLayout, int]:
        """(layout, solve-time entry) of the packed :class:`ControlStep` of a step with k force rows: the
        errors position (the linear rows of x_d − x), tangential, force, null_velocity, x_N_dot
        (and orientation for a pose task), the extras mode, damping, lambda_F, manipulability, a_E,
        h_E, solve_time and safe_mode, all in :func:`exhic_step`'s result vector (:func:`out_layout`)
        followed by a few entries of their own (the constants 0, NaN and k, the time, safe mode)."""
        lay = self._layouts[k]
        zero, nan, mode, time_at, safe = range(lay.size, lay.size + 5)
        template = np.zeros(lay.size + 5)
        template[nan], template[mode] = np.nan, float(k)
        r = self._r
        errors = [("position", lay.x_error.start, (self._n_pos,), "array"),
                  ("tangential", lay.tangential if self.surface is not None else zero, (), "array"),
                  ("force", lay.e_F.start if k else nan, (), "array"),
                  ("null_velocity", lay.e_N_dot.start, (r,), "array"),
                  ("x_N_dot", lay.x_N_dot.start, (r,), "array")]
        if self._kind == KIND_POSE:
            errors.append(("orientation", lay.orientation, (), "array"))
        n = self.robot.nv
        extras = [("mode", mode, (), "float"), ("damping", lay.damping, (), "float"),
                  ("lambda_F", lay.lam_F.start if k else zero, (), "float"),
                  ("manipulability", lay.manipulability, (), "float"), ("a_E", lay.a_E.start, (n,), "array"),
                  ("h_E", lay.h_E.start, (n,), "array"), ("solve_time", time_at, (), "float"),
                  ("safe_mode", safe, (), "float")]
        return DiagnosticsLayout(errors, extras, template), time_at

    def _desired_pva(self, t: float) -> np.ndarray:
        """(3, 3) rows p_d, ṗ_d, p̈_d [m, m/s, m/s²] of the trajectory at t (world; a user's callable:
        its three (3,) outputs)."""
        traj = self._traj
        if isinstance(traj, Trajectory):
            return traj.pva(t)
        pva = np.array(traj(t), dtype=float)
        if pva.shape != (3, 3):
            raise DimensionError("trajectory(t)", "three (3,) arrays (p, ṗ, p̈)", pva.shape)
        return pva

    def _gain_or_zero(self, block: str) -> np.ndarray:
        M = self._M[block]
        return M if M is not None else self._zero_gain[block]

    def _manip_rows(self) -> tuple[int, ...]:
        return tuple(r for r in self.task.rows) if not self.robot.planar else tuple(r for r in self.task.rows if r < 3)

    def _objective_gradient(self, st: RobotState, t: float) -> np.ndarray:
        if callable(self.null_objective):
            return as_vector("null_objective gradient", self.null_objective(st, t), self.robot.nv)
        if self.null_objective == "manipulability":
            return st.manipulability_gradient(self._manip_rows())
        return self._posture - st.q if self._flat else self.robot.difference(st.q, self._posture)  # q_posture ⊖ q

    @property
    def null_space_basis(self) -> np.ndarray | None:
        """The current (transported) null-space basis V (n, r)."""
        return self._V.basis

    def decomposition(self) -> ExtendedTaskSpace | None:
        """The extended-task-space decomposition of the last step (computed on request;
        ``None`` before the first step)."""
        if self._inputs is None:
            return None
        q, v, V, E_F, N, lam = self._inputs
        if self._decomposition_ws is None:  # (not the step's workspace: a call between steps changes nothing)
            self._decomposition_ws = Workspace(self.robot)
        st = RobotState(self.robot, q, v, workspace=self._decomposition_ws, _checked=True)
        J, H = st.tip_jacobian[self._rows], st.H
        metric = Metric.from_cholesky(cholesky(H)) if self.metric == "H" else Metric.identity(self.robot.nv)
        return compute_extended_task_space(J, metric, metric if self.metric == "H" else H, V, E_F, N, damping=lam)


def _kernel_error(status: int, lam: float) -> Exception:
    """The library's exception for a kernel status code."""
    from ..errors import TaskDefinitionError

    if status == status_codes.NOT_POSITIVE_DEFINITE:
        return np.linalg.LinAlgError("H is not positive definite")
    if status == status_codes.ERR_DAMPING:
        return InvalidParameter("damping", lam, "> 0: J W⁻¹ Jᵀ is singular (J has rank < m), "
                                "the undamped inverse does not exist")
    what = {status_codes.ERR_FORCE: "E_F must have full row rank (E_F M⁻¹ E_Fᵀ is singular)",
            status_codes.ERR_MOTION: "N must have full column rank",
            status_codes.ERR_NULL: "V must have full column rank (Vᵀ W V is singular) and H positive definite"}
    return TaskDefinitionError(what.get(status, f"decomposition failed ({status_codes.describe(status)})"))
