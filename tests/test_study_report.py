"""A study's HTML report (hybrid_impedance.study.report) on synthetic rows: no simulation.

The synthetic study: criterion ``force_error_rms`` = K_F · stiffness · (1 + 0.1 · seed) on a 3 × 4 × 2 grid
(K_F, stiffness, control_rate) with seeds 0, 1, 2, so the median over the seeds is K_F · stiffness · 1.1;
a run passes when its value is < 2.3e4. One value is NaN, one point's runs all raised, one seed of another
point raised (with ``<b>`` in its message).
"""

from __future__ import annotations

import base64
import math
import re
import statistics
from pathlib import Path

import numpy as np
import pytest

from hybrid_impedance._atomic import write_json
from hybrid_impedance.errors import InvalidParameter
from hybrid_impedance.study import Row, StudySpec, bounds, load_rows, write_row
from hybrid_impedance.study import report as rp

SPEC = {"name": "demo <i>", "scenario": "exhic_line", "seeds": 3, "metrics": ["force_error_rms", "settle_time"],
        "parameters": {"gains.K_F": [0.5, 1, 2], "stiffness": {"low": 1e4, "high": 1e6, "num": 4, "log": True},
                       "control_rate": [250, 1000]}}
STIFF = np.geomspace(1e4, 1e6, 4)
PASS_BELOW = 2.3e4
NAN_AT = ({"gains.K_F": 0.5, "stiffness": 1e4, "control_rate": 250}, 2)  # force_error_rms NaN (not raised)
ALL_RAISED = {"gains.K_F": 2, "stiffness": 1e6, "control_rate": 250}
ONE_RAISED = ({"gains.K_F": 1, "stiffness": 1e4, "control_rate": 1000}, 0)
BOLD = "SolverError: the QP <b>exploded</b> & stopped"
PNG = b"\x89PNG\r\n\x1a\n"


def synthetic_study(folder: Path, report: dict | None = None, seeds: int = 3) -> tuple[StudySpec, list[Row]]:
    """Write the synthetic study (study.json and its rows) into ``folder``; returns the spec and the rows."""
    spec = StudySpec.from_dict({**SPEC, "seeds": seeds, "report": report or {}})
    write_json(folder / "study.json", spec.to_dict())
    for run in spec.runs():
        p, s = run.params, run.seed
        value = p["gains.K_F"] * p["stiffness"] * (1 + 0.1 * s)
        error = None
        if all(p[k] == v for k, v in ALL_RAISED.items()):
            error = f"InvalidParameter: stiffness = {p['stiffness']:g} is invalid at seed {s}"
        elif (p, s) == ONE_RAISED:
            error = BOLD
        if (p, s) == NAN_AT:
            value = math.nan
        crit = {"force_error_rms": math.nan if error else value, "settle_time": math.nan if error else 0.1 + s}
        write_row(folder, Row(key=run.key, params=p, seed=s, criteria=crit,
                              passed=None if error else bool(value < PASS_BELOW), wall_time=0.5 + 0.25 * s,
                              error=error))
    return spec, load_rows(folder)


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> tuple[Path, StudySpec, list[Row]]:
    folder = tmp_path_factory.mktemp("study")
    spec, rows = synthetic_study(folder)
    return folder, spec, rows


@pytest.fixture(scope="module")
def page(study) -> str:
    folder, _, _ = study
    path = rp.write_report(folder)
    assert path == folder / "report.html"
    return path.read_text(encoding="utf-8")


def _reference(rows, criterion, x, y, where=lambda p: True):
    """The median over every finished row at each (y, x), by brute force (NaN: none)."""
    xs = sorted({r.params[x] for r in rows})
    ys = sorted({r.params[y] for r in rows})
    Z = np.full((len(ys), len(xs)), np.nan)
    for i, yv in enumerate(ys):
        for j, xv in enumerate(xs):
            vals = [r.criteria[criterion] for r in rows if r.params[x] == xv and r.params[y] == yv
                    and where(r.params) and r.error is None and not math.isnan(r.criteria[criterion])]
            if vals:
                Z[i, j] = statistics.median(vals)
    return np.array(xs, float), np.array(ys, float), Z


def test_grid_is_the_median_over_seeds(study):
    _, _, rows = study
    xs, ys, Z = rp.grid(rows, "stiffness", "gains.K_F", "force_error_rms", facet="control_rate", facet_value=250)
    np.testing.assert_allclose(xs, STIFF)
    np.testing.assert_array_equal(ys, [0.5, 1.0, 2.0])
    assert Z.shape == (3, 4)
    expected = np.outer(ys, xs) * 1.1
    expected[0, 0] = 0.5 * 1e4 * (1.0 + 1.1) / 2  # seed 2 is NaN there: the median of seeds 0 and 1
    expected[2, 3] = np.nan  # every run raised
    np.testing.assert_allclose(Z, expected, rtol=1e-12)

    _, _, Z1000 = rp.grid(rows, "stiffness", "gains.K_F", "force_error_rms", facet="control_rate", facet_value=1000)
    assert Z1000[1, 0] == pytest.approx(1e4 * (1.1 + 1.2) / 2)  # seed 0 raised: seeds 1 and 2
    assert Z1000[2, 3] == pytest.approx(2e6 * 1.1) and Z1000[0, 0] == pytest.approx(0.5e4 * 1.1)

    # no facet: the median over the seeds and both control rates, as a brute-force reference has it
    xs, ys, Z = rp.grid(rows, "stiffness", "gains.K_F", "force_error_rms")
    np.testing.assert_allclose(Z, _reference(rows, "force_error_rms", "stiffness", "gains.K_F")[2], rtol=1e-12)
    assert Z[0, 0] == pytest.approx(0.5e4 * 1.1)  # median of 1.0, 1.1 (rate 250) and 1.0, 1.1, 1.2 (rate 1000)
    assert Z[2, 3] == pytest.approx(2e6 * 1.1)  # rate 1000's runs only
    _, _, Zmax = rp.grid(rows, "stiffness", "gains.K_F", "force_error_rms", reduce="max")
    assert Zmax[0, 0] == pytest.approx(0.5e4 * 1.2)
    # axes the other way round: the transpose
    _, _, ZT = rp.grid(rows, "gains.K_F", "stiffness", "force_error_rms")
    np.testing.assert_array_equal(ZT, Z.T)


def test_pass_fraction_counts_raised_runs_as_not_passed(study):
    _, _, rows = study
    _, _, F = rp.pass_fraction(rows, "stiffness", "gains.K_F", facet="control_rate", facet_value=250)
    assert F.shape == (3, 4)
    assert F[2, 0] == pytest.approx(2 / 3)  # K_F 2, 1e4: 2.0e4 and 2.2e4 pass, 2.4e4 does not
    assert F[0, 0] == pytest.approx(2 / 3)  # K_F 0.5, 1e4: the run whose value is NaN did not pass
    assert F[1, 0] == 1.0 and F[0, 1] == 0.0  # 1e4 · (1, 1.1, 1.2) all pass; 2.32e4 · (…) none
    assert F[2, 3] == 0.0  # every run raised: none passed (not NaN: the runs exist)
    assert F[1, 3] == 0.0
    _, _, F1000 = rp.pass_fraction(rows, "stiffness", "gains.K_F", facet="control_rate", facet_value=1000)
    assert F1000[1, 0] == pytest.approx(2 / 3)  # seed 0 raised, seeds 1 and 2 passed
    _, _, Fall = rp.pass_fraction(rows, "stiffness", "gains.K_F")
    assert Fall[2, 0] == pytest.approx(4 / 6) and Fall[1, 0] == pytest.approx(5 / 6)
    assert np.all((Fall >= 0) & (Fall <= 1))
    # a cell without any row is NaN, not 0
    some = [r for r in rows if not (r.params["gains.K_F"] == 0.5 and r.params["stiffness"] == STIFF[1])]
    _, _, Fsome = rp.pass_fraction(some, "stiffness", "gains.K_F")
    assert math.isnan(Fsome[0, 1]) and np.isfinite(np.delete(Fsome.ravel(), 1)).all()


def test_grid_validates_its_inputs(study):
    _, _, rows = study
    with pytest.raises(InvalidParameter, match="force_error_rms"):
        rp.grid(rows, "stiffness", "gains.K_F", "nope")
    with pytest.raises(InvalidParameter, match="control_rate"):
        rp.grid(rows, "stiff", "gains.K_F", "force_error_rms")
    with pytest.raises(InvalidParameter):
        rp.grid(rows, "stiffness", "stiffness", "force_error_rms")
    with pytest.raises(InvalidParameter, match="facet_value"):
        rp.grid(rows, "stiffness", "gains.K_F", "force_error_rms", facet="control_rate")
    with pytest.raises(InvalidParameter, match="median"):
        rp.grid(rows, "stiffness", "gains.K_F", "force_error_rms", reduce="mode")
    xs, ys, Z = rp.grid([], "a", "b", "c")
    assert xs.size == ys.size == 0 and Z.shape == (0, 0)


def test_default_axes_and_facets(study):
    _, spec, rows = study
    assert rp.choose_axes(spec, rows) == ("stiffness", "gains.K_F", "control_rate")  # 4, 3, 2 values
    assert rp.choose_axes(spec, []) == ("stiffness", "gains.K_F", "control_rate")  # from the spec alone
    two = StudySpec.from_dict({**SPEC, "parameters": {k: SPEC["parameters"][k] for k in ("gains.K_F",
                                                                                      "control_rate")}})
    assert rp.choose_axes(two, []) == ("gains.K_F", "control_rate", None)
    named = StudySpec.from_dict({**SPEC, "report": {"x": "control_rate", "facet": "gains.K_F"}})
    assert rp.choose_axes(named, rows) == ("control_rate", "stiffness", "gains.K_F")
    off = StudySpec.from_dict({**SPEC, "report": {"facet": ""}})
    assert rp.choose_axes(off, rows) == ("stiffness", "gains.K_F", None)
    with pytest.raises(InvalidParameter, match=r"report\.y"):
        rp.choose_axes(StudySpec.from_dict({**SPEC, "report": {"y": "K_F"}}), rows)
    with pytest.raises(InvalidParameter, match=r"report\.y"):
        rp.choose_axes(StudySpec.from_dict({**SPEC, "report": {"x": "stiffness", "y": "stiffness"}}), rows)
    np.testing.assert_array_equal(rp.distinct_values(rows, "control_rate"), [250.0, 1000.0])
    assert list(rp.distinct_values([Row("k", {"c": "b"}, 0), Row("j", {"c": "a"}, 0)], "c")) == ["a", "b"]


def test_log_decisions():
    assert rp.log_axis([1e4, 1e5, 1.01e6])
    assert not rp.log_axis([1e4, 1e6])  # exactly 2 decades: linear ...
    assert rp.log_axis([1e4, 1e6], spaced_log=True)  # ... unless the spec spaces it logarithmically
    assert not rp.log_axis([0.0, 1.0, 1e6]) and not rp.log_axis([-1e6, -1.0])
    assert not rp.log_axis(["a", "b"]) and not rp.log_axis([5.0], spaced_log=True)
    assert rp.log_colour([1.0, 1e3, math.nan])
    assert not rp.log_colour([1.0, 50.0])
    assert rp.log_colour([1.0, 50.0], requested=True)
    assert rp.log_colour([0.0, 1.0, 1e6], requested=True)  # asked for: the value ≤ 0 at the lowest colour
    assert not rp.log_colour([0.0, 1.0, 1e6])  # not by itself
    assert not rp.log_colour([0.0, -1.0], requested=True)  # no value > 0
    assert not rp.log_colour([1.0, 1e6], requested=False)
    assert not rp.log_colour([math.nan, math.nan])


def _table(text: str) -> str:
    m = re.search(r'<table id="rows">(.*?)</table>', text, re.S)
    assert m is not None
    return m.group(1)


def _images(text: str) -> list[tuple[str, int, bytes]]:
    out = []
    for tag in re.findall(r"<img [^>]*>", text):
        kind = re.search(r'data-kind="(\w+)"', tag).group(1)
        panels = int(re.search(r'data-panels="(\d+)"', tag).group(1))
        data = base64.b64decode(re.search(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', tag).group(1),
                                validate=True)
        out.append((kind, panels, data))
    return out


def test_page_holds_the_rows_and_their_errors(study, page):
    _, _, rows = study
    table = _table(page)
    body = table.split("<tbody>", 1)[1]
    assert body.count("<tr ") == len(rows) == 72
    assert body.count('<tr class="failed">') == sum(r.failed for r in rows) == 4
    for r in rows:
        assert f">{r.key}<" in table
    for msg in {r.error for r in rows if r.error}:
        assert msg.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;") in table
    assert "&lt;b&gt;exploded&lt;/b&gt; &amp; stopped" in page
    assert "<b>" not in page and "<i>" not in page  # every string from the rows and the spec is escaped
    assert "demo &lt;i&gt;" in page
    assert f"<td>{2.2e6:.4g}</td>" in table  # the criteria as %.4g
    # the header: runs, finished, raised, passed fraction, wall time, throughput
    summary = re.search(r'<table class="summary" id="summary">(.*?)</table>', page, re.S).group(1)
    passed = sum(r.passed is True for r in rows)
    assert "72 planned, 72 written: 68 finished, 4 raised" in summary
    assert f"{passed} of 72 ({100 * passed / 72:.1f}%)" in summary
    total = sum(r.wall_time for r in rows)
    assert f"{total:.4g} s in all, median 0.75 s" in summary
    assert f"{72 / (total / 60):.4g} runs per minute" in summary
    # offline: no address, script or stylesheet outside the file
    assert not re.search(r"https?://|<script|<link|@import|url\(", page)


def test_page_images_are_pngs_one_panel_per_facet(page):
    images = _images(page)
    assert all(data.startswith(PNG) and len(data) > 1000 for _, _, data in images)
    kinds = [(k, n) for k, n, _ in images]
    # two criteria × one figure of 2 facet panels, the pass map (2 panels), two distribution figures
    assert kinds == [("heatmap", 2), ("heatmap", 2), ("pass", 2), ("distribution", 1), ("distribution", 1)]
    assert "log colour scale" in page  # force_error_rms spans > 2 decades
    assert "linear colour scale" in page  # settle_time: 0.1 … 2.1
    assert "theory bound" not in page


def test_distributions_split_beyond_max_groups(tmp_path):
    spec = StudySpec.from_dict({"name": "many", "scenario": "exhic_line", "seeds": 2,
                                "parameters": {"stiffness": {"low": 1.0, "high": 2.0, "num": 90}}})
    rows = [Row(r.key, r.params, r.seed, {"e": r.params["stiffness"] + r.seed}, passed=True) for r in spec.runs()]
    images = _images(rp.render_report(spec, rows))
    dists = [n for k, n, _ in images if k == "distribution"]
    assert len(dists) == math.ceil(90 / rp.MAX_GROUPS) == 3
    assert [k for k, _, _ in images].count("heatmap") == 1  # one parameter: a profile
    one_seed = rp.render_report(spec, [r for r in rows if r.seed == 0])
    assert 'data-kind="distribution"' not in one_seed and "One seed" in one_seed


def test_overlay_is_drawn_and_an_unknown_one_refused(study, monkeypatch):
    _, _, rows = study
    calls = []

    def bound(s, x, y, facet):
        calls.append((s.report["x"], s.report["y"], x.shape, facet))
        return x * y / 2e5  # crosses 1 inside the panels

    monkeypatch.setitem(bounds.OVERLAYS, "_test_bound", bound)
    with_bound = StudySpec.from_dict({**SPEC, "report": {"overlay": "_test_bound"}})
    text = rp.render_report(with_bound, rows)
    assert "theory bound" in text
    # every map panel (2 criteria + the pass map) × 2 facets, on the resolved axes
    assert len(calls) == 6 and {c[3] for c in calls} == {250.0, 1000.0}
    assert all(c[:2] == ("stiffness", "gains.K_F") and c[2][0] > 10 and c[2][1] > 10 for c in calls)
    monkeypatch.delitem(bounds.OVERLAYS, "_test_bound")
    with pytest.raises(InvalidParameter, match=re.escape(str(sorted(bounds.OVERLAYS)))):
        rp.render_report(with_bound, rows)
    assert "_test_bound" not in bounds.OVERLAYS


def test_report_options_are_validated(study):
    _, _, rows = study
    with pytest.raises(InvalidParameter, match="overlay"):
        rp.render_report(StudySpec.from_dict({**SPEC, "report": {"colour": "red"}}), rows)
    with pytest.raises(InvalidParameter, match=r"report\.criterion"):
        rp.render_report(StudySpec.from_dict({**SPEC, "report": {"criterion": "nope"}}), rows)
    assert rp.criteria_of(StudySpec.from_dict({**SPEC, "report": {"criterion": "settle_time"}}), rows) == [
        "settle_time", "force_error_rms"]


def test_a_folder_without_study_json_is_refused(tmp_path):
    with pytest.raises(InvalidParameter, match=r"study\.json"):
        rp.write_report(tmp_path)
    (tmp_path / "study.json").write_text("not json")
    with pytest.raises(InvalidParameter, match=r"study\.json"):
        rp.write_report(tmp_path)
    assert not (tmp_path / "report.html").exists()


def test_report_of_a_study_without_rows_and_a_chosen_out(tmp_path):
    spec = StudySpec.from_dict(SPEC)
    write_json(tmp_path / "study.json", spec.to_dict())
    out = rp.write_report(tmp_path, out=tmp_path / "sub" / "r.html")
    text = out.read_text()
    assert out == tmp_path / "sub" / "r.html" and "72 planned, 0 written" in text
    assert "<img" not in text and _table(text).split("<tbody>", 1)[1].count("<tr ") == 0
