r"""DAQP's C solver called from compiled code (private; the DAQP slot's fast path).

The daqp wheel links its C solver into its Cython extension and exports the C API. This module registers the
symbols it needs with llvmlite and declares them as ``numba.types.ExternalFunction``, so that an ``@njit`` kernel
calls the solver with pointers to its buffers, without the binding's Python layer. The C structs are laid out here
by hand: the offsets were read from the daqp 0.11.0 wheel's debug information and hold for that build only
(:data:`LAYOUT_VERSION`). With any other version, or without the symbols, :data:`AVAILABLE` is false and the slot
calls ``daqp.solve`` instead; the two give bit-identical solutions, statuses and iterations, and the same
multipliers where the QP is solved (``tests/test_qp.py``).

Every buffer the C code reads or writes is allocated by the caller (:class:`SlotBuffers`, one per slot: its sizes
are fixed) and passed in, so it outlives the call; the kernel allocates nothing.

Layouts (x86-64, double): DAQPProblem 80 B — n@0 m@4 ms@8 (int32), H@16 f@24 A@32 bupper@40 blower@48 sense@56
break_points@64 (pointers), nh@72 problem_type@76 (int32); DAQPResult 64 B — x@0 lam@8, exitflag@32 iter@36
(int32); DAQPSettings 136 B — primal_tol the first double, iter_limit the 12th int32;
DAQPWorkspace 328 B — settings@224.
"""

from __future__ import annotations

import ctypes
import sys

import numpy as np
from numba import njit, types

#: The daqp version whose struct layouts this module knows.
LAYOUT_VERSION = "0.11.0"
#: int64 words of DAQPProblem, DAQPResult, DAQPSettings and DAQPWorkspace.
PROBLEM_WORDS, RESULT_WORDS, SETTINGS_WORDS, WORK_WORDS = 10, 8, 17, 41
#: DAQP's bound for ±inf.
DAQP_INF = 1e30
_SYMBOLS = ("daqp_quadprog", "daqp_solve", "setup_daqp_main", "daqp_set_primal_start", "daqp_primal_init_active",
            "free_daqp_workspace", "free_daqp_ldp", "daqp_default_settings")
_JIT = {"cache": True, "nogil": True}


def _load() -> ctypes.CDLL | None:
    """The daqp extension's symbols registered with llvmlite, or ``None`` (another version, or not exported)."""
    try:
        from importlib.metadata import version

        import daqp
        import llvmlite.binding as llvm

        if version("daqp") != LAYOUT_VERSION or sys.maxsize <= 2**32:
            return None
        lib = ctypes.CDLL(daqp.__file__)  # the extension already loaded: the same copy
        addresses = {name: ctypes.cast(getattr(lib, name), ctypes.c_void_p).value for name in _SYMBOLS}
    except (ImportError, OSError, AttributeError, ValueError):
        return None
    for name, address in addresses.items():
        llvm.add_symbol(name, address)
    return lib


_LIB = _load()
#: Whether the compiled route can be used (daqp 0.11.0 with its C API exported).
AVAILABLE = _LIB is not None

_ptr, _i32 = types.uint64, types.int32
_c_quadprog = types.ExternalFunction("daqp_quadprog", types.void(_ptr, _ptr, _ptr))
_c_solve = types.ExternalFunction("daqp_solve", types.void(_ptr, _ptr))
_c_setup = types.ExternalFunction("setup_daqp_main", types.int32(_ptr, _ptr, _ptr, _i32))
_c_start = types.ExternalFunction("daqp_set_primal_start", types.void(_ptr, _ptr))
_c_init_active = types.ExternalFunction("daqp_primal_init_active", types.void(_ptr, _ptr))
_c_free_ws = types.ExternalFunction("free_daqp_workspace", types.void(_ptr))
_c_free_ldp = types.ExternalFunction("free_daqp_ldp", types.void(_ptr))


def settings(primal_tol: float, iter_limit: int) -> np.ndarray:
    """A DAQPSettings buffer (SETTINGS_WORDS int64) as daqp 0.11's ``daqp.solve`` fills it: DAQP's defaults, with
    ``primal_tol`` and ``iter_limit``."""
    if _LIB is None:
        raise RuntimeError(f"the compiled DAQP route needs daqp {LAYOUT_VERSION}")
    buf = np.zeros(SETTINGS_WORDS, np.int64)
    _LIB.daqp_default_settings(ctypes.c_void_p(buf.ctypes.data))
    buf.view(np.float64)[0] = primal_tol
    buf.view(np.int32)[11] = iter_limit
    return buf


class SlotBuffers:
    """The buffers of one slot's solves (n variables, n_eq equalities, n_in rows, a box or not): the problem's
    H, f, A, bounds and senses, the result's x and λ, DAQP's problem, result and workspace structs, and the
    settings."""

    __slots__ = ("A", "H", "bl", "bu", "f", "lam", "prob", "res", "sense", "st", "start", "work", "x")

    def __init__(self, n: int, n_eq: int, n_in: int, box: bool, primal_tol: float, iter_limit: int):
        m = (n if box else 0) + n_eq + n_in
        self.H, self.f, self.A = np.zeros((n, n)), np.zeros(n), np.zeros((n_eq + n_in, n))
        self.bu, self.bl, self.sense = np.zeros(m), np.zeros(m), np.zeros(m, np.int32)
        self.x, self.lam, self.start = np.zeros(n), np.zeros(m), np.zeros(n)
        self.prob, self.res = np.zeros(PROBLEM_WORDS, np.int64), np.zeros(RESULT_WORDS, np.int64)
        self.work, self.st = np.zeros(WORK_WORDS, np.int64), settings(primal_tol, iter_limit)

    def solve(self, P, g, E, e, C, l, u, lb, ub, box: bool, x0) -> tuple[int, int]:
        """:func:`slot_solve` into these buffers (x0 ``None``: a cold start). Returns (exit flag, iterations);
        the solution is in ``x`` and ``lam``."""
        warm = x0 is not None
        if warm:
            self.start[:] = x0
        flag, iters = slot_solve((P, g, E, e, C, l, u, lb, ub), box, warm,
                                 (self.H, self.f, self.A, self.bu, self.bl, self.sense, self.start, self.x, self.lam,
                                  self.prob, self.res, self.work, self.st))
        return int(flag), int(iters)


@njit(**_JIT)
def slot_solve(qp, box, warm, buffers):
    r"""One QP min ½xᵀPx + gᵀx s.t. E x = e, l ≤ C x ≤ u and (with ``box``) lb ≤ x ≤ ub, as ``daqp.solve`` does it
    for :class:`hybrid_impedance.qp._backend.DaqpSlot`: the box as simple bounds, then the equalities (sense 5),
    then the rows, the bounds clipped to ±:data:`DAQP_INF`; with ``warm`` from the primal point ``start`` (the
    active set at it, then the point itself: the binding's ``primal_start``), else cold (``daqp_quadprog``).

    qp: (P (n, n), g (n,), E (n_eq, n), e (n_eq,), C (n_in, n), l, u (n_in,), lb, ub (n,), read if ``box``);
    buffers: (H, f, A, bu, bl, sense, start, x, lam, prob, res, work, st) of :class:`SlotBuffers`, which the C solver
    reads and writes, so they outlive the call. Writes x (n,) and λ (m,) in DAQP's order (box, equalities, rows).
    Returns (exit flag, iterations).
    """
    P, g, E, e, C, l, u, lb, ub = qp
    H, f, A, bu, bl, sense, start, x, lam, prob, res, work, st = buffers
    n = P.shape[0]
    n_eq, n_in = E.shape[0], C.shape[0]
    ms = n if box else 0
    m = ms + n_eq + n_in
    for i in range(n):
        f[i] = g[i]
        x[i] = 0.0
        for j in range(n):
            H[i, j] = P[i, j]
    for i in range(n_eq):
        for j in range(n):
            A[i, j] = E[i, j]
        bu[ms + i] = bl[ms + i] = e[i]
        sense[ms + i] = 5
    for i in range(n_in):
        for j in range(n):
            A[n_eq + i, j] = C[i, j]
        bu[ms + n_eq + i], bl[ms + n_eq + i] = u[i], l[i]
        sense[ms + n_eq + i] = 0
    for i in range(ms):
        bu[i], bl[i] = ub[i], lb[i]
        sense[i] = 0
    for i in range(m):
        bu[i] = min(max(bu[i], -DAQP_INF), DAQP_INF)
        bl[i] = min(max(bl[i], -DAQP_INF), DAQP_INF)
        lam[i] = 0.0
    prob[:] = 0
    res[:] = 0
    p32 = prob.view(np.int32)
    p32[0], p32[1], p32[2] = n, m, ms
    prob[2], prob[3], prob[4] = H.ctypes.data, f.ctypes.data, A.ctypes.data
    prob[5], prob[6], prob[7] = bu.ctypes.data, bl.ctypes.data, sense.ctypes.data
    res[0], res[1] = x.ctypes.data, lam.ctypes.data
    r32 = res.view(np.int32)
    if not warm:
        _c_quadprog(res.ctypes.data, prob.ctypes.data, st.ctypes.data)
        return r32[8], r32[9]
    _c_init_active(prob.ctypes.data, start.ctypes.data)
    work[:] = 0
    work[28] = st.ctypes.data  # work->settings: ours, cleared before the workspace is freed
    flag = _c_setup(prob.ctypes.data, work.ctypes.data, 0, 192)  # as the binding's setup with a primal start
    if flag >= 0:
        _c_start(work.ctypes.data, start.ctypes.data)
        _c_solve(res.ctypes.data, work.ctypes.data)
    else:
        r32[8] = flag
    work[28] = 0
    _c_free_ws(work.ctypes.data)
    _c_free_ldp(work.ctypes.data)
    return r32[8], r32[9]
