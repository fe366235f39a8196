r"""Lexicographic (prioritised) least squares on q̈ over dense QPs (DAQP or ProxQP; docs/theory.md §5.3, §9).

Level k of K (highest priority first) solves

.. math::
    \min_{\ddot q}\ \tfrac12\|A_k\ddot q - b_k\|^2_{D_k} + \tfrac12\varepsilon_k\|\ddot q\|_W^2
    \quad\text{s.t.}\quad \text{the higher levels keep what they achieved},\quad
    lb \le \ddot q \le ub,\quad l \le G\ddot q \le u,

with :math:`D_k = \mathrm{diag}(w_k)`, W = L Lᵀ symmetric positive definite (H for
dynamic consistency, or I).

**How the higher levels' optima are kept.** The solver works in the whitened
coordinates :math:`y = L^T\ddot q`, where :math:`\|\ddot q\|_W = \|y\|` and level k's
rows become :math:`\hat A_k = D_k^{1/2} A_k L^{-T}`. It carries an orthonormal
basis :math:`[Z_\perp\ Z]` of ℝⁿ: Z spans the freedom the higher levels leave,
:math:`Z_\perp` the directions they have fixed. Level k sees
:math:`y = y_0 + Z w` with :math:`y_0 = Z_\perp Z_\perp^T y_{k-1}` and takes the
SVD :math:`\hat A_k Z = U S V^T`. Only the singular values above
``rank_tol · ‖Â_k‖_F`` count (the numerical rank r); the level's objective is
the rank-r truncation

.. math::
    \tfrac12\|S_r V_r^T w - U_r^T(\hat b_k - \hat A_k y_0)\|^2 + \tfrac12\varepsilon_k(\|y_0\|^2 + \|w\|^2),

and afterwards the r directions :math:`Z V_r` are appended to :math:`Z_\perp`, the
others :math:`Z V_{r+}` remain free. So a lower level keeps the higher levels'
optima as the equalities :math:`Z_\perp^T L^T\ddot q = Z_\perp^T y_{k-1}`: an
orthonormal (in y) basis of the *numerically independent* part of the stacked
higher rows, never the raw rows. This is robust to rank deficiency: an exactly
or numerically singular task (σ below the tolerance), dependent rows within a
level or across levels (a row that lies in the span of higher rows has a
vanishing singular value after projection onto Z) never produce a 1/σ gain,
inconsistent or dependent equality rows, or a shrinking feasible set: the
directions the higher levels cannot use are released to the lower levels, at
the price of changing a higher residual by at most ``rank_tol`` relative.
(docs/theory.md §9.1 keeps the raw rows; the result is the same when they are
independent, and this basis is better conditioned when they are not.)

**Closed form first.** Without inequalities the level's minimiser is
:math:`w = V_r\,\mathrm{diag}(s_i/(s_i^2+\varepsilon_k))\,U_r^T(\hat b_k - \hat A_k y_0)`,
a weighted damped least-squares step in the null space of the higher levels
(docs/theory.md §5.3). It is always computed first; if it lies inside every bound
and inequality row by more than ``margin``, it is the exact optimum of the
constrained level too and is taken. Otherwise the QP backend (``backend``: DAQP's
active-set method by default, or ProxSuite's ProxQP; "ProxQP" below stands for either)
solves the *same* truncated
objective in q̈ with the equality rows above and the box and rows as
inequalities: Hessian :math:`B^TB + \varepsilon_kW`, :math:`B = S_rV_r^TZ^TL^T`,
linear term :math:`-B^TU_r^T(\hat b_k - \hat A_ky_0)`.

**Compiled hot path.** The all-closed-form case (the common one in a control loop) runs as one
compiled routine (:mod:`hybrid_impedance.qp.kernels`, numba): the same cascade from the same
compiled level pieces (``level_rows``, ``level_residual``, ``level_rank``, ``level_step``,
``level_kept``, ``violation``, which the reference path here calls too), with a one-sided
Jacobi SVD instead of LAPACK's gesdd (equal to rounding; several times faster at these sizes,
where gesdd's set-up dominates). As soon as some point fails the feasibility
check, the whole stack is solved again by the Python reference path described here, so
ProxQP levels, retries and best effort are unchanged. The controllers call it through
``solve_trusted`` with already validated, stacked rows; ``solve`` validates first.

**Limits a level presses against.** After an undamped level solved by ProxQP,
the limits active at its optimum with a non-zero multiplier join the kept
directions (exact: every optimum of that level satisfies them with equality, see
``_active_rows``). Once a feasible point is known, every later level is feasible
too, so its QP has the bounds widened to contain that point and ProxQP's
infeasibility test off (``_backend``). If ProxQP still stalls, which happens on
single-point or razor-thin feasible sets (ProxSuite 0.8.0 then reports "primal
infeasible" or runs to ``max_iter``), the limits active at the current point are
held as equalities and the level is solved once more in the remaining freedom.

**Uniqueness.** Each closed-form step is the minimum-W-norm minimiser of its
level. After the last level, if a QP left a component in the remaining free
directions (possible when ε_k = 0 makes its Hessian singular) or the point was
never checked against the constraints, a final *regularisation stage* minimises
½‖q̈‖²_W over the kept set (closed form :math:`y - ZZ^Ty`, or a QP with the same
constraints). So the solution is the minimum-W-norm point among the lexicographic
optima: no ε_reg biases any level.

**Damping.** ε_k is fixed, or :class:`~hybrid_impedance.qp.AutoDamping`
(``"auto"``): :math:`\varepsilon = \varepsilon_{\max}(1 - (\sigma/\sigma_0)^2)` for
σ < σ₀ and 0 above, with σ the smallest singular value of :math:`\hat A_kZ` above
the rank tolerance (docs/theory.md §1.3).

**Infeasibility.** Inconsistent bounds (some lb > ub or l > u) are detected
before any solve; a ProxQP status other than solved (or a non-finite x) marks
that level failed. When no feasible point is known yet (the first level that
reaches ProxQP), a "primal infeasible" verdict is checked with the
least-violation problem below before it is believed: ProxQP's certificate can
fire on thin but feasible sets, and then the stack is solved again from that
feasible point. With ``on_infeasible="raise"`` an
:class:`~hybrid_impedance.errors.InfeasibleLevel` is raised. With
``"best_effort"`` (default):

* a level k ≥ 2 that fails, while the levels above were solved under the true
  constraints, is dropped together with every level below it; q̈ is the
  (feasible) solution of levels 1..k−1;
* if the constraints themselves have no solution, the **box** gives way and the
  inequality rows (the torque limits) stay: crossed bounds are replaced by their
  midpoints, then the box is widened by the least-squares-smallest amount that makes
  it consistent with the rows (``_soften_box``: a QP
  :math:`\min \tfrac12\|s\|^2 + \tfrac12\mu\|\ddot q\|_W^2` s.t.
  :math:`lb \le \ddot q - s \le ub`, rows hard, μ = 1e-12 only as a tie-break; first
  with the outer box ``outer_lb``/``outer_ub`` hard, e.g. the velocity bounds when the
  box also holds the position bounds, then with it softened too), and the whole stack
  is solved again under the widened box, starting from that point; the softened bounds
  are ``StackSolution.softened``. Only rows that contradict each other are widened
  themselves (the phase-1 QP :math:`l \le G\ddot q - s \le u`, box hard). Every level is
  then reported ``feasible=False``; the first one carries the original failure status.

Either way the result is flagged ``best_effort=True`` and its x is finite.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from typing import Literal

import numpy as np
from scipy.linalg import blas, lapack

from .._revision import Revisioned, bump
from ..errors import DimensionError, InfeasibleLevel, InvalidParameter, NonFiniteError
from ..linalg import eye
from ..status import OK
from ..subspaces.weighted import Metric, factor_metric
from . import _backend
from . import kernels as kern
from ._backend import BACKENDS, EPS_ABS, MAX_ITER, QPCache
from .results import AutoDamping, LevelResult, LevelRows, LevelSpec, SoftenedBound, StackSolution
from .stack_kernel import NON_FINITE as LEVEL_NON_FINITE
from .stack_kernel import NOT_RUN as LEVEL_NOT_RUN
from .stack_kernel import SOLVED as LEVEL_SOLVED

__all__ = ["PriorityQP"]

_log = logging.getLogger(__name__)

#: Singular values below ``RANK_TOL · ‖Â_k‖_F`` are treated as zero (relative to
#: the level's own weighted rows, so the decision does not depend on its units).
RANK_TOL = 1e-9
#: A closed-form point closer than this to a bound (in that bound's units: rad/s²
#: for the box, N·m for torque rows) goes to the QP instead.
MARGIN = 1e-8
#: A point counts as satisfying the limits if it violates none by more than this
#: (their units; ProxQP's own solutions meet them to ~1e-10).
FEAS_TOL = 1e-8
#: A multiplier above this (relative to the largest) marks a strongly active row.
ACTIVE_TOL = 1e-8
#: Weight of ‖q̈‖²_W in the phase-1 (least violation) problem of best effort.
PHASE1_MU = 1e-12
#: Extra widening of a relaxed inequality row beyond the phase-1 point.
RELAX_PAD = 1e-7

_SVD = lapack.dgesdd  # direct LAPACK: the wrappers cost more than a 7×7 SVD


def _gesdd(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Full SVD A = U diag(s) Vt (U: m×m, Vt: d×d)."""
    U, s, Vt, info = _SVD(A, compute_uv=1, full_matrices=1)
    if info != 0:  # pragma: no cover - LAPACK convergence failure
        U, s, Vt = np.linalg.svd(A, full_matrices=True)
    return U, s, Vt


_TRSM, _TRSV = blas.dtrsm, blas.dtrsv
_NO_L = np.zeros((0, 0))  # the compiled level pieces' L when W = I (not read)
_NO_VECTOR, _NO_ROWS = np.zeros(0), np.zeros((0, 0))  # absent bounds and rows (kernels.trusted_inputs)


def _lsolve(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """L⁻¹ B for the lower factor L and B (n, p), by BLAS trsm.

    Not LAPACK ``trtrs``: OpenBLAS threads its own ``trtrs``, and on a busy
    machine with other thread pools (OpenMP) loaded its median time for a 7×6
    right-hand side was 8 ms instead of 1.5 µs.
    """
    return _TRSM(1.0, L, B, lower=1)


def _ltsolve(L: np.ndarray, v: np.ndarray) -> np.ndarray:
    """L⁻ᵀ v for the lower factor L and a vector v (n,)."""
    return _TRSV(L, v, lower=1, trans=1)


class _Constraints:
    """Box and inequality rows of one solve (validated), with cheap feasibility tests."""

    __slots__ = ("C", "G", "_args", "box", "hi", "l", "lb", "lo", "outer", "u", "ub")

    def __init__(self, lb, ub, G, l, u, outer=None):
        self.lb, self.ub, self.G, self.l, self.u = lb, ub, G, l, u
        self.outer = outer  # (lb_o, ub_o): the box best effort softens after (lb, ub), or None
        self._args: tuple | None = None  # kernels.violation's constraint arguments, made on first use
        self.box = lb is not None
        rows = G is not None and G.shape[0] > 0
        # All limits as one stack lo <= C x <= hi, for a cheap feasibility test.
        if self.box and rows:
            self.C = np.vstack([eye(G.shape[1]), G])
            self.lo, self.hi = np.concatenate([lb, l]), np.concatenate([ub, u])
        elif rows:
            self.C, self.lo, self.hi = G, l, u
        else:
            self.C, self.lo, self.hi = None, lb, ub

    @property
    def n_in(self) -> int:
        return 0 if self.G is None else self.G.shape[0]

    def violation(self, x: np.ndarray) -> float:
        """Largest violation (negative: distance inside); -inf without constraints (``kernels.violation``)."""
        if self.lo is None:
            return -math.inf
        if self._args is None:
            n = x.shape[0]
            G = self.G if self.G is not None else np.zeros((0, n))
            l, u = (self.l, self.u) if self.G is not None else (np.zeros(0), np.zeros(0))
            box = (self.lb, self.ub) if self.box else (np.zeros(n), np.zeros(n))
            self._args = (self.box, *(np.ascontiguousarray(a, dtype=float) for a in (*box, G, l, u)))
        return float(kern.violation(np.ascontiguousarray(x, dtype=float), *self._args))

    def inconsistency(self) -> str | None:
        """A description of the first crossed bound, or None."""
        for lo, hi, what in ((self.lb, self.ub, "lb > ub"), (self.l, self.u, "l > u")):
            if lo is not None and (lo > hi).any():
                i = int(np.flatnonzero(lo > hi)[0])
                return f"{what} at index {i} ({lo[i]:.6g} > {hi[i]:.6g})"
        return None

    def repaired(self) -> _Constraints:
        """Crossed bounds replaced by their midpoints."""

        def fix(lo, hi):
            if lo is None or not np.any(lo > hi):
                return lo, hi
            mid = 0.5 * (lo + hi)
            bad = lo > hi
            return np.where(bad, mid, lo), np.where(bad, mid, hi)

        lb, ub = fix(self.lb, self.ub)
        l, u = fix(self.l, self.u)
        outer = None if self.outer is None else fix(*self.outer)
        return _Constraints(lb, ub, self.G, l, u, outer)


class _Outcome:
    __slots__ = ("fail", "records", "status", "x", "x_ok")

    def __init__(self, x, records, fail=None, status="", x_ok=True):
        self.x, self.records, self.fail, self.status, self.x_ok = x, records, fail, status, x_ok


class PriorityQP(Revisioned):
    r"""Prioritised (lexicographic) least-squares solver on q̈ (docs/theory.md §5.3, §9).

    Create it once per controller; call :meth:`solve` every control step. It
    keeps one ``proxsuite.proxqp.dense.QP`` per stage and size (key: level,
    number of kept equality rows, number of inequality rows, box or not),
    created and ``init``-ed on first use and afterwards only ``update``-d and
    warm-started. When a size changes (a task activates, a rank changes) the
    object for the new size is created once and kept. See the module docstring
    for the method and :mod:`hybrid_impedance.qp._backend` for the tolerances.

    Args:
        n: number of decision variables (joint accelerations), n ≥ 1.
        levels: the levels, highest priority first: :class:`LevelSpec` or bare
            names (undamped).
        on_infeasible: ``"best_effort"`` (default) or ``"raise"``; see the module
            docstring.
        eps_abs: ProxQP's absolute tolerance [rad/s²] (eps_rel is always 0; DAQP's active sets are exact).
        max_iter: the backend's iteration limit per solve (ProxQP's outer iterations, DAQP's
            active-set changes).
        rank_tol: relative singular-value threshold of the numerical rank.
        margin: closed-form points closer than this to a bound go to the QP.
        closed_form: try the closed form first (default); ``False`` solves every
            level with the QP backend (slower; for cross-checking).
        backend: the QP solver of the levels the closed form cannot take: ``"daqp"`` (default; DAQP's
            dense active-set method: exact active sets, a bounded number of iterations) or
            ``"proxqp"`` (ProxSuite's ProxQP, the library's first backend). Chosen by measurement
            (docs/theory.md §9.3): on 200 fuzz states of the Panda's AHIC with active bounds, a step took a
            median 0.84 ms (p99 1.6 ms, max 2.6 ms) with DAQP and 41.6 ms (p99 139 ms, max 180 ms) with
            ProxQP, and the two gave the same torques to 3.4e-7 (relative) where both were feasible.

    Raises:
        InvalidParameter: bad n, no level, duplicate names, or a bad setting.

    Example:
        >>> import numpy as np
        >>> from hybrid_impedance.qp import LevelSpec, PriorityQP
        >>> solver = PriorityQP(3, [LevelSpec("tip", damping="auto"), "posture"])
        >>> sol = solver.solve([(np.eye(2, 3), np.ones(2)), (np.eye(3), np.zeros(3))])
        >>> np.round(sol.x, 6).tolist()
        [1.0, 1.0, 0.0]
    """

    def __init__(
        self,
        n: int,
        levels: Sequence[LevelSpec | str],
        *,
        on_infeasible: Literal["best_effort", "raise"] = "best_effort",
        eps_abs: float = EPS_ABS,
        max_iter: int = MAX_ITER,
        rank_tol: float = RANK_TOL,
        margin: float = MARGIN,
        closed_form: bool = True,
        backend: str = "daqp",
    ):
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise InvalidParameter("n", n, "an integer >= 1")
        self._n = int(n)
        specs = tuple(lev if isinstance(lev, LevelSpec) else LevelSpec(lev) for lev in levels)
        if not specs:
            raise InvalidParameter("levels", list(levels), "at least one level")
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise InvalidParameter("levels", names, "unique level names")
        self._levels = specs
        if on_infeasible not in ("best_effort", "raise"):
            raise InvalidParameter("on_infeasible", on_infeasible, "'best_effort' or 'raise'")
        self.on_infeasible = on_infeasible
        for name, val in (("eps_abs", eps_abs), ("rank_tol", rank_tol)):
            if not (np.isfinite(val) and val > 0.0):
                raise InvalidParameter(name, val, "a finite number > 0")
        if not (np.isfinite(margin) and margin >= 0.0):
            raise InvalidParameter("margin", margin, "a finite number >= 0")
        if isinstance(max_iter, bool) or int(max_iter) != max_iter or max_iter < 1:
            raise InvalidParameter("max_iter", max_iter, "an integer >= 1")
        self.rank_tol = float(rank_tol)
        self.margin = float(margin)
        self.closed_form = bool(closed_form)
        if backend not in BACKENDS:
            raise InvalidParameter("backend", backend, f"one of {list(BACKENDS)}")
        self.backend = backend
        self._cache = QPCache(eps_abs=float(eps_abs), max_iter=int(max_iter), backend=backend)
        # The compiled closed-form cascade (``kernels``); False runs the Python reference stack only.
        self._use_kernel = True
        K = len(specs)
        self._dkind = np.zeros(K, dtype=np.int64)
        self._dthr = np.zeros(K)
        self._dmax = np.zeros(K)
        for k, spec in enumerate(specs):
            d = spec.damping
            if isinstance(d, AutoDamping):
                self._dkind[k], self._dthr[k], self._dmax[k] = 1, d.threshold, d.damping_max
            else:
                self._dthr[k] = float(d)
        self._names = tuple(names)
        self._no_rows = np.zeros((0, self._n))
        self._no_vec = np.zeros(0)
        self._no_box = np.zeros(self._n)
        self._no_L = np.zeros((1, 1), order="F")
        self._no_L_c = np.zeros((self._n, self._n))  # (the compiled levels' L when W = I: not read)
        # The reference levels compiled with DAQP (``_stack_compiled``); False runs them in Python.
        self._compiled_levels = True
        self._level_tables: dict[tuple[int, bool], tuple] = {}  # their warm starts, buffers, records
        self._stacked: tuple = (None, None)  # (data, its rows stacked) of the last trusted solve
        self._best_effort_tables: dict[int, tuple] = {}  # best effort's QPs (compiled), per row count
        self._soft_buf = np.zeros((self._n, 3), dtype=np.int8)  # the joints best effort softened
        self._eps_buf, self._res_buf = np.empty(K), np.empty(K)  # read out by tolist() after each solve
        self._svd_cache = svd_cache(self._n)
        self._qp_key: tuple | None = None
        self._qp_arr = np.zeros(3)

    @property
    def n(self) -> int:
        """Number of decision variables."""
        return self._n

    def reset(self) -> None:
        """Forget every warm start (the cached SVD of the first level and ProxQP's objects with their
        last solutions): the next :meth:`solve` computes exactly what a new solver's first one would."""
        self._svd_cache[4][:] = 0
        self._cache.forget()
        for (_, ready, _), *_ in self._level_tables.values():
            ready[:] = 0
        for (_, s_ready, _), _, (_, p_ready, _), _ in self._best_effort_tables.values():
            s_ready[:] = 0
            p_ready[:] = 0

    @property
    def levels(self) -> tuple[LevelSpec, ...]:
        """The level settings, highest priority first."""
        return self._levels

    @property
    def qp_count(self) -> int:
        """How many QP objects (ProxQP's, or DAQP's slots) this solver has created so far: the compiled levels'
        count each (stage, size) they have solved as one."""
        return self._cache.created + sum(int(t[0][2].sum()) for t in self._level_tables.values())

    # ------------------------------------------------------------------ input

    def _rows(self, rows: Sequence[object]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
        K, n = len(self._levels), self._n
        if isinstance(rows, (np.ndarray, LevelRows)) or len(rows) != K:
            got = "a LevelRows" if isinstance(rows, LevelRows) else f"({len(rows)},)"
            raise DimensionError("levels", f"({K},) (one entry per level)", got)
        out = []
        for k, item in enumerate(rows):
            if isinstance(item, tuple):
                if len(item) not in (2, 3):
                    raise DimensionError(f"levels[{k}]", "(A, b) or (A, b, weights)", f"a tuple of {len(item)}")
                A, b, w = item[0], item[1], item[2] if len(item) == 3 else None
            else:
                A, b, w = getattr(item, "A"), getattr(item, "b"), getattr(item, "weights", None)  # noqa: B009
            Am = _matrix(f"levels[{k}].A", A, n)
            m = Am.shape[0]
            bv = _vector(f"levels[{k}].b", b, m)
            sw = None
            if w is not None:
                wv = _vector(f"levels[{k}].weights", w, m)
                if not (wv > 0.0).all():
                    i = int(np.flatnonzero(~(wv > 0.0))[0])
                    raise InvalidParameter(f"levels[{k}].weights[{i}]", float(wv[i]), "a number > 0")
                sw = np.sqrt(wv)
            out.append((Am, bv, sw))
        return out

    def _metric(self, W: object) -> tuple[np.ndarray | None, np.ndarray]:
        n = self._n
        if W is None:
            return None, eye(n)
        if not isinstance(W, Metric):
            if isinstance(W, tuple):
                W = Metric.from_cholesky(W)
            else:
                Wm = np.asarray(W, dtype=float)
                if Wm.shape != (n, n):
                    raise DimensionError("W", (n, n), Wm.shape)
                W = factor_metric(Wm)
        if W.n != n:
            raise DimensionError("W", (n, n), (W.n, W.n))
        return (None if W.L is None else np.asfortranarray(W.L)), W.W

    def _constraints(self, lb, ub, G, l, u, outer_lb=None, outer_ub=None) -> _Constraints:
        n = self._n
        lbv: np.ndarray | None
        ubv: np.ndarray | None
        if lb is not None or ub is not None:
            lbv = np.full(n, -np.inf) if lb is None else _vector("lb", lb, n, allow_inf=True)
            ubv = np.full(n, np.inf) if ub is None else _vector("ub", ub, n, allow_inf=True)
        else:
            lbv = ubv = None
        outer = None
        if outer_lb is not None or outer_ub is not None:
            if lbv is None:
                raise InvalidParameter("outer_lb/outer_ub", "given", "only with lb or ub (an outer box of a box)")
            outer = (np.full(n, -np.inf) if outer_lb is None else _vector("outer_lb", outer_lb, n, allow_inf=True),
                     np.full(n, np.inf) if outer_ub is None else _vector("outer_ub", outer_ub, n, allow_inf=True))
        if G is None:
            if l is not None or u is not None:
                raise InvalidParameter("G", None, "an (m, n) matrix when l or u is given")
            return _Constraints(lbv, ubv, None, None, None, outer)
        Gm = _matrix("G", G, n)
        m = Gm.shape[0]
        lv = np.full(m, -np.inf) if l is None else _vector("l", l, m, allow_inf=True)
        uv = np.full(m, np.inf) if u is None else _vector("u", u, m, allow_inf=True)
        return _Constraints(lbv, ubv, Gm, lv, uv, outer)

    # ------------------------------------------------------------------ solve

    def solve(
        self,
        levels: Sequence[LevelRows | tuple],
        *,
        W: Metric | np.ndarray | tuple | None = None,
        lb: np.ndarray | None = None,
        ub: np.ndarray | None = None,
        G: np.ndarray | None = None,
        l: np.ndarray | None = None,
        u: np.ndarray | None = None,
        outer_lb: np.ndarray | None = None,
        outer_ub: np.ndarray | None = None,
    ) -> StackSolution:
        r"""Solve the stack for this control step (docs/theory.md §9.1).

        Args:
            levels: one entry per level (same order as at construction): a
                :class:`LevelRows`, ``(A, b)`` or ``(A, b, weights)`` with
                A (m_k, n), b (m_k,), weights (m_k,) > 0; m_k may be 0 (inactive).
            W: the metric: a :class:`~hybrid_impedance.subspaces.Metric` (e.g.
                ``Metric.from_cholesky(state.H_cho)``), the (n, n) SPD matrix W
                itself (factored here), a ``cho_factor`` tuple, or ``None`` for I.
            lb, ub: (n,) box on q̈ [rad/s²] (±inf allowed), e.g. from
                :func:`~hybrid_impedance.qp.joint_acceleration_bounds`.
            G, l, u: (m_in, n) rows with (m_in,) bounds, e.g. from
                :func:`~hybrid_impedance.qp.torque_limit_rows` (±inf allowed).
            outer_lb, outer_ub: (n,) a second box [rad/s²] that best effort gives up only after
                (lb, ub), when the box and the rows have no common point (the velocity bounds,
                when lb, ub also hold the position bounds); it constrains nothing otherwise.

        Returns:
            :class:`StackSolution`.

        Raises:
            DimensionError: a wrong shape or number of levels.
            NonFiniteError: NaN anywhere, or inf in A, b, W or G.
            InvalidParameter: a weight ≤ 0, or l/u without G.
            InfeasibleLevel: with ``on_infeasible="raise"``, the level that failed.
        """
        data = self._rows(levels)
        L, Wm = self._metric(W)
        cons = self._constraints(lb, ub, G, l, u, outer_lb, outer_ub)
        if self.closed_form and self._use_kernel:
            A = np.vstack([d[0] for d in data])
            b = np.concatenate([d[1] for d in data])
            w = np.concatenate([np.ones(d[0].shape[0]) if d[2] is None else d[2] * d[2] for d in data])
            offs = np.zeros(len(data) + 1, dtype=np.int64)
            np.cumsum([d[0].shape[0] for d in data], out=offs[1:])
            c = np.ascontiguousarray
            box = cons.box
            sol = self._kernel(
                A,
                b,
                w,
                offs,
                L,
                c(cons.lb) if box else None,
                c(cons.ub) if box else None,
                None if cons.G is None else c(cons.G),
                c(cons.l),
                c(cons.u),
            )
            if sol is not None:
                return sol
        return self._solve_checked(data, L, Wm, cons)

    # ------------------------------------------------------------ fast path

    def _kernel(self, A, b, w, offs, L, lb, ub, G, l, u) -> StackSolution | None:
        """The compiled closed-form cascade on trusted inputs; ``None`` when some level
        (or the final stage) needs ProxQP or the bounds are crossed.

        A (m, n), b (m,), w (m,) are every level's rows stacked, ``offs`` (K+1,) int64
        their row offsets; L the metric's lower Cholesky factor (``None``: W = I);
        lb/ub (n,) or ``None``; G (p, n), l, u (p,) or ``None``.
        """
        t0 = time.perf_counter()
        has_box = lb is not None
        if not has_box:
            lb = ub = self._no_box
        if G is None:
            G, l, u = self._no_rows, self._no_vec, self._no_vec
        K = len(self._levels)
        x, eps, res = np.empty(self._n), self._eps_buf, self._res_buf
        status = kern.closed_form_stack(
            (A, b, w, offs), (self._no_L if L is None else L, L is not None), (self._dkind, self._dthr, self._dmax),
            (has_box, lb, ub, G, l, u, self._no_rows, self._no_vec), self._qp_params(), (x, eps, res),
            self._svd_cache)
        if status != OK:
            return None
        return self._closed_form_solution(x, (time.perf_counter() - t0) / K)

    @property
    def compiled(self) -> bool:
        """Whether a solve tries the compiled closed-form cascade first (``closed_form`` and the kernel on)."""
        return self.closed_form and self._use_kernel

    @property
    def names(self) -> tuple[str, ...]:
        """The levels' names, highest priority first."""
        return self._names

    def kernel_params(self) -> tuple:
        """The solver as the compiled steps take it (:func:`~hybrid_impedance.qp.kernels.closed_form_stack`):
        (damping = (kind (K,) int64, threshold or fixed ε (K,), ε_max (K,)), settings (3,) = (rank_tol,
        margin, feasibility tolerance), the first level's SVD cache (cA, cU, cs, cV, meta), buffers =
        (eps (K,), res (K,), offs (K+1,) int64): where a step writes each level's ε and residual (read by
        :meth:`closed_form_result`) and a scratch for the levels' row offsets). The same tuple while
        rank_tol, margin and the SVD cache stay; the cache is warm across steps."""
        p = self.__dict__.get("_kernel_params")
        settings = self._qp_params()
        if p is None or p[1] is not settings or p[2] is not self._svd_cache:
            bufs = (self._eps_buf, self._res_buf, np.zeros(len(self._levels) + 1, dtype=np.int64))
            p = self._kernel_params = ((self._dkind, self._dthr, self._dmax), settings, self._svd_cache, bufs)
        return p

    def share_svd_cache(self, other: PriorityQP) -> None:
        """Use ``other``'s SVD cache of the first level (two stacks that whiten the same rows in one step)."""
        self._svd_cache = other._svd_cache
        bump()

    def closed_form_result(self, x: np.ndarray, share: float) -> StackSolution:
        """The :class:`StackSolution` of a compiled closed-form cascade that wrote its levels' ε and
        residuals into :meth:`kernel_params`' buffers: q̈ = x (n,) (made read-only), ``share`` [s]
        each level's time."""
        return self._closed_form_solution(x, share)

    def _qp_params(self) -> np.ndarray:
        """(3,) rank_tol, margin and the feasibility tolerance, as the compiled stages take them."""
        key = (self.rank_tol, self.margin)
        if self._qp_key != key:
            self._qp_key = key
            self._qp_arr = np.array([self.rank_tol, self.margin, FEAS_TOL])
        return self._qp_arr

    def _closed_form_solution(self, x: np.ndarray, share: float) -> StackSolution:
        """The :class:`StackSolution` of a closed-form cascade: q̈ = x (n,) (made read-only), each
        level's ε and residual from the solver's buffers, ``share`` [s] as each level's time (its
        :class:`LevelResult` objects are built when ``levels`` is first read)."""
        return closed_form_solution(self._names, x, self._res_buf.tolist(), self._eps_buf.tolist(), share)

    def solve_trusted(self, A, b, w, offs, L, lb, ub, G, l, u, outer=None) -> StackSolution:
        """:meth:`solve` on trusted inputs (the controllers' hot path): stacked rows as for
        :meth:`_kernel`, L the metric's lower Cholesky factor (``None``: W = I), ``outer`` the
        (outer_lb, outer_ub) of :meth:`solve` or ``None``.
        The compiled closed form first; the reference stack when it does not apply."""
        if self.closed_form and self._use_kernel:
            sol = self._kernel(A, b, w, offs, L, lb, ub, G, l, u)
            if sol is not None:
                return sol
        problem = self._trusted_problem(A, b, w, offs, L, lb, ub, G, l, u, outer)
        if problem is None:  # a non-finite value or a bad factor: through the public checks, which raise as solve()
            levels = [
                (A[offs[k] : offs[k + 1]], b[offs[k] : offs[k + 1]], w[offs[k] : offs[k + 1]])
                for k in range(len(self._levels))
            ]
            o_lb, o_ub = (None, None) if outer is None else outer
            problem = (self._rows(levels), *self._metric(None if L is None else (L, True)),
                       self._constraints(lb, ub, G, l, u, o_lb, o_ub))
        return self._solve_checked(*problem)

    def _trusted_problem(self, A, b, w, offs, L, lb, ub, G, l, u, outer) -> tuple | None:
        """(data, L, W, constraints) of :meth:`_solve_checked` as :meth:`_rows`, :meth:`_metric` and
        :meth:`_constraints` make them from the same inputs (the same arrays, bit for bit), with one compiled
        check in place of theirs; ``None`` when that check fails (those then raise)."""
        n, K = self._n, len(self._levels)
        none = _NO_VECTOR
        o_lb, o_ub = (None, None) if outer is None else outer
        bounds = tuple(none if x is None else x for x in (lb, ub, l, u, o_lb, o_ub))
        arrays = (A, b, w, *bounds) + ((G,) if G is not None else ())
        if (not all(type(x) is np.ndarray and x.dtype == np.float64 for x in arrays)
                or A.ndim != 2 or A.shape[1] != n or b.shape != (A.shape[0],) or w.shape != b.shape
                or offs.shape != (K + 1,) or offs[K] != A.shape[0]
                or any(x is not none and x.shape != (n,) for x in (lb, ub, o_lb, o_ub) if x is not None)
                or (G is not None and (G.ndim != 2 or G.shape[1] != n))
                or (G is None and (l is not None or u is not None))
                or any(x is not None and x.shape != (G.shape[0],) for x in (l, u))  # type: ignore[union-attr]
                or (outer is not None and lb is None and ub is None)
                or not kern.trusted_inputs(A, b, w, _NO_ROWS if G is None else G, bounds)):
            return None
        sw = np.sqrt(w)
        data = [(A[offs[k] : offs[k + 1]], b[offs[k] : offs[k + 1]], sw[offs[k] : offs[k + 1]]) for k in range(K)]
        self._stacked = (data, (A, b, sw, offs))  # the same rows stacked, for the compiled levels
        if L is None:
            Lf, Wm = None, eye(n)
        else:
            if type(L) is not np.ndarray or L.shape != (n, n) or not kern.finite_positive_diagonal(L):
                return None
            Lm = np.ascontiguousarray(np.tril(L))
            W = Lm @ Lm.T
            Lf, Wm = np.asfortranarray(Lm), 0.5 * (W + W.T)  # as Metric.from_cholesky
        box = lb is not None or ub is not None
        lbv = (np.full(n, -np.inf) if lb is None else lb) if box else None
        ubv = (np.full(n, np.inf) if ub is None else ub) if box else None
        o = None if outer is None else (np.full(n, -np.inf) if o_lb is None else o_lb,
                                        np.full(n, np.inf) if o_ub is None else o_ub)
        if G is None:
            return data, Lf, Wm, _Constraints(lbv, ubv, None, None, None, o)
        m = G.shape[0]
        return data, Lf, Wm, _Constraints(lbv, ubv, G, np.full(m, -np.inf) if l is None else l,
                                          np.full(m, np.inf) if u is None else u, o)

    def _solve_checked(self, data, L, Wm, cons: _Constraints) -> StackSolution:
        """The reference solve on validated inputs (a QP where the closed form fails): compiled with DAQP's C
        call on consistent bounds (:meth:`_solve_compiled`), else here."""
        if self.compiled_levels:
            sol = self._solve_compiled(data, L, Wm, cons)
            if sol is not None:
                return sol
        names = [s.name for s in self._levels]

        bad = cons.inconsistency()
        x_star = None
        if bad is None:
            out = self._stack(data, L, Wm, cons)
            if out.fail is not None and not out.x_ok:
                # ProxQP found no feasible point. Check with the least-violation
                # problem: its certificate can fire on thin but feasible sets.
                x_star = self._phase1(L, Wm, cons)
                if cons.violation(x_star) <= FEAS_TOL:
                    out = self._stack(data, L, Wm, cons, x_start=x_star)
                else:
                    bad = f"no q̈ meets the box and the rows (least violation {cons.violation(x_star):.3g})"
            if out.fail is None:
                return self._finish(data, out.x, out.records, feasible=True, best_effort=False)
            if self.on_infeasible == "raise":
                rec = out.records[out.fail]
                detail = bad or f"ProxQP gave up after {rec[2]} iterations"
                raise InfeasibleLevel(names[out.fail], out.status, detail)
            if out.x_ok:
                # Levels above the failing one are solved and feasible: drop the rest.
                records = out.records + [_not_run() for _ in range(len(data) - len(out.records))]
                _log.debug("level %r failed (%s): dropped with those below", names[out.fail], out.status)
                return self._finish(data, out.x, records, feasible=False, best_effort=True)
            fail, status, first = out.fail, out.status, out.records[out.fail]
            relax_from = cons
        else:
            if self.on_infeasible == "raise":
                raise InfeasibleLevel(names[0], "inconsistent_bounds", bad)
            fail, status, first = 0, "inconsistent_bounds", ["inconsistent_bounds", 0.0, 0, 0.0, False, False]
            relax_from = cons.repaired()
        return self._relaxed(data, L, Wm, relax_from, fail, status, first, x_star)

    def _relaxed(self, data, L, Wm, cons, fail, status, first, x_star=None) -> StackSolution:
        """Best effort when the constraints have no solution: the box gives way by the least amount
        (:meth:`_soften_box`: (lb, ub) first, then the outer box) while the rows hold; only rows that
        contradict each other are widened themselves (:meth:`_phase1`). Then the stack is solved again."""
        _log.debug("constraints infeasible at level %d (%s): relaxing", fail, status)
        soft = self._soften_box(L, Wm, cons)
        softened: tuple[SoftenedBound, ...] = ()
        if soft is not None:
            x_star, relaxed, softened = soft
        else:  # the rows alone have no solution: widen them, box hard
            if x_star is None:
                x_star = self._phase1(L, Wm, cons)
            relaxed = cons
            if cons.G is not None and cons.G.shape[0]:
                Gx = cons.G @ x_star
                l = np.where(Gx < cons.l, Gx - RELAX_PAD, cons.l)
                u = np.where(Gx > cons.u, Gx + RELAX_PAD, cons.u)
                relaxed = _Constraints(cons.lb, cons.ub, cons.G, l, u)
        out = self._stack(data, L, Wm, relaxed, x_start=x_star)
        records = out.records
        x = out.x
        if out.fail is not None and not out.x_ok:
            x = x_star
            records = [_not_run() for _ in data]
        records = records + [_not_run() for _ in range(len(data) - len(records))]
        for rec in records:
            rec[5] = False
        f_rec = list(first)
        f_rec[0], f_rec[5] = status, False
        if out.fail is None or out.fail > fail:
            # keep the relaxed solve's time and iterations, report the original failure
            f_rec[1:5] = records[fail][1:5]
        records[fail] = f_rec
        return self._finish(data, x, records, feasible=False, best_effort=True, softened=softened)

    def _soften_box(self, L, Wm, cons: _Constraints) -> tuple[np.ndarray, _Constraints, tuple] | None:
        r"""The least box violation the rows allow: (x*, the constraints with the box widened to x*,
        the :class:`SoftenedBound` entries), or ``None`` when there is no box or the rows alone have
        no solution.

        Solves :math:`\min \tfrac12\|s\|^2 + \tfrac12\mu\|x\|^2_W` s.t. :math:`lb \le x - s \le ub`,
        :math:`l \le Gx \le u` (rows hard), first with the outer box kept hard on x (only (lb, ub)
        gives way), then, if that has no solution, softening the outer box itself."""
        if not cons.box:
            return None
        stages = [(cons.lb, cons.ub, cons.outer, "inner")] if cons.outer is not None else []
        o = cons.outer if cons.outer is not None else (cons.lb, cons.ub)
        stages.append((o[0], o[1], None, "outer"))
        n, m = self._n, cons.n_in
        G = cons.G if m else np.zeros((0, n))
        l, u = (cons.l, cons.u) if m else (np.zeros(0), np.zeros(0))
        P = np.zeros((2 * n, 2 * n))
        P[:n, :n] = PHASE1_MU * Wm
        P[n:, n:] = eye(n)
        C = np.block([[eye(n), -eye(n)], [G, np.zeros((m, n))]])
        for k, (lo, hi, hard, box) in enumerate(stages):
            lbz = ubz = None
            if hard is not None:
                lbz = np.concatenate([hard[0], np.full(n, -np.inf)])
                ubz = np.concatenate([hard[1], np.full(n, np.inf)])
            slot = self._cache.get(("soften", k), 2 * n, 0, n + m, hard is not None, True)
            ok, _, _, z, _ = slot.solve(P, np.zeros(2 * n), None, None, C, np.concatenate([lo, l]),
                                        np.concatenate([hi, u]), lbz, ubz)
            if not ok:
                continue
            x = z[:n]
            if m:
                Gx = G @ x
                scale = 1.0 + np.abs(Gx)
                if np.any(Gx < l - FEAS_TOL * scale) or np.any(Gx > u + FEAS_TOL * scale):
                    continue
            tol = FEAS_TOL * (1.0 + np.abs(x))
            lb = np.where(x < cons.lb - tol, x - RELAX_PAD, cons.lb)
            ub = np.where(x > cons.ub + tol, x + RELAX_PAD, cons.ub)
            softened = tuple(
                SoftenedBound(int(i), "lower" if x[i] < cons.lb[i] else "upper",
                              float(cons.lb[i] if x[i] < cons.lb[i] else cons.ub[i]), float(x[i]),
                              "inner" if box == "inner" or (cons.outer is not None
                                                            and cons.outer[0][i] <= x[i] <= cons.outer[1][i])
                              else "outer")
                for i in np.flatnonzero(lb != cons.lb) .tolist() + np.flatnonzero(ub != cons.ub).tolist())
            return x, _Constraints(lb, ub, cons.G, cons.l, cons.u), tuple(sorted(softened))
        return None

    def _phase1(self, L, Wm, cons: _Constraints) -> np.ndarray:
        r"""Least-violation point: min ½‖s‖² + ½μ‖x‖²_W s.t. l ≤ Gx − s ≤ u, box on x."""
        n = self._n
        if cons.box:
            x0 = np.clip(np.zeros(n), cons.lb, cons.ub)
        else:
            x0 = np.zeros(n)
        m = cons.n_in
        if m == 0:
            return x0
        nv = n + m
        P = np.zeros((nv, nv))
        P[:n, :n] = PHASE1_MU * Wm
        P[n:, n:] = eye(m)
        C = np.hstack([cons.G, -eye(m)])
        lbx: np.ndarray | None
        ubx: np.ndarray | None
        if cons.box:
            lbx = np.concatenate([cons.lb, np.full(m, -np.inf)])
            ubx = np.concatenate([cons.ub, np.full(m, np.inf)])
        else:
            lbx = ubx = None
        slot = self._cache.get("phase1", nv, 0, m, cons.box, True)
        ok, _, _, xs, _ = slot.solve(P, np.zeros(nv), None, None, C, cons.l, cons.u, lbx, ubx)
        return xs[:n] if ok else x0

    def _damping(self, spec: LevelSpec, s: np.ndarray, rank: int) -> float:
        d = spec.damping
        if isinstance(d, AutoDamping):
            return d.damping(float(s[rank - 1])) if rank else 0.0
        return float(d)

    def _stack(self, data, L, Wm, cons: _Constraints, x_start: np.ndarray | None = None) -> _Outcome:
        """Run the levels and the regularisation stage; stop at the first failure.

        ``x_start`` (default 0) is the point the levels start from; when it is
        feasible, no level's QP can be infeasible. With DAQP's C API (``_daqp_c``) the levels run compiled
        (:meth:`_stack_compiled`), else here.
        """
        if self.compiled_levels:
            return self._stack_compiled(data, L, Wm, cons, x_start)
        n = self._n
        margin = -self.margin
        closed_form = self.closed_form
        if x_start is None:
            x = y = np.zeros(n)
        else:
            x = x_start
            y = x if L is None else L.T @ x
        Zp = np.zeros((n, 0))
        Z = eye(n)
        Lc = _NO_L if L is None else np.ascontiguousarray(L)  # (the compiled level pieces' layout)
        whole = True  # nothing kept yet: Z = I, Zp empty (saves products)
        x_ok = cons.violation(x) <= FEAS_TOL
        records: list[list] = []
        for k, (A, b, sw) in enumerate(data):
            t0 = time.perf_counter()
            if A.shape[0] == 0 or Z.shape[1] == 0:
                records.append(["solved", time.perf_counter() - t0, 0, 0.0, False, True])
                continue
            c = np.ascontiguousarray
            Ah, b, thresh = kern.level_rows(c(A, dtype=float), c(b, dtype=float),
                                            np.ones(A.shape[0]) if sw is None else c(sw, dtype=float), Lc,
                                            L is not None, self.rank_tol)
            iters, used_qp, retried, z = 0, False, False, None
            while True:
                if whole:
                    U, s, Vt = _gesdd(Ah)
                    r_k, y0 = b, y
                else:
                    r_k, y0 = kern.level_residual(Ah, b, Zp, y)
                    U, s, Vt = _gesdd(Ah @ Z)
                rank = kern.level_rank(s, Ah.shape[0], thresh)
                eps = self._damping(self._levels[k], s, rank)
                if rank == 0:
                    break  # nothing this level can change: x stays
                V = np.ascontiguousarray(Vt.T)
                y_c, ZV, beta = kern.level_step(np.ascontiguousarray(U), s, V, r_k, rank, eps, Z, whole, y0)
                sr = s[:rank]
                x_c = y_c if L is None else _ltsolve(L, y_c)
                if closed_form and cons.violation(x_c) < margin:
                    y, x = y_c, x_c
                    break
                M = ZV * sr
                if L is not None:
                    M = L @ M
                P = M @ M.T
                if eps > 0.0:
                    P += eps * Wm
                ok, status, it, xq, z = self._qp(k, P, -(M @ beta), L, Zp, y, x, x_ok, cons)
                iters += it
                used_qp = True
                if ok:
                    x = xq
                    y = x if L is None else L.T @ x
                    break
                if not x_ok or retried:
                    records.append([status, time.perf_counter() - t0, iters, eps, True, False])
                    return _Outcome(x, records, k, status, x_ok)
                # x is feasible, so the level is too: ProxQP stalled on a degenerate
                # (single-point or razor-thin) feasible set. Hold the limits active at
                # x as equalities and try once more in what freedom remains.
                retried, z = True, None
                Zp, Z = self._freeze_rows(self._active_rows(x, cons), L, Zp, Z)
                whole = False
                if Z.shape[1] == 0:
                    rank = 0
                    break
            x_ok = True
            if rank:
                Zp = np.hstack([Zp, ZV])
                Z = kern.level_kept(Z, V, rank, whole)
                whole = False
                if z is not None and eps == 0.0 and Z.shape[1]:
                    Zp, Z = self._freeze_rows(self._active_rows(x, cons, z), L, Zp, Z)
            records.append(["solved", time.perf_counter() - t0, iters, eps, used_qp, True])
        # Regularisation stage: the minimum-W-norm point among the optima.
        d = Z.shape[1]
        c = y if whole else Z.T @ y
        if not x_ok or (d and np.abs(c).max() > 1e-12 * (1.0 + np.abs(y).max())):
            y_f = y - Z @ c if d else y
            x_f = y_f if L is None else _ltsolve(L, y_f)
            if closed_form and cons.violation(x_f) < margin:
                x = x_f
            else:
                ok, status, _, xq, _ = self._qp(len(data), Wm, np.zeros(n), L, Zp, y, x, x_ok, cons)
                if ok:
                    x = xq
                elif not x_ok:
                    # No level ever produced a feasible point: the constraints are to blame.
                    return _Outcome(x, records, 0, status, False)
        return _Outcome(x, records)

    @property
    def compiled_levels(self) -> bool:
        """Whether the reference levels run compiled (DAQP with its C call: :meth:`level_qp_params`)."""
        return self._compiled_levels and self.backend == "daqp" and _backend.USE_COMPILED_DAQP and _daqp_available()

    def level_qp_params(self, n_in: int, box: bool) -> tuple:
        """What ``qp.stack_kernel.stack_levels`` takes of this solver for n_in rows with or without the box:
        (warm, buffers, records, settings) — the warm starts of its level QPs (kept as its slots keep theirs,
        forgotten by :meth:`reset`), DAQP's buffers, the levels' records and (rank_tol, margin, closed_form,
        feasibility and activity tolerances). The same arrays for the same (n_in, box)."""
        key = (n_in, box)
        p = self._level_tables.get(key)
        if p is None:
            from . import _daqp_c
            from . import stack_kernel as sk

            n, K = self._n, len(self._levels)
            b_ = _daqp_c.SlotBuffers(n, n, n_in, True, _backend.DAQP_PRIMAL_TOL, self._cache.max_iter)
            bufs = (b_.H, b_.f, b_.A, b_.bu, b_.bl, b_.sense, b_.start, b_.x, b_.lam, b_.prob, b_.res, b_.work,
                    b_.st)
            p = self._level_tables[key] = (sk.warm_table(K + 1, n), bufs, np.zeros((K + 1, 5)),
                                           (self.rank_tol, self.margin, self.closed_form, FEAS_TOL, ACTIVE_TOL))
        if p[3][0] != self.rank_tol or p[3][1] != self.margin or p[3][2] != self.closed_form:
            p = self._level_tables[key] = (*p[:3], (self.rank_tol, self.margin, self.closed_form, FEAS_TOL,
                                                    ACTIVE_TOL))
        return p

    def best_effort_params(self, n_in: int) -> tuple:
        """The warm starts and DAQP buffers of best effort's QPs for n_in rows (``stack_kernel.best_effort_table``:
        the box softening's and the least-violation one's), forgotten by :meth:`reset`."""
        p = self._best_effort_tables.get(n_in)
        if p is None:
            from . import stack_kernel as sk

            p = self._best_effort_tables[n_in] = sk.best_effort_table(self._n, n_in)
        return p

    @property
    def soft_buffer(self) -> np.ndarray:
        """The (n, 3) int8 buffer the compiled best effort marks softened bounds in (``stack_kernel.soften_box``)."""
        return self._soft_buf

    @property
    def best_effort_settings(self) -> tuple[float, float, float]:
        """(μ of the least-violation QPs, pad of a relaxed bound, 1.0 when ``on_infeasible="raise"``) as the
        compiled best effort takes them."""
        return PHASE1_MU, RELAX_PAD, 1.0 if self.on_infeasible == "raise" else 0.0

    def qp_tables(self, n_in: int, box: bool) -> tuple:
        """Everything the compiled QP levels take of this solver for n_in rows with or without the box
        (``controllers._ahic_kernel.qp_levels``): (:meth:`level_qp_params`, :meth:`best_effort_params`,
        :attr:`soft_buffer`, :attr:`best_effort_settings`). The same arrays while the configuration stays
        (:func:`~hybrid_impedance._revision.revision`), so a step may hold them in one
        :class:`~hybrid_impedance.bundle.Bundle`."""
        return self.level_qp_params(n_in, box), self.best_effort_params(n_in), self._soft_buf, self.best_effort_settings

    def _compiled_inputs(self, data, L, Wm, cons: _Constraints) -> tuple:
        """(rows, metric, limits) of the compiled levels: the levels' rows stacked (A, b, √w, offsets), (L, has_L,
        W) and (has_box, lb, ub, G, l, u) with empty arrays where there are none."""
        K = len(data)
        if self._stacked[0] is data:  # made by _trusted_problem
            rows = self._stacked[1]
        else:
            offs = np.zeros(K + 1, dtype=np.int64)
            offs[1:] = np.cumsum([a.shape[0] for a, _, _ in data])
            rows = (np.ascontiguousarray(np.vstack([a for a, _, _ in data]), dtype=float),
                    np.ascontiguousarray(np.concatenate([bk for _, bk, _ in data]), dtype=float),
                    np.ascontiguousarray(np.concatenate([np.ones(a.shape[0]) if w is None else w
                                                         for a, _, w in data]), dtype=float), offs)
        has_L = L is not None
        metric = (np.ascontiguousarray(L) if has_L else self._no_L_c, has_L, np.ascontiguousarray(Wm))
        m = cons.n_in
        zeros = self._no_box
        limits = (cons.box, cons.lb if cons.box else zeros, cons.ub if cons.box else zeros,
                  np.ascontiguousarray(cons.G) if m else self._no_rows, cons.l if m else self._no_vec,
                  cons.u if m else self._no_vec)
        return rows, metric, limits

    def _solve_compiled(self, data, L, Wm, cons: _Constraints) -> StackSolution | None:
        """:meth:`_solve_checked` in one compiled call (``stack_kernel.solve_levels``: the levels, the least-violation
        start, best effort's box softening or row widening, the levels again), ``None`` on crossed bounds or, with
        ``on_infeasible="raise"``, an infeasible level (the Python reference then says why)."""
        from . import stack_kernel as sk

        if cons.inconsistency() is not None:
            return None
        t0 = time.perf_counter()
        K, m = len(data), cons.n_in
        rows, metric, limits = self._compiled_inputs(data, L, Wm, cons)
        warm, bufs, records, lev = self.level_qp_params(m, cons.box)
        s_warm, s_bufs, p_warm, p_bufs = self.best_effort_params(m)
        outer = (cons.outer is not None, *(cons.outer if cons.outer is not None else (self._no_box, self._no_box)))
        settings = (*lev, *self.best_effort_settings)
        soft = self._soft_buf
        x, outcome, x_star = sk.solve_levels(rows, metric, limits, outer, settings,
                                             (self._dkind, self._dthr, self._dmax),
                                     (warm, bufs, s_warm, s_bufs, p_warm, p_bufs), records, soft)
        if outcome == sk.MUST_RAISE:
            return None
        recs = []
        run = sum(1 for k in range(K) if records[k, 0] != LEVEL_NOT_RUN)
        share = (time.perf_counter() - t0) / max(run, 1)
        for k in range(K):
            st, it, eps, used, feas = records[k]
            code = int(st)
            recs.append([level_status(code), 0.0 if code == LEVEL_NOT_RUN else share, int(it), float(eps), bool(used),
                         bool(feas)])
        softened: tuple[SoftenedBound, ...] = ()
        if soft.any():
            out = []
            for i in np.flatnonzero(soft[:, 0]).tolist() + np.flatnonzero(soft[:, 1]).tolist():
                lower = x_star[i] < cons.lb[i]
                out.append(SoftenedBound(int(i), "lower" if lower else "upper",
                                         float(cons.lb[i] if lower else cons.ub[i]), float(x_star[i]),
                                         "inner" if soft[i, 2] else "outer"))
            softened = tuple(sorted(out))
        return self._finish(data, x, recs, feasible=outcome == sk.FEASIBLE, best_effort=outcome == sk.BEST_EFFORT,
                            softened=softened)

    def _stack_compiled(self, data, L, Wm, cons: _Constraints, x_start: np.ndarray | None) -> _Outcome:
        """:meth:`_stack` in one compiled call (``stack_kernel.stack_levels``, DAQP's C solver per QP, warm
        starts as this solver's slots keep them: one table per row count and box)."""
        from . import stack_kernel as sk

        t0 = time.perf_counter()
        rows, metric, cons_k = self._compiled_inputs(data, L, Wm, cons)
        warm, bufs, records, settings = self.level_qp_params(cons.n_in, cons.box)
        start = (x_start is not None, self._no_box if x_start is None else np.ascontiguousarray(x_start, dtype=float))
        x, run, fail, flag, x_ok = sk.stack_levels(rows, metric, cons_k, start, settings,
                                                   (self._dkind, self._dthr, self._dmax), warm, bufs, records)
        share = (time.perf_counter() - t0) / max(run, 1)
        recs = []
        for k in range(run):
            st, it, eps, used, feas = records[k]
            recs.append([level_status(int(st)), share, int(it), float(eps), bool(used), bool(feas)])
        return _Outcome(x, recs, None if fail < 0 else int(fail), level_status(int(flag)) if fail >= 0 else "",
                        bool(x_ok))

    def _active_rows(self, x, cons: _Constraints, z: np.ndarray | None = None) -> np.ndarray | None:
        r"""The rows (in q̈) of the limits active at x; with multipliers z, only the strongly active.

        Used to keep limits as equalities below a level (:meth:`_freeze_rows`).
        With z (the level's own optimum, ε_k = 0): if row c is active with
        multiplier λ_c ≠ 0, every other optimum x' (A_k x' = A_k x, feasible) has
        a_cᵀx' = a_cᵀx, since f(x') − f(x) = ∇fᵀ(x' − x) = −Σ λ_c a_cᵀ(x' − x) = 0
        with every term of one sign (the hierarchical-QP argument of Escande,
        Mansard & Wieber), so keeping them changes nothing and removes the thin or
        single-point feasible sets that the kept equalities and the active bounds
        would otherwise leave to ProxQP. Not done for damped levels (ε_k > 0), for
        which the argument fails. Without z: every limit within 1e-8 (relative) of
        x, the fallback when ProxQP stalls on such a set.
        """
        if cons.C is None and cons.lo is None:
            return None
        C = eye(self._n) if cons.C is None else cons.C
        if z is None:
            act = _near(C @ x, cons.lo, cons.hi)
        else:
            # ProxQP orders its multipliers rows first, then box; the stack C box first.
            if cons.box and cons.n_in:
                z = np.concatenate([z[cons.n_in :], z[: cons.n_in]])
            az = np.abs(z)
            act = az > ACTIVE_TOL * max(1.0, float(az.max()))  # complementarity: only active rows
        return C[act] if act.any() else None

    def _freeze_rows(self, R, L, Zp, Z):
        """Move the free directions along which rows R (p, n) vary into the kept set."""
        if R is None or Z.shape[1] == 0:
            return Zp, Z
        Ry = R if L is None else _lsolve(L, R.T).T
        Ry = Ry / np.linalg.norm(Ry, axis=1)[:, None]
        _, s, Vt = _gesdd(Ry @ Z)
        r = int(np.count_nonzero(s > self.rank_tol))
        if r == 0:
            return Zp, Z
        return np.hstack([Zp, Z @ Vt[:r].T]), Z @ Vt[r:].T

    def _qp(self, stage, P, g, L, Zp, y, x, x_ok, cons: _Constraints):
        """One QP of the stack: keep Z_⊥ᵀ Lᵀ q̈ = Z_⊥ᵀ y, plus box and rows.

        Once a feasible point x is known (the higher levels' solution), it is
        feasible for this level too, but only to the solver's tolerance while the
        kept equalities are exact: the bounds are widened to contain x (by its
        ~1e-10 violation at most), so that the level's feasible set is never
        empty, and ProxQP's infeasibility test is switched off (``detect``).
        """
        n_eq = Zp.shape[1]
        lb, ub, l, u = cons.lb, cons.ub, cons.l, cons.u
        if x_ok:
            if cons.box:
                lb = np.minimum(lb, x)
                ub = np.maximum(ub, x)
            if cons.n_in:
                Gx = cons.G @ x
                l = np.minimum(l, Gx)
                u = np.maximum(u, Gx)
        if n_eq:
            E = (Zp if L is None else L @ Zp).T
            e = Zp.T @ y
        else:
            E = e = None
        slot = self._cache.get(stage, self._n, n_eq, cons.n_in, cons.box, not x_ok)
        return slot.solve(P, g, E, e, cons.G, l, u, lb, ub)

    def _finish(self, data, x, records, *, feasible, best_effort, softened=()) -> StackSolution:
        if not np.isfinite(x).all():  # pragma: no cover - guarded upstream
            raise NonFiniteError("x", "the solver produced a non-finite solution")
        x = np.array(x, dtype=float)
        x.flags.writeable = False
        results = []
        for spec, (A, b, _), rec in zip(self._levels, data, records, strict=True):
            if A.shape[0]:
                r = A @ x - b
                res = math.sqrt(float(r @ r))
            else:
                res = 0.0
            results.append(
                LevelResult(
                    name=spec.name,
                    status=rec[0],
                    residual=res,
                    solve_time=float(rec[1]),
                    iterations=int(rec[2]),
                    damping=float(rec[3]),
                    used_qp=bool(rec[4]),
                    feasible=bool(rec[5]),
                )
            )
        return StackSolution(x=x, levels=tuple(results), feasible=feasible, best_effort=best_effort,
                             softened=softened)


def svd_cache(n: int, rows: int | None = None) -> tuple[np.ndarray, ...]:
    """Buffers of the compiled SVD cache (``linalg.svd_cached``) for levels of up to ``rows``
    (default 2n) rows on n variables; solvers and kernels of one controller may share one."""
    p = 2 * n if rows is None else int(rows)
    return (np.zeros((p, n)), np.zeros((p, n)), np.zeros(n), np.zeros((n, n)), np.zeros(3, dtype=np.int64))


def _near(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Where v is within 1e-8 (relative) of its lower or upper bound."""
    tol = 1e-8 * (1.0 + np.abs(v))
    return (np.abs(v - hi) <= tol) | (np.abs(v - lo) <= tol)


_DAQP_C: list = []  # the qp._daqp_c module, imported on first use (it loads DAQP's C library)


def _daqp_available() -> bool:
    if not _DAQP_C:  # (an import statement costs about a microsecond even when the module is loaded)
        from . import _daqp_c

        _DAQP_C.append(_daqp_c)
    return _DAQP_C[0].AVAILABLE


def level_status(code: int) -> str:
    """A compiled level record's status (``qp.stack_kernel``): solved, not run, non-finite, or the name of DAQP's
    exit flag."""
    if code == LEVEL_SOLVED:
        return "solved"
    if code == LEVEL_NON_FINITE:
        return "non_finite"
    if code == LEVEL_NOT_RUN:
        return "not_run"
    return _backend.DAQP_STATUS.get(code, f"daqp_{code}")


def _not_run() -> list:
    return ["not_run", 0.0, 0, 0.0, False, False]


def _matrix(name: str, value: object, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != n:
        raise DimensionError(name, f"(m, {n})", arr.shape)
    if not np.isfinite(arr).all():
        raise NonFiniteError(name)
    return arr


def _vector(name: str, value: object, m: int, *, allow_inf: bool = False) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (m,):
        raise DimensionError(name, (m,), arr.shape)
    if np.isnan(arr).any() if allow_inf else not np.isfinite(arr).all():
        raise NonFiniteError(name)
    return arr


def closed_form_solution(names: list[str], x: np.ndarray, res: list[float], eps: list[float],
                         share: float) -> StackSolution:
    """The :class:`StackSolution` of a closed-form cascade of the levels ``names``: q̈ = x (n,) (made
    read-only), each level's residual and damping ε, ``share`` [s] as each level's time."""
    x.flags.writeable = False
    sol = object.__new__(_ClosedFormSolution)  # the frozen dataclass without its __init__ (trusted fields)
    d = sol.__dict__
    d["x"] = x
    d["feasible"] = True
    d["best_effort"] = False
    d["_cascade"] = (names, res, eps, share)
    return sol


class _ClosedFormSolution(StackSolution):
    """A :class:`StackSolution` of the closed-form cascade: every level solved, no ProxQP. Its
    ``levels`` are made from the levels' names, residuals, dampings and time share on first read
    (most control steps never read them)."""

    @property
    def levels(self) -> tuple[LevelResult, ...]:  # type: ignore[override]
        d = self.__dict__
        made = d.get("_levels")
        if made is None:
            names, res, eps, share = d["_cascade"]
            made = d["_levels"] = tuple(
                LevelResult(name=name, status="solved", residual=r, solve_time=share, iterations=0, damping=e,
                            used_qp=False, feasible=True)
                for name, r, e in zip(names, res, eps, strict=True))
        return made
