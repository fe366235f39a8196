"""A study's report: one self-contained HTML page of its rows (``folder/report.html``).

:func:`write_report` reads the study's folder (``study.json`` and the rows, :mod:`~hybrid_impedance.study.rows`)
and writes a page that renders offline — matplotlib figures embedded as base64 PNG images, inline CSS, no
script, font or address outside the file (its Content-Security-Policy refuses them). It holds:

* a header: the study, its scenario, robot and controller, sampler, the runs planned / written / finished /
  raised, the fraction that passed, the total and median wall time and the throughput;
* heat maps of each kept criterion over two parameters (``[report] x``, ``y``), one panel per value of a third
  (``facet``), colour = the median over the seeds (and over any other parameter); cells without a value are
  hatched grey; a sampled (``random``/``lhs``) space with many distinct values is drawn as a scatter instead;
* the pass-region map: the fraction of the runs at each cell that passed (a run that raised did not);
* with ``[report] overlay = NAME`` (:data:`~hybrid_impedance.study.bounds.OVERLAYS`), the bound's contour at 1
  (the "theory bound") over both;
* with more than one seed, box plots of each criterion over the seeds at each parameter point;
* the table of every row, the rows that raised highlighted with their messages.

The pure helpers the page is drawn from (:func:`grid`, :func:`pass_fraction`, :func:`choose_axes`,
:func:`log_axis`, :func:`log_colour`, ...) are public so they can be checked and reused.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import io
import json
import math
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._atomic import atomic_write
from ..errors import DimensionError, InvalidParameter
from .rows import Row, load_rows
from .spec import StudySpec

__all__ = ["MAX_GROUPS", "MAX_PANELS", "REDUCERS", "REPORT_OPTIONS", "choose_axes", "criteria_of",
           "distinct_values", "grid", "log_axis", "log_colour", "pass_fraction", "read_study", "render_report",
           "write_report"]

#: The options of a spec's ``[report]`` table.
REPORT_OPTIONS: dict[str, str] = {
    "x": "the parameter on the maps' x axis (default: the parameter with the most distinct values)",
    "y": "the parameter on the maps' y axis (default: the one with the next most)",
    "facet": "one panel per value of this parameter (default: a third parameter with 2 to MAX_PANELS values; "
             "'' or false: none)",
    "criterion": "the criterion drawn first (default: the spec's first metric)",
    "log": "true: log colour scale for the criteria; false: linear; unset: log when every value is > 0 and "
           "they span more than 2 decades",
    "overlay": "a name of hybrid_impedance.study.bounds.OVERLAYS: its contour at 1 drawn over the maps",
}

#: How :func:`grid` reduces the values of one cell (NaN-ignoring).
REDUCERS: dict[str, Callable[[np.ndarray], float]] = {
    "median": lambda v: float(np.median(v)),
    "mean": lambda v: float(np.mean(v)),
    "min": lambda v: float(np.min(v)),
    "max": lambda v: float(np.max(v)),
}

#: At most this many boxes in one distribution figure (and distinct values drawn as cells on a map's axis).
MAX_GROUPS = 40
#: At most this many facet panels in one figure (more: several figures); a default facet has at most this many.
MAX_PANELS = 16
_MAX_FACETS = 64  # an explicit facet with more values is refused
_MAX_SPLIT = 4  # distribution figures per criterion before the points are aggregated
_ANNOTATE = 80  # cells per panel up to which each cell's value is written in it
_DPI = 80
_DECADES = 2.0


# -- values -----------------------------------------------------------------------------------------------------

def _order_key(value: Any) -> tuple[int, float, str]:
    """A total order of parameter values: numbers (by value), then booleans, strings, anything else."""
    if isinstance(value, (bool, np.bool_)):
        return (1, float(value), "")
    if isinstance(value, (int, float, np.integer, np.floating)):
        return (0, float(value), "")
    if isinstance(value, str):
        return (2, 0.0, value)
    return (3, 0.0, repr(value))


def _numeric(values: Sequence[Any]) -> bool:
    return len(values) > 0 and all(_order_key(v)[0] == 0 and math.isfinite(float(v)) for v in values)


def _fmt(value: Any, digits: int = 3) -> str:
    if _order_key(value)[0] == 0:
        return f"{float(value):.{digits}g}"
    return str(value)


def distinct_values(rows: Iterable[Row], name: str) -> np.ndarray:
    """The distinct values of parameter ``name`` among ``rows`` (rows without it ignored), sorted (numbers by
    value, then booleans, then strings); a float array when they are all numbers, else an object array."""
    seen: dict[tuple[int, float, str], Any] = {}
    for r in rows:
        if name in r.params:
            seen.setdefault(_order_key(r.params[name]), r.params[name])
    values = [seen[k] for k in sorted(seen)]
    if _numeric(values):
        return np.array([float(v) for v in values], dtype=float)
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out


def log_axis(values: Sequence[Any] | np.ndarray, spaced_log: bool = False) -> bool:
    """Whether an axis of these parameter values is drawn log-scaled: all numbers, all > 0, and they span more
    than 2 decades (max / min > 100) — or at least two of them and ``spaced_log`` (the spec's parameter is a
    range with ``log = true``)."""
    vals = list(values)
    if not _numeric(vals):
        return False
    v = np.asarray(vals, dtype=float)
    if not np.all(v > 0):
        return False
    return bool(v.max() / v.min() > 10.0 ** _DECADES or (spaced_log and v.max() > v.min()))


def log_colour(values: Sequence[float] | np.ndarray, requested: bool | None = None) -> bool:
    """Whether criterion ``values`` (NaN ignored) are coloured on a log scale.

    ``requested`` (the spec's ``[report] log``): ``True`` asks for it (it needs one finite value > 0; values ≤ 0
    are then drawn at the lowest colour), ``False`` refuses it, ``None`` decides: log when every finite value is
    > 0 and they span more than 2 decades.
    """
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if requested is False or v.size == 0 or not np.any(v > 0):
        return False
    if requested:
        return True
    return bool(np.all(v > 0) and v.max() / v.min() > 10.0 ** _DECADES)


# -- grids ------------------------------------------------------------------------------------------------------

def _check_name(rows: Sequence[Row], name: Any, what: str) -> None:
    if not isinstance(name, str) or not name:
        raise InvalidParameter(what, name, "a parameter's name (a non-empty string)")
    if rows and not any(name in r.params for r in rows):
        names = sorted({k for r in rows for k in r.params})
        raise InvalidParameter(what, name, f"a parameter of the rows, one of {names}")


def _cells(rows: Sequence[Row], x: str, y: str, facet: str | None, facet_value: Any,
           value: Callable[[Row], float | None], reduce: Callable[[np.ndarray], float]
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows = list(rows)
    _check_name(rows, x, "x")
    _check_name(rows, y, "y")
    if x == y:
        raise InvalidParameter("y", y, f"a parameter other than x = {x!r}")
    if facet is not None:
        _check_name(rows, facet, "facet")
        if facet in (x, y):
            raise InvalidParameter("facet", facet, "a parameter other than x and y")
        if facet_value is None:
            raise InvalidParameter("facet_value", None, f"the value of facet {facet!r} the grid is drawn at")
    elif facet_value is not None:
        raise InvalidParameter("facet", None, f"a parameter's name with facet_value = {facet_value!r}")
    placed = [r for r in rows if x in r.params and y in r.params]
    xs, ys = distinct_values(placed, x), distinct_values(placed, y)
    xi = {_order_key(v): j for j, v in enumerate(xs)}
    yi = {_order_key(v): i for i, v in enumerate(ys)}
    cells: list[list[list[float]]] = [[[] for _ in xs] for _ in ys]
    fkey = None if facet is None else _order_key(facet_value)
    for r in placed:
        if fkey is not None and (facet not in r.params or _order_key(r.params[facet]) != fkey):
            continue
        v = value(r)
        if v is not None:
            cells[yi[_order_key(r.params[y])]][xi[_order_key(r.params[x])]].append(v)
    Z = np.full((len(ys), len(xs)), np.nan)
    for i, line in enumerate(cells):
        for j, vals in enumerate(line):
            finite = np.asarray(vals, dtype=float)
            finite = finite[np.isfinite(finite)]
            if finite.size:
                Z[i, j] = reduce(finite)
    return xs, ys, Z


def grid(rows: Sequence[Row], x: str, y: str, criterion: str, *, facet: str | None = None,
         facet_value: Any = None, reduce: str = "median") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A criterion over two parameters.

    Args:
        rows: the study's rows.
        x, y: the parameters of the columns and lines.
        criterion: the criterion's name (a key of ``Row.criteria``).
        facet, facet_value: only the rows whose parameter ``facet`` is ``facet_value`` (both or neither).
        reduce: how the values of one cell are reduced, one of :data:`REDUCERS`.

    Returns:
        ``(xs, ys, Z)``: the distinct values of x (n) and y (m) among all the rows (every facet: the panels share
        their axes), and ``Z`` (m, n): ``Z[i, j]`` = ``reduce`` over the finished rows (not raised) at
        ``y = ys[i]``, ``x = xs[j]`` — over the seeds and any other parameter — of their finite values of the
        criterion; NaN where there is none.

    Raises:
        InvalidParameter: x, y or facet not a parameter of the rows (or the same), a criterion no row holds, an
            unknown ``reduce``.
    """
    if reduce not in REDUCERS:
        raise InvalidParameter("reduce", reduce, f"one of {sorted(REDUCERS)}")
    rows = list(rows)
    if rows and not any(criterion in r.criteria for r in rows):
        raise InvalidParameter("criterion", criterion,
                               f"a criterion of the rows, one of {sorted({k for r in rows for k in r.criteria})}")

    def value(r: Row) -> float | None:
        return None if r.failed else r.criteria.get(criterion, math.nan)

    return _cells(rows, x, y, facet, facet_value, value, REDUCERS[reduce])


def pass_fraction(rows: Sequence[Row], x: str, y: str, *, facet: str | None = None,
                  facet_value: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fraction of the runs that passed over two parameters: like :func:`grid`, ``F[i, j]`` ∈ [0, 1] is the
    fraction of all the rows at ``y = ys[i]``, ``x = xs[j]`` (seeds, other parameters) whose ``passed`` is
    true — a row that raised counts as not passed; NaN where there is no row."""
    return _cells(list(rows), x, y, facet, facet_value, lambda r: 1.0 if r.passed is True else 0.0,
                  REDUCERS["mean"])


# -- the study and its options ----------------------------------------------------------------------------------

def read_study(folder: str | os.PathLike[str]) -> tuple[StudySpec, list[Row]]:
    """The spec (``folder/study.json``) and the rows of the study in ``folder``.

    Raises:
        InvalidParameter: ``folder`` holds no readable ``study.json`` (it is not a study's folder).
    """
    record = Path(folder) / "study.json"
    if not record.is_file():
        raise InvalidParameter("study folder", str(folder),
                               "a study's folder, holding the study.json run_study writes (this one is not a "
                               "study folder: it has no study.json)")
    try:
        data = json.loads(record.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InvalidParameter("study folder", str(folder), f"a readable study.json ({err})") from err
    if not isinstance(data, dict):
        raise InvalidParameter("study folder", str(folder), "a study.json holding a JSON object")
    data.pop("fingerprint", None)
    return StudySpec.from_dict(data), load_rows(folder)


def criteria_of(spec: StudySpec, rows: Sequence[Row]) -> list[str]:
    """The criteria the report draws: the spec's metrics (else every criterion of the rows, first seen first)
    that some row holds, ``[report] criterion`` first."""
    held: dict[str, None] = {}
    for r in rows:
        held.update(dict.fromkeys(r.criteria))
    names = [m for m in spec.metrics if m in held] if spec.metrics else list(held)
    first = spec.report.get("criterion")
    if first is not None:
        if rows and first not in names:
            raise InvalidParameter("report.criterion", first, f"a criterion of the rows, one of {names}")
        names = [first, *(n for n in names if n != first)]
    return names


def _counts(spec: StudySpec, rows: Sequence[Row]) -> dict[str, int]:
    if rows:
        return {p.name: len(distinct_values(rows, p.name)) for p in spec.parameters}
    return {p.name: len(p.values) or p.num for p in spec.parameters}


def choose_axes(spec: StudySpec, rows: Sequence[Row]) -> tuple[str | None, str | None, str | None]:
    """The maps' ``(x, y, facet)`` parameters (``None``: not there).

    ``[report] x``, ``y`` and ``facet`` where given; else x and y are the parameters with the most distinct values
    (x the most; ties in the spec's order), and the facet a remaining parameter with 2 to :data:`MAX_PANELS`
    values (the one with the most); ``facet = ""`` (or false) draws none.

    Raises:
        InvalidParameter: a named axis that is not one of the spec's parameters, or two the same.
    """
    names = [p.name for p in spec.parameters]
    opts = spec.report
    picked: dict[str, str | None] = {}
    for axis in ("x", "y", "facet"):
        if axis not in opts:
            continue
        name = opts[axis]
        if axis == "facet" and name in ("", False, None):
            picked[axis] = None
            continue
        if name not in names:
            raise InvalidParameter(f"report.{axis}", name, f"one of the study's parameters {names}")
        if name in picked.values():
            raise InvalidParameter(f"report.{axis}", name, "a parameter no other axis of the report uses")
        picked[axis] = name
    count = _counts(spec, rows)
    rest = [n for n in sorted(names, key=lambda n: -count[n]) if n not in picked.values()]
    x = picked["x"] if "x" in picked else (rest.pop(0) if rest else None)
    y = picked["y"] if "y" in picked else (rest.pop(0) if rest else None)
    if "facet" in picked:
        facet = picked["facet"]
    else:
        facet = next((n for n in rest if 2 <= count[n] <= MAX_PANELS), None) if y is not None else None
    if x is None and y is not None:
        x, y = y, None
    return x, y, facet


@dataclasses.dataclass(frozen=True)
class _Plan:
    """What the page draws (validated once, before any figure)."""

    spec: StudySpec
    rows: list[Row]
    x: str | None
    y: str | None
    facet: str | None
    facets: list[Any]
    criteria: list[str]
    log: bool | None
    overlay: Callable[..., np.ndarray] | None
    overlay_name: str | None


def _plan(spec: StudySpec, rows: list[Row]) -> _Plan:
    unknown = sorted(set(spec.report) - set(REPORT_OPTIONS))
    if unknown:
        raise InvalidParameter("report", unknown, f"options among {sorted(REPORT_OPTIONS)}")
    log = spec.report.get("log")
    if log is not None and not isinstance(log, bool):
        raise InvalidParameter("report.log", log, "true or false")
    x, y, facet = choose_axes(spec, rows)
    facets: list[Any] = list(distinct_values(rows, facet)) if facet is not None else [None]
    if facet is not None and len(facets) > _MAX_FACETS:
        raise InvalidParameter("report.facet", facet, f"a parameter with at most {_MAX_FACETS} distinct values "
                                                      f"in the rows (it has {len(facets)})")
    overlay, name = None, spec.report.get("overlay")
    if name is not None:
        from .bounds import OVERLAYS

        if name not in OVERLAYS:
            raise InvalidParameter("report.overlay", name, f"one of {sorted(OVERLAYS)}")
        if x is None or y is None:
            raise InvalidParameter("report.overlay", name, "a study with two parameters (x and y) to draw it over")
        if rows and not (_numeric(list(distinct_values(rows, x))) and _numeric(list(distinct_values(rows, y)))):
            raise InvalidParameter("report.overlay", name, f"numeric parameters x = {x!r} and y = {y!r}")
        overlay = OVERLAYS[name]
    resolved = dataclasses.replace(spec, report={**spec.report, "x": x, "y": y, "facet": facet})
    return _Plan(spec=resolved, rows=rows, x=x, y=y, facet=facet, facets=facets, criteria=criteria_of(spec, rows),
                 log=log, overlay=overlay, overlay_name=name)


# -- figures ----------------------------------------------------------------------------------------------------

def _figure(width: float, height: float) -> Any:
    from matplotlib.figure import Figure  # no pyplot: no global state, no GUI backend

    return Figure(figsize=(width, height), dpi=_DPI, layout="constrained")


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _edges(c: np.ndarray, log: bool) -> np.ndarray:
    """Cell edges around the centres ``c`` (sorted; midpoints, geometric on a log axis)."""
    if c.size == 1:
        v = float(c[0])
        if log:
            return np.array([v / 2.0, v * 2.0])
        h = 0.5 * abs(v) or 0.5
        return np.array([v - h, v + h])
    t = np.log(c) if log else c.astype(float)
    mid = 0.5 * (t[1:] + t[:-1])
    e = np.concatenate([[2 * t[0] - mid[0]], mid, [2 * t[-1] - mid[-1]]])
    return np.exp(e) if log else e


@dataclasses.dataclass(frozen=True)
class _Axis:
    """One axis of a map: where its values sit, their cells' edges, its scale and ticks."""

    name: str
    values: np.ndarray
    centres: np.ndarray
    edges: np.ndarray
    log: bool
    numeric: bool

    @classmethod
    def of(cls, name: str, values: np.ndarray, spec: StudySpec) -> _Axis:
        numeric = _numeric(list(values))
        log = log_axis(values, any(p.name == name and p.log for p in spec.parameters))
        centres = values.astype(float) if numeric else np.arange(len(values), dtype=float)
        return cls(name, values, centres, _edges(centres, log) if len(values) else np.array([0.0, 1.0]), log,
                   numeric)

    def style(self, ax: Any, which: str, cells: bool) -> None:
        getattr(ax, f"set_{which}label")(self.name)
        ax.tick_params(axis=which, labelsize=8)
        if self.log:
            getattr(ax, f"set_{which}scale")("log")
        if not self.numeric:
            getattr(ax, f"set_{which}ticks")(self.centres, [_fmt(v) for v in self.values])
        elif cells and len(self.values) <= 10:
            getattr(ax, f"set_{which}ticks")(self.centres, [_fmt(v, 2) for v in self.values])
            getattr(ax, f"set_{which}ticks")([], minor=True)
            if which == "x":  # labels of a whole grid: slanted, so that neighbours do not overlap
                ax.tick_params(axis="x", labelrotation=45)
        getattr(ax, f"set_{which}lim")(self.edges[0], self.edges[-1])


def _norm(values: np.ndarray, log: bool) -> Any:
    from matplotlib.colors import LogNorm, Normalize

    v = values[np.isfinite(values)]
    if log:
        v = v[v > 0]
    if v.size == 0:
        return Normalize(0.0, 1.0)
    return LogNorm(float(v.min()), float(v.max())) if log else Normalize(float(v.min()), float(v.max()))


def _text_colour(cmap: Any, norm: Any, v: float) -> str:
    r, g, b, _ = cmap(norm(v))
    return "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "white"


def _panel(ax: Any, xa: _Axis, ya: _Axis, Z: np.ndarray, norm: Any, cmap: Any, fmt: Callable[[float], str]) -> None:
    """One map: cells (or, for many distinct values, points) coloured by Z; cells without a value hatched."""
    from matplotlib.patches import Rectangle

    cells = len(xa.values) <= MAX_GROUPS and len(ya.values) <= MAX_GROUPS
    from matplotlib.colors import LogNorm

    if isinstance(norm, LogNorm):  # values ≤ 0 at the lowest colour, not blank
        Z = np.where(np.isfinite(Z) & (Z < norm.vmin), norm.vmin, Z)
    if cells:
        ax.pcolormesh(xa.edges, ya.edges, np.ma.masked_invalid(Z), norm=norm, cmap=cmap, shading="flat")
        for i, j in zip(*np.nonzero(~np.isfinite(Z)), strict=True):
            ax.add_patch(Rectangle((xa.edges[j], ya.edges[i]), xa.edges[j + 1] - xa.edges[j],
                                   ya.edges[i + 1] - ya.edges[i], facecolor="0.82", edgecolor="0.45", hatch="//",
                                   linewidth=0.0, zorder=1))
        if Z.size <= _ANNOTATE:
            for i, j in np.ndindex(Z.shape):
                v = Z[i, j]
                ax.text(xa.centres[j], ya.centres[i], fmt(v) if np.isfinite(v) else "n/a", ha="center",
                        va="center", fontsize=7, zorder=3,
                        color=_text_colour(cmap, norm, v) if np.isfinite(v) else "0.2")
    else:
        X, Y = np.meshgrid(xa.centres, ya.centres)
        ok = np.isfinite(Z)
        ax.scatter(X[ok], Y[ok], c=Z[ok], norm=norm, cmap=cmap, s=22, edgecolors="0.2", linewidths=0.3, zorder=2)
    xa.style(ax, "x", cells)
    ya.style(ax, "y", cells)


def _bound(plan: _Plan, ax: Any, xa: _Axis, ya: _Axis, facet_value: Any) -> bool:
    """Draw the overlay's contour at 1 on ``ax``; whether it crosses the panel."""
    if plan.overlay is None:
        return False
    xd = np.geomspace(xa.edges[0], xa.edges[-1], 160) if xa.log else np.linspace(xa.edges[0], xa.edges[-1], 160)
    yd = np.geomspace(ya.edges[0], ya.edges[-1], 160) if ya.log else np.linspace(ya.edges[0], ya.edges[-1], 160)
    X, Y = np.meshgrid(xd, yd)
    B = np.asarray(plan.overlay(plan.spec, X, Y, facet_value), dtype=float)
    if B.shape != X.shape:
        raise DimensionError(f"overlay {plan.overlay_name!r}", X.shape, B.shape)
    finite = B[np.isfinite(B)]
    if finite.size == 0 or not (finite.min() < 1.0 < finite.max()):
        return False
    Bm = np.ma.masked_invalid(B)
    ax.contour(X, Y, Bm, levels=[1.0], colors="black", linewidths=3.0, zorder=4)
    ax.contour(X, Y, Bm, levels=[1.0], colors="white", linewidths=1.5, linestyles="--", zorder=5)
    return True


def _legend(fig: Any, bound: bool) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(facecolor="0.82", edgecolor="0.45", hatch="//", label="no value (raised, NaN or not run)")]
    if bound:
        handles.append(Line2D([], [], color="black", linestyle="--", linewidth=1.5, label="theory bound"))
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8, frameon=False)


@dataclasses.dataclass
class _Image:
    """A figure of the page: its PNG (base64), what it shows, its caption."""

    kind: str
    png: str
    caption: str
    panels: int = 1
    criterion: str = ""


def _maps(plan: _Plan, title: str, label: str, kind: str, criterion: str,
          get: Callable[[Any], tuple[np.ndarray, np.ndarray, np.ndarray]], log: bool | None, pass_map: bool
          ) -> list[_Image]:
    """The figures of one quantity over (x, y), one panel per facet value (:data:`MAX_PANELS` per figure)."""
    import matplotlib

    assert plan.x is not None and plan.y is not None
    grids = [get(fv) for fv in plan.facets]
    xa, ya = _Axis.of(plan.x, grids[0][0], plan.spec), _Axis.of(plan.y, grids[0][1], plan.spec)
    every = np.concatenate([g[2].ravel() for g in grids]) if grids else np.array([])
    if pass_map:
        from matplotlib.colors import Normalize

        norm, cmap, scale = Normalize(0.0, 1.0), matplotlib.colormaps["RdYlGn"], "fraction of runs passed"
        fmt: Callable[[float], str] = lambda v: f"{100 * v:.0f}%"  # noqa: E731
    else:
        use_log = log_colour(every, log)
        norm, cmap = _norm(every, use_log), matplotlib.colormaps["viridis"]
        scale = f"median over seeds, {'log' if use_log else 'linear'} colour scale"
        if log is True and not use_log:
            scale += " (log asked for, but no value is > 0)"
        elif use_log and np.any(np.asarray(every)[np.isfinite(every)] <= 0):
            scale += " (values ≤ 0 at the lowest colour)"
        fmt = lambda v: f"{v:.3g}"  # noqa: E731
    cmap = cmap.with_extremes(bad=(0.0, 0.0, 0.0, 0.0))
    others = [p.name for p in plan.spec.parameters if p.name not in (plan.x, plan.y, plan.facet)]
    images = []
    for start in range(0, len(plan.facets), MAX_PANELS):
        chunk = list(range(start, min(start + MAX_PANELS, len(plan.facets))))
        ncols = min(4, len(chunk))
        nrows = math.ceil(len(chunk) / ncols)
        fig = _figure(1.2 + 3.3 * ncols, 0.9 + 2.9 * nrows)
        axes = fig.subplots(nrows, ncols, squeeze=False)
        bound = False
        for n, k in enumerate(chunk):
            ax = axes.flat[n]
            _panel(ax, xa, ya, grids[k][2], norm, cmap, fmt)
            bound |= _bound(plan, ax, xa, ya, plan.facets[k])
            if plan.facet is not None:
                ax.set_title(f"{plan.facet} = {_fmt(plan.facets[k])}", fontsize=9)
        for ax in axes.flat[len(chunk):]:
            ax.set_visible(False)
        from matplotlib.cm import ScalarMappable

        fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=axes, label=label, shrink=0.9)
        fig.suptitle(title, fontsize=10)
        _legend(fig, bound)
        caption = f"{title}: {scale}"
        if others:
            caption += f"; each cell also over {', '.join(others)}"
        if plan.overlay is not None:
            caption += (f"; theory bound {plan.overlay_name!r} (contour at 1, below: predicted stable)"
                        + ("" if bound else ": it does not cross these panels"))
        images.append(_Image(kind, _png(fig), caption, panels=len(chunk), criterion=criterion))
    return images


def _profiles(plan: _Plan) -> list[_Image]:
    """One parameter: each criterion's median over the seeds (and the min–max band) against it, and the fraction
    passed."""
    assert plan.x is not None
    xs = distinct_values(plan.rows, plan.x)
    xa = _Axis.of(plan.x, xs, plan.spec)
    idx = {_order_key(v): j for j, v in enumerate(xs)}
    images = []
    for name in [*plan.criteria, None]:
        fig = _figure(6.0, 3.2)
        ax = fig.subplots()
        per: list[list[float]] = [[] for _ in xs]
        for r in plan.rows:
            if plan.x not in r.params:
                continue
            if name is None:
                per[idx[_order_key(r.params[plan.x])]].append(1.0 if r.passed is True else 0.0)
            elif not r.failed and np.isfinite(r.criteria.get(name, math.nan)):
                per[idx[_order_key(r.params[plan.x])]].append(r.criteria[name])
        have = [j for j, v in enumerate(per) if v]
        med = np.array([np.median(per[j]) if name is not None else np.mean(per[j]) for j in have])
        if name is not None and have:
            ax.fill_between(xa.centres[have], [min(per[j]) for j in have], [max(per[j]) for j in have],
                            alpha=0.3, label="min–max over seeds")
        ax.plot(xa.centres[have], med, "o-", label="median over seeds" if name is not None else "fraction passed")
        if name is not None and log_colour(med, plan.log):
            ax.set_yscale("log")
        xa.style(ax, "x", False)
        ax.set_xlim(xa.edges[0], xa.edges[-1])
        ax.set_ylabel(name or "fraction of runs passed")
        ax.legend(fontsize=8)
        title = f"{name} against {plan.x}" if name is not None else f"fraction of runs passed against {plan.x}"
        images.append(_Image("heatmap" if name is not None else "pass", _png(fig), title, criterion=name or ""))
    return images


def _points(plan: _Plan) -> list[tuple[tuple[Any, ...], list[Row]]]:
    """The finished rows grouped by parameter point, in the order (facet, y, x, the others)."""
    order = [n for n in (plan.facet, plan.y, plan.x) if n is not None]
    order += [p.name for p in plan.spec.parameters if p.name not in order]
    groups: dict[tuple[Any, ...], list[Row]] = {}
    for r in plan.rows:
        if not r.failed:
            groups.setdefault(tuple(_order_key(r.params.get(n)) for n in order), []).append(r)
    return [(tuple(g[0].params.get(n) for n in order), g) for _, g in sorted(groups.items())]


def _distributions(plan: _Plan) -> list[_Image]:
    """Box plots (and the points) of each criterion over the seeds at each parameter point: :data:`MAX_GROUPS`
    points per figure, up to a few figures; beyond, the deviation from each point's median, grouped."""
    order = [n for n in (plan.facet, plan.y, plan.x) if n is not None]
    order += [p.name for p in plan.spec.parameters if p.name not in order]
    points = _points(plan)
    images = []
    for name in plan.criteria:
        data = [(pt, np.array([r.criteria.get(name, math.nan) for r in g], dtype=float)) for pt, g in points]
        data = [(pt, v[np.isfinite(v)]) for pt, v in data]
        data = [(pt, v) for pt, v in data if v.size]
        if not data:
            continue
        every = np.concatenate([v for _, v in data])
        use_log = log_colour(every, plan.log)
        label = " | ".join(order) if order else "the study's single point"
        if len(data) <= MAX_GROUPS * _MAX_SPLIT:
            chunks = [data[i:i + MAX_GROUPS] for i in range(0, len(data), MAX_GROUPS)]
            for n, chunk in enumerate(chunks):
                groups = [(" | ".join(_fmt(v) for v in pt) or "—", v) for pt, v in chunk]
                part = f" ({n + 1}/{len(chunks)})" if len(chunks) > 1 else ""
                title = f"{name} over the seeds at each point{part}"
                images.append(_Image("distribution", _boxes(groups, name, label, title, use_log), title,
                                     criterion=name))
        else:  # too many points: how far the seeds fall from their point's median, in groups along x
            along = order.index(plan.x) if plan.x in order else 0
            dev = sorted(((pt, v - np.median(v)) for pt, v in data if v.size > 1),
                         key=lambda d: _order_key(d[0][along]))
            if not dev:  # no point has two finite values: no spread to draw
                continue
            groups = []
            for part in np.array_split(np.arange(len(dev)), min(MAX_GROUPS, len(dev))):
                head, tail = _fmt(dev[part[0]][0][along]), _fmt(dev[part[-1]][0][along])
                groups.append((head if head == tail else f"{head} … {tail}",
                               np.concatenate([dev[k][1] for k in part])))
            title = (f"{name}: deviation of each seed from its point's median ({len(data)} points in "
                     f"{len(groups)} groups along {order[along]})")
            images.append(_Image("distribution", _boxes(groups, f"{name} − median over seeds", order[along], title,
                                                        False), title, criterion=name))
    return images


def _boxes(groups: list[tuple[str, np.ndarray]], ylabel: str, xlabel: str, title: str, log: bool) -> str:
    fig = _figure(max(5.0, 1.5 + 0.26 * len(groups)), 3.6)
    ax = fig.subplots()
    pos = np.arange(len(groups), dtype=float)
    ax.boxplot([v for _, v in groups], positions=pos, widths=0.6, showfliers=False, manage_ticks=False)
    rng = np.random.default_rng(0)  # the jitter of the points: the same picture every time
    for p, (_, v) in zip(pos, groups, strict=True):
        ax.plot(p + rng.uniform(-0.15, 0.15, v.size), v, ".", color="tab:blue", alpha=0.6, markersize=4)
    ax.set_xticks(pos, [g for g, _ in groups], rotation=60, ha="right", fontsize=7)
    ax.set_xlim(-0.7, len(groups) - 0.3)
    if log:
        ax.set_yscale("log")
    ax.set_ylabel(ylabel)
    ax.set_xlabel(xlabel, fontsize=8)
    ax.set_title(title, fontsize=10)
    return _png(fig)


# -- the page ---------------------------------------------------------------------------------------------------

_CSS = """
body { font-family: sans-serif; margin: 1.5em; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; font-size: 0.85em; }
td, th { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
th { background: #eee; position: sticky; top: 0; }
td.text { text-align: left; }
tr.failed td { background: #f8d0d0; } tr.notpassed td { background: #fff1cc; }
td.error { color: #900; text-align: left; font-family: monospace; }
table.summary td, table.summary th { text-align: left; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; }
.note { color: #555; font-size: 0.9em; }
"""


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _summary(plan: _Plan) -> str:
    spec, rows = plan.spec, plan.rows
    try:
        planned: Any = len(spec.points()) * len(spec.seeds)
    except (InvalidParameter, ImportError):
        planned = "?"
    failed = sum(r.failed for r in rows)
    passed = sum(r.passed is True for r in rows)
    walls = np.array([r.wall_time for r in rows], dtype=float)
    total = float(walls.sum()) if walls.size else 0.0
    sampler = spec.sampler if spec.sampler == "grid" else f"{spec.sampler} ({spec.samples} samples, seed " \
                                                          f"{spec.sample_seed})"
    items = [
        ("scenario", spec.scenario),
        ("robot / controller", f"{spec.robot or 'the scenario default'} / "
                               f"{spec.controller or 'the scenario default'}"),
        ("sampler", sampler),
        ("parameters", ", ".join(f"{p.name} ({n} values)" for p, n in
                                 zip(spec.parameters, _counts(spec, rows).values(), strict=True)) or "none"),
        ("seeds", ", ".join(str(s) for s in spec.seeds)),
        ("fixed", ", ".join(f"{k} = {v}" for k, v in spec.fixed.items()) or "nothing"),
        ("runs", f"{planned} planned, {len(rows)} written: {len(rows) - failed} finished, {failed} raised"
                 + (f", {planned - len(rows)} still to run" if isinstance(planned, int) and planned > len(rows)
                    else "")),
        ("passed", f"{passed} of {len(rows)} ({100 * passed / len(rows):.1f}%)" if rows else "no rows"),
        ("wall time", f"{total:.4g} s in all, median {float(np.median(walls)):.4g} s per run" if rows else "—"),
        ("throughput", f"{len(rows) / (total / 60.0):.4g} runs per minute of summed wall time" if total > 0
         else "—"),
    ]
    cells = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in items)
    return f'<table class="summary" id="summary">{cells}</table>'


def _table(plan: _Plan) -> str:
    names = [p.name for p in plan.spec.parameters]
    names += sorted({k for r in plan.rows for k in r.params} - set(names))
    crit: dict[str, None] = dict.fromkeys(plan.criteria)
    for r in plan.rows:
        crit.update(dict.fromkeys(r.criteria))
    head = ["key", "seed", *names, *crit, "passed", "wall time [s]", "error"]
    rows = sorted(plan.rows, key=lambda r: ([_order_key(r.params.get(n)) for n in names], r.seed, r.key))
    lines = []
    for r in rows:
        cls = "failed" if r.failed else ("passed" if r.passed else "notpassed")
        cells = [f'<td class="text">{_e(r.key)}</td>', f"<td>{r.seed}</td>"]
        cells += [f'<td class="text">{_e(_fmt(r.params[n], 6))}</td>' if n in r.params else "<td></td>" for n in names]
        cells += [f"<td>{_e(f'{r.criteria[c]:.4g}')}</td>" if c in r.criteria else "<td></td>" for c in crit]
        cells.append(f"<td>{'' if r.passed is None else ('yes' if r.passed else 'no')}</td>")
        cells.append(f"<td>{r.wall_time:.3g}</td>")
        cells.append(f'<td class="error">{_e(r.error or "")}</td>')
        lines.append(f'<tr class="{cls}">{"".join(cells)}</tr>')
    header = "".join(f"<th>{_e(h)}</th>" for h in head)
    return f'<table id="rows"><thead><tr>{header}</tr></thead><tbody>{"".join(lines)}</tbody></table>'


def _errors(rows: Sequence[Row]) -> str:
    count: dict[str, int] = {}
    for r in rows:
        if r.error is not None:
            count[r.error] = count.get(r.error, 0) + 1
    if not count:
        return '<p class="note">No run raised.</p>'
    items = "".join(f"<li><code>{_e(msg)}</code> ({n} run{'s' if n > 1 else ''})</li>"
                    for msg, n in sorted(count.items(), key=lambda kv: -kv[1]))
    return f'<p>{sum(count.values())} runs raised:</p><ul id="errors">{items}</ul>'


def _figures(images: Sequence[_Image]) -> str:
    out = []
    for im in images:
        out.append(f'<figure><img alt="{_e(im.caption)}" data-kind="{_e(im.kind)}" data-panels="{im.panels}" '
                   f'data-criterion="{_e(im.criterion)}" src="data:image/png;base64,{im.png}">'
                   f"<figcaption>{_e(im.caption)}</figcaption></figure>")
    return "".join(out)


def render_report(spec: StudySpec, rows: Sequence[Row]) -> str:
    """The report's HTML page of ``spec`` and its ``rows`` (see the module docstring), as text.

    Raises:
        InvalidParameter: a ``[report]`` option that is unknown or invalid (an axis that is not a parameter, an
            overlay that is not in :data:`~hybrid_impedance.study.bounds.OVERLAYS`, ...).
        DimensionError: an overlay that returns an array of another shape than its mesh.
    """
    plan = _plan(spec, list(rows))
    maps: list[_Image] = []
    passes: list[_Image] = []
    if plan.rows and plan.x is not None and plan.y is not None:
        x, y, facet = plan.x, plan.y, plan.facet
        for name in plan.criteria:
            maps += _maps(plan, name, name, "heatmap", name,
                          lambda fv, n=name: grid(plan.rows, x, y, n, facet=facet, facet_value=fv), plan.log, False)
        passes = _maps(plan, "fraction of runs passed (raised: not passed)", "passed", "pass", "",
                       lambda fv: pass_fraction(plan.rows, x, y, facet=facet, facet_value=fv), None, True)
    elif plan.rows and plan.x is not None:
        drawn = _profiles(plan)
        maps, passes = drawn[:-1], drawn[-1:]
    seeds = {r.seed for r in plan.rows}
    dists = _distributions(plan) if len(seeds) > 1 else []
    axes = ", ".join(f"{k} = {v}" for k, v in (("x", plan.x), ("y", plan.y), ("facet", plan.facet)) if v)
    body = [
        f"<h1>Study {_e(spec.name)}</h1>",
        _summary(plan),
        f'<h2 id="maps">Criteria</h2><p class="note">{_e(axes or "no parameter")}; colour: the median over the '
        "seeds of the runs that finished; hatched: no value.</p>",
        _figures(maps) or '<p class="note">No map: no row yet, or no parameter.</p>',
        '<h2 id="pass">Pass region</h2>',
        _figures(passes) or '<p class="note">No map.</p>',
        '<h2 id="distributions">Distributions over the seeds</h2>',
        _figures(dists) or f'<p class="note">{"One seed: no distribution." if len(seeds) <= 1 else "No values."}'
                           "</p>",
        '<h2 id="failures">Failed runs</h2>',
        _errors(plan.rows),
        f'<h2 id="table">Rows ({len(plan.rows)})</h2>',
        _table(plan),
    ]
    csp = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f'<meta http-equiv="Content-Security-Policy" content="{csp}">'
            f"<title>Study {_e(spec.name)}: report</title><style>{_CSS}</style></head>\n<body>\n"
            + "\n".join(body) + "\n</body></html>\n")


def write_report(folder: str | os.PathLike[str], *, out: str | os.PathLike[str] | None = None) -> Path:
    """Write the HTML report of the study in ``folder`` (see the module docstring) to ``out`` (default:
    ``folder/report.html``), atomically; returns its path.

    Raises:
        InvalidParameter: ``folder`` is not a study's folder (no ``study.json``), or an invalid ``[report]`` option.
    """
    spec, rows = read_study(folder)
    text = render_report(spec, rows)
    path = Path(folder) / "report.html" if out is None else Path(out)
    with atomic_write(path, "w", encoding="utf-8") as fh:
        fh.write(text)
    return path
