r"""DAQP's C solver called from compiled code (``hybrid_impedance.qp._daqp_c``) against its Python binding: do they
agree, and what does a solve cost? The measurement behind the DAQP slot's compiled call and the route to the bounded
step time (issue "Torques a real arm can take", point 6).

Usage::

    python -m benchmarks.daqp_c_route [--problems 300]

For random strictly convex QPs on n = 7 variables (a box on x and 7 general rows, as a Panda level with its joint and
torque bounds) whose optimum has exactly k constraints active, it prints the largest difference between the compiled
call's solution and ``daqp.solve``'s (cold, and warm-started from a primal point as the slot does), and the thread
time per solve of the compiled call (``SlotBuffers.solve``), of ``daqp.solve`` and of ``DaqpSlot.solve`` with either.

Measured here (session 17, an idle window, 200 problems per k; medians in µs, k = 0 / 3 / 7): the compiled call
from Python 4.6 / 5.6 / 6.5, ``daqp.solve`` 4.8 / 5.8 / 6.7, ``DaqpSlot.solve`` 9.9 / 11.0 / 11.6 with the compiled
call against 22.8 / 24.2 / 24.9 through the binding (the slot's own assembly moved into the kernel); the solutions
are bit-identical.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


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
    from hybrid_impedance.qp import _backend, _daqp_c

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", type=int, default=300)
    args = ap.parse_args(argv)
    if not _daqp_c.AVAILABLE:
        raise SystemExit(f"the compiled DAQP call needs daqp {_daqp_c.LAYOUT_VERSION}")
    tol, none, no_rows = _backend.DAQP_PRIMAL_TOL, np.zeros(0), np.zeros((0, 7))
    buf = _daqp_c.SlotBuffers(7, 0, 7, True, tol, 1000)
    rng = np.random.default_rng(18)
    print("n = 7, a box and 7 rows; µs per solve (thread time, median)")
    print(f"{'active':>6} {'max |dx| cold':>14} {'max |dx| warm':>14} {'compiled':>9} {'daqp.solve':>11} "
          f"{'slot, compiled':>15} {'slot, binding':>14}")
    with single_threaded_blas():
        for k in (0, 3, 7):
            worst_cold = worst_warm = 0.0
            times: list[list[float]] = [[], [], [], []]
            for _ in range(args.problems):
                H, f, A, bu, bl, xs = qp_with_active(rng, k)
                qp = (H, f, no_rows, none, A, bl[7:], bu[7:], bl[:7], bu[:7], True)

                def compiled(x0=None, qp=qp):
                    buf.solve(*qp, x0)
                    return buf.x.copy()

                def binding(x0=None, H=H, f=f, A=A, bu=bu, bl=bl):
                    return daqp.solve(H, f, A, bu, bl, np.zeros(14, np.intc), primal_tol=tol, primal_start=x0)[0]

                worst_cold = max(worst_cold, float(np.abs(compiled() - binding()).max()))
                x0 = xs + 1e-3 * rng.standard_normal(7)
                worst_warm = max(worst_warm, float(np.abs(compiled(x0) - binding(x0)).max()))
                times[0].append(_median_us(compiled, 5))
                times[1].append(_median_us(binding, 5))
                for j, use in ((2, True), (3, False)):
                    _backend.USE_COMPILED_DAQP = use
                    slot = _backend.DaqpSlot(7, 0, 7, True, 1000)
                    times[j].append(_median_us(lambda s=slot, qp=qp: s.solve(*qp[:9]), 5))
                _backend.USE_COMPILED_DAQP = True
            print(f"{k:>6} {worst_cold:>14.3g} {worst_warm:>14.3g} "
                  + " ".join(f"{np.median(t):>{w}.1f}" for t, w in zip(times, (9, 11, 15, 14), strict=True)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
