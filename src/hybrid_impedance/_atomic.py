"""Atomic file writes (a temporary file in the same folder, fsync, then rename) and strict JSON.

Every JSON text the library writes goes through :func:`json_dumps` (or :func:`write_json`): it parses
with a strict parser, since a non-finite number (NaN, ±inf: a criterion without a bound, a value a run
could not measure) is written as ``null``, never as the ``NaN``/``Infinity`` tokens JSON does not have.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["atomic_write", "json_dumps", "json_safe", "write_json"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "wb", **kw) -> Iterator[IO]:
    """Open a temporary file next to ``path``; on success it replaces ``path`` atomically.

    A reader never sees a half-written file, and an interrupted write leaves
    the previous file (if any) intact. The file gets the usual permissions
    (0o666 minus the umask), not ``mkstemp``'s 0o600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **kw) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def json_safe(obj: Any, default: Callable[[Any], Any] | None = None) -> Any:
    """A copy of ``obj`` that strict JSON can hold, converted recursively.

    Non-finite floats (Python's and NumPy's: NaN, ±inf) become ``None``; NumPy scalars become Python
    numbers, NumPy arrays and tuples become lists (their elements converted too), paths become strings,
    mapping keys that are NumPy scalars become Python ones. Any other object goes to ``default`` (whose
    result is converted in turn) or, without one, is left for ``json`` to refuse.
    """
    if obj is None or isinstance(obj, (str, bool, int)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.generic):
        return json_safe(obj.item(), default)
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist(), default)
    if isinstance(obj, Mapping):
        return {(k.item() if isinstance(k, np.generic) else k): json_safe(v, default) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v, default) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if default is not None:
        return json_safe(default(obj), default)
    return obj


def json_dumps(obj: Any, *, default: Callable[[Any], Any] | None = None, **kw: Any) -> str:
    """``json.dumps`` of :func:`json_safe` ``(obj, default)`` with ``allow_nan=False``: the text parses
    with a strict parser (no ``NaN``/``Infinity``; a non-finite number reads back as ``null``).

    Raises:
        TypeError: an object neither JSON nor ``default`` can convert.
    """
    return json.dumps(json_safe(obj, default), allow_nan=False, **kw)


def write_json(path: str | os.PathLike[str], obj: Any, *, indent: int | None = 2) -> Path:
    """Write :func:`json_dumps` ``(obj)`` to ``path`` atomically (UTF-8, a final newline).

    Returns:
        The path written.
    """
    path = Path(path)
    text = json_dumps(obj, indent=indent)
    with atomic_write(path, "w", encoding="utf-8") as fh:
        fh.write(text + "\n")
    return path
