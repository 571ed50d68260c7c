"""``core.jit.CompiledEntry``: a compiled function called past numba's dispatch gives what the
dispatcher gives, with one compiled entry per signature."""

from collections import namedtuple

import numpy as np
from numba import njit

from sdre_cli.core.jit import CompiledEntry

Pack = namedtuple("Pack", ["M", "scale", "count"])
Other = namedtuple("Other", ["M", "scale", "count"])  # the same fields: another numba type


@njit
def _weighted(pack, v):
    return pack.scale * (pack.M[0, 1] + 2.0 * pack.M[1, 0]) + pack.count * v[1]


@njit
def _length(text, v):
    return len(text) + v[0]


def test_the_entry_gives_the_dispatchers_result_per_signature():
    fast = CompiledEntry(_weighted)
    M = np.arange(4.0).reshape(2, 2)
    v = np.array([1.0, 3.0])
    cases = [
        (Pack(M, 2.0, 3), v),
        (Pack(M, 2.0, 3), v),  # the entry found
        (Pack(np.asfortranarray(M), 0.5, 1), v),  # an F-ordered array: another signature
        (Pack(M, 2.0, 3.5), v),  # a float count: another
        (Other(M, 2.0, 3), v),  # another pack class: another
        (Pack(M[:, ::-1], 2.0, 3), v[::-1]),  # strided views: another
    ]
    for pack, w in cases:
        assert fast(pack, w) == _weighted.py_func(pack, w)
    assert len(fast._entries) == 5
    assert len(_weighted.overloads) == 5


def test_an_argument_numba_cannot_fingerprint_goes_through_the_dispatcher():
    fast = CompiledEntry(_length)
    assert fast("abc", np.array([0.5])) == 3.5
    assert fast._entries == {}  # a str has no fingerprint: nothing cached, the dispatcher called


def test_a_numba_without_the_private_fingerprint_goes_through_the_dispatcher(monkeypatch):
    import sdre_cli.core.jit as jit

    monkeypatch.setattr(jit, "compute_fingerprint", None)
    fast = CompiledEntry(_weighted)
    M = np.arange(4.0).reshape(2, 2)
    v = np.array([1.0, 3.0])
    assert fast(Pack(M, 2.0, 3), v) == _weighted.py_func(Pack(M, 2.0, 3), v)
    assert fast._entries == {}  # nothing keyed: every call is the dispatcher's


def test_a_pack_passed_again_reuses_its_fingerprint_and_a_new_one_is_fingerprinted(monkeypatch):
    import sdre_cli.core.jit as jit

    seen = []

    def counting(arg):
        seen.append(type(arg))
        return jit_fingerprint(arg)

    jit_fingerprint = jit.compute_fingerprint
    monkeypatch.setattr(jit, "compute_fingerprint", counting)
    fast = CompiledEntry(_weighted)
    M = np.arange(4.0).reshape(2, 2)
    v = np.array([1.0, 3.0])
    pack = Pack(M, 2.0, 3)
    for _ in range(3):
        assert fast(pack, v) == _weighted.py_func(pack, v)
    assert seen.count(tuple) == 1  # the pack's fields once; the array each call (it may be another)
    assert seen.count(np.ndarray) == 3
    other = Pack(M, 2.0, 3.5)  # a float count at the same position: another signature, found as such
    assert fast(other, v) == _weighted.py_func(other, v)
    assert seen.count(tuple) == 2
    assert len(fast._entries) == 2
