r"""DAQP's C solver called from compiled (numba) code: does it agree with the Python binding, and what does a solve
cost? The measurement behind the route to the bounded step time (issue "Torques a real arm can take", point 6).

Usage::

    python -m benchmarks.daqp_c_route [--problems 300]

The daqp wheel links its C solver statically into its Cython extension and exports the C API
(``daqp_quadprog``, ``setup_daqp_main``, ``daqp_solve``, ...). Registering those symbols with llvmlite
(``llvmlite.binding.add_symbol``) and declaring them as ``numba.types.ExternalFunction`` lets an ``@njit(cache=True)``
kernel call them with pointers to NumPy buffers. The C structs are laid out by hand: their offsets below were read
from the daqp 0.11.0 wheel's own debug information and hold for that build only, so this script refuses any other
version (a wrong layout would corrupt memory, not raise).

It prints, for random strictly convex QPs on n = 7 variables (a box on x and 7 general rows, as a Panda level with
its joint and torque bounds) whose optimum has exactly k active constraints:

* the largest difference between the compiled call's solution and ``daqp.solve``'s (both cold, and both warm-started
  from a primal point as :class:`hybrid_impedance.qp._backend.DaqpSlot` does);
* the thread time per solve of the compiled call timed from Python, of ``daqp.solve``, and of ``DaqpSlot.solve``.

Measured here (session 17; medians in µs, k = 0 / 3 / 7): compiled call from Python 4.6 / 6.6 / 9.2 (timed inside a
compiled loop 1.6 / 3.6 / 6.1), ``daqp.solve`` 8.7 / 11.0 / 13.5, ``DaqpSlot.solve`` ≈ 54; the compiled and the
binding's solutions are bit-identical. The bounded AHIC step's 0.5–1 ms is therefore the Python stack around the
solver, not the solver.
"""

from __future__ import annotations

import argparse
import ctypes
import time

import numpy as np

#: The daqp version whose struct layouts this script knows.
LAYOUT_VERSION = "0.11.0"
#: DAQPProblem 80 B: n@0 m@4 ms@8 (int32) | H@16 f@24 A@32 bupper@40 blower@48 sense@56 break_points@64 (pointers)
#: | nh@72 problem_type@76 (int32). DAQPResult 64 B: x@0 lam@8 ... exitflag@32 iter@36 (int32).
#: DAQPSettings 136 B (primal_tol the first double, iter_limit the 12th int32). DAQPWorkspace 328 B, settings@224.
PROBLEM_WORDS, RESULT_WORDS, SETTINGS_WORDS, WORK_WORDS = 10, 8, 17, 41
_SYMBOLS = ("daqp_quadprog", "daqp_solve", "setup_daqp_main", "daqp_set_primal_start", "daqp_primal_init_active",
            "free_daqp_workspace", "free_daqp_ldp", "daqp_default_settings")


def _installed_version() -> str:
    from importlib.metadata import version

    return version("daqp")


def bind():
    """Register DAQP's C symbols and return (the compiled cold and warm solves, the settings factory)."""
    import daqp
    import llvmlite.binding as llvm
    from numba import njit, types

    if _installed_version() != LAYOUT_VERSION:
        raise SystemExit(f"daqp {_installed_version()} is installed; this script knows the struct layouts of "
                         f"daqp {LAYOUT_VERSION} only")
    lib = ctypes.CDLL(daqp.__file__)  # the extension already loaded: the same copy
    for name in _SYMBOLS:
        llvm.add_symbol(name, ctypes.cast(getattr(lib, name), ctypes.c_void_p).value)
    ptr, i32 = types.uint64, types.int32
    c_quadprog = types.ExternalFunction("daqp_quadprog", types.void(ptr, ptr, ptr))
    c_solve = types.ExternalFunction("daqp_solve", types.void(ptr, ptr))
    c_setup = types.ExternalFunction("setup_daqp_main", types.int32(ptr, ptr, ptr, i32))
    c_start = types.ExternalFunction("daqp_set_primal_start", types.void(ptr, ptr))
    c_init_active = types.ExternalFunction("daqp_primal_init_active", types.void(ptr, ptr))
    c_free_ws = types.ExternalFunction("free_daqp_workspace", types.void(ptr))
    c_free_ldp = types.ExternalFunction("free_daqp_ldp", types.void(ptr))

    @njit(cache=True, nogil=True)
    def fill_problem(prob, H, f, A, bu, bl, sense):
        p32 = prob.view(np.int32)
        p32[0], p32[1], p32[2] = H.shape[0], bu.shape[0], bu.shape[0] - A.shape[0]
        prob[2], prob[3], prob[4] = H.ctypes.data, f.ctypes.data, A.ctypes.data
        prob[5], prob[6], prob[7] = bu.ctypes.data, bl.ctypes.data, sense.ctypes.data
        prob[8] = 0  # no break points: one QP
        p32[18], p32[19] = 0, 0

    @njit(cache=True, nogil=True)
    def cold(H, f, A, bu, bl, sense, settings, x, lam, prob, res):
        """``daqp_quadprog``: A (m − ms, n) C order; bu, bl, sense (m,), the first ms the box on x. Returns
        (exit flag, iterations)."""
        fill_problem(prob, H, f, A, bu, bl, sense)
        res[0], res[1] = x.ctypes.data, lam.ctypes.data
        c_quadprog(res.ctypes.data, prob.ctypes.data, settings.ctypes.data)
        r32 = res.view(np.int32)
        return r32[8], r32[9]

    @njit(cache=True, nogil=True)
    def warm(H, f, A, bu, bl, sense, settings, x0, x, lam, prob, res, work):
        """What ``daqp.solve(..., primal_start=x0)`` does: the active set at x0, set-up, x0 injected, solve, free
        (``sense`` is overwritten)."""
        fill_problem(prob, H, f, A, bu, bl, sense)
        res[0], res[1] = x.ctypes.data, lam.ctypes.data
        c_init_active(prob.ctypes.data, x0.ctypes.data)
        work[:] = 0
        work[28] = settings.ctypes.data  # work->settings: ours, cleared before the workspace is freed
        flag = c_setup(prob.ctypes.data, work.ctypes.data, 0, 192)
        r32 = res.view(np.int32)
        if flag >= 0:
            c_start(work.ctypes.data, x0.ctypes.data)
            c_solve(res.ctypes.data, work.ctypes.data)
        else:
            r32[8] = flag
        work[28] = 0
        c_free_ws(work.ctypes.data)
        c_free_ldp(work.ctypes.data)
        return r32[8], r32[9]

    def settings(primal_tol: float, iter_limit: int) -> np.ndarray:
        buf = np.zeros(SETTINGS_WORDS, np.int64)
        lib.daqp_default_settings(ctypes.c_void_p(buf.ctypes.data))
        buf.view(np.float64)[0] = primal_tol
        buf.view(np.int32)[11] = iter_limit
        return buf

    return cold, warm, settings


def qp_with_active(rng: np.random.Generator, k: int, n: int = 7, rows: int = 7):
    """A strictly convex QP (H, f, A, bu, bl) whose optimum has exactly k of its n + rows constraints active
    (strict complementarity), and that optimum."""
    B = rng.standard_normal((n, n))
    H = B @ B.T + 0.1 * np.eye(n)
    A = rng.standard_normal((rows, n))
    C = np.vstack([np.eye(n), A])
    xs = rng.uniform(-0.5, 0.5, n)
    val = C @ xs
    bu, bl = val + rng.uniform(0.3, 1.0, n + rows), val - rng.uniform(0.3, 1.0, n + rows)
    g = np.zeros(n)
    for i in rng.choice(n + rows, size=k, replace=False):
        lam = rng.uniform(0.5, 2.0)
        if rng.random() < 0.5:
            bu[i] = val[i]
            g += lam * C[i]
        else:
            bl[i] = val[i]
            g -= lam * C[i]
    return H, -H @ xs - g, A, bu, bl, xs


def _median_us(fn, reps: int) -> float:
    times = np.empty(reps)
    for r in range(reps):
        t0 = time.thread_time_ns()
        fn()
        times[r] = time.thread_time_ns() - t0
    return float(np.median(times)) / 1e3


def main(argv: list[str] | None = None) -> int:
    import daqp

    from hybrid_impedance import single_threaded_blas
    from hybrid_impedance.qp._backend import DAQP_PRIMAL_TOL, DaqpSlot

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", type=int, default=300)
    args = ap.parse_args(argv)
    cold, warm, make_settings = bind()
    st = make_settings(DAQP_PRIMAL_TOL, 1000)
    prob, res, work = np.zeros(PROBLEM_WORDS, np.int64), np.zeros(RESULT_WORDS, np.int64), np.zeros(WORK_WORDS,
                                                                                                       np.int64)
    rng = np.random.default_rng(18)
    print(f"daqp {_installed_version()}: n = 7, a box and 7 rows; µs per solve (thread time, median)")
    print(f"{'active':>6} {'max |dx| cold':>14} {'max |dx| warm':>14} {'compiled':>9} {'daqp.solve':>11} "
          f"{'DaqpSlot.solve':>15}")
    with single_threaded_blas():
        for k in (0, 3, 7):
            worst_cold = worst_warm = 0.0
            t_c, t_b, t_s = [], [], []
            for _ in range(args.problems):
                H, f, A, bu, bl, xs = qp_with_active(rng, k)
                sense = np.zeros(14, np.int32)
                x, lam = np.zeros(7), np.zeros(14)
                cold(H, f, A, bu, bl, sense, st, x, lam, prob, res)
                xb = daqp.solve(H, f, A, bu, bl, np.zeros(14, np.int32), primal_tol=DAQP_PRIMAL_TOL)[0]
                worst_cold = max(worst_cold, float(np.abs(x - xb).max()))
                x0 = xs + 1e-3 * rng.standard_normal(7)
                xw = np.zeros(7)
                warm(H, f, A, bu, bl, np.zeros(14, np.int32), st, x0, xw, lam, prob, res, work)
                xbw = daqp.solve(H, f, A, bu, bl, np.zeros(14, np.int32), primal_tol=DAQP_PRIMAL_TOL,
                                 primal_start=x0)[0]
                worst_warm = max(worst_warm, float(np.abs(xw - xbw).max()))
                t_c.append(_median_us(lambda H=H, f=f, A=A, bu=bu, bl=bl, x=x, lam=lam, s=sense: cold(
                    H, f, A, bu, bl, s, st, x, lam, prob, res), 5))
                t_b.append(_median_us(lambda H=H, f=f, A=A, bu=bu, bl=bl: daqp.solve(
                    H, f, A, bu, bl, np.zeros(14, np.int32), primal_tol=DAQP_PRIMAL_TOL), 5))
                slot = DaqpSlot(7, 0, 7, True, 1000)
                t_s.append(_median_us(lambda H=H, f=f, A=A, bu=bu, bl=bl, s=slot: s.solve(
                    H, f, None, None, A, bl[7:], bu[7:], bl[:7], bu[:7]), 5))
            print(f"{k:>6} {worst_cold:>14.3g} {worst_warm:>14.3g} {np.median(t_c):>9.1f} {np.median(t_b):>11.1f} "
                  f"{np.median(t_s):>15.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
