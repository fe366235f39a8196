"""The fuzz command: seeded random, singular and faulty states through every controller family."""

from __future__ import annotations

import json

import numpy as np
import pytest

import hybrid_impedance as hi
from hybrid_impedance.cli import main
from hybrid_impedance.scenarios import fuzz as F


def test_states_cover_what_the_issue_lists():
    robot = hi.load_robot("panda")
    sing = F.singular_postures("panda")
    assert sing  # the wrist and elbow singularities exist within the Panda's limits
    for q in sing:
        assert np.all(q >= robot.q_min) and np.all(q <= robot.q_max)
        assert np.linalg.svd(robot.state(q).tip_jacobian, compute_uv=False)[-1] < 1e-6
    states = list(F.fuzz_states(robot, 2000, seed=3, singular=sing))
    t = np.array([s[0] for s in states])
    q = np.array([s[1] for s in states])
    v = np.array([s[2] for s in states])
    f = [s[3] for s in states]
    assert np.all(np.diff(t) >= 0.0) and np.any(np.diff(t) == 0.0) and np.any(np.diff(t) >= 1.0)
    assert np.all(q >= robot.q_min) and np.all(q <= robot.q_max)
    ratio = np.abs(v) / robot.v_max
    assert ratio.max() <= 1.5 and ratio.max() > 1.45  # up to 1.5 v_max
    near = np.min(np.minimum(q - robot.q_min, robot.q_max - q), axis=1) <= 1e-4 + 1e-12
    assert 0.1 < near.mean() < 0.4  # one in eight by construction, plus singular postures on a limit
    assert sum(any(np.array_equal(qi, s) for s in sing) for qi in q) > 150  # exact singular postures
    missing = sum(x is None for x in f)
    nan = sum(x is not None and np.isnan(x).any() for x in f)
    inf = sum(x is not None and np.isinf(x).any() for x in f)
    assert missing > 50 and nan > 100 and inf > 50
    again = list(F.fuzz_states(robot, 50, seed=3, singular=sing))  # seeded: the same states
    assert all(np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2]) for a, b in zip(states, again, strict=False))


@pytest.mark.parametrize("family", F.FAMILIES)
def test_every_family_survives_the_fuzz_on_the_planar_arm(family):
    row = F.fuzz("planar_3r", family, 60, seed=1)
    assert row.states == 60 and row.non_finite == 0 and row.foreign == 0, row.first_foreign
    assert row.tau_ratio_max <= 1.0  # saturation (the default) and the torque rows
    assert row.saturated + row.softened > 0  # the states do press the limits
    if family == "adaptive":  # the estimates stay within EstimateBounds' masses
        assert 0.2 - 1e-12 <= row.mass_ratio[0] <= row.mass_ratio[1] <= 5.0 + 1e-12
    else:
        assert np.isnan(row.mass_ratio[0])


def test_fuzz_command_prints_the_table_and_writes_json(tmp_path, capsys):
    out = tmp_path / "fuzz.json"
    code = main(["fuzz", "--states", "20", "--robots", "planar_3r", "--controllers", "exhic", "ahic",
                 "--json", str(out)])
    assert code == 0
    text = capsys.readouterr().out
    assert "non-finite" in text and "exhic" in text and "ahic" in text
    rows = json.loads(out.read_text())
    assert [r["controller"] for r in rows] == ["exhic", "ahic"] and all(r["states"] == 20 for r in rows)
    with pytest.raises(hi.InvalidParameter, match="controller"):
        F.fuzz("planar_3r", "nope", 5)
    with pytest.raises(hi.InvalidParameter, match="states"):
        F.fuzz("planar_3r", "exhic", 0)


@pytest.mark.slow
@pytest.mark.parametrize("robot", F.ROBOTS)
@pytest.mark.parametrize("family", F.FAMILIES)
def test_ten_thousand_fuzz_states_give_safe_torques(family, robot):
    """Issue "Torques a real arm can take", point 5: 10⁴ fuzz states per controller and robot, saturation on (the
    default): no non-finite torque, no exception that is not the library's, |τ| ≤ τ_max."""
    row = F.fuzz(robot, family, 10_000, seed=7)
    assert row.non_finite == 0 and row.foreign == 0, row.first_foreign
    assert row.tau_ratio_max <= 1.0
    assert row.saturated + row.softened > 0  # the states did press the limits


_DIGEST = """
import hashlib, sys
from hybrid_impedance.scenarios import fuzz as F
R = F.load_robot("panda")
h = hashlib.sha256()
c = F.controller_for(sys.argv[1], R)
for s in F.fuzz_states(R, 40, 3, F.singular_postures("panda")):
    h.update(c.compute(*s).tobytes())
print(h.hexdigest())
"""


@pytest.mark.parametrize("family", ["ahic", "ahic_self_motion"])
def test_bound_active_steps_are_bit_identical_across_instances_and_processes(family):
    """The QP path (DAQP, best effort, softened bounds) is as deterministic as the compiled one: the same fuzz
    states give the same torque bits in two fresh instances and in a fresh process."""
    import hashlib
    import subprocess
    import sys

    robot = hi.load_robot("panda")
    digests = []
    for _ in range(2):
        h = hashlib.sha256()
        c = F.controller_for(family, robot)
        for s in F.fuzz_states(robot, 40, 3, F.singular_postures("panda")):
            h.update(c.compute(*s).tobytes())
        digests.append(h.hexdigest())
    out = subprocess.run([sys.executable, "-c", _DIGEST, family], capture_output=True, text=True, check=True)
    assert digests[0] == digests[1] == out.stdout.strip()
