r"""Reusable dense QPs, ProxSuite's (below) or DAQP's (:class:`DaqpSlot`): settings, one object per stage and
size, warm start (private).

Every QP object is created once per key ``(stage, n, n_eq, n_in, box, detect)``,
initialised (``init``) on its first use and afterwards only ``update``-d and
re-solved, warm-started from its previous result (docs/theory.md §9.3). After a
failed solve the next call re-``init``-s the same object (a cold start) instead
of warm-starting from a non-solution. All settings are fixed before the first
``init``.

Tolerances (docs/theory.md §9.4), passed explicitly because ProxSuite 0.8.0's
defaults (``eps_abs = 1e-5``, ``eps_rel = 0``) are too loose for the solver's
contract:

* ``eps_abs = 1e-10``: the decision variable is q̈ in rad/s², of order 1–100.
  ProxQP stops when the primal residuals (equality rows, inequality and box
  violations) and the dual residual are below ``eps_abs`` in the ∞-norm; the
  error in q̈ is about the dual residual divided by the smallest eigenvalue of
  the level's Hessian on its free directions. 1e-10 keeps the agreement with the
  closed forms (tested at 1e-8 relative) for eigenvalues down to ~1e-2; 1e-9
  already missed it on 1 of 200 random 3-level stacks (1.3e-8), while 1e-10 and
  1e-11 cost the same 8 iterations. In torque this is λ_max(H)·1e-10 ≲ 1e-9 N·m,
  invisible to any force loop (docs/theory.md §9.4). Warm starting keeps the
  tight value cheap.
* ``eps_rel = 0``: an absolute test that does not loosen when ‖b‖ is large (a
  stiff impact produces large targets).
* ``check_duality_gap`` with ``eps_duality_gap_abs = 1e-9`` (objective units,
  ½‖A q̈ − b‖²) and ``eps_duality_gap_rel = 1e-10``: small primal and dual
  residuals alone do not enforce complementarity. Without the gap test ProxQP
  reported "solved" on a box-constrained level whose q̈ sat 1e-6 inside bounds
  that the optimum touches (objective 1e-5 too high, x off by 2e-6); with it,
  two more iterations give the optimum to 1e-10. The relative part keeps the
  test reachable when the objective is large (stiff impacts).
* ``eps_primal_inf = eps_dual_inf = 1e-6``: the infeasibility certificates are
  tighter than the 1e-4 defaults, so that a feasible but tight problem is not
  declared infeasible, and still found within a few iterations when the limits
  really contradict each other (the solver then double-checks with a
  least-violation QP). They are only used where infeasibility is possible: at
  the first level that reaches ProxQP. Below it the start point
  (the higher levels' solution) is feasible by construction, and the feasible
  set can be very thin (the kept equalities plus active limits can leave a
  segment of width 1e-6); there ProxQP 0.8.0's certificate fires falsely (seen
  on a 1-D segment it solves in 35 iterations with the test off), so it is
  switched off with ``EPS_INF_OFF = 1e-14``.
* ``max_iter = 300``: a warm-started solve needs 2–20 iterations and a cold one
  about 10–60 on these sizes; a degenerate infeasible problem (for which no
  certificate is found) is given up after about 1–2 ms.
"""

from __future__ import annotations

import functools
import importlib
import sys
import types
import warnings
from typing import Any

import numpy as np

from ..errors import HybridImpedanceWarning


def _import_portable_proxsuite() -> tuple[Any, bool]:
    """``(proxsuite, deterministic)``: ProxSuite with its portable (SSE2) build, not AVX2/AVX-512.

    ProxSuite's wheels carry three builds and ``import proxsuite`` loads the widest one the CPU
    has. The AVX builds' vectorised reductions (Eigen) start with a scalar head whose length
    depends on where the solver's work arrays land in memory, so one QP solved by two fresh
    objects differs in the last bits (seen: 1.6e-16 in x on 7 variables), and a controller
    that reaches ProxQP differs from instance to instance (a cascade amplified it to 40 N·m).
    The portable build's 16-byte packets are always aligned, so its results depend on the
    inputs only. The build is chosen when ``proxsuite`` is first imported: when another module
    imported it before this one, that build is kept and ``deterministic`` is False (a warning).
    """
    if "proxsuite" in sys.modules:
        mod = sys.modules["proxsuite"]
    else:
        stand_in = types.ModuleType("proxsuite.instructionset")  # ProxSuite asks it which build to load
        stand_in.has_AVX512F = stand_in.has_AVX2 = lambda: False  # type: ignore[attr-defined]
        sys.modules[stand_in.__name__] = stand_in
        try:
            mod = importlib.import_module("proxsuite")
        finally:
            del sys.modules[stand_in.__name__]
        if getattr(mod, "instructionset", None) is stand_in:
            del mod.instructionset  # the real module loads on its next import
    portable = mod.proxqp.__name__.split(".")[1] == "proxsuite_pywrap"
    if not portable:
        warnings.warn(f"proxsuite was imported before hybrid_impedance and loaded {mod.proxqp.__name__}: "
                      "its results depend on memory addresses in the last bits, so controller steps that "
                      "use ProxQP are not bit-reproducible; import hybrid_impedance first", HybridImpedanceWarning,
                      stacklevel=2)
    return mod, portable


proxsuite, DETERMINISTIC = _import_portable_proxsuite()
proxqp = proxsuite.proxqp

__all__ = [
    "DETERMINISTIC",
    "EPS_ABS",
    "EPS_GAP_ABS",
    "EPS_GAP_REL",
    "EPS_INF",
    "EPS_INF_OFF",
    "MAX_ITER",
    "QPCache",
    "Slot",
    "status_name",
]

EPS_ABS = 1e-10
EPS_REL = 0.0
EPS_INF = 1e-6
EPS_GAP_ABS = 1e-9
EPS_GAP_REL = 1e-10
EPS_INF_OFF = 1e-14
MAX_ITER = 300

_STATUS = {
    proxqp.QPSolverOutput.PROXQP_SOLVED: "solved",
    proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED: "max_iter_reached",
    proxqp.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE: "primal_infeasible",
    proxqp.QPSolverOutput.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: "solved_closest_primal_feasible",
    proxqp.QPSolverOutput.PROXQP_DUAL_INFEASIBLE: "dual_infeasible",
    proxqp.QPSolverOutput.PROXQP_NOT_RUN: "not_run",
}
_SOLVED = proxqp.QPSolverOutput.PROXQP_SOLVED


def status_name(status: object) -> str:
    """ProxQP's status as a lower-case name without the ``PROXQP_`` prefix."""
    return _STATUS.get(status, str(status).rsplit(".", 1)[-1].lower())


#: ProxQP inner-loop iteration cap (its default 1500 is per outer iteration).
MAX_ITER_IN = 100


class Slot:
    """One ProxQP object and whether it has been initialised (``init``) yet."""

    __slots__ = ("box", "n", "n_eq", "n_in", "qp", "ready")

    def __init__(self, qp: Any, n: int, n_eq: int, n_in: int, box: bool):
        self.qp = qp
        self.n, self.n_eq, self.n_in, self.box = n, n_eq, n_in, box
        self.ready = False

    def solve(
        self,
        P: np.ndarray,
        g: np.ndarray,
        E: np.ndarray | None,
        e: np.ndarray | None,
        C: np.ndarray | None,
        l: np.ndarray | None,
        u: np.ndarray | None,
        lb: np.ndarray | None,
        ub: np.ndarray | None,
    ) -> tuple[bool, str, int, np.ndarray, np.ndarray]:
        r"""Solve :math:`\min \tfrac12 x^T P x + g^T x` s.t. E x = e, l ≤ C x ≤ u, lb ≤ x ≤ ub.

        Returns:
            ``(solved, status, iterations, x, z)``: copies of the primal solution
            and of the inequality multipliers (the n_in rows, then the n box rows;
            > 0 where an upper bound is active, < 0 where a lower one is).
        """
        qp = self.qp
        if self.box:
            if self.ready:
                qp.update(H=P, g=g, A=E, b=e, C=C, l=l, u=u, l_box=lb, u_box=ub)
            else:
                qp.init(P, g, E, e, C, l, u, lb, ub)
        elif self.ready:
            qp.update(H=P, g=g, A=E, b=e, C=C, l=l, u=u)
        else:
            qp.init(P, g, E, e, C, l, u)
        self.ready = True
        qp.solve()
        res = qp.results
        status = res.info.status
        x = np.array(res.x, dtype=float)
        solved = status == _SOLVED and bool(np.all(np.isfinite(x)))
        if not solved:
            # A failed run leaves duals that are a poor warm start: cold-start next time.
            self.ready = False
        name = "non_finite" if status == _SOLVED and not solved else status_name(status)
        return solved, name, int(res.info.iter), x, np.array(res.z, dtype=float)


#: DAQP's flags (its ``exitflag``) as the statuses ProxQP's slots report.
DAQP_STATUS = {1: "solved", 2: "solved", -1: "primal_infeasible", -2: "cycling", -3: "dual_infeasible",
                -4: "max_iter_reached", -5: "non_convex", -6: "overdetermined", -7: "time_limit_reached"}
#: DAQP's primal feasibility tolerance: an inactive constraint may be violated by this much at its
#: solution (its default, 1e-6, is looser than the solver's FEAS_TOL = 1e-8; the active ones hold exactly).
DAQP_PRIMAL_TOL = 1e-10
#: DAQP's bound for ±inf (its own "no bound").
_DAQP_INF = 1e30
#: Whether DAQP slots call the C solver from compiled code (where ``qp._daqp_c.AVAILABLE``); false: ``daqp.solve``.
USE_COMPILED_DAQP = True


_NONE = np.zeros(0)
_NONE.flags.writeable = False


@functools.cache
def _no_rows(n: int) -> np.ndarray:
    """A read-only (0, n) array: a slot's absent rows."""
    a = np.zeros((0, n))
    a.flags.writeable = False
    return a


class DaqpSlot:
    """One QP of a stage and size solved by DAQP (a dense active-set method, Arnström, Bemporad &
    Axehill 2022): the same ``solve`` as :class:`Slot`. Equalities are rows of sense 5, the box is
    DAQP's simple bounds; the last solution warm-starts the next solve of this slot (its active set), so
    a step depends on its inputs and the slot's own history only."""

    __slots__ = ("_buffers", "_daqp", "box", "iter_limit", "n", "n_eq", "n_in", "ready", "x_prev")

    def __init__(self, n: int, n_eq: int, n_in: int, box: bool, iter_limit: int):
        import daqp

        from . import _daqp_c  # (loaded with the first DAQP slot)

        self._daqp = daqp
        self.iter_limit = iter_limit  # active-set changes per solve (the solver's max_iter)
        self.n, self.n_eq, self.n_in, self.box = n, n_eq, n_in, box
        self.ready = False
        self.x_prev: np.ndarray | None = None
        self._buffers = _daqp_c.SlotBuffers(n, n_eq, n_in, box, DAQP_PRIMAL_TOL, iter_limit) if (
            _daqp_c.AVAILABLE) else None

    def solve(self, P, g, E, e, C, l, u, lb, ub) -> tuple[bool, str, int, np.ndarray, np.ndarray]:
        """As :meth:`Slot.solve` (z: the n_in rows' multipliers, then the box's). DAQP's C solver is called from
        compiled code where the installed daqp's struct layout is known (``qp._daqp_c``; :data:`USE_COMPILED_DAQP`),
        else through ``daqp.solve``: the same x, status and iterations bit for bit, and the same z where it solves
        (a failed solve's multipliers differ; the stack reads none)."""
        n, n_eq, n_in = self.n, self.n_eq, self.n_in
        buf = self._buffers
        if buf is not None and USE_COMPILED_DAQP:
            none, no_rows = _NONE, _no_rows(n)
            flag, iters = buf.solve(P, g, E if n_eq else no_rows, e if n_eq else none, C if n_in else no_rows,
                                    l if n_in else none, u if n_in else none, lb if self.box else none,
                                    ub if self.box else none, self.box, self.x_prev if self.ready else None)
            return self._result(buf.x.copy(), buf.lam.copy(), flag, iters)
        rows = [M for M in (E if n_eq else None, C if n_in else None) if M is not None]
        A = np.vstack(rows) if rows else np.zeros((0, n))
        hi_parts, lo_parts = [], []
        if self.box:
            hi_parts.append(ub)
            lo_parts.append(lb)
        if n_eq:
            hi_parts.append(e)
            lo_parts.append(e)
        if n_in:
            hi_parts.append(u)
            lo_parts.append(l)
        m_box = n if self.box else 0
        bu = np.clip(np.concatenate(hi_parts), -_DAQP_INF, _DAQP_INF) if hi_parts else np.zeros(0)
        bl = np.clip(np.concatenate(lo_parts), -_DAQP_INF, _DAQP_INF) if lo_parts else np.zeros(0)
        sense = np.zeros(bu.shape[0], dtype=np.int32)
        sense[m_box: m_box + n_eq] = 5
        start = self.x_prev if self.ready else None
        # (copies: DAQP's buffers must be writable, and the solver's identity matrices are read-only)
        x, _, flag, info = self._daqp.solve(np.array(P, dtype=float, order="C"), np.array(g, dtype=float),
                                            np.array(A, dtype=float, order="C"), bu, bl, sense,
                                            iter_limit=self.iter_limit, primal_tol=DAQP_PRIMAL_TOL,
                                            primal_start=start)
        return self._result(np.array(x, dtype=float), np.asarray(info["lam"], dtype=float), int(flag),
                            int(info["iterations"]))

    def _result(self, x: np.ndarray, lam: np.ndarray, flag: int, iters: int
                ) -> tuple[bool, str, int, np.ndarray, np.ndarray]:
        """(solved, status, iterations, x, z) of a DAQP solve; the slot keeps x to start its next solve."""
        solved = flag in (1, 2) and bool(np.all(np.isfinite(x)))
        self.ready = solved
        self.x_prev = x if solved else None
        m_box = self.n if self.box else 0
        z = np.concatenate([lam[m_box + self.n_eq:], lam[:m_box]])  # ProxQP's order: the rows, then the box
        name = DAQP_STATUS.get(flag, f"daqp_{flag}")
        if flag in (1, 2) and not solved:
            name = "non_finite"
        return solved, name, iters, x, z


#: The QP backends a :class:`QPCache` can create slots of.
BACKENDS = ("proxqp", "daqp")


class QPCache:
    """The QP objects of one solver, keyed by ``(stage, n_eq, n_in, box)``: ProxQP's (``"proxqp"``) or
    DAQP's (``"daqp"``)."""

    def __init__(self, *, eps_abs: float, max_iter: int, backend: str = "proxqp"):
        self.eps_abs = eps_abs
        self.max_iter = max_iter
        self.backend = backend
        self.created = 0
        self._slots: dict[tuple[object, int, int, int, bool, bool], Slot] = {}

    def get(self, stage: object, n: int, n_eq: int, n_in: int, box: bool, detect: bool) -> Slot:
        """The slot for this stage and size, creating its QP on first request.

        ``detect=False`` switches ProxQP's infeasibility test off (``EPS_INF_OFF``):
        for a level whose start point is known to be feasible, where a thin
        feasible set would otherwise be declared infeasible.
        """
        key = (stage, n, n_eq, n_in, box, detect)
        slot = self._slots.get(key)
        if slot is None:
            if self.backend == "daqp":
                slot = DaqpSlot(n, n_eq, n_in, box, self.max_iter)
                self.created += 1
            else:
                slot = Slot(self._new(n, n_eq, n_in, box, detect), n, n_eq, n_in, box)
            self._slots[key] = slot
        return slot

    def forget(self) -> None:
        """Forget every warm start: the next solve of each slot is a new slot's first. DAQP's slots keep their
        buffers (a cold solve overwrites every one it reads); ProxQP's objects, which carry their last solution
        inside, are dropped."""
        if self.backend == "daqp":
            for slot in self._slots.values():
                slot.ready, slot.x_prev = False, None
        else:
            self._slots.clear()

    def _new(self, n: int, n_eq: int, n_in: int, box: bool, detect: bool) -> Any:
        # Looked up at call time so that tests can count constructions.
        qp = proxsuite.proxqp.dense.QP(n, n_eq, n_in, box)
        s = qp.settings
        s.eps_abs = self.eps_abs
        s.eps_rel = EPS_REL
        s.eps_primal_inf = s.eps_dual_inf = EPS_INF if detect else EPS_INF_OFF
        s.check_duality_gap = True
        s.eps_duality_gap_abs = EPS_GAP_ABS
        s.eps_duality_gap_rel = EPS_GAP_REL
        s.max_iter = self.max_iter
        s.max_iter_in = MAX_ITER_IN  # the inner loop's default (1500) let one hopeless solve take 385 ms
        s.verbose = False
        s.compute_timings = False
        # Must be set before the first init(): in ProxSuite 0.8.0, setting it
        # between init() and the first solve() segfaults.
        s.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        self.created += 1
        return qp

    def __len__(self) -> int:
        return len(self._slots)
