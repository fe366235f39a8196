r"""What :class:`~hybrid_impedance.qp.PriorityQP` takes and returns: level settings, rows, results.

A priority level is described once by a :class:`LevelSpec` (its name and its
damping rule, :class:`AutoDamping` for the singularity-robust law) and, at every
control step, by its :class:`LevelRows` (A, b and optional row weights). A solve
returns a :class:`StackSolution` holding q̈ and one :class:`LevelResult` per
level (docs/theory.md §5.3, §9).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

from ..errors import InvalidParameter
from .kernels import auto_damping

__all__ = [
    "AutoDamping",
    "LevelResult",
    "LevelRows",
    "LevelSpec",
    "SoftenedBound",
    "StackSolution",
]


@dataclass(frozen=True)
class AutoDamping:
    r"""Damping raised only near a singularity of the level (docs/theory.md §1.3, §5.3).

    .. math::
        \varepsilon = \begin{cases}
            \varepsilon_{\max}\left(1 - (\sigma/\sigma_0)^2\right) & \sigma < \sigma_0 \\
            0 & \sigma \ge \sigma_0
        \end{cases}

    σ is the smallest singular value, above the rank tolerance, of the level's
    weighted rows restricted to the null space of the higher levels,
    :math:`\tilde A_k = D_k^{1/2} A_k L^{-T} Z_k` (W = L Lᵀ, Z_k an orthonormal
    basis of the freedom left by levels 1..k−1 in the coordinates y = Lᵀ q̈).
    Directions whose singular value is below the rank tolerance are not inverted
    at all (see the module docstring of :mod:`hybrid_impedance.qp.solver`), so
    damping only has to handle the *nearly* singular ones. ε plays the role of
    λ² in §1.3: in a direction of singular value s the gain 1/s becomes
    s/(s² + ε) ≤ 1/(2√ε).

    Attributes:
        threshold: σ₀ > 0, in the units of σ (task units per √(W-units)·rad/s²).
        damping_max: ε_max ≥ 0, the damping at σ = 0, in units of σ².
    """

    threshold: float = 0.05
    damping_max: float = 1e-2

    def __post_init__(self) -> None:
        if not (math.isfinite(self.threshold) and self.threshold > 0.0):
            raise InvalidParameter("threshold", self.threshold, "a finite number > 0")
        if not (math.isfinite(self.damping_max) and self.damping_max >= 0.0):
            raise InvalidParameter("damping_max", self.damping_max, "a finite number >= 0")

    def damping(self, sigma: float) -> float:
        """ε for the smallest singular value ``sigma`` ≥ 0 (continuous, non-increasing)."""
        return float(auto_damping(sigma, self.threshold, self.damping_max))


Damping = float | Literal["auto"] | AutoDamping


@dataclass(frozen=True)
class LevelSpec:
    """A priority level's settings, fixed when the solver is created.

    Attributes:
        name: the level's name in results and errors (unique within a stack).
        damping: ε_k ≥ 0 (fixed, units of σ² as in :class:`AutoDamping`), or
            ``"auto"`` (:class:`AutoDamping` with its defaults), or an
            :class:`AutoDamping`.
    """

    name: str
    damping: Damping = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise InvalidParameter("name", self.name, "a non-empty string")
        d = self.damping
        if isinstance(d, str):
            if d != "auto":
                raise InvalidParameter("damping", d, "a number >= 0, 'auto' or an AutoDamping")
            object.__setattr__(self, "damping", AutoDamping())
        elif not isinstance(d, AutoDamping):
            try:
                val = float(d)
            except (TypeError, ValueError) as err:
                raise InvalidParameter("damping", d, "a number >= 0, 'auto' or an AutoDamping") from err
            if not (math.isfinite(val) and val >= 0.0):
                raise InvalidParameter(f"damping of level {self.name!r}", d, "a finite number >= 0")
            object.__setattr__(self, "damping", val)


@dataclass(frozen=True, eq=False)
class LevelRows:
    r"""A level's equality-task rows for one solve: :math:`\min \tfrac12\|A\ddot q - b\|^2_{\mathrm{diag}(w)}`.

    Attributes:
        A: (m, n) task rows, e.g. J_e (task units per rad).
        b: (m,) targets, e.g. Ẍ_t − J̇_e q̇ (task units per s²).
        weights: (m,) row weights > 0, or ``None`` for all ones (the weighted
            one-level form of Patel & Shadpey, docs/theory.md §5.3).
    """

    A: np.ndarray
    b: np.ndarray
    weights: np.ndarray | None = None


@dataclass(frozen=True)
class LevelResult:
    """How one priority level was solved.

    Attributes:
        name: the level's name.
        status: ``"solved"``; ProxQP's outcome in lower case without the
            ``PROXQP_`` prefix (``"primal_infeasible"``, ``"max_iter_reached"``...);
            ``"inconsistent_bounds"`` (some lower bound above its upper bound);
            ``"non_finite"``; or ``"not_run"`` (dropped after a higher level failed).
        residual: ‖A_k q̈ − b_k‖ (unweighted) at the *final* q̈ of the stack.
        solve_time: wall time spent on this level [s].
        iterations: ProxQP iterations (0 for the closed form).
        damping: the ε_k used.
        used_qp: whether ProxQP solved this level (False: closed form).
        feasible: whether the level was solved under the true constraints.
    """

    name: str
    status: str
    residual: float
    solve_time: float
    iterations: int
    damping: float
    used_qp: bool
    feasible: bool


class SoftenedBound(NamedTuple):
    """One bound of the box that best effort gave way on (docs/theory.md §9.2).

    Attributes:
        index: the variable (joint) [0, n).
        side: ``"lower"`` or ``"upper"``.
        bound: the bound as given [rad/s²].
        value: q̈ of the solution there [rad/s²] (beyond ``bound``).
        box: ``"inner"``: the box (lb, ub) gave way while the outer box held; ``"outer"``: the
            outer box (or the only box) had to give way too.
    """

    index: int
    side: str
    bound: float
    value: float
    box: str


@dataclass(frozen=True, eq=False)
class StackSolution:
    """The result of one prioritised solve.

    Attributes:
        x: (n,) the joint accelerations q̈ [rad/s²], always finite (read-only).
        levels: one :class:`LevelResult` per level, highest priority first.
        feasible: every level was solved under the true constraints.
        best_effort: a level failed and the ``"best_effort"`` policy produced ``x``.
        softened: the box bounds best effort gave way on (:class:`SoftenedBound`), when the box and
            the inequality rows had no common point; the rows (the torque limits) never give way
            while they are consistent among themselves. Empty otherwise.
    """

    x: np.ndarray
    levels: tuple[LevelResult, ...]
    feasible: bool
    best_effort: bool
    softened: tuple[SoftenedBound, ...] = ()

    @property
    def closed_form(self) -> tuple | None:
        """(names, residuals, dampings, time share [s]) of the levels when the compiled closed-form
        cascade solved every one of them (read without building :attr:`levels`), else ``None``."""
        return self.__dict__.get("_cascade")

    def level(self, name: str) -> LevelResult:
        """The result of the level called ``name``.

        Raises:
            KeyError: no level has that name.
        """
        for lev in self.levels:
            if lev.name == name:
                return lev
        raise KeyError(f"no level {name!r}; levels: {[lev.name for lev in self.levels]}")
