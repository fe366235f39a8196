"""Command line: ``python -m hybrid_impedance list | run NAME | view LOG | demo | fuzz``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ._atomic import write_json
from ._version import __version__
from .errors import HybridImpedanceError

__all__ = ["DEMO_SCENARIO", "main"]

#: The scenario ``make demo`` runs.
DEMO_SCENARIO = "panda_wipe"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hybrid_impedance",
                                description="Hybrid motion/force impedance control: scenarios and views.")
    p.add_argument("--version", action="version", version=f"hybrid_impedance {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the scenarios")
    r = sub.add_parser("run", help="run a scenario and check its pass criteria (exit 0 = passed)")
    r.add_argument("name")
    r.add_argument("--robot", help="robot name or URDF path (default: the scenario's)")
    r.add_argument("--controller", help="controller name (default: the scenario's)")
    r.add_argument("--duration", type=float, help="override the simulated time [s]")
    r.add_argument("--json", type=Path,
                   help="write the criteria summary as JSON (strict: a NaN or inf number is null)")
    r.add_argument("--plot", type=Path, help="write the scenario's figure (PNG)")
    r.add_argument("--html", type=Path, help="write a self-contained Meshcat recording (HTML)")
    r.add_argument("--log", type=Path, help="write the log (.npz)")
    r.add_argument("--live", action="store_true", help="show the run live in Meshcat (127.0.0.1)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    v = sub.add_parser("view", help="replay a saved log live in Meshcat")
    v.add_argument("log", type=Path)
    v.add_argument("--speed", type=float, default=1.0, help="replay speed factor")
    v.add_argument("--html", type=Path, help="write the recording as HTML instead of serving it")
    v.add_argument("--loop", action="store_true", help="keep the server running after the replay")
    d = sub.add_parser("demo", help="run the demo scenario and write its outputs")
    d.add_argument("--out", type=Path, default=Path("out"))
    f = sub.add_parser("fuzz", help="feed every controller random, singular and faulty states; print a table "
                                    "(exit 0 = no non-finite torque, no foreign exception, |τ| <= τ_max)")
    f.add_argument("--states", type=int, default=1000, help="states per controller and robot (default 1000)")
    f.add_argument("--robots", nargs="+", help="registered robots (default: scenarios.fuzz.ROBOTS)")
    f.add_argument("--controllers", nargs="+", help="controller families (default: all four)")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--json", type=Path, help="write the rows as JSON (strict: a NaN number is null)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "list":
            return _list()
        if args.command == "run":
            return _run(args)
        if args.command == "view":
            return _view(args)
        if args.command == "fuzz":
            return _fuzz(args)
        if args.command == "demo":
            out: Path = args.out
            ns = argparse.Namespace(
                name=DEMO_SCENARIO, robot=None, controller=None, duration=None, json=out / f"{DEMO_SCENARIO}.json",
                plot=out / f"{DEMO_SCENARIO}.png", html=out / f"{DEMO_SCENARIO}.html",
                log=out / f"{DEMO_SCENARIO}.npz", live=False, no_progress=False,
            )
            return _run(ns)
    except HybridImpedanceError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 2  # pragma: no cover - argparse enforces a command


def _list() -> int:
    from . import scenarios

    rows = scenarios.describe()
    width = max(len(n) for n, _, _ in rows)
    for name, family, desc in rows:
        print(f"{name:<{width}}  [{family}]  {desc}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from . import scenarios

    overrides: dict[str, Any] = {}
    if args.duration is not None:
        overrides["duration"] = args.duration
    sc = scenarios.build(args.name, robot=args.robot, controller=args.controller, **overrides)
    progress = None if not args.no_progress else False
    if args.live:
        from .viz.meshcat import LiveViewer

        with LiveViewer(sc.robot, contacts=sc.contacts, obstacles=sc.obstacles, q0=sc.q0,
                        announce=lambda url: print(f"Meshcat live view: {url}", flush=True)) as live:
            result = scenarios.run(sc, progress=progress, log_path=args.log,
                                   callback=live.callback(sc.control_rate))
    else:
        result = scenarios.run(sc, progress=progress, log_path=args.log)
    log = result.log
    print(result.summary())
    if args.json:
        write_json(args.json, result.to_json())
        print(f"wrote {args.json}")
    if args.plot:
        (sc.plot or _default_plot)(result, args.plot)
        print(f"wrote {args.plot}")
    if args.html:
        from .viz.meshcat import export_html

        size = export_html(log, args.html, robot=sc.robot).stat().st_size
        print(f"wrote {args.html} ({size / 1e6:.1f} MB)")
    if args.log:
        print(f"wrote {args.log}")
    return 0 if result.passed else 1


def _fuzz(args: argparse.Namespace) -> int:
    from .scenarios import fuzz

    rows = []
    for robot in args.robots or fuzz.ROBOTS:
        for family in args.controllers or fuzz.FAMILIES:
            rows.append(fuzz.fuzz(robot, family, args.states, seed=args.seed,
                                  progress=lambda i, r=robot, c=family: print(f"  {c} on {r}: {i}/{args.states}",
                                                                              end="\r", file=sys.stderr,
                                                                              flush=True)))
    print(fuzz.table(rows))
    if args.json:
        write_json(args.json, [r.as_dict() for r in rows])
        print(f"wrote {args.json}")
    ok = all(r.non_finite == 0 and r.foreign == 0 and r.tau_ratio_max <= 1.0 for r in rows)
    return 0 if ok else 1


def _default_plot(result: Any, path: Path) -> None:
    from .viz.plots import plot_overview, run_title

    plot_overview(result.log, path, title=run_title(result.name, result.robot.name, result.passed))


def _view(args: argparse.Namespace) -> int:
    from .sim import Log
    from .viz.meshcat import export_html, replay

    log = Log.load(args.log)
    if args.html:
        export_html(log, args.html)
        print(f"wrote {args.html}")
        return 0
    replay(log, speed=args.speed, keep_open=args.loop, wait_for_browser=True,
           announce=lambda url: print(f"Meshcat: {url} (the replay starts when a browser connects)", flush=True))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
