"""A study's specification: the scenario, the parameter space, the seeds, the metrics (a TOML file).

.. code-block:: toml

    name = "exhic_stability"
    scenario = "exhic_line"          # a registered scenario
    robot = "planar_3r"              # optional: the scenario's default
    controller = "exhic"             # optional: the scenario's default
    seeds = 1                        # n (seeds 0 … n−1) or a list of seeds
    sampler = "grid"                 # "grid" (every combination), "random" or "lhs" (Latin hypercube)
    samples = 0                      # points drawn by "random" and "lhs"
    sample_seed = 0                  # seed of those draws
    comparisons = false              # also run the scenario's comparison runs (criteria that need them)
    metrics = ["force_error_rms"]    # criteria kept in the rows (default: every criterion)

    [fixed]                          # the same for every run
    duration = 1.5

    [parameters]                     # each: values = [...], or low/high (num points on a grid, log = true)
    "gains.K_F" = {values = [0.2, 0.8, 2.0]}
    stiffness = {low = 1e4, high = 1e6, num = 5, log = true}
    control_rate = {values = [250, 500, 1000]}

    [report]                         # optional: what python -m hybrid_impedance study report draws first
    x = "stiffness"
    y = "gains.K_F"
    facet = "control_rate"
    criterion = "force_error_rms"
    log = true                       # log colour scale (default: when the values span > 2 decades)
    overlay = "exhic_force_loop"     # a bound of study.bounds.OVERLAYS drawn at its contour 1

A parameter is a keyword of the scenario's builder (``hi.scenarios.build``), ``robot`` or ``controller``, a
controller gain ``gains.NAME`` (the builder's ``gains`` dictionary), or one of the study's own knobs
(:data:`~hybrid_impedance.study.runner.KNOBS`: the control rate, the sensor noise, the surfaces' stiffness and
friction, ...). The rows are keyed by the parameters and the seed; what the study holds fixed is its
fingerprint (:meth:`StudySpec.fingerprint`), and a folder holds the rows of one fingerprint only.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InvalidParameter
from .rows import row_key

__all__ = ["SAMPLERS", "Parameter", "Run", "StudySpec"]

#: The samplers of a study's parameter space.
SAMPLERS = ("grid", "random", "lhs")


@dataclass(frozen=True)
class Parameter:
    """One axis of the parameter space: a list of ``values``, or a range [low, high] (``num`` grid points,
    spaced logarithmically with ``log``)."""

    name: str
    values: tuple[Any, ...] = ()
    low: float | None = None
    high: float | None = None
    num: int = 0
    log: bool = False

    @classmethod
    def parse(cls, name: str, raw: Any) -> Parameter:
        """From a spec's entry: a list (the values), a scalar (one value) or a table (values, or low/high/num/log)."""
        if isinstance(raw, list):
            raw = {"values": raw}
        elif not isinstance(raw, dict):
            raw = {"values": [raw]}
        unknown = set(raw) - {"values", "low", "high", "num", "log"}
        if unknown:
            raise InvalidParameter(f"parameters.{name}", sorted(unknown), "keys among values, low, high, num, log")
        if "values" in raw:
            values = tuple(raw["values"])
            if not values:
                raise InvalidParameter(f"parameters.{name}.values", [], "at least one value")
            return cls(name, values=values)
        if "low" not in raw or "high" not in raw:
            raise InvalidParameter(f"parameters.{name}", raw, "values = [...] or low and high")
        low, high = float(raw["low"]), float(raw["high"])
        log = bool(raw.get("log", False))
        if not (math.isfinite(low) and math.isfinite(high) and low <= high) or (log and low <= 0):
            raise InvalidParameter(f"parameters.{name}", (low, high), "finite low <= high (> 0 with log)")
        num = int(raw.get("num", 0))
        if num < 0:
            raise InvalidParameter(f"parameters.{name}.num", num, ">= 0")
        return cls(name, low=low, high=high, num=num, log=log)

    def grid(self) -> tuple[Any, ...]:
        """The values a grid takes: ``values``, or ``num`` points from low to high."""
        if self.values:
            return self.values
        if self.num < 1:
            raise InvalidParameter(f"parameters.{self.name}.num", self.num, ">= 1 for the grid sampler")
        assert self.low is not None and self.high is not None
        pts = np.geomspace(self.low, self.high, self.num) if self.log else np.linspace(self.low, self.high, self.num)
        return tuple(float(p) for p in pts)

    def at(self, u: float) -> Any:
        """The value at u ∈ [0, 1): one of ``values`` (uniform), or the (log-)uniform point of the range."""
        if self.values:
            return self.values[min(int(u * len(self.values)), len(self.values) - 1)]
        assert self.low is not None and self.high is not None
        if self.log:
            return float(math.exp(math.log(self.low) + u * (math.log(self.high) - math.log(self.low))))
        return float(self.low + u * (self.high - self.low))


@dataclass(frozen=True)
class Run:
    """One run of a study: its parameters, seed and key."""

    params: dict[str, Any]
    seed: int
    key: str


@dataclass(frozen=True)
class StudySpec:
    """A study (see the module docstring for the TOML form).

    Attributes:
        name: the study's name; scenario: a registered scenario; robot, controller: ``None`` for its defaults.
        parameters: the axes; sampler: :data:`SAMPLERS`; samples, sample_seed: the draws of "random"/"lhs".
        seeds: the seeds each point runs with; fixed: parameters the same in every run; comparisons: run the
        scenario's comparison runs; metrics: the criteria kept (``()``: all); report: options of the report.
    """

    name: str
    scenario: str
    parameters: tuple[Parameter, ...] = ()
    sampler: str = "grid"
    samples: int = 0
    sample_seed: int = 0
    seeds: tuple[int, ...] = (0,)
    fixed: dict[str, Any] = field(default_factory=dict)
    robot: str | None = None
    controller: str | None = None
    comparisons: bool = False
    metrics: tuple[str, ...] = ()
    report: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.sampler not in SAMPLERS:
            raise InvalidParameter("sampler", self.sampler, f"one of {list(SAMPLERS)}")
        if self.sampler != "grid" and self.samples < 1:
            raise InvalidParameter("samples", self.samples, f">= 1 for the {self.sampler!r} sampler")
        names = [p.name for p in self.parameters]
        dup = {n for n in names if names.count(n) > 1} | (set(names) & set(self.fixed))
        if dup:
            raise InvalidParameter("parameters", sorted(dup), "each name once (and not also in [fixed])")
        if not self.seeds:
            raise InvalidParameter("seeds", list(self.seeds), "at least one seed")

    # -- reading -------------------------------------------------------------

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, name: str | None = None) -> StudySpec:
        """From the parsed TOML (a dict); ``name`` defaults to the file's stem."""
        known = {"name", "scenario", "robot", "controller", "seeds", "sampler", "samples", "sample_seed",
                 "comparisons", "metrics", "fixed", "parameters", "report"}
        data = {k: v for k, v in data.items() if k != "fingerprint"}  # what to_dict adds (study.json)
        unknown = set(data) - known
        if unknown:
            raise InvalidParameter("study spec", sorted(unknown), f"keys among {sorted(known)}")
        if "scenario" not in data:
            raise InvalidParameter("study spec", sorted(data), "a 'scenario' key (a registered scenario's name)")
        seeds = data.get("seeds", 1)
        seeds_t = tuple(range(int(seeds))) if isinstance(seeds, int) else tuple(int(s) for s in seeds)
        params = tuple(Parameter.parse(k, v) for k, v in dict(data.get("parameters", {})).items())
        return cls(name=str(data.get("name") or name or data["scenario"]), scenario=str(data["scenario"]),
                   parameters=params, sampler=str(data.get("sampler", "grid")), samples=int(data.get("samples", 0)),
                   sample_seed=int(data.get("sample_seed", 0)), seeds=seeds_t, fixed=dict(data.get("fixed", {})),
                   robot=data.get("robot"), controller=data.get("controller"),
                   comparisons=bool(data.get("comparisons", False)), metrics=tuple(data.get("metrics", ())),
                   report=dict(data.get("report", {})))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> StudySpec:
        """Read a TOML spec.

        Raises:
            InvalidParameter: the file is missing, is not TOML, or holds an invalid spec (the message says what).
        """
        p = Path(path)
        if not p.is_file():
            raise InvalidParameter("study spec", str(p), "an existing TOML file")
        if sys.version_info >= (3, 11):
            import tomllib
        else:  # pragma: no cover - Python 3.10
            import tomli as tomllib
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as err:
            raise InvalidParameter("study spec", str(p), f"valid TOML ({err})") from err
        return cls.from_dict(data, name=p.stem)

    # -- the runs ------------------------------------------------------------

    def points(self) -> list[dict[str, Any]]:
        """The parameter points of the sampler, in a fixed order."""
        if not self.parameters:
            return [{}]
        names = [p.name for p in self.parameters]
        if self.sampler == "grid":
            return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*(p.grid() for p in
                                                                                         self.parameters))]
        d = len(self.parameters)
        if self.sampler == "random":
            u = np.random.default_rng(self.sample_seed).random((self.samples, d))
        else:
            from scipy.stats import qmc

            u = qmc.LatinHypercube(d=d, seed=self.sample_seed).random(self.samples)
        return [{p.name: p.at(float(x)) for p, x in zip(self.parameters, row, strict=True)} for row in u]

    def runs(self) -> list[Run]:
        """Every (point, seed) run, point by point."""
        return [Run(params=pt, seed=s, key=row_key(pt, s)) for pt in self.points() for s in self.seeds]

    def fingerprint(self) -> str:
        """A hash of what every run shares (scenario, robot, controller, fixed, comparisons): the rows of two
        studies with the same fingerprint and keys are the same runs."""
        text = json.dumps({"scenario": self.scenario, "robot": self.robot, "controller": self.controller,
                           "fixed": self.fixed, "comparisons": self.comparisons}, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def to_dict(self) -> dict[str, Any]:
        """The spec as plain data (what the study's folder records in ``study.json``)."""
        return {"name": self.name, "scenario": self.scenario, "robot": self.robot, "controller": self.controller,
                "sampler": self.sampler, "samples": self.samples, "sample_seed": self.sample_seed,
                "seeds": list(self.seeds), "comparisons": self.comparisons, "metrics": list(self.metrics),
                "fixed": self.fixed, "report": self.report,
                "parameters": {p.name: ({"values": list(p.values)} if p.values else
                                        {"low": p.low, "high": p.high, "num": p.num, "log": p.log})
                               for p in self.parameters},
                "fingerprint": self.fingerprint()}
