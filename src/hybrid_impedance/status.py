"""Status codes of the compiled kernels, one set for the whole library.

A numba kernel cannot raise the library's exceptions, so it returns one of these integers; the
Python caller turns a failure into an exception (an ExHIC decomposition that does not exist) or
into running its reference path (a stack that needs ProxQP). Each value means one thing wherever
it is returned, and :func:`describe` names it.
"""

from __future__ import annotations

__all__ = [
    "ACCELERATION_DECLINED",
    "ERR_DAMPING",
    "ERR_FORCE",
    "ERR_MOTION",
    "ERR_NULL",
    "FALLBACK",
    "INCONSISTENT",
    "NOT_POSITIVE_DEFINITE",
    "OK",
    "ROWS_NEEDED",
    "SELF_MOTION_FAILED",
    "VELOCITY_DECLINED",
    "describe",
]

#: Success.
OK = 0
#: A level or the final stage of the closed-form cascade needs ProxQP (docs/theory.md §9.3).
FALLBACK = 1
#: The joint-acceleration box is crossed (lb > ub).
INCONSISTENT = 2
#: The self-motion level's SVD or polar factor failed (§6.6).
SELF_MOTION_FAILED = 3
#: The inertia matrix H is not numerically positive definite.
NOT_POSITIVE_DEFINITE = 4
#: λ = 0 with J W⁻¹ Jᵀ singular (§1.3).
ERR_DAMPING = 5
#: E_F not of full row rank (§2.2).
ERR_FORCE = 6
#: N not of full column rank (§2.2).
ERR_MOTION = 7
#: V not of full column rank (§1.4).
ERR_NULL = 8
#: The velocity stack of a self-motion step declined (nothing of the step is valid).
VELOCITY_DECLINED = 9
#: The acceleration stack of a self-motion step declined (q̇_r is valid).
ACCELERATION_DECLINED = 10
#: The closed form could not certify the collision rows it was given as bounds: it needs them exactly.
ROWS_NEEDED = 11

_NAMES = {v: k for k, v in dict(globals()).items() if k.isupper() and isinstance(v, int)}


def describe(code: int) -> str:
    """The name of a status code (``"OK"``, ``"FALLBACK"``, ...), or ``"unknown status N"``."""
    return _NAMES.get(int(code), f"unknown status {code}")
