"""Running a study: each run is ``hi.scenarios.run`` with its parameters, on Dask (``dask.distributed``).

:func:`run_study` sends the runs a folder does not hold yet to a Dask cluster — an embedded ``LocalCluster``
with one single-threaded worker process per core by default, or the scheduler at ``scheduler`` — and writes
each row as it finishes (:func:`~hybrid_impedance.study.rows.write_row`). Batching, back-pressure and the
retry of a run whose worker was lost are Dask's (``retries``); a run that raises is a failed row with its
message (:func:`run_task` never raises), and the study goes on. ``workers=0`` runs the same function in this
process, one run after the other (the reference the tests compare Dask's rows with).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from .._atomic import write_json
from ..errors import HybridImpedanceError, InvalidParameter
from .rows import Row, load_rows, row_key, write_row, write_table
from .spec import Run, StudySpec

__all__ = ["KNOBS", "StudyResult", "apply_parameters", "run_study", "run_task"]

#: The study's own parameters, applied to the built scenario (a builder keyword of the same name wins):
#: name → what it sets.
KNOBS: dict[str, str] = {
    "control_rate": "the controller's rate [Hz] (Scenario.control_rate)",
    "dt": "the simulator's step [s] (Scenario.dt)",
    "noise": "the force sensor's noise σ [N] (a ForceSensor with that noise_std)",
    "stiffness": "every contact surface's K_s [N/m]",
    "surface_damping": "every contact surface's D_s [N·s/m]",
    "friction": "every contact surface's Coulomb μ",
}


def _builder_keywords(scenario: str) -> set[str]:
    from ..scenarios import keywords

    return set(keywords(scenario))


def apply_parameters(scenario: str, params: Mapping[str, Any], seed: int, *, robot: str | None = None,
                     controller: str | None = None) -> Any:
    """Build ``scenario`` with ``params`` (see :mod:`hybrid_impedance.study.spec`) and ``seed``: the builder's
    keywords as overrides, ``gains.NAME`` into its ``gains``, ``robot``/``controller``, then :data:`KNOBS` on the
    scenario built; ``seed`` is the force sensor's seed (and the builder's ``seed`` if it has one).

    Raises:
        InvalidParameter: a parameter that is none of these (the message lists those that exist).
    """
    from .. import scenarios
    from ..sim import ForceSensor

    words = _builder_keywords(scenario)
    overrides: dict[str, Any] = {}
    gains: dict[str, Any] = {}
    knobs: dict[str, Any] = {}
    for name, value in params.items():
        if name == "robot":
            robot = value
        elif name == "controller":
            controller = value
        elif name.startswith("gains."):
            gains[name[len("gains."):]] = value
        elif name in words:
            overrides[name] = value
        elif name in KNOBS:
            knobs[name] = value
        else:
            raise InvalidParameter(f"parameter {name!r} of scenario {scenario!r}", value,
                                   f"one of its keywords {sorted(words)}, robot, controller, gains.NAME or a study "
                                   f"knob {sorted(KNOBS)}")
    if gains:
        if "gains" not in words:
            raise InvalidParameter(f"gains of scenario {scenario!r}", sorted(gains),
                                   "a scenario whose builder takes gains (its keywords: " f"{sorted(words)})")
        overrides["gains"] = gains
    if "seed" in words:
        overrides["seed"] = seed
    sc = scenarios.build(scenario, robot=robot, controller=controller, **overrides)
    if "control_rate" in knobs:
        sc.control_rate = float(knobs["control_rate"])
    if "dt" in knobs:  # the study's step wins over the one that resolves friction (scenarios.resolve_friction)
        sc.dt = float(knobs["dt"])
        sc.params = {**sc.params, "dt": sc.dt}
    surface = {k: float(knobs[n]) for n, k in (("stiffness", "stiffness"), ("surface_damping", "damping"))
               if n in knobs}
    if surface:
        sc.contacts = [replace(s, **surface) for s in sc.contacts]
    if "friction" in knobs:
        scenarios.with_friction(sc, knobs["friction"])
    s = sc.sensor
    if "noise" in knobs or s is not None:
        noise = float(knobs["noise"]) if "noise" in knobs else s.noise_std
        sc.sensor = ForceSensor(noise_std=noise, seed=int(seed)) if s is None else ForceSensor(
            noise_std=noise, bias=s.bias, cutoff_hz=s.cutoff_hz, dropout=s.dropout, seed=int(seed))
    return sc


def run_task(task: Mapping[str, Any]) -> Row:
    """One run of a study (what a worker executes): ``task`` = {"scenario", "robot", "controller", "fixed",
    "params", "seed", "comparisons", "metrics"}. Never raises: an exception is the row's ``error``."""
    from .. import scenarios

    params, seed = dict(task["params"]), int(task["seed"])
    t0 = time.perf_counter()
    try:
        sc = apply_parameters(task["scenario"], {**task["fixed"], **params}, seed, robot=task["robot"],
                              controller=task["controller"])
        res = scenarios.run(sc, progress=False, comparisons=bool(task["comparisons"]))
        keep = task["metrics"] or [c.name for c in res.criteria]
        values = {c.name: float(c.value) for c in res.criteria}
        criteria = {k: values.get(k, math.nan) for k in keep}
        return Row(key=row_key(params, seed), params=params, seed=seed, criteria=criteria, passed=res.passed,
                   wall_time=time.perf_counter() - t0)
    except Exception as err:  # a failed run is a row, not the end of the study
        kind = type(err).__name__ if isinstance(err, HybridImpedanceError) else f"{type(err).__module__}." \
            f"{type(err).__name__}"
        return Row(key=row_key(params, seed), params=params, seed=seed,
                   criteria={k: math.nan for k in task["metrics"]}, passed=None,
                   wall_time=time.perf_counter() - t0, error=f"{kind}: {err}")


@dataclass(frozen=True)
class StudyResult:
    """What :func:`run_study` did: the folder, every row it holds now, how many runs it ran this time."""

    folder: Path
    rows: list[Row]
    ran: int
    skipped: int

    @property
    def failed(self) -> list[Row]:
        """The rows whose run raised."""
        return [r for r in self.rows if r.failed]


def _task(spec: StudySpec, run: Run) -> dict[str, Any]:
    return {"scenario": spec.scenario, "robot": spec.robot, "controller": spec.controller, "fixed": spec.fixed,
            "params": run.params, "seed": run.seed, "comparisons": spec.comparisons, "metrics": list(spec.metrics)}


def _prepare(spec: StudySpec, folder: Path) -> None:
    """Record the study in ``folder/study.json``; refuse a folder that holds another study's rows."""
    record = folder / "study.json"
    if record.is_file():
        import json

        old = json.loads(record.read_text()).get("fingerprint")
        if old != spec.fingerprint():
            raise InvalidParameter("study folder", str(folder),
                                   f"a folder of this study (it holds the rows of study fingerprint {old}, this "
                                   f"one is {spec.fingerprint()}: what the runs share changed); use another --out")
    folder.mkdir(parents=True, exist_ok=True)
    write_json(record, spec.to_dict())


def run_study(spec: StudySpec, folder: str | os.PathLike[str], *, workers: int | None = None,
              scheduler: str | None = None, progress: bool = True, retries: int = 2,
              on_row: Callable[[Row], None] | None = None) -> StudyResult:
    """Run every run of ``spec`` that ``folder`` does not hold yet, write each row as it finishes, and gather
    them into ``folder/rows.csv``.

    Args:
        workers: worker processes of the embedded ``LocalCluster`` (default: one per core); ``0``: in this
            process, one after the other (no Dask).
        scheduler: address of an existing Dask scheduler (``tcp://host:8786``): the runs go there instead.
        progress: a progress bar (runs done, failed, remaining).
        retries: how often Dask reruns a run whose worker was lost.
        on_row: called with each row as it is written.

    Raises:
        InvalidParameter: the folder holds another study's rows, or a parameter the scenario does not take
            (checked on the first run here, before anything is sent).
    """
    out = Path(folder)
    _prepare(spec, out)
    done = {r.key for r in load_rows(out)}
    runs = spec.runs()
    todo = [r for r in runs if r.key not in done]
    if todo:  # a parameter that cannot apply is the user's error, not a failed row: check one before sending
        apply_parameters(spec.scenario, {**spec.fixed, **todo[0].params}, todo[0].seed, robot=spec.robot,
                         controller=spec.controller)
    bar = _progress(spec.name, len(runs), len(runs) - len(todo), progress)
    failed = 0

    def finish(row: Row) -> None:
        nonlocal failed
        write_row(out, row)
        failed += row.failed
        if on_row is not None:
            on_row(row)
        if bar is not None:
            bar.set_postfix_str(f"failed {failed}", refresh=False)
            bar.update(1)

    try:
        if not todo:
            pass
        elif workers == 0 and scheduler is None:
            for run in todo:
                finish(run_task(_task(spec, run)))
        else:
            _run_on_dask(spec, todo, workers, scheduler, retries, finish)
    finally:
        if bar is not None:
            bar.close()
    rows = load_rows(out)
    write_table(out, rows)
    return StudyResult(folder=out, rows=rows, ran=len(todo), skipped=len(runs) - len(todo))


def _run_on_dask(spec: StudySpec, todo: list[Run], workers: int | None, scheduler: str | None, retries: int,
                 finish: Callable[[Row], None]) -> None:
    import logging

    from distributed import Client, LocalCluster, as_completed

    if scheduler is not None:
        client, cluster = Client(scheduler), None
    else:
        n = workers if workers is not None else (os.cpu_count() or 1)
        if n < 1:
            raise InvalidParameter("workers", n, ">= 1 (0: in this process)")
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=":0", silence_logs=logging.ERROR)
        client = Client(cluster)
    try:
        futures = client.map(run_task, [_task(spec, r) for r in todo], key=[f"run-{r.key}" for r in todo],
                             pure=False, retries=retries)
        for fut in as_completed(futures):
            finish(fut.result())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _progress(name: str, total: int, done: int, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=done, desc=f"study {name}", unit="run", postfix="failed 0")
