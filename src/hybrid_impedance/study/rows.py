"""A study's rows: one per (parameters, seed) run, written as it finishes, read back for resuming and reports.

Each finished run is one small CSV file ``rows/<key>.csv`` (a header and one line) in the study's folder,
written atomically (a temporary file renamed into place), so a killed study leaves only whole rows; ``key`` is a
hash of the parameters and the seed (:func:`row_key`), so a restarted study skips the rows it has.
:func:`write_table` gathers them into ``rows.csv``.

Columns: ``key``, ``seed``, one ``p:<name>`` per parameter, one ``c:<name>`` per criterion (its value), ``passed``
(``true``/``false``, empty when the run raised), ``wall_time`` [s], ``error`` (empty, or "ExceptionType: message").
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .._atomic import atomic_write

__all__ = ["Row", "load_rows", "row_key", "write_row", "write_table"]


def _canonical(value: Any) -> Any:
    """A JSON-stable form of a parameter value (floats that are integers stay floats: 1.0 ≠ 1)."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    return value


def row_key(params: Mapping[str, Any], seed: int) -> str:
    """16 hex digits of SHA-256 over the canonical JSON of ``{"params": params, "seed": seed}``."""
    text = json.dumps({"params": {k: _canonical(v) for k, v in sorted(params.items())}, "seed": int(seed)},
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Row:
    """One run of a study.

    Attributes:
        key: :func:`row_key` of (params, seed).
        params: parameter name → value (float, int, str or bool), in the spec's order.
        seed: the run's seed.
        criteria: criterion name → measured value (NaN when absent).
        passed: whether every criterion of the scenario passed; ``None`` when the run raised.
        wall_time: the run's wall time [s].
        error: ``None``, or "ExceptionType: message" of the exception the run raised.
    """

    key: str
    params: dict[str, Any]
    seed: int
    criteria: dict[str, float] = field(default_factory=dict)
    passed: bool | None = None
    wall_time: float = 0.0
    error: str | None = None

    @property
    def failed(self) -> bool:
        """The run raised (not: its criteria failed)."""
        return self.error is not None

    def same_result(self, other: Row) -> bool:
        """Equal in everything but the wall time (NaN criteria equal each other)."""
        if (self.key, self.params, self.seed, self.passed, self.error) != (other.key, other.params, other.seed,
                                                                           other.passed, other.error):
            return False
        if self.criteria.keys() != other.criteria.keys():
            return False
        return all(a == b or (math.isnan(a) and math.isnan(b))
                   for a, b in ((self.criteria[k], other.criteria[k]) for k in self.criteria))

    def columns(self) -> dict[str, str]:
        """The row as CSV cells (floats as ``repr``: read back bit for bit)."""
        cells = {"key": self.key, "seed": str(self.seed)}
        for k, v in self.params.items():
            cells[f"p:{k}"] = _cell(v)
        for k, v in self.criteria.items():
            cells[f"c:{k}"] = repr(float(v))
        cells["passed"] = "" if self.passed is None else ("true" if self.passed else "false")
        cells["wall_time"] = repr(float(self.wall_time))
        cells["error"] = self.error or ""
        return cells

    @classmethod
    def from_columns(cls, cells: Mapping[str, str]) -> Row:
        """The inverse of :meth:`columns`."""
        params = {k[2:]: _value(v) for k, v in cells.items() if k.startswith("p:")}
        criteria = {k[2:]: float(v) if v != "" else math.nan for k, v in cells.items() if k.startswith("c:")}
        passed = {"true": True, "false": False}.get(cells.get("passed", ""))
        return cls(key=cells["key"], params=params, seed=int(cells["seed"]), criteria=criteria, passed=passed,
                   wall_time=float(cells.get("wall_time") or 0.0), error=cells.get("error") or None)


def _cell(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _value(text: str) -> Any:
    """A parameter cell back to its value: bool, int, float, else the string."""
    if text in ("true", "false"):
        return text == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _csv(header: list[str], lines: Iterable[Mapping[str, str]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=header, lineterminator="\n", extrasaction="ignore", restval="")
    w.writeheader()
    for line in lines:
        w.writerow(line)
    return buf.getvalue()


def write_row(folder: str | os.PathLike[str], row: Row) -> Path:
    """Write ``row`` as ``folder/rows/<key>.csv``, atomically; returns the path."""
    path = Path(folder) / "rows" / f"{row.key}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    cells = row.columns()
    with atomic_write(path, "w", newline="") as fh:
        fh.write(_csv(list(cells), [cells]))
    return path


def load_rows(folder: str | os.PathLike[str]) -> list[Row]:
    """Every finished row of the study in ``folder`` (``rows/*.csv``), sorted by key; a file that does not parse
    (a foreign file) is skipped."""
    rows = []
    for path in sorted((Path(folder) / "rows").glob("*.csv")):
        try:
            with path.open(newline="") as fh:
                lines = list(csv.DictReader(fh))
            if len(lines) == 1 and lines[0].get("key") == path.stem:
                rows.append(Row.from_columns(lines[0]))
        except (OSError, ValueError, KeyError, csv.Error):
            continue
    return rows


def write_table(folder: str | os.PathLike[str], rows: list[Row] | None = None) -> Path:
    """Gather the rows into ``folder/rows.csv`` (atomically; columns: the union, in first-seen order)."""
    rows = load_rows(folder) if rows is None else rows
    header: dict[str, None] = {}
    cells = [r.columns() for r in rows]
    for c in cells:
        header.update(dict.fromkeys(c))
    path = Path(folder) / "rows.csv"
    with atomic_write(path, "w", newline="") as fh:
        fh.write(_csv(list(header) or ["key"], cells))
    return path
