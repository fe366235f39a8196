"""Every arm example-robot-data ships (issue 19, point 2): ``panda_wipe`` with AHIC for 4 s on each passes its
criteria, or raises a library error whose message says why the arm cannot do it."""

from __future__ import annotations

import numpy as np
import pytest

import hybrid_impedance as hi
from hybrid_impedance.errors import HybridImpedanceError, InvalidParameter

#: (arm, nq, nv, the reason it cannot do the wipe, or None: it must pass).
ARMS = [
    ("panda", 7, 7, None),
    ("ur3", 6, 6, None),
    ("ur5", 6, 6, None),
    ("ur10", 6, 6, None),
    ("xarm7", 7, 7, None),
    ("kinova", 9, 6, None),  # three continuous joints; its tool frame points along x
    ("talos_arm", 6, 6, None),  # its tool frame points along −z; it reaches down and to its side
    ("z1", 6, 6, None),
    ("bravo7_no_ee", 9, 6, None),
    ("so100", 5, 5, "at least 6 joints"),  # bolted down (free-flyer root locked), gripper locked: 5 joints
    ("so101", 5, 5, "at least 6 joints"),
    ("baxter", 7, 7, None),  # the left arm: the chain from the base to left_gripper
]


@pytest.mark.slow
@pytest.mark.parametrize(("arm", "nq", "nv", "reason"), ARMS, ids=[a[0] for a in ARMS])
def test_panda_wipe_with_ahic_on_every_arm(arm, nq, nv, reason):
    robot = hi.load_robot(arm)
    assert (robot.nq, robot.nv) == (nq, nv)
    if reason is not None:
        with pytest.raises(InvalidParameter, match=reason):
            hi.scenarios.build("panda_wipe", robot=robot, controller="ahic", duration=4.0)
        return
    try:
        res = hi.scenarios.run("panda_wipe", robot=robot, controller="ahic", duration=4.0, progress=False)
    except HybridImpedanceError as err:  # pragma: no cover - the table says it must pass
        pytest.fail(f"{arm}: {type(err).__name__}: {err}")
    failed = {c.name: c.value for c in res.criteria if not c.passed}
    assert res.passed, f"{arm}: {failed}"
    assert res.log.q.shape[1] == nq and res.log.tau.shape[1] == nv
    assert np.all(np.abs(res.log.tau) <= robot.tau_max + 1e-9)


def test_baxter_is_one_arm_and_other_chains_can_be_chosen():
    left, right = hi.load_robot("baxter"), hi.load_robot("baxter", tip="right_gripper")
    assert left.joint_names == [f"left_{j}" for j in ("s0", "s1", "e0", "e1", "w0", "w1", "w2")]
    assert right.joint_names == [f"right_{j}" for j in ("s0", "s1", "e0", "e1", "w0", "w1", "w2")]
    whole = hi.load_robot("baxter", chain_only=False, locked_joints=())
    assert whole.nv == 19  # every joint, as the URDF has them
    with pytest.raises(hi.errors.FrameNotFound):
        hi.load_robot("baxter", tip="no_such_frame")


def test_a_free_flyer_root_is_refused_unless_locked():
    with pytest.raises(hi.errors.ModelError, match=r"root_joint.*locked_joints"):
        hi.load_robot("so100", locked_joints=("gripper",))
    assert hi.load_robot("so100", locked_joints=("root_joint",)).nv == 6  # bolted down, gripper kept
