"""Command line: ``python -m hybrid_impedance list | run NAME | view LOG | demo | fuzz | info ROBOT | study SPEC``."""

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
    r.add_argument("--friction", type=float,
                   help="every contact surface's Coulomb coefficient μ (default: the scenario's)")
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
    v.add_argument("--margin", type=float, help="show the closest pair's line where its distance is below this "
                                                "[m] (default: the log's collision margin, else 0.1)")
    d = sub.add_parser("demo", help="run the demo scenario and write its outputs")
    d.add_argument("--out", type=Path, default=Path("out"))
    f = sub.add_parser("fuzz", help="feed every controller random, singular and faulty states; print a table "
                                    "(exit 0 = no non-finite torque, no foreign exception, |τ| <= τ_max)")
    f.add_argument("--states", type=int, default=1000, help="states per controller and robot (default 1000)")
    f.add_argument("--robots", nargs="+", help="registered robots (default: scenarios.fuzz.ROBOTS)")
    f.add_argument("--controllers", nargs="+", help="controller families (default: all four)")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--json", type=Path, help="write the rows as JSON (strict: a NaN number is null)")
    i = sub.add_parser("info", help="print an arm's chain (joints, types, limits, frames, masses) and its URDF's "
                                    "meshes found or missing (exit 0 = it loads)")
    i.add_argument("robot", help="registered robot name or URDF path")
    i.add_argument("--tip", help="tip frame (default: the registry's, else the URDF's last frame)")
    i.add_argument("--package-dir", action="append", default=[], dest="package_dirs",
                   help="folder holding the packages of package:// mesh URIs (repeatable)")
    s = sub.add_parser("study", help="run a study (SPEC.toml) on Dask, resumable; or 'study report DIR' "
                                     "(exit 0 = no run raised)")
    s.add_argument("spec", help="the study's TOML file, or 'report'")
    s.add_argument("folder", nargs="?", type=Path, help="with 'report': the study's folder")
    s.add_argument("--workers", type=int, help="worker processes of the local cluster (default: one per core; "
                                               "0: in this process)")
    s.add_argument("--scheduler", help="address of an existing Dask scheduler (tcp://host:8786)")
    s.add_argument("--out", type=Path, help="the study's folder (default: out/studies/<name>)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--no-report", action="store_true", help="do not write the report after the runs")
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
        if args.command == "info":
            return _info(args)
        if args.command == "study":
            return _study(args)
        if args.command == "demo":
            out: Path = args.out
            ns = argparse.Namespace(
                name=DEMO_SCENARIO, robot=None, controller=None, duration=None, friction=None,
                json=out / f"{DEMO_SCENARIO}.json",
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
    if getattr(args, "friction", None) is not None:
        scenarios.with_friction(sc, args.friction)
    progress = None if not args.no_progress else False
    if args.live:
        from .viz.meshcat import LiveViewer, closest_margin

        with LiveViewer(sc.robot, contacts=sc.contacts, obstacles=sc.obstacles, q0=sc.q0,
                        collisions=sc.collisions, margin=closest_margin(controller=sc.controller),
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


def _study(args: argparse.Namespace) -> int:
    from .errors import InvalidParameter
    from .study import StudySpec, run_study

    if args.spec == "report":
        if args.folder is None:
            raise InvalidParameter("study report", None, "a study folder: python -m hybrid_impedance study report DIR")
        from .study.report import write_report

        print(f"wrote {write_report(args.folder)}")
        return 0
    if args.folder is not None:
        raise InvalidParameter("study", str(args.folder), "no second argument (the folder is --out DIR)")
    spec = StudySpec.load(args.spec)
    out = args.out or Path("out") / "studies" / spec.name
    res = run_study(spec, out, workers=args.workers, scheduler=args.scheduler, progress=not args.no_progress)
    passed = sum(1 for r in res.rows if r.passed)
    print(f"study {spec.name}: {len(res.rows)} rows in {out} ({res.ran} run now, {res.skipped} already there), "
          f"{passed} passed, {len(res.failed)} raised; table: {out / 'rows.csv'}")
    for row in res.failed[:5]:
        print(f"  raised: {row.params} seed {row.seed}: {row.error}")
    if not args.no_report:
        from .study.report import write_report

        print(f"wrote {write_report(out)}")
    return 0 if not res.failed else 1


_JOINT_KINDS = {"R": "revolute", "P": "prismatic", "RUB": "continuous"}


def _joint_kind(shortname: str) -> str:
    """'revolute', 'prismatic' or 'continuous' (and the axis) from a Pinocchio joint type."""
    kind = shortname.removeprefix("JointModel")
    for prefix, name in (("RevoluteUnboundedUnaligned", "continuous"), ("RevoluteUnaligned", "revolute"),
                         ("PrismaticUnaligned", "prismatic")):
        if kind == prefix:
            return name
    base, axis = kind[:-1], kind[-1:]
    return f"{_JOINT_KINDS.get(base, kind)} {axis.lower()}" if base in _JOINT_KINDS else kind


def _info(args: argparse.Namespace) -> int:
    from .model import check_urdf, load_robot

    target = Path(args.robot).expanduser()
    check = None
    if target.is_file():  # a user's URDF: its check first (a missing mesh is listed even if it does not load)
        check = check_urdf(target, args.package_dirs or [str(target.parent)])
    try:
        robot = load_robot(args.robot, tip=args.tip, package_dirs=args.package_dirs)
    except HybridImpedanceError as err:
        if check is not None:
            _print_check(check)
        print(f"error: {err}", file=sys.stderr)
        return 2
    if check is None and robot.source is not None and robot.source.suffix == ".urdf":
        check = check_urdf(robot.source, robot.package_dirs)
    m = robot.model
    print(f"robot {robot.name}: nq {robot.nq}, nv {robot.nv}, tip {robot.tip!r} (one of {m.nframes} frames), "
          f"planar: {'yes' if robot.planar else 'no'}")
    print(f"  source: {robot.source}" if robot.source else "  source: built in code")
    g = m.gravity.linear
    print(f"  gravity [m/s²]: ({g[0]:g}, {g[1]:g}, {g[2]:g}); total mass {sum(Y.mass for Y in m.inertias):.3f} kg")
    rows = [("#", "joint", "type", "q_min", "q_max", "v_max", "tau_max", "body mass [kg]")]
    for i, name in enumerate(robot.joint_names):
        jid = i + 1
        rows.append((str(i), name, _joint_kind(m.joints[jid].shortname()), f"{robot.joint_min[i]:.4g}",
                     f"{robot.joint_max[i]:.4g}", f"{robot.v_max[i]:.4g}", f"{robot.tau_max[i]:.4g}",
                     f"{m.inertias[jid].mass:.4g}"))
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    for r in rows:
        print("  " + "  ".join(cell.rjust(w) if c >= 3 or c == 0 else cell.ljust(w)
                               for c, (cell, w) in enumerate(zip(r, widths, strict=True))))
    if robot.continuous_joints:
        print(f"  continuous joints (q holds cos θ, sin θ; no position limits): {', '.join(robot.continuous_joints)}")
    if check is not None:
        _print_check(check)
    return 0


def _print_check(check: Any) -> None:
    """The URDF check's summary: the tree, the links' masses, the meshes found and missing."""
    moving = sum(1 for j in check.joints if j.type != "fixed")
    print(f"URDF {check.path}: robot {check.name!r}, {len(check.joints)} joints ({moving} moving), "
          f"{len(check.masses)} links, root {', '.join(check.roots)}")
    heavy = sorted(check.masses.items(), key=lambda kv: -kv[1])
    print("  link masses [kg]: " + ", ".join(f"{k} {v:.4g}" for k, v in heavy if v > 0))
    for problem in check.problems:
        print(f"  problem: {problem}")
    missing = check.missing
    print(f"  meshes: {len(check.meshes) - len(missing)} found, missing: {len(missing)}")
    for mesh in missing:
        print(f"    missing: {mesh.filename} ({mesh.link}, {mesh.use})")
    if missing:
        print(f"  package folders searched: {list(check.searched)} and the URDF's folder and its parents")


def _default_plot(result: Any, path: Path) -> None:
    from .viz.plots import plot_overview, run_title

    plot_overview(result.log, path, title=run_title(result.name, result.robot.name, result.passed))


def _view(args: argparse.Namespace) -> int:
    from .sim import Log
    from .viz.meshcat import export_html, replay

    log = Log.load(args.log)
    if args.html:
        export_html(log, args.html, margin=args.margin)
        print(f"wrote {args.html}")
        return 0
    replay(log, speed=args.speed, keep_open=args.loop, wait_for_browser=True, margin=args.margin,
           announce=lambda url: print(f"Meshcat: {url} (the replay starts when a browser connects)", flush=True))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
