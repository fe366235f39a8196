"""hybrid_impedance.bundle: one reference to a tuple of arrays, shared with compiled code both ways."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

from hybrid_impedance.bundle import Bundle, bundle, joined
from hybrid_impedance.errors import InvalidParameter


@njit(cache=True)
def _write_through(b, x):
    b.items[0][1] = x
    return b.items[1][0] + b.items[2]


@njit(cache=True)
def _read(qp):
    if qp is None:  # (an argument: numba compiles one branch for each type of qp)
        return -1.0
    return qp[0].items[0][0] + qp[1]


@njit(cache=True)
def _joined_or_none(b, rest):
    return _read(joined(b, rest))


def test_a_bundle_holds_the_same_arrays_not_copies():
    a, c = np.zeros(3), np.array([2.0])
    b = bundle((a, (c,), 0.5))
    assert isinstance(b, Bundle)
    assert _write_through(b, 7.0) == 2.5
    assert a[1] == 7.0  # the kernel's write is seen from Python
    c[0] = 4.0
    assert _write_through(b, 1.0) == 4.5  # and Python's from the kernel
    assert np.shares_memory(b.items[0], a)


def test_joined_picks_its_branch_by_type_in_compiled_code_and_in_python():
    b = bundle((np.array([3.0]),))
    assert _joined_or_none(b, (2.0,)) == 5.0
    assert _joined_or_none(None, (2.0,)) == -1.0
    assert joined(None, (1,)) is None
    assert joined(b, (1, 2)) == (b, 1, 2)


@pytest.mark.parametrize("bad", [[np.zeros(2)], np.zeros(2), None])
def test_a_bundle_holds_only_a_tuple(bad):
    with pytest.raises(InvalidParameter, match="holds a tuple"):
        bundle(bad)
