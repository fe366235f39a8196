"""One reference to many arrays, for the compiled steps' arguments that stay between steps.

Calling a numba kernel from Python costs about 0.15–0.2 µs for every array and number in its
arguments, nested tuples included (numba types and unboxes each one on every call): a tuple of
120 arrays, such as the QP tables of both stacks of a self-motion step, costs about 20 µs a call
(measured here, docs/theory.md §11). A :class:`Bundle` holds such a tuple behind one reference
(a numba *structref*), so passing it costs one object, about 2 µs.

Build a bundle once, with :func:`bundle`, from what stays (tables, buffers the kernel fills in
place, settings), and keep it while they stay: the bundle holds the same arrays, not copies,
so what a kernel writes into them is seen from Python and the other way round. In compiled code
the tuple is ``b.items``.

Pass a bundle as a kernel's own argument, never inside a tuple: numba types a tuple from Python
quickly only when it holds arrays, numbers and tuples of them, and a tuple holding a bundle makes
it type the whole tuple in Python (milliseconds for a step's arguments). Inside compiled code,
tuples holding bundles are as fast as any (:func:`joined`).
"""

from __future__ import annotations

from numba import njit, types
from numba.core.typing.typeof import typeof_impl
from numba.experimental import structref
from numba.extending import overload

from .errors import InvalidParameter

__all__ = ["Bundle", "BundleType", "bundle", "joined"]


@structref.register
class BundleType(types.StructRef):
    """The numba type of a :class:`Bundle`: one field, ``items``, of the held tuple's type."""

    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(t)) for name, t in fields)


class Bundle(structref.StructRefProxy):
    """A tuple of arrays and numbers behind one reference (make it with :func:`bundle`)."""

    @property
    def items(self) -> tuple:
        """The held tuple (the same arrays)."""
        return _items(self)


structref.define_boxing(BundleType, Bundle)


@typeof_impl.register(Bundle)
def _typeof_bundle(val, c):
    return val._type


def _new(items):  # pragma: no cover - replaced in compiled code by the overload below
    raise NotImplementedError


@overload(_new)
def _new_overload(items):
    typ = BundleType(fields=(("items", items),))

    def impl(items):
        b = structref.new(typ)
        b.items = items
        return b

    return impl


@njit(cache=True)
def _make(items):
    return _new(items)


@njit(cache=True)
def _items(b):
    return b.items


def joined(b: Bundle | None, rest: tuple) -> tuple | None:
    """``(b, *rest)``, or ``None`` where b is ``None``: in compiled code chosen by b's type when the caller is
    compiled, so a kernel with an optional bundle argument compiles one branch or the other."""
    return None if b is None else (b, *rest)


@overload(joined)
def _joined_overload(b, rest):
    if isinstance(b, (types.NoneType, types.Omitted)):
        return lambda b, rest: None
    return lambda b, rest: (b,) + rest


def bundle(items: tuple) -> Bundle:
    """A :class:`Bundle` holding ``items`` (a tuple, nested tuples of contiguous arrays, numbers and booleans
    allowed): the same arrays, not copies. About 0.1 ms to make once it is compiled for that tuple's type."""
    if not isinstance(items, tuple):
        raise InvalidParameter("bundle items", type(items).__name__,
                               "a tuple (of arrays, numbers and tuples of them): a bundle holds a tuple")
    return _make(items)
