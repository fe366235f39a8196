"""Valid JSON (issue 19, point 5): every JSON text the library writes parses with a strict parser.

No ``NaN`` nor ``Infinity`` token: a criterion without a bound has ``"limit": null``, a value a run could
not measure ``"value": null``. The writers: ``run --json`` and ``demo`` (the criteria summary,
``ScenarioResult.to_json``), ``fuzz --json`` (the rows) and the metadata inside a saved log (``Log.save``).
All of them go through ``hybrid_impedance._atomic.json_dumps``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import hybrid_impedance as hi
from hybrid_impedance import scenarios
from hybrid_impedance._atomic import json_dumps, json_safe, write_json
from hybrid_impedance.cli import main
from hybrid_impedance.scenarios import core

PROBE = "_strict_json_probe"


def strict_loads(text: str):
    """``json.loads`` that raises on the ``NaN``/``Infinity``/``-Infinity`` tokens strict JSON lacks."""

    def refuse(token: str):
        raise ValueError(f"non-standard JSON constant {token}")

    return json.loads(text, parse_constant=refuse)


def test_the_strict_parser_and_the_helper_bite():
    data = {"limit": math.inf, "value": math.nan}
    plain = json.dumps(data)  # what the library wrote before
    assert "Infinity" in plain and "NaN" in plain
    with pytest.raises(ValueError, match="Infinity"):
        strict_loads(plain)
    assert strict_loads(json_dumps(data)) == {"limit": None, "value": None}


def test_json_safe_converts_numpy_and_nested_values():
    data = {
        "arr": np.array([[1.0, np.nan], [np.inf, -2.5]]),
        "f64": np.float64(-np.inf), "f32": np.float32(0.5), "i": np.int64(3), "b": np.bool_(True),
        "tuple": (1.0, float("nan"), (np.inf,)), "path": Path("a/b"), np.int64(7): [np.float32(np.nan)],
        "ok": [0, -1.25, "text", None, False],
    }
    back = strict_loads(json_dumps(data))
    assert back == {
        "arr": [[1.0, None], [None, -2.5]], "f64": None, "f32": 0.5, "i": 3, "b": True,
        "tuple": [1.0, None, [None]], "path": "a/b", "7": [None], "ok": [0, -1.25, "text", None, False],
    }
    assert type(json_safe(np.int64(3))) is int and type(json_safe(np.bool_(False))) is bool
    with pytest.raises(TypeError):  # an object JSON cannot hold and no default for it
        json_dumps({"x": object()})
    assert strict_loads(json_dumps({"x": {1, 2}}, default=sorted)) == {"x": [1, 2]}


def test_write_json_writes_strict_text(tmp_path):
    path = write_json(tmp_path / "sub" / "d.json", {"limit": np.inf, "v": [np.nan, 1.0]})
    text = path.read_text(encoding="utf-8")
    assert text.endswith("\n") and strict_loads(text) == {"limit": None, "v": [None, 1.0]}


@pytest.fixture
def probe(monkeypatch):
    """A short static push (0.3 s: its steady criterion has no sample, NaN) with a reported-only criterion
    (limit inf), registered as :data:`PROBE` for this test only."""
    scenarios.names()  # the registry is loaded before the probe joins it

    def builder(robot=None, q0=None, controller=None, **kw):
        sc = scenarios.build("static_push", robot=robot, q0=q0, controller=controller, duration=0.3)
        inner = sc.evaluate
        sc.evaluate = lambda log, s, others: [*inner(log, s, others),
                                              core.Criterion("reported", 1.5, math.inf, unit="N")]
        sc.params = {**sc.params, "unbounded": math.inf, "gains": np.array([1.0, np.nan])}
        return sc

    monkeypatch.setitem(core._REGISTRY, PROBE, core._Entry(builder, "test", "strict JSON probe"))
    return PROBE


def check_summary(data: dict) -> None:
    crit = data["criteria"]
    assert crit["reported"]["limit"] is None and crit["reported"]["value"] == 1.5 and crit["reported"]["passed"]
    assert crit["force_error_max"]["value"] is None and crit["force_error_max"]["passed"] is False
    assert crit["force_error_max"]["limit"] == pytest.approx(0.2)
    assert data["passed"] is False
    assert data["params"]["unbounded"] is None and data["params"]["gains"] == [1.0, None]


def check_log_meta(path: Path) -> None:
    with np.load(path) as npz:
        meta = strict_loads(npz["meta"].tobytes().decode())
    assert meta["params"]["unbounded"] is None and meta["params"]["gains"] == [1.0, None]
    loaded = hi.Log.load(path)  # the reader takes null where it read inf before
    assert loaded.meta["params"]["unbounded"] is None and len(loaded) == 150


def test_run_json_and_its_log_are_strict(probe, tmp_path, capsys):
    out, log = tmp_path / "m.json", tmp_path / "l.npz"
    assert main(["run", probe, "--json", str(out), "--log", str(log), "--no-progress"]) == 1  # NaN fails
    assert "(<= inf)" in capsys.readouterr().out  # the text summary still shows the bound
    check_summary(strict_loads(out.read_text(encoding="utf-8")))
    check_log_meta(log)


def test_demo_metrics_and_log_are_strict(probe, tmp_path, monkeypatch):
    from hybrid_impedance import cli

    monkeypatch.setattr(cli, "DEMO_SCENARIO", probe)
    assert main(["demo", "--out", str(tmp_path)]) == 1
    check_summary(strict_loads((tmp_path / f"{probe}.json").read_text(encoding="utf-8")))
    check_log_meta(tmp_path / f"{probe}.npz")


def test_fuzz_json_is_strict(tmp_path):
    out = tmp_path / "fuzz.json"
    main(["fuzz", "--states", "6", "--robots", "planar_3r", "--controllers", "exhic", "--json", str(out)])
    (row,) = strict_loads(out.read_text(encoding="utf-8"))
    assert row["controller"] == "exhic" and row["states"] == 6
    assert row["mass_ratio"] == [None, None]  # NaN for a controller without estimates


def test_log_meta_round_trip_and_older_logs(planar, tmp_path):
    meta = {"limit": math.inf, "nan": np.float32(np.nan), "arr": np.array([1.0, -np.inf]), "path": Path("x")}
    log = hi.Simulator(planar).run(hi.GravityCompensation(planar), np.zeros(3), duration=0.02, progress=False,
                                   meta=meta)
    path = log.save(tmp_path / "log.npz")
    with np.load(path) as npz:
        payload = {k: npz[k] for k in npz.files}
    raw = strict_loads(payload["meta"].tobytes().decode())
    assert raw["limit"] is None and raw["nan"] is None and raw["arr"] == [1.0, None] and raw["path"] == "x"
    back = hi.Log.load(path)
    assert back.meta["limit"] is None and back.meta["arr"] == [1.0, None] and back.meta["robot"] == "planar_3r"
    # a log written before (NaN/Infinity tokens in its metadata) still loads
    old = {**raw, "limit": math.inf, "nan": math.nan}
    payload["meta"] = np.frombuffer(json.dumps(old).encode(), dtype=np.uint8)
    np.savez(tmp_path / "old.npz", **payload)
    older = hi.Log.load(tmp_path / "old.npz")
    assert older.meta["limit"] == math.inf and math.isnan(older.meta["nan"])
