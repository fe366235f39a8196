"""Draw the scenario gallery: run every registered scenario once, save its figure and criteria.

``make gallery`` (or ``python docs/gallery.py [NAME ...] [--missing]``) writes, for each scenario,
``docs/_static/gallery/<name>.png`` (the scenario's own figure, at a small resolution) and
``docs/_static/gallery/<name>.json`` (robot, verdict and pass criteria of the run). The documentation
build (``docs/conf.py``) turns them into the gallery page and warns about a scenario without them, so a
new scenario must be drawn here before ``make docs`` passes.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

import matplotlib
import matplotlib.figure

GALLERY = Path(__file__).resolve().parent / "_static" / "gallery"
#: Resolution of the gallery figures (the library's own figures use 110 dpi).
DPI = 80


def _small_figures() -> None:
    """Every figure saved from here on is written at :data:`DPI`, whatever dpi its caller asks for."""
    savefig = matplotlib.figure.Figure.savefig

    def small(self, *args, **kwargs):
        kwargs["dpi"] = DPI
        return savefig(self, *args, **kwargs)

    matplotlib.figure.Figure.savefig = small


def strict(obj):
    """``obj`` with every non-finite float replaced by ``None`` (strict JSON: an unbounded limit is null)."""
    if isinstance(obj, dict):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def record(result, description: str, family: str) -> dict:
    """The JSON record of one run: what the gallery page shows next to the figure."""
    return strict({
        "scenario": result.name,
        "family": family,
        "description": description,
        "robot": result.robot.name,
        "duration": result.scenario.duration,
        "passed": result.passed,
        "criteria": {c.name: {"value": float(c.value), "limit": float(c.limit), "op": c.op, "unit": c.unit,
                              "passed": bool(c.passed), "description": c.description} for c in result.criteria},
    })


def draw(name: str, family: str, description: str, out: Path) -> dict:
    from hybrid_impedance import scenarios
    from hybrid_impedance.viz.plots import plot_overview, run_title

    sc = scenarios.build(name)
    result = scenarios.run(sc, progress=False)
    png = out / f"{name}.png"
    if sc.plot is not None:
        sc.plot(result, png)
    else:  # the command line's default figure
        plot_overview(result.log, png, title=run_title(result.name, result.robot.name, result.passed))
    rec = record(result, description, family)
    (out / f"{name}.json").write_text(json.dumps(rec, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    return rec


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("names", nargs="*", help="scenarios to draw (default: all registered)")
    p.add_argument("--missing", action="store_true", help="only the scenarios without a figure or record")
    p.add_argument("--out", type=Path, default=GALLERY)
    args = p.parse_args(argv)
    _small_figures()
    from hybrid_impedance import scenarios

    rows = {n: (fam, desc) for n, fam, desc in scenarios.describe()}
    unknown = [n for n in args.names if n not in rows]
    if unknown:
        p.error(f"unknown scenario(s) {unknown}; registered: {list(rows)}")
    todo = args.names or list(rows)
    if args.missing:
        todo = [n for n in todo if not ((args.out / f"{n}.png").exists() and (args.out / f"{n}.json").exists())]
    args.out.mkdir(parents=True, exist_ok=True)
    failed = 0
    for name in todo:
        t0 = time.perf_counter()
        rec = draw(name, *rows[name], args.out)
        failed += not rec["passed"]
        size = (args.out / f"{name}.png").stat().st_size
        print(f"{name:<22} {'passed' if rec['passed'] else 'FAILED'}  {time.perf_counter() - t0:6.1f} s  "
              f"{size / 1e3:6.1f} kB", flush=True)
    total = sum(f.stat().st_size for f in args.out.glob("*.png"))
    print(f"{len(todo)} drawn, {failed} failed their criteria; gallery {total / 1e6:.2f} MB in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
