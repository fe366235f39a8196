"""`Log`: the record of a run at the control instants, saved atomically as ``.npz``."""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from itertools import repeat
from operator import attrgetter, itemgetter, setitem
from pathlib import Path
from typing import Any

import numpy as np

from .._atomic import atomic_write, json_dumps
from ..errors import LogFormatError

__all__ = ["LOG_FORMAT_VERSION", "Log", "LogRecorder"]

#: Version of the ``.npz`` layout; loading refuses other versions.
LOG_FORMAT_VERSION = 1

#: Types of the ``extras`` values the simulator logs (others, e.g. solver objects, are skipped).
_NUMERIC = (int, float, np.ndarray, np.generic)

#: Python numbers the recorder's plan holds back until a flush (converting them can never fail).
_HELD = (float, bool)

_shape = attrgetter("shape")

_ARRAYS = ("t", "q", "v", "tau", "tip_position", "tip_rotation", "force", "force_true", "force_desired", "step_time")


@dataclass
class Log:
    """Arrays of a run, one row per control instant.

    Attributes:
        t: (T,) time [s].
        q: (T, nq) joint positions; v: (T, nv) velocities; tau: (T, nv) commanded torques [Nm].
        tip_position: (T, 3) tip position (world) [m]; tip_rotation: (T, 3, 3).
        force: (T, k, 3) force-sensor readings (what the controller saw) [N],
            the force the robot exerts on the environment, world frame.
        force_true: (T, k, 3) true contact forces [N].
        force_desired: (T, k, 3) desired forces reported by the controller (NaN if none).
        step_time: (T,) wall time of each controller call [s].
        errors: named task-error series from ``controller.last`` (each (T, ...)).
        extras: other named series (QP status, obstacle centres and poses, clearances, estimates, ...;
            the simulator's own: :class:`~hybrid_impedance.sim.Simulator`'s ``obstacles`` and ``collisions``).
        meta: JSON-serialisable metadata: library version, robot, scenario, parameters, status
            (saved as strict JSON: a non-finite number reads back as None).
    """

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    tau: np.ndarray
    tip_position: np.ndarray
    tip_rotation: np.ndarray
    force: np.ndarray
    force_true: np.ndarray
    force_desired: np.ndarray
    step_time: np.ndarray
    errors: dict[str, np.ndarray] = field(default_factory=dict)
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def complete(self) -> bool:
        """False when the run stopped early (exception or interrupt)."""
        return self.meta.get("status", "complete") == "complete"

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the log to ``path`` (``.npz``) atomically: a temporary file, then rename.

        Returns:
            The path written.
        """
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(path.suffix + ".npz") if path.suffix else path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        payload: dict[str, np.ndarray] = {name: getattr(self, name) for name in _ARRAYS}
        for k, arr in self.errors.items():
            payload[f"errors/{k}"] = np.asarray(arr)
        for k, arr in self.extras.items():
            payload[f"extras/{k}"] = np.asarray(arr)
        meta = {**self.meta, "format_version": LOG_FORMAT_VERSION}
        # strict JSON: a non-finite number in the metadata reads back as None
        payload["meta"] = np.frombuffer(json_dumps(meta, default=_jsonable).encode(), dtype=np.uint8)
        with atomic_write(path) as fh:
            np.savez_compressed(fh, **payload)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Log:
        """Read a log written by :meth:`save`.

        Raises:
            LogFormatError: missing, truncated or corrupt file, or another format version.
        """
        path = Path(path)
        if not path.is_file():
            raise LogFormatError(path, "no such file")
        try:
            with np.load(path, allow_pickle=False) as npz:
                files = set(npz.files)
                if "meta" not in files:
                    raise LogFormatError(path, "no metadata: not a hybrid_impedance log")
                meta = json.loads(npz["meta"].tobytes().decode())
                version = meta.get("format_version")
                if version != LOG_FORMAT_VERSION:
                    raise LogFormatError(
                        path, f"format version {version!r}, this library reads version {LOG_FORMAT_VERSION}"
                    )
                missing = [a for a in _ARRAYS if a not in files]
                if missing:
                    raise LogFormatError(path, f"arrays missing: {missing}")
                arrays = {a: npz[a] for a in _ARRAYS}
                errors = {k.split("/", 1)[1]: npz[k] for k in files if k.startswith("errors/")}
                extras = {k.split("/", 1)[1]: npz[k] for k in files if k.startswith("extras/")}
        except LogFormatError:
            raise
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError, json.JSONDecodeError) as err:
            raise LogFormatError(path, f"truncated or corrupt file ({type(err).__name__}: {err})") from err
        T = arrays["t"].shape[0]
        bad = [a for a, arr in arrays.items() if arr.shape[:1] != (T,)]
        if bad:
            raise LogFormatError(path, f"arrays {bad} do not have {T} rows like 't'")
        meta.pop("format_version", None)
        return cls(**arrays, errors=errors, extras=extras, meta=meta)


def _jsonable(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return repr(obj)


class LogRecorder:
    """Accumulates rows during a run into preallocated arrays and builds the :class:`Log`
    (complete or partial). Memory: 8 bytes per logged number, allocated once per series.

    :meth:`record` writes one row straight into the arrays (nothing is copied on the way:
    the caller may reuse its buffers afterwards); :meth:`append` is the keyword form.
    A named series (``errors``/``extras``) appears at its first sample (earlier rows NaN),
    keeps NaN where a row lacks it, and must keep its shape.

    :meth:`record` keeps a *plan* per group (``errors``, ``extras``): the keys of the last row,
    the type of each value, the shapes of its arrays and the series they go to. A row with the
    same keys, types and shapes is written by the plan (the same stores as :meth:`put`'s, with
    the checks done once per row); any other row goes through :meth:`put` and makes a new plan.
    The plan copies arrays at once but holds Python floats and bools (immutable) back in a list
    and writes them, all rows in one go, at the next :meth:`build`, :meth:`put`, growth or new plan.
    """

    def __init__(self, nq: int, nv: int, k: int, meta: Mapping[str, Any], capacity: int = 1024):
        self.nq, self.nv, self.k = nq, nv, k
        self.meta = dict(meta)
        self.capacity = max(int(capacity), 1)
        self.n = 0
        self._shapes = {"t": (), "q": (nq,), "v": (nv,), "tau": (nv,), "tip_position": (3,), "tip_rotation": (3, 3),
                        "force": (k, 3), "force_true": (k, 3), "force_desired": (k, 3), "step_time": ()}
        self._errors: dict[str, np.ndarray] = {}
        self._extras: dict[str, np.ndarray] = {}
        self._plans: dict[tuple[int, bool], tuple] = {}  # (id(store), numeric_only) → plan
        self._blocks: dict[Any, tuple[np.ndarray, list[int]]] = {}  # packed steps' rows per layout
        self._alloc({name: np.full((self.capacity, *shape), np.nan) for name, shape in self._shapes.items()})

    def _alloc(self, core: dict[str, np.ndarray]) -> None:
        self._core = core
        (self._t, self._q, self._v, self._tau, self._tip_position, self._tip_rotation, self._force,
         self._force_true, self._force_desired, self._step_time) = (core[name] for name in _ARRAYS)

    def _grow(self) -> None:
        self._flush()
        self._blocks.clear()  # empty after the flush: remade at the new capacity
        self.capacity *= 2
        for store in (self._core, self._errors, self._extras):
            for key, arr in store.items():
                bigger = np.full((self.capacity, *arr.shape[1:]), np.nan)
                bigger[: arr.shape[0]] = arr
                store[key] = bigger
        self._plans.clear()  # they hold the old series
        self._alloc(self._core)

    def append(self, **values: Any) -> None:
        """Add a row given by keyword (the names of :class:`Log`'s arrays, ``errors``, ``extras``)."""
        errors = values.pop("errors", None) or {}
        extras = values.pop("extras", None) or {}
        self.record(*(values[name] for name in _ARRAYS), errors, extras)

    def record(self, t: float, q: Any, v: Any, tau: Any, tip_position: Any, tip_rotation: Any, force: Any,
               force_true: Any, force_desired: Any, step_time: float,
               errors: Mapping[str, Any] | None = None, extras: Mapping[str, Any] | None = None, *,
               numeric_extras: bool = False, packed: tuple | None = None) -> None:
        """Add a row (positional :meth:`append`); the values are written into the arrays directly.
        ``numeric_extras``: skip ``extras`` that are not numbers or arrays (solver objects etc.).
        ``packed``: the (layout, values) of a packed :class:`~hybrid_impedance.ControlStep` in place
        of ``errors`` and ``extras`` (its non-numeric extras are not logged)."""
        if self.n == self.capacity:
            self._grow()
        i = self.n
        if packed is not None:
            block = self._blocks.get(packed[0])
            if block is None:
                block = self._blocks[packed[0]] = self._new_block(packed[0])
            block[0][i] = packed[1]
            block[1].append(i)
        self._t[i] = t
        self._q[i] = q
        self._v[i] = v
        self._tau[i] = tau
        self._tip_position[i] = tip_position
        self._tip_rotation[i] = tip_rotation
        self._force[i] = force
        self._force_true[i] = force_true
        self._force_desired[i] = force_desired
        self._step_time[i] = step_time
        if errors:
            self._put_planned(self._errors, errors, i, False)
        if extras:
            self._put_planned(self._extras, extras, i, numeric_extras)
        self.n += 1

    def _put_planned(self, store: dict[str, np.ndarray], values: Mapping[str, Any], i: int,
                     numeric_only: bool) -> None:
        """:meth:`put` through the store's plan when ``values`` fits it, else :meth:`put` and a
        new plan from this row (the series then all exist)."""
        slot = (id(store), numeric_only)
        plan = self._plans.get(slot)
        if plan is not None:
            n, get_all, types, get_arrays, shapes, array_series, get_numbers, rows, others = plan
            if len(values) == n:
                try:
                    vals = get_all(values)
                except KeyError:
                    vals = None
                if vals is not None and tuple(map(type, vals)) == types:
                    arrays = get_arrays(values)
                    if tuple(map(_shape, arrays)) == shapes:
                        for _ in map(setitem, array_series, repeat(i), arrays):  # arr[i] = val, as put
                            pass
                        if rows is not None:  # immutable: written at the next flush
                            rows.append(i)
                            rows.numbers.extend(get_numbers(values))
                        if others:
                            self._put(store, {key: values[key] for key in others}, i, numeric_only)
                        return
            _flush(plan)
        self._put(store, values, i, numeric_only)
        self._plans[slot] = _make_plan(store, values, numeric_only)

    def _flush(self) -> None:
        """Write the Python numbers the plans hold back, and the packed rows, into their series."""
        for plan in self._plans.values():
            _flush(plan)
        for layout, (block, rows) in self._blocks.items():
            if rows:
                index = np.array(rows, dtype=np.intp)
                for store, items in ((self._errors, layout.errors), (self._extras, layout.extras)):
                    for key, start, shape, kind in items:
                        if kind != "object":
                            size = int(np.prod(shape, dtype=np.int64))
                            store[key][index] = block[index, start : start + size].reshape(len(rows), *shape)
                rows.clear()

    def _new_block(self, layout: Any) -> tuple[np.ndarray, list[int]]:
        """(rows (capacity, layout.size), indices of the rows not yet written to their series) for the
        packed steps of ``layout``; its series are made here (NaN), in the layout's order, as
        :meth:`put` would at their first sample."""
        for store, items in ((self._errors, layout.errors), (self._extras, layout.extras)):
            for key, _, shape, kind in items:
                if kind == "object":
                    continue
                series = store.get(key)
                if series is None:
                    store[key] = np.full((self.capacity, *shape), np.nan)
                elif series.shape[1:] != tuple(shape):
                    raise ValueError(f"series {key!r} changed shape from {series.shape[1:]} to {tuple(shape)}")
        return np.empty((self.capacity, layout.size)), []

    def put(self, store: dict[str, np.ndarray], values: Mapping[str, Any], i: int,
            numeric_only: bool = False) -> None:
        """Write the named series ``values`` into row ``i`` of ``store`` (``self._errors`` or
        ``self._extras``). ``numeric_only``: skip values that are not numbers or arrays (as
        :class:`~hybrid_impedance.sim.Simulator` does for ``extras``)."""
        self._flush()
        self._put(store, values, i, numeric_only)

    def _put(self, store: dict[str, np.ndarray], values: Mapping[str, Any], i: int,
             numeric_only: bool = False) -> None:
        """:meth:`put` without the flush."""
        for key, val in values.items():
            tv = type(val)
            # fast paths: a Python number or a float array of the series' shape
            if tv is float or tv is int or tv is bool:
                series = store.get(key)
                if series is not None and series.ndim == 1:
                    series[i] = val
                    continue
            elif tv is np.ndarray:
                series = store.get(key)
                if series is not None and series.shape[1:] == val.shape:
                    series[i] = val
                    continue
            elif numeric_only and not isinstance(val, _NUMERIC):
                continue
            arr = np.asarray(val, dtype=float)
            series = store.get(key)
            if series is None:
                series = store[key] = np.full((self.capacity, *arr.shape), np.nan)  # earlier rows: NaN
            if series.shape[1:] != arr.shape:
                raise ValueError(f"series {key!r} changed shape from {series.shape[1:]} to {arr.shape}")
            series[i] = arr

    def build(self, status: str = "complete") -> Log:
        """The :class:`Log` of the rows so far (copies; recording may go on)."""
        self._flush()
        T = self.n
        meta = {**self.meta, "status": status, "samples": T}
        core = {name: self._core[name][:T].copy() for name in _ARRAYS}
        return Log(
            **core,
            errors={k: v[:T].copy() for k, v in self._errors.items()},
            extras={k: v[:T].copy() for k, v in self._extras.items()},
            meta=meta,
        )


def _getter(keys: list[str]) -> Callable[[Mapping[str, Any]], tuple]:
    """``values → tuple(values[k] for k in keys)`` in one C call (``itemgetter`` returns a bare
    value for one key)."""
    if len(keys) >= 2:
        return itemgetter(*keys)
    if keys:
        key = keys[0]
        return lambda values: (values[key],)
    return lambda values: ()


def _make_plan(store: dict[str, np.ndarray], values: Mapping[str, Any], numeric_only: bool) -> tuple:
    """Plan of :meth:`LogRecorder._put_planned` for rows like ``values``, made right after ``put``
    wrote them (so each numeric key has its series, of the value's shape).

    Returns:
        (number of keys, getter of all values, their types, getter of the arrays, their shapes,
        their series, getter of the floats and bools, their :class:`_HeldRows` (``None`` if
        there are none), the other keys), the others being values that ``put`` converts (ints,
        lists, NumPy scalars, ...): they still go through ``put``.
    """
    keys = list(values)
    types, arrays, shapes, array_series, numbers, number_series, others = [], [], [], [], [], [], []
    for key in keys:
        val = values[key]
        tv = type(val)
        types.append(tv)
        arr = store.get(key)
        if tv in _HELD and arr is not None and arr.ndim == 1:
            numbers.append(key)
            number_series.append(arr)
        elif tv is np.ndarray and arr is not None and arr.shape[1:] == val.shape:
            arrays.append(key)
            shapes.append(val.shape)
            array_series.append(arr)
        elif not (numeric_only and not isinstance(val, _NUMERIC)):  # a skipped value just keeps its type
            others.append(key)
    rows = _HeldRows(number_series) if numbers else None
    return (len(keys), _getter(keys), tuple(types), _getter(arrays), tuple(shapes), tuple(array_series),
            _getter(numbers), rows, tuple(others))


class _HeldRows(list):
    """Row indices of a plan whose Python numbers (``numbers``, flat, row after row) are not yet in
    their ``series`` (one per number of a row). Floats are not tracked by the garbage collector,
    so holding them back costs no collections."""

    def __init__(self, series: list[np.ndarray]) -> None:
        super().__init__()
        self.series = series
        self.numbers: list[float | bool] = []


def _flush(plan: tuple) -> None:
    """Write a plan's held-back numbers: ``series[rows] = numbers`` per series, through one float
    array (each number converted as ``series[i] = number`` would)."""
    rows = plan[7]
    if rows:
        block = np.array(rows.numbers, dtype=float).reshape(len(rows), len(rows.series))
        index = np.array(rows, dtype=np.intp)
        for j, arr in enumerate(rows.series):
            arr[index] = block[:, j]
        rows.clear()
        rows.numbers.clear()
