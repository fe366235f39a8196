r"""Extended hybrid impedance control (ExHIC), docs/theory.md §4.

Oh, Chung & Youm's law in the inertially decoupled extended task space
:math:`\dot x_E = [\dot r_P; \dot r_F; \dot x_N] = J_E \dot q`:

.. math::
    \tau = J_P^T\Lambda_P(a_P - h_P) + J_F^T\Lambda_F(a_F - h_F) + J_N^T\Lambda_N(a_N - h_N)
         + C\dot q + g + J^T \hat F

(:math:`\hat F`: the measured force, its tangential part led by half its last change, §4.2)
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
from ..errors import DimensionError, InvalidParameter, TaskDefinitionError
from ..geometry import Plane, Sphere, Surface, project_onto
from ..linalg import cholesky, fit_arena, new_arena
from ..model import RobotModel, RobotState, Workspace
from ..model.state import tip_dynamics
from ..subspaces import ExtendedTaskSpace, Metric, NullSpaceBasis, compute_extended_task_space
from ..tasks.kernels import KIND_CODES, KIND_POSE
from ..trajectories import Constant, Trajectory
from ._exhic_kernel import (
    P_THETA_D,
    SURF_NONE,
    SURF_PLANE,
    SURF_SPHERE,
    exhic_step,
    out_layout,
    pack_constants,
)
from .base import ControllerBase, ControlStep, DiagnosticsLayout, Safety

__all__ = ["ContactSwitch", "ExHIC", "ExHICGains", "SensedNormal", "TaskSpace", "sensed_normal"]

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
        friction_lead: ℓ ∈ [0, 1] of the fed-forward force F̂ = F + ℓ P_t (F_k − F_{k−1}) (docs/theory.md
            §4.2): the share of the last period's change of the tangential (friction) reading added to the
            feed-forward, ½ extrapolating it to the middle of the hold; 0 feeds the reading forward as it is.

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
    friction_lead: float = 0.5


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


@dataclass(frozen=True)
class SensedNormal:
    r"""Force directions from the sensor, for a surface whose pose the controller is not told
    (docs/theory.md §4.7; Oh, Chung & Youm's tracking task frame, "derived from sensor measurements").

    Each control step with a measured push of at least ``min_force`` [N] measures the normal
    :func:`sensed_normal` (the tip force without its part along the tip's velocity, which is where
    the friction lies) and low-passes the estimate towards it with time constant ``time_constant``
    [s]; below ``min_force`` the estimate is held. The surface given to :class:`ExHIC` is the prior:
    its normal at the tip starts the estimate. The estimated surface is the plane through the tip with
    the estimated normal (E_F = n̂ᵀ, Ė_F = 0: the estimate is treated as piecewise constant).

    Attributes:
        time_constant: τ of the low-pass [s], > 0.
        min_force: the smallest push that updates the estimate [N], > 0.
        min_speed: below this tip speed [m/s] the force alone gives the normal (no friction correction).
    """

    time_constant: float = 0.05
    min_force: float = 2.0
    min_speed: float = 1e-3

    def __post_init__(self) -> None:
        positive("time_constant", self.time_constant)
        positive("min_force", self.min_force)
        positive("min_speed", self.min_speed, allow_zero=True)


def sensed_normal(F: np.ndarray, xdot: np.ndarray, min_speed: float) -> np.ndarray:
    r"""The outward normal (3,) a measured tip force F (3,) [N] shows while the tip moves at ẋ (3,) [m/s]
    (docs/theory.md §4.7): :math:`\hat n = -F_\perp/\lVert F_\perp\rVert`, :math:`F_\perp = F - (F^T\hat v)\hat v`
    with :math:`\hat v = \dot x/\lVert\dot x\rVert` (Coulomb friction lies along the sliding velocity, the
    push along −n̂); F itself below ``min_speed``. F must be non-zero."""
    speed = float(np.linalg.norm(xdot))
    Fp = F
    if speed > min_speed:
        vh = xdot / speed
        Fp = F - vh * float(F @ vh)
    return -Fp / np.linalg.norm(Fp)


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
        surface: the controller's model of the contact surface (:class:`Plane`, :class:`Sphere`,
            :class:`Cylinder` or an :class:`ImplicitSurface` φ(x) of your own: E_F and Ė_F from its
            gradient and Hessian), or a sequence of up to 3 of them touched at once (a corner: two
            walls; a groove; a vertex: three), each a force direction E_F row n̂ᵀ while in
            contact (k ≤ 3 rows, in the order given); ``None`` for free motion only.
        force: desired normal push f_d ≥ 0 [N] into the surface, or a callable of t;
            in the library's sign convention λ_Fd = −f_d (docs/theory.md §2.3). With several
            surfaces: one value for all, or a sequence of one per surface.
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
        sensed_normal: a :class:`SensedNormal` to take the force direction from the measured force and
            the tip's motion instead of ``surface`` (then the prior: one surface only); ``None``: the
            surface model's normal.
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
        sensed_normal: SensedNormal | None = None,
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
        self.surface = surface
        self.surfaces = _surfaces(surface, m)
        self.force = force
        self._forces = _forces(force, len(self.surfaces))
        if sensed_normal is not None:
            if not isinstance(sensed_normal, SensedNormal):
                raise TypeError(f"sensed_normal must be a hi.SensedNormal or None, got {type(sensed_normal).__name__}")
            if len(self.surfaces) != 1:
                raise InvalidParameter("sensed_normal", sensed_normal, "one surface (the prior) to sense the normal "
                                       f"of; got {len(self.surfaces)} surfaces")
        self.sensed_normal = sensed_normal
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
        self._K_F = as_gain("K_F", g.K_F, 1, definite=False)  # scalars: K_F I_k, B_F I_k, M_F I_k
        self._B_F = as_gain("B_F", g.B_F, 1, definite=False)
        r = robot.nv - m
        self._B_N = as_gain("B_N", g.B_N, r, definite=False)
        self._M = {
            "P": None if g.M_P is None else as_gain("M_P", g.M_P, m),
            "F": None if g.M_F is None else as_gain("M_F", g.M_F, 1),
            "N": None if g.M_N is None else as_gain("M_N", g.M_N, r),
        }
        self.kappa = float(g.kappa)
        self.friction_lead = positive("friction_lead", g.friction_lead, allow_zero=True, upper=1.0)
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
        self._planes = sensed_normal is None and all(isinstance(sf, Plane) for sf in self.surfaces)
        self._surf = [_surface_model(sf) for sf in self.surfaces]  # the kernel's models (SURF_* code, ...)
        self._projected = [bool(sm[0] != SURF_NONE) for sm in self._surf]  # p_d projected in the kernel
        # fixed planes: their (n̂_c, ṅ_c = 0), the same at every x and t
        self._plane_geo = [sf.normal_rate(np.zeros(3), np.zeros(3), 0.0) for sf in self.surfaces] \
            if self._planes else None
        self._n = n
        self._surf_none = np.zeros(8)  # SURF_NONE: p_d projected here (several surfaces in contact)
        self._sensed_surf = np.zeros(8)  # SensedNormal: the plane through the tip with the sensed normal
        self._sensed_surf[0] = SURF_PLANE
        self._fixed_normals: dict[tuple[int, ...], np.ndarray] = {}  # planes: (k, 3) normals per active set
        self._zeros_k3 = np.zeros((0, 3))
        self._kind = KIND_CODES[kind]
        self._metric_H = metric == "H"
        s_count = len(self.surfaces)
        self._layouts = tuple(out_layout(n, m, k) for k in range(s_count + 1))  # where exhic_step puts what, per k
        self._packs = tuple(self._packed_layout(k) for k in range(s_count + 1))  # the packed ControlStep, per k
        self._arena = new_arena()  # the compiled step's intermediate arrays (grown to fit by its first step)
        has_M = tuple(self._M[b] is not None for b in "PFN")
        self._idx = pack_constants(self.task.rows, self._pos_index, self._pos_src, self._manip_index, self._kind,
                                   self._metric_H, has_M)
        self._GP = np.ascontiguousarray(np.stack([self._K_P, self._B_P, self._gain_or_zero("P")]))
        self._GN = np.ascontiguousarray(np.stack([self._B_N, self._gain_or_zero("N")]))
        self._par = np.array([self.damping[0], self.damping[1], self.kappa, 0.0, self._K_F[0, 0], self._B_F[0, 0],
                              self._gain_or_zero("F")[0, 0], getattr(self._V, "rank_tol", 0.0),
                              self.friction_lead])
        self.reset()

    # -- state ------------------------------------------------------------

    def reset(self) -> None:
        """Forget the targets, the contact mode and the bases (next step re-initialises them)."""
        super().reset()
        self._V.reset()
        self._N.reset()
        self._on = [self.contact.mode == "force"] * len(self.surfaces)  # force control per surface
        self._below_since: list[float | None] = [None] * len(self.surfaces)
        self._traj: Trajectory | Callable | None = self.trajectory
        self._R_d: np.ndarray | None = None
        self._theta_d: float | None = None
        self._R_d_arr = np.eye(3)  # the kernel's R_d (a placeholder until initialised)
        self._posture: np.ndarray | None = self._posture_arg
        self._active: tuple[int, ...] | None = None  # the surfaces in force control at the last step
        # constant desired pushes: f_d (k,) per set of surfaces in contact, made once
        self._fd_const: dict | None = None if any(callable(f) for f in self._forces) else {}
        self._inputs: tuple | None = None  # (q, q̇, V, E_F, N, λ) of the last step, for decomposition()
        self._decomposition_ws: Workspace | None = None
        self._ready = False  # targets taken from the first state
        self._F_prev = np.zeros(3)  # the last reading, for F̂ (read while the same surfaces stay in contact)
        cls = type(self)
        self._own_state = all(getattr(cls, k) is getattr(ExHIC, k) for k in ("_state", "_initialise"))
        self._E_prev = self._zeros_0m[:, :0]
        self._n_est: np.ndarray | None = None  # the sensed normal (SensedNormal) and when it was updated
        self._n_est_t = 0.0

    @property
    def in_contact(self) -> bool:
        """True while a normal direction is force-controlled (any surface's)."""
        return any(self._on)

    @property
    def contacts(self) -> tuple[bool, ...]:
        """Per surface (in the order given), whether its normal is force-controlled now."""
        return tuple(self._on)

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

    @property
    def normal_estimate(self) -> np.ndarray | None:
        """The sensed normal (3,) (:class:`SensedNormal`; ``None`` before the first step or without one)."""
        return None if self._n_est is None else self._n_est.copy()

    def _sense(self, t: float, x: np.ndarray, xdot: np.ndarray, F: np.ndarray) -> np.ndarray:
        """Update the sensed normal with the measured force F (3,) at time t (docs/theory.md §4.7)."""
        sn = self.sensed_normal
        assert sn is not None
        if self._n_est is None:  # the prior: the surface model's normal at the tip
            self._n_est = np.array(self.surfaces[0].normal_rate(x, self._zeros_3, t)[0], dtype=float)
            self._n_est_t = t
        n = self._n_est
        push = -float(n @ F)
        if push >= sn.min_force and np.all(np.isfinite(F)):
            a = 1.0 - np.exp(-max(t - self._n_est_t, 0.0) / sn.time_constant)
            n = n + a * (sensed_normal(F, xdot, sn.min_speed) - n)
            n = n / np.linalg.norm(n)
        self._n_est, self._n_est_t = n, t
        return n

    def _surface_now(self, c: int, t: float) -> np.ndarray:
        """The kernel's (8,) model of surface c at t (``_exhic_kernel.project``)."""
        s, model = self.surfaces[c], self._surf[c]
        if isinstance(s, Sphere):
            out = model.copy()
            out[1:4] = s.center_at(t)
            return out
        return model

    def _pushes(self, normals: list[np.ndarray], F: np.ndarray) -> np.ndarray:
        """The measured push f_c ≥ 0 [N] on each surface from the tip force F (3,): −n̂ᵀF for one surface,
        else the pushes whose sum −Σ f_c n̂_c is nearest F (the normals' least squares; −n̂_cᵀF each where the
        normals are dependent)."""
        if len(normals) == 1:
            return np.array([-float(normals[0] @ F)])
        Nm = np.array(normals)
        G = Nm @ Nm.T
        if np.linalg.cond(G) < 1e8:
            return -np.linalg.solve(G, Nm @ F)
        return -(Nm @ F)

    def _update_mode(self, t: float, pushes: np.ndarray) -> tuple[str, ...]:
        """Apply the hysteresis of each surface (docs/theory.md §4.6) to its measured push [N]; the events
        of the surfaces whose mode changed."""
        events = []
        c_on, c_off, dwell = self.contact.on, self.contact.off, self.contact.dwell
        for c, f_normal in enumerate(pushes):
            was = self._on[c]
            if not was:
                if f_normal > c_on:
                    self._on[c] = True
                    self._below_since[c] = None
            elif f_normal < c_off:
                since = self._below_since[c]
                if since is None:
                    self._below_since[c] = t
                elif t - since >= dwell:
                    self._on[c] = False
                    self._below_since[c] = None
            else:
                self._below_since[c] = None
            if was != self._on[c]:
                what = "contact" if len(pushes) == 1 else f"contact {self.surfaces[c].name or c}"
                events.append(f"{what} {'on' if self._on[c] else 'off'} at t = {t:.4f} s")
        return tuple(events)

    # -- control law ------------------------------------------------------

    def _forces_desired(self, t: float, active: tuple[int, ...]) -> np.ndarray:
        """(k,) desired pushes f_d [N] on the surfaces ``active`` at t."""
        return np.array([float(f(t)) if callable(f) else f for f in (self._forces[c] for c in active)])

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
        surfaces = self.surfaces

        # contact modes and the normals n̂_c (E_F = (n̂_cᵀ), docs/theory.md §2.1)
        events: tuple[str, ...] = ()
        geo: list[tuple[np.ndarray, np.ndarray]] = []
        if surfaces:
            xdot = self._zeros_3 if self._planes else tip_J[:3] @ v
            if self._planes:  # fixed planes: constant normals, no rates
                geo = self._plane_geo
            elif self.sensed_normal is None:
                geo = [sf.normal_rate(x, xdot, t) for sf in surfaces]
            else:  # the plane through the tip with the sensed normal
                n_est = self._sense(t, x, xdot, F)
                geo = [(n_est, self._zeros_3)]
                self._sensed_surf[1:4], self._sensed_surf[4:7] = x, n_est
            if self._auto:
                events = self._update_mode(t, self._pushes([g[0] for g in geo], F))
        active = self._active
        if events or active is None:  # the surfaces in force control (changed only by a mode switch or reset)
            active = tuple(c for c, on in enumerate(self._on) if on)
        k = len(active)
        F_prev = self._F_prev if active == self._active else F  # F̂ = F on the first step of a contact set
        if active != self._active:
            self._N.reset()
            self._active = active
            if k > 1 and np.linalg.matrix_rank(np.array([geo[c][0] for c in active]), tol=1e-6) < k:
                names = [surfaces[c].name or str(c) for c in active]
                raise TaskDefinitionError(f"the normals of the surfaces in contact {names} are linearly dependent "
                                          "at the tip: one tip cannot push on them independently (E_F must have "
                                          "full row rank)")
        if self._planes:
            normals = self._fixed_normals.get(active)
            if normals is None:
                normals = self._fixed_normals[active] = np.array([geo[c][0] for c in active]).reshape(k, 3)
            rates, has_Ed = normals, False
        else:
            normals = np.array([geo[c][0] for c in active]).reshape(k, 3)
            rates = np.array([geo[c][1] for c in active]).reshape(k, 3)
            has_Ed = self.sensed_normal is None and any(not isinstance(surfaces[c], Plane) for c in active)
        V_basis, N_basis = self._V, self._N
        if V_basis.basis is None:
            V_basis.compute(tip_J[self._rows])
        if N_basis.basis is None:
            N_basis.compute(np.array([self._task_vector(nc) for nc in normals]).reshape(k, self.m))
            self._E_prev = self._zeros_0m[:, :0]  # align the new basis once

        pva = self._desired_pva(t)
        surf = self._surf_none
        if k == 1 and self.sensed_normal is not None:
            surf = self._sensed_surf  # projected in the kernel on the sensed plane
        elif k == 1 and self._projected[active[0]]:  # projected in the kernel
            surf = self._surf[active[0]] if self._planes else self._surface_now(active[0], t)
        elif k > 0:  # p_d on the surface (any φ), or on the edge or vertex of the surfaces in contact
            pva = pva.copy()
            pva[0] = project_onto(tuple(surfaces[c] for c in active), pva[0], t)
        has_grad = self._r > 0 and self.null_objective is not None
        if not has_grad:
            grad = self._zeros_n
        elif st is None:  # the posture objective (the stateless case): q_posture ⊖ q (q_posture − q when nq = nv)
            grad = self._posture - q if self._flat else self.robot.difference(q, self._posture)
        else:
            grad = self._objective_gradient(st, t)
        f_d = self._forces_desired(t, active) if self._fd_const is None else self._fd_const.get(active)
        if f_d is None:
            f_d = self._fd_const[active] = self._forces_desired(t, active)
        lay = self._layouts[k]
        pack, time_at = self._packs[k]
        out, ar = pack.new_values(), self._arena
        status = exhic_step(
            (H, C, g, v, tip_J, tip_dJ, x, R, F, F_prev), (V_basis.basis, N_basis.basis, self._E_prev),
            (k, has_Ed, normals, rates, surf, f_d),
            (pva, self._R_d_arr, grad, has_grad),
            (self._idx, self._par, self._GP, self._GN), (out, ar))
        if ar[1] > ar.shape[0]:
            self._arena = fit_arena(ar)
        if status:
            raise _kernel_error(status, float(out[lay.damping]))
        n, r, m = self._n, self._r, self.m
        V = out[lay.V].reshape(n, r)
        N = out[lay.N].reshape(m, m - k)
        E_F = out[lay.E_F].reshape(k, m)
        V_basis.advance(V)  # the transported bases (NullSpaceBasis state)
        N_basis.advance(N)
        self._E_prev = E_F
        self._F_prev[:] = F
        self._inputs = (q.copy(), v.copy(), V, E_F, N, float(out[lay.damping]))
        tau = out[lay.tau]
        if len(surfaces) > 1:  # the per-surface force errors and λ_F (NaN, 0 off contact)
            at = lay.size + 5
            for i, c in enumerate(active):
                out[at + c] = out[lay.e_F.start + i]
                out[at + len(surfaces) + c] = out[lay.lam_F.start + i]
        if self._n_est is not None:
            out[pack.size - 3: pack.size] = self._n_est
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
        s = len(self.surfaces)
        many = s > 1  # then (s,) per-surface force errors and λ_F after those (filled by _compute)
        sensed = self.sensed_normal is not None  # then the sensed normal (3,) after those
        at_n = lay.size + 5 + (2 * s if many else 0)
        template = np.zeros(at_n + (3 if sensed else 0))
        template[nan], template[mode] = np.nan, float(k)
        if many:
            template[lay.size + 5: lay.size + 5 + s] = np.nan
        r = self._r
        force = (lay.size + 5, (s,)) if many else (lay.e_F.start if k else nan, ())
        lambda_F = (lay.size + 5 + s, (s,), "array") if many else (lay.lam_F.start if k else zero, (), "float")
        errors = [("position", lay.x_error.start, (self._n_pos,), "array"),
                  ("tangential", lay.tangential if self.surfaces else zero, (), "array"),
                  ("force", *force, "array"),
                  ("null_velocity", lay.e_N_dot.start, (r,), "array"),
                  ("x_N_dot", lay.x_N_dot.start, (r,), "array")]
        if self._kind == KIND_POSE:
            errors.append(("orientation", lay.orientation, (), "array"))
        n = self.robot.nv
        extras = [("mode", mode, (), "float"), ("damping", lay.damping, (), "float"),
                  ("lambda_F", *lambda_F),
                  ("manipulability", lay.manipulability, (), "float"), ("a_E", lay.a_E.start, (n,), "array"),
                  ("h_E", lay.h_E.start, (n,), "array"), ("solve_time", time_at, (), "float"),
                  ("safe_mode", safe, (), "float")]
        if sensed:
            extras.append(("normal_estimate", at_n, (3,), "array"))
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


def _surfaces(surface: object, m: int) -> tuple[Surface, ...]:
    """The surfaces of ``ExHIC(surface=...)``: none, one, or a sequence of 1 to 3 (at most m)."""
    if surface is None:
        return ()
    many = isinstance(surface, (list, tuple))
    found = tuple(surface) if many else (surface,)
    for sf in found:
        if not isinstance(sf, Surface):
            raise TypeError("surface must be a hi.Plane, hi.Sphere, hi.Cylinder or hi.ImplicitSurface (or a sequence "
                            f"of them), got {type(sf).__name__}")
    if many and not 1 <= len(found) <= min(3, m):
        raise InvalidParameter("surface", f"{len(found)} surfaces", f"1 to {min(3, m)} surfaces (one force row "
                               f"each, at most 3 and at most the task's {m} rows)")
    return found


def _forces(force: object, count: int) -> tuple[float | Callable[[float], float], ...]:
    """Per surface, the desired push of ``ExHIC(force=...)``: a number ≥ 0 [N] or a callable of t."""
    def one(name: str, f: object) -> float | Callable[[float], float]:
        return f if callable(f) else positive(name, f, allow_zero=True)

    if isinstance(force, (list, tuple, np.ndarray)):
        if len(force) != count:
            raise InvalidParameter("force", list(force), f"one push per surface ({count})")
        return tuple(one(f"force[{c}]", f) for c, f in enumerate(force))
    return (one("force", force),) * max(count, 1)


def _surface_model(sf: Surface) -> np.ndarray:
    """The (8,) model of a plane or sphere that ``_exhic_kernel.project`` reads (``SURF_NONE`` for the others,
    projected by :meth:`Surface.closest_point`)."""
    out = np.zeros(8)
    if isinstance(sf, Plane):
        out[0], out[1:4], out[4:7] = SURF_PLANE, sf.point, sf.normal
    elif isinstance(sf, Sphere):
        out[0], out[1:4], out[4] = SURF_SPHERE, sf.center, sf.radius
    else:
        out[0] = SURF_NONE
    return out


def _kernel_error(status: int, lam: float) -> Exception:
    """The library's exception for a kernel status code."""
    if status == status_codes.NOT_POSITIVE_DEFINITE:
        return np.linalg.LinAlgError("H is not positive definite")
    if status == status_codes.ERR_DAMPING:
        return InvalidParameter("damping", lam, "> 0: J W⁻¹ Jᵀ is singular (J has rank < m), "
                                "the undamped inverse does not exist")
    what = {status_codes.ERR_FORCE: "E_F must have full row rank (E_F M⁻¹ E_Fᵀ is singular)",
            status_codes.ERR_MOTION: "N must have full column rank",
            status_codes.ERR_NULL: "V must have full column rank (Vᵀ W V is singular) and H positive definite"}
    return TaskDefinitionError(what.get(status, f"decomposition failed ({status_codes.describe(status)})"))
