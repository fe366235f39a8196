r"""Analytic drift terms of the extended task space for the ExHIC law (docs/theory.md §4).

Differentiating ẋ_E = J_E q̇ gives ẍ_E = J_E q̈ + h_E with (Oh, Chung & Youm, eq. (21))

.. math::
    h_P = \tfrac{d}{dt}(E_P J)\,\dot q, \qquad
    h_F = \tfrac{d}{dt}(E_F J)\,\dot q, \qquad
    h_N = \dot J_N \dot q .

E_P, E_F and J_N vary with q (and E_F with the contact geometry), so beyond the
classical drift J̇ q̇ these need the time derivatives of M, N and V. They are
computed here in closed form from the factorisations already held by an
:class:`~hybrid_impedance.subspaces.extended.ExtendedTaskSpace`: matrix products,
triangular solves and two small QR factorisations (for the Moore–Penrose
inverses of J and E_F); no matrix is inverted and no finite difference is taken.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validation import as_matrix, as_vector
from ..errors import InvalidParameter
from ..status import ERR_DAMPING, OK
from . import kernels
from .extended import ExtendedTaskSpace

#: Kernel arguments in place of an absent Ẇ, Ė_F or extra vector (not read).
_NO_MATRIX = np.zeros((0, 0))
_NO_VECTOR = np.zeros(0)

__all__ = ["Drifts", "compute_drifts"]


@dataclass(frozen=True, eq=False)
class Drifts:
    r"""Drift terms at one (q, q̇): ẍ_E = J_E q̈ + [h_P; h_F; h_N].

    Attributes:
        h_P: (m − k,) :math:`\tfrac{d}{dt}(E_P J)\dot q` [task units/s²].
        h_F: (k,) :math:`\tfrac{d}{dt}(E_F J)\dot q`.
        h_N: (r,) :math:`\dot J_N \dot q`.
        Jdot_v: (m,) the classical drift :math:`\dot J \dot q`.
        V_dot: (n, r) :math:`\dot V = -J^+ \dot J V`.
        N_dot: (m, m − k) :math:`\dot N = -E_F^+ \dot E_F N`.
        M_inv_dot: (m, m) :math:`\tfrac{d}{dt} M^{-1}` (λ held constant).
        E_P_dot_extra: (m − k,) :math:`\dot E_P y` for the ``extra`` vector y, or ``None``.
    """

    h_P: np.ndarray
    h_F: np.ndarray
    h_N: np.ndarray
    Jdot_v: np.ndarray
    V_dot: np.ndarray
    N_dot: np.ndarray
    M_inv_dot: np.ndarray
    E_P_dot_extra: np.ndarray | None = None

    @property
    def h_E(self) -> np.ndarray:
        """(n,) the stacked drift [h_P; h_F; h_N] of the extended coordinates."""
        return np.concatenate([self.h_P, self.h_F, self.h_N])


def compute_drifts(
    ets: ExtendedTaskSpace,
    Jdot: object,
    v: object,
    *,
    Wdot: object = None,
    E_Fdot: object = None,
    extra: object = None,
) -> Drifts:
    r"""Drifts h_P, h_F, h_N of the extended task space (docs/theory.md §4).

    With x = J q̇, B = W⁻¹Jᵀ and S = M⁻¹ = J W⁻¹ Jᵀ + λ²I (held by ``ets``;
    λ taken constant), Φ = (E_F S E_Fᵀ)⁻¹, G = NᵀN and D = VᵀWV:

    .. math::
        \dot S &= \dot J B + B^T \dot J^T - B^T \dot W B
            \qquad (\tfrac{d}{dt} W^{-1} = -W^{-1} \dot W W^{-1}) \\
        \dot V &= -J^+ \dot J V, \qquad \dot N = -E_F^+ \dot E_F N
            \qquad (\text{Moore–Penrose; parallel transport}) \\
        \dot\Phi &= -\Phi\,(\dot E_F S E_F^T + E_F \dot S E_F^T + E_F S \dot E_F^T)\,\Phi,
        \qquad
        \dot E_F^\# = \dot S E_F^T \Phi + S \dot E_F^T \Phi + S E_F^T \dot\Phi \\
        E_P &= G^{-1} N^T T, \quad T = I - E_F^\# E_F, \quad
        \dot T = -\dot E_F^\# E_F - E_F^\# \dot E_F \\
        \dot E_P &= G^{-1}\left[\dot N^T T + N^T \dot T - (\dot N^T N + N^T \dot N) E_P\right]
            = G^{-1} N^T \left[\dot T - \dot N E_P\right] \quad (T = N E_P) \\
        \dot J_N &= D^{-1}\left[\dot V^T W + V^T \dot W
            - (\dot V^T W V + V^T \dot W V + V^T W \dot V) J_N\right] \\
        h_P &= \dot E_P x + E_P \dot J \dot q, \qquad
        h_F = \dot E_F x + E_F \dot J \dot q, \qquad
        h_N = \dot J_N \dot q

    E_P = G⁻¹NᵀT is the same matrix as (NᵀMN)⁻¹NᵀM (see
    :func:`compute_extended_task_space`); differentiating this form needs Ṡ = d(M⁻¹)/dt
    only, never Ṁ = −M Ṡ M, which is huge near a singularity of J. Each bracket
    is applied to a vector (E_F x, E_P x, J_N q̇), so the cost is a few
    matrix–vector products with the triangular factors already in ``ets``. Ḣ does
    not appear: E_P, E_F^# and J_N are built from W, and for W = H one passes
    ``Wdot`` = Ḣ = C + Cᵀ (valid because Ḣ − 2C is skew for the Christoffel C).

    The formulas hold for the bases of :class:`NullSpaceBasis` (Procrustes-aligned,
    whose continuous limit is the transport above); any other time-varying basis
    choice would add a rotation term. With ``ets.damping`` = λ > 0 the damped J⁺
    is used in V̇ and λ is taken as constant (exact where λ = 0, i.e. away from
    singularities).

    Validates its input, then runs :func:`hybrid_impedance.subspaces.kernels.drifts` (the one
    definition).

    Args:
        ets: the decomposition at (q, q̇), from :func:`compute_extended_task_space`.
        Jdot: (m, n) the true time derivative of J at (q, q̇) (Pinocchio's
            ``getFrameJacobianTimeVariation``, LOCAL_WORLD_ALIGNED).
        v: (n,) joint velocity q̇ [rad/s].
        Wdot: (n, n) time derivative of the metric: Ḣ = C + Cᵀ for W = H, zeros
            (or ``None``) for a constant metric such as W = I. Required for a
            non-identity metric.
        E_Fdot: (k, m) time derivative of the force directions: ``None`` (zero)
            for a plane, non-zero on a curved surface.
        extra: optional (m,) task vector y for which :math:`\dot E_P y` is also
            returned (``E_P_dot_extra``; the controller's :math:`\dot E_P \dot x_d`).

    Returns:
        :class:`Drifts`.

    Raises:
        DimensionError: a shape inconsistent with ``ets``.
        InvalidParameter: ``Wdot`` omitted for a non-identity metric.
    """
    J, n, m, k = ets.J, ets.n, ets.m, ets.k
    Jd = as_matrix("Jdot", Jdot, (m, n))
    q_dot = as_vector("v", v, n)
    if Wdot is None:
        if not ets.metric.is_identity:
            raise InvalidParameter(
                "Wdot",
                None,
                "the (n, n) time derivative of the metric W (Ḣ = C + Cᵀ when W = H; "
                "pass zeros explicitly for a constant metric)",
            )
        Wd = None
    else:
        Wd = as_matrix("Wdot", Wdot, (n, n))
    Ed = None if E_Fdot is None else as_matrix("E_Fdot", E_Fdot, (k, m))

    c = np.ascontiguousarray
    met = ets.metric
    y = None if extra is None else as_vector("extra", extra, m)
    status, h_P, h_F, h_N, Jdot_v, V_dot, N_dot, S_dot, E_P_dot_y = kernels.drifts(
        c(J, dtype=float), c(Jd, dtype=float), c(q_dot, dtype=float),
        (c(met.W, dtype=float), met.is_identity, _NO_MATRIX if Wd is None else c(Wd, dtype=float), Wd is not None),
        (_NO_MATRIX if Ed is None else c(Ed, dtype=float), Ed is not None),
        (_NO_VECTOR if y is None else c(y, dtype=float), y is not None),
        (c(ets.N, dtype=float), c(ets.V, dtype=float), c(ets.E_P, dtype=float), c(ets.W_inv_Jt, dtype=float),
         c(ets.M_inv, dtype=float), c(ets.E_F, dtype=float), c(ets.E_F_sharp, dtype=float),
         c(ets.R_F_inv, dtype=float), c(ets.R_N_inv, dtype=float), c(ets.R_V_inv, dtype=float),
         c(ets.J_N, dtype=float), c(ets.WV, dtype=float), float(ets.damping)))
    if status != OK:
        lam = float(ets.damping) if status == ERR_DAMPING else 0.0
        raise InvalidParameter("damping", lam,
                               "> 0: the matrix is rank deficient, its Moore–Penrose inverse is ill-posed")
    if y is None:
        E_P_dot_y = None

    return Drifts(
        h_P=h_P, h_F=h_F, h_N=h_N, Jdot_v=Jdot_v, V_dot=V_dot, N_dot=N_dot, M_inv_dot=S_dot,
        E_P_dot_extra=E_P_dot_y,
    )
