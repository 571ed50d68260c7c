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
    for w in (v, v.copy(), v.copy()):  # a new array each call: it may be another type
        assert fast(pack, w) == _weighted.py_func(pack, w)
    assert seen.count(tuple) == 1  # the pack's fields once; the array each call
    assert seen.count(np.ndarray) == 3
    other = Pack(M, 2.0, 3.5)  # a float count at the same position: another signature, found as such
    assert fast(other, v) == _weighted.py_func(other, v)
    assert seen.count(tuple) == 2
    assert len(fast._entries) == 2


def test_the_very_objects_of_the_last_call_take_no_fingerprint_and_give_the_same_result(monkeypatch):
    import sdre_cli.core.jit as jit

    seen = []
    jit_fingerprint = jit.compute_fingerprint
    monkeypatch.setattr(jit, "compute_fingerprint", lambda arg: seen.append(arg) or jit_fingerprint(arg))
    fast = CompiledEntry(_weighted)
    M = np.arange(4.0).reshape(2, 2)
    pack, v = Pack(M, 2.0, 3), np.array([1.0, 3.0])
    assert fast(pack, v) == _weighted.py_func(pack, v)  # the first call: through the dispatcher
    keyed = len(seen)
    for k in range(3):  # the same objects, their contents changed: no key, the new contents' result
        M[0, 1] = k
        v[1] = 10.0 + k
        assert fast(pack, v) == _weighted.py_func(pack, v)
    assert len(seen) == keyed
    other = Pack(np.asfortranarray(M), 2.0, 3)  # another object of another type: keyed, its own entry
    assert fast(other, v) == _weighted.py_func(other, v)
    assert len(seen) > keyed
    assert len(_weighted.overloads) >= 2


def test_the_last_call_is_this_threads_own():
    import threading

    fast = CompiledEntry(_weighted)
    M = np.arange(4.0).reshape(2, 2)
    mine, v = Pack(M, 2.0, 3), np.array([1.0, 3.0])
    theirs = Pack(np.asfortranarray(M), 0.5, 1)
    fast(mine, v), fast(mine, v)
    results = []
    worker = threading.Thread(target=lambda: results.extend([fast(theirs, v), fast(theirs, v)]))
    worker.start()
    worker.join()
    assert results == [_weighted.py_func(theirs, v)] * 2
    assert fast._last_call.args[0] is mine  # the other thread's calls left this thread's last call alone
    assert fast(mine, v) == _weighted.py_func(mine, v)


def test_a_structref_is_keyed_by_its_numba_type_and_its_entry_reused():
    """numba cannot fingerprint a structref (the linearisation's pack is one): it is keyed by the numba
    type it carries, so that a new structref of the same type finds the entry of the first, another
    type gets its own, and the result is the dispatcher's each time."""
    from sdre_cli.core.linear_pack import LinearPack

    make = njit(lambda M, scale: LinearPack(M, scale, 0, 0, 0, 0.0))
    fast = CompiledEntry(_first_and_scale)
    M = np.arange(4.0).reshape(2, 2)
    for pack in (make(M, 2.0), make(M, 3.0), make(M, 3)):  # the third: an int scale, another type
        assert fast(pack, np.array([0.5])) == _first_and_scale(pack, np.array([0.5]))
    assert len(fast._entries) == 2
    assert all(isinstance(part[0], type) for key in fast._entries for part in key)


@njit
def _first_and_scale(pack, v):
    return pack.plant[0, 1] * pack.law + v[0]
