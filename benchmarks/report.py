r"""Print the benchmark table from pytest-benchmark JSON: medians, ratios to the floor, targets.

Usage::

    python -m benchmarks.report [out/bench.json ...] [--markdown]

With several JSON files (repeated runs) every number is the median over the runs
(of each run's median; ratios are formed within each run, then their median is
taken) and the ``runs`` column gives the spread of the medians. Ratios are a
controller step's median over ``test_floor``'s median for the same robot in the
same run. PASS/FAIL compares with the targets of issue 17 (``RATIO_TARGETS``); nothing here fails the
build (the exit status is 0 unless the input is unreadable).
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

__all__ = ["RATIO_TARGETS", "RTF_TARGET", "Run", "load", "main", "render"]

#: Panda targets (issue "One compiled core"; those of issue 8 were 8, 15, 20, 25 and RTF 20): controller
#: step median / floor median (same run).
RATIO_TARGETS = {
    "test_exhic_step": ("ExHIC", 2.5),
    "test_ahic_step": ("AHIC", 2.5),
    "test_ahic_self_motion_step": ("AHICSelfMotion", 5.0),
    "test_adaptive_step": ("AdaptiveAHIC", 8.0),
}
#: Simulator: simulated time / wall time of the whole wipe run.
RTF_TARGET = 40.0
#: Steps with active bounds (issue "Torques a real arm can take", point 6): median ≤ this × the same
#: controller's no-bound step (both from a fresh start), p99 and max ≤ these [s].
BOUNDED_MEDIAN_RATIO, BOUNDED_P99, BOUNDED_MAX = 3.0, 300e-6, 1e-3
TARGET_ROBOT = "panda"
#: Collision avoidance (issue 20, point 6): the AHIC step with self-collision and this many boxes ≤ this × the
#: AHIC step without a collision model (same run).
COLLISION_TARGET_BOXES, COLLISION_TARGET_RATIO = 4, 2.0

STEP_ROWS = ("test_floor", "test_state", "test_sim_step", "test_exhic_step", "test_ahic_step",
             "test_ahic_self_motion_step", "test_adaptive_step")


@dataclass
class Run:
    """One pytest-benchmark JSON: stats by (function name, parameter tuple)."""

    path: str
    machine: dict
    timer: str
    stats: dict[tuple[str, tuple], dict]
    extra: dict[tuple[str, tuple], dict]


def load(path: str | Path) -> Run:
    """Read one ``--benchmark-json`` file."""
    doc = json.loads(Path(path).read_text(encoding="utf-8"))
    stats, extra = {}, {}
    for b in doc.get("benchmarks", []):
        fn = b["name"].split("[", 1)[0]
        params = tuple(sorted((b.get("params") or {}).items()))
        st = dict(b["stats"])
        positive = [x for x in st.get("data") or () if x > 0]
        if st.get("min", 1.0) <= 0 and positive:
            # a CPU-time clock can return the same reading around a ~10 µs call: a zero round is
            # a clock artefact, not a measurement; the min is then the smallest real round
            st["min"] = min(positive)
        stats[(fn, params)] = st
        extra[(fn, params)] = b.get("extra_info", {})
    machine = dict(doc.get("machine_info", {}))
    timer = str(doc.get("benchmarks", [{}])[0].get("options", {}).get("timer", "?")) if doc.get("benchmarks") else "?"
    return Run(str(path), machine, timer, stats, extra)


def _qp_share(fractions) -> str:
    """The median share of steps that needed ProxQP, as a percentage ("—" when not recorded)."""
    return f"{100 * _med(fractions):.0f} %" if fractions else "—"


def _med(values: Sequence[float]) -> float:
    return float(statistics.median(values)) if values else float("nan")


class _Agg:
    """Per-benchmark numbers aggregated over the runs."""

    def __init__(self, runs: Sequence[Run]):
        self.runs = runs

    def values(self, fn: str, params: tuple, key: str = "median") -> list[float]:
        return [r.stats[(fn, params)][key] for r in self.runs if (fn, params) in r.stats]

    def has(self, fn: str, params: tuple) -> bool:
        return bool(self.values(fn, params))

    def median(self, fn: str, params: tuple) -> float:
        return _med(self.values(fn, params))

    def best(self, fn: str, params: tuple) -> float:
        v = self.values(fn, params, "min")
        return min(v) if v else float("nan")

    def spread(self, fn: str, params: tuple) -> str:
        v = self.values(fn, params)
        if len(v) < 2:
            return ""
        return f"{min(v) * 1e6:.0f}–{max(v) * 1e6:.0f}"

    def ratio(self, fn: str, params: tuple, floor_fn: str, floor_params: tuple, key: str = "median") -> float:
        """Median over the runs of (this benchmark's ``key`` / the floor's ``key``) within each run.

        A run whose floor ``key`` is not positive is left out (a CPU-time clock can return the
        same reading around a ~10 µs call, so a min over rounds may be 0)."""
        rs = [r.stats[(fn, params)][key] / r.stats[(floor_fn, floor_params)][key]
              for r in self.runs if (fn, params) in r.stats and (floor_fn, floor_params) in r.stats
              and r.stats[(floor_fn, floor_params)][key] > 0]
        return _med(rs)

    def extra(self, fn: str, params: tuple, key: str) -> list:
        return [r.extra[(fn, params)][key] for r in self.runs
                if (fn, params) in r.extra and key in r.extra[(fn, params)]]


def _fmt_us(sec: float) -> str:
    if sec != sec:
        return "—"
    us = sec * 1e6
    return f"{us:,.1f}" if us < 100 else f"{us:,.0f}"


def _table(headers: Sequence[str], rows: Sequence[Sequence[str]], markdown: bool) -> list[str]:
    if markdown:
        out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
        out += ["| " + " | ".join(r) + " |" for r in rows]
        return out
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]
    line = "  ".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(headers, widths, strict=True)))
    out = [line, "-" * len(line)]
    for r in rows:
        cells = enumerate(zip(r, widths, strict=True))
        out.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in cells))
    return out


def _machine_lines(runs: Sequence[Run]) -> list[str]:
    m = runs[0].machine
    facts = m.get("hybrid_impedance_bench", {})
    cpu = facts.get("cpu_model") or m.get("cpu", {}).get("brand_raw", "?")
    loads = []
    for r in runs:
        f = r.machine.get("hybrid_impedance_bench", {})
        a, b = f.get("loadavg_at_start"), f.get("loadavg_at_end")
        if a and b:
            loads.append(f"{a[0]:.1f}→{b[0]:.1f}")
    return [
        f"machine: {cpu}, nproc {facts.get('nproc', '?')}; Python {facts.get('python', m.get('python_version', '?'))}, "
        f"numpy {facts.get('numpy', '?')}, scipy {facts.get('scipy', '?')}, pinocchio {facts.get('pinocchio', '?')}, "
        f"proxsuite {facts.get('proxsuite', '?')}",
        f"runs: {len(runs)} ({', '.join(r.path for r in runs)}); timer {runs[0].timer}; "
        f"1-min load average start→end: {', '.join(loads) or '?'}",
    ]


def render(runs: Sequence[Run], *, markdown: bool = False) -> str:
    """The whole report as text (or Markdown tables)."""
    agg = _Agg(runs)
    many = len(runs) > 1
    out = ["hybrid_impedance benchmarks (µs; BLAS single-threaded)", *_machine_lines(runs), ""]
    verdicts: list[tuple[str, bool]] = []

    # -- per step --------------------------------------------------------------------
    robots = ("planar_3r", "panda")
    headers = ["benchmark"]
    for rb in robots:
        headers += [f"{rb} median", f"{rb} min", f"{rb} ×floor", f"{rb} ×floor(min)"]
    headers += ["target (panda)", "verdict"]
    if many:
        headers.append("panda medians over runs")
    rows = []
    for fn in STEP_ROWS:
        row = [fn]
        for rb in robots:
            p = (("robot", rb),)
            both = agg.has(fn, p) and agg.has("test_floor", p)
            row += [_fmt_us(agg.median(fn, p)), _fmt_us(agg.best(fn, p)),
                    f"{agg.ratio(fn, p, 'test_floor', p):.1f}" if both else "—",
                    f"{agg.ratio(fn, p, 'test_floor', p, 'min'):.1f}" if both else "—"]
        if fn in RATIO_TARGETS:
            _, limit = RATIO_TARGETS[fn]
            p = (("robot", TARGET_ROBOT),)
            r = agg.ratio(fn, p, "test_floor", p)
            r_min = agg.ratio(fn, p, "test_floor", p, "min")
            ok = r <= limit
            verdicts.append((f"{RATIO_TARGETS[fn][0]} step ≤ {limit:g}× floor (panda): {r:.1f}× "
                             f"(min/min: {r_min:.1f}×)", ok))
            row += [f"≤ {limit:g}×", "PASS" if ok else "FAIL"]
        else:
            row += ["", ""]
        if many:
            row.append(agg.spread(fn, (("robot", TARGET_ROBOT),)))
        rows.append(row)
    out += ["One control step (median and min over rounds; ×floor = median / test_floor median, ×floor(min) ="
            " min / test_floor min, same robot and run; the verdict uses the medians)"]
    out += _table(headers, rows, markdown)
    qp_notes = []
    for fn in STEP_ROWS:
        for rb in robots:
            fr = agg.extra(fn, (("robot", rb),), "qp_fraction")
            if fr:
                qp_notes.append(f"{fn.removeprefix('test_')}[{rb}] {100 * _med(fr):.0f} %")
    if qp_notes:
        out += ["", "steps that needed ProxQP (over one 512-step state cycle): " + ", ".join(qp_notes)]
    out.append("")

    # -- collision avoidance -------------------------------------------------------------
    boxes = sorted({dict(k[1])["boxes"] for r in runs for k in r.stats if k[0] == "test_ahic_collision_step"})
    base_p = (("robot", TARGET_ROBOT),)
    if boxes and agg.has("test_ahic_step", base_p) and agg.has("test_floor", base_p):
        base = agg.median("test_ahic_step", base_p)
        floor = agg.median("test_floor", base_p)
        rows = [["no collision model", _fmt_us(base), f"{base / floor:.1f}", "1.0", "—", "—", "—"]]
        for nb in boxes:
            p = (("boxes", nb),)
            med = agg.median("test_ahic_collision_step", p)
            share = agg.extra("test_ahic_collision_step", p, "distance_share")
            nrows = agg.extra("test_ahic_collision_step", p, "collision_rows")
            exact = agg.extra("test_ahic_collision_step", p, "exact_share")
            rows.append([f"self-collision + {nb} boxes", _fmt_us(med), f"{med / floor:.1f}", f"{med / base:.2f}",
                         f"{_med(nrows):.0f}" if nrows else "—", f"{100 * _med(exact):.0f} %" if exact else "—",
                         f"{100 * _med(share):.0f} %" if share else "—"])
            if nb == COLLISION_TARGET_BOXES:
                ok = med / base <= COLLISION_TARGET_RATIO
                verdicts.append((f"AHIC with self-collision and {nb} boxes ≤ {COLLISION_TARGET_RATIO:g}× AHIC without "
                                 f"(panda): {med / base:.2f}×", ok))
        out += ["Collision avoidance: AHIC on the panda with its convex hulls (medians; ×AHIC = / the AHIC step "
                "without a collision model; rows: pairs within the watch band; exact: steps whose rows the bounds "
                "could not certify; coal: computeDistances' share of the step)"]
        out += _table(["case", "median", "×floor", "×AHIC", "rows", "exact", "coal"], rows, markdown)
        out.append("")

    # -- real-time factor ----------------------------------------------------------------
    rtf_key = ("test_wipe_rtf", ())
    if agg.has(*rtf_key):
        sim_t = agg.extra(*rtf_key, "simulated_time")
        scen = agg.extra(*rtf_key, "scenario")
        ctrl = agg.extra(*rtf_key, "controller")
        rtfs = agg.extra(*rtf_key, "rtf_median")
        passed = agg.extra(*rtf_key, "criteria_passed")
        share = agg.extra(*rtf_key, "controller_share")
        rtf = _med(rtfs)
        ok = rtf >= RTF_TARGET
        name = scen[0] if scen else "?"
        verdicts.append((f"simulator RTF ≥ {RTF_TARGET:g} ({name}): {rtf:.2f}", ok))
        walls = [w for ws in agg.extra(*rtf_key, "wall_times") for w in ws]
        wall_med = _med(walls) if walls else agg.median(*rtf_key)
        wall_min = min(walls) if walls else agg.best(*rtf_key)
        rows = [[name, ctrl[0] if ctrl else "?", f"{sim_t[0]:g}" if sim_t else "?",
                 f"{wall_med:.2f}", f"{wall_min:.2f}", f"{rtf:.2f}", f"≥ {RTF_TARGET:g}",
                 "PASS" if ok else "FAIL", f"{100 * _med(share):.0f} %" if share else "—",
                 "yes" if passed and all(passed) else "no"]]
        cpu = agg.extra(*rtf_key, "rtf_cpu_median")
        out += ["Whole run: real-time factor = simulated time / wall time (1 kHz physics, 500 Hz control); "
                + (f"simulated / CPU time: {_med(cpu):.2f}" if cpu else "")]
        out += _table(["scenario", "controller", "simulated s", "wall median s", "wall min s", "RTF",
                       "target", "verdict", "controller share of wall", "criteria passed"], rows, markdown)
        if name != "panda_wipe":
            out.append("(panda_wipe is not registered: exhic_line was run instead)")
        out.append("")

    # -- steps with active bounds -------------------------------------------------------------
    ctrls = [dict(k[1])["controller"] for r in runs for k in r.stats if k[0] == "test_bounded_step"]
    if ctrls:
        rows = []
        for c in dict.fromkeys(ctrls):
            p = (("controller", c),)
            med = _med([float(x) for x in agg.extra("test_bounded_step", p, "median")])
            p99 = _med([float(x) for x in agg.extra("test_bounded_step", p, "p99")])
            mx = max(float(x) for x in agg.extra("test_bounded_step", p, "max"))
            base = agg.extra("test_unbounded_reset_step", p, "median")
            ref = _med([float(x) for x in base]) if base else float("nan")
            ratio = med / ref if base else float("nan")
            ok = ratio <= BOUNDED_MEDIAN_RATIO and p99 <= BOUNDED_P99 and mx <= BOUNDED_MAX
            verdicts.append((f"{c} with bounds active: median {ratio:.1f}× its no-bound step (≤ "
                             f"{BOUNDED_MEDIAN_RATIO:g}×), p99 {_fmt_us(p99)} µs (≤ {_fmt_us(BOUNDED_P99)}), max "
                             f"{_fmt_us(mx)} µs (≤ {_fmt_us(BOUNDED_MAX)})", ok))
            rows.append([c, _fmt_us(ref), _fmt_us(med), f"{ratio:.1f}", _fmt_us(p99), _fmt_us(mx),
                         "PASS" if ok else "FAIL"])
        out += ["Steps with active bounds (panda, fresh start each call; one bound, several, torque saturation, "
                "infeasible level; per-call times)"]
        out += _table(["controller", "no-bound median", "median", "×no-bound", "p99", "max", "verdict"], rows,
                      markdown)
        out.append("")

    # -- scaling with joints ---------------------------------------------------------------
    ns = sorted({dict(k[1])["n"] for r in runs for k in r.stats if k[0] == "test_exhic_joints"})
    if ns:
        rows = []
        for n in ns:
            p = (("n", n),)
            rows.append([str(n), _fmt_us(agg.median("test_floor_joints", p)),
                         _fmt_us(agg.median("test_exhic_joints", p)), _fmt_us(agg.best("test_exhic_joints", p)),
                         f"{agg.ratio('test_exhic_joints', p, 'test_floor_joints', p):.0f}",
                         _fmt_us(agg.median("test_ahic_joints", p)), _fmt_us(agg.best("test_ahic_joints", p)),
                         f"{agg.ratio('test_ahic_joints', p, 'test_floor_joints', p):.0f}",
                         _qp_share(agg.extra("test_ahic_joints", p, "qp_fraction"))])
        out += ["Scaling with joints (planar nR arm, 0.1 m / 1 kg links; AHIC: 2 levels + limits)"]
        out += _table(["n", "floor median", "ExHIC median", "ExHIC min", "ExHIC ×floor", "AHIC median", "AHIC min",
                       "AHIC ×floor", "AHIC steps using ProxQP"], rows, markdown)
        out.append("")

    # -- scaling with levels ----------------------------------------------------------------
    ls = sorted({dict(k[1])["levels"] for r in runs for k in r.stats if k[0] == "test_ahic_levels"})
    if ls:
        rows = []
        prev = None
        for lv in ls:
            p = (("levels", lv),)
            med, best = agg.median("test_ahic_levels", p), agg.best("test_ahic_levels", p)
            if prev is None:
                per_med = per_min = ""
            else:
                per_med = _fmt_us((med - prev[1]) / (lv - prev[0]))
                per_min = _fmt_us((best - prev[2]) / (lv - prev[0]))
            rows.append([str(lv), _fmt_us(med), _fmt_us(best), per_med, per_min,
                         _qp_share(agg.extra("test_ahic_levels", p, "qp_fraction"))])
            prev = (lv, med, best)
        out += ["Scaling with priority levels (AHIC on a planar 15R arm, limits on; medians)"]
        out += _table(["levels", "median", "min", "added per level (median)", "added per level (min)",
                       "steps using ProxQP"], rows, markdown)
        out.append("")

    out += ["Targets:"]
    out += [f"  [{'PASS' if ok else 'FAIL'}] {text}" for text, ok in verdicts]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="print the benchmark table from pytest-benchmark JSON")
    ap.add_argument("json", nargs="*", default=["out/bench.json"])
    ap.add_argument("--markdown", action="store_true", help="Markdown tables (for benchmarks/README.md)")
    args = ap.parse_args(argv)
    runs = [load(p) for p in args.json]
    print(render(runs, markdown=args.markdown))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
