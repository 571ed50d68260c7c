"""How the closed-loop kernel's hot functions are compiled.

:data:`kernel_jit` is ``numba.njit`` with the on-disk cache and without numba's
reference counting (NRT). Numba increments and decrements the reference count of
every array it binds to a variable, and an inlined function binds every array of
every parameter pack it is given, at every call: perf put 24 % of the former
kernel's run time, and 39 % of the packed one's, in those atomic operations on
counts that never reach zero there. Without them a run is about 20 % faster than
the former kernel. The hot functions allocate nothing (their caller allocates the buffers
with NRT on), so they need no counting at all; numba then refuses, at compile
time, any allocation in them. ``_nrt`` is numba's (underscored but long-standing)
switch for this; it changes no floating-point operation.
"""

from __future__ import annotations

import threading
from operator import is_

from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

try:  # numba's private fingerprint: a numba without it only loses CompiledEntry's shortcut
    from numba._dispatcher import compute_fingerprint
except ImportError:  # pragma: no cover - another numba
    compute_fingerprint = None

kernel_jit = njit(cache=True, _nrt=False)
"""Decorator of a hot kernel function: compiled, cached, no reference counting, no allocation."""

inner_jit = njit(cache=True, _nrt=False, no_cpython_wrapper=True, no_cfunc_wrapper=True)
""":data:`kernel_jit` for a function that only compiled code calls: numba then builds neither of its
wrappers (the one that converts every argument from Python objects, for calls from Python, and the
C one, for calls as a first-class function). A kernel function takes the law's packs, hundreds of
machine words: those wrappers were a large part of the code numba lowered and LLVM optimised.
Called from Python, such a function raises ``TypeError``."""


@intrinsic
def fma(typingctx, a, b, c):
    """``a * b + c`` rounded once (LLVM's ``fma``), for float64: half the operations of the
    two, and the same bits wherever it runs (LLVM never fuses ``a * b + c`` itself without
    fastmath, which the kernel does not use)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
        return builder.call(fn, args)

    return sig, codegen


class CompiledEntry:
    """A compiled function called from Python through its compiled entry, past numba's dispatch.

    A call of a numba dispatcher types every argument first, and a ``namedtuple`` pack is typed from its
    fingerprint with every field's name: about 2 us for a control law's pack, 1 us for the plant's, and
    some 6 us a call in all for :func:`sdre_cli.core.linear_jit.linearise_loop` right after a kernel run
    (cold caches), a quarter of the per-run linearisation, and 2 to 3 us of the kernel's own call
    (:func:`sdre_cli.core.engine.simulate_kernel`, the runner's; README, Speed). This keys the compiled entry
    (``overloads[signature].entry_point``, the wrapper that converts the arguments) by each argument's
    class and numba's fingerprint of it (a pack as a plain tuple, kept while the same pack comes back,
    :meth:`_key_part`): numba's own fingerprint, which encodes every field's type (an array's dtype,
    dimensions, layout, writability), so the same key means the same signature. An argument numba cannot
    fingerprint (or a first call of a signature) goes through the dispatcher, which compiles or loads as
    usual; so does every call under a numba whose internals are not where this expects them.

    A call with the very objects of this thread's last call takes that call's entry without a key: the
    same assumption as for a pack passed again, made of every argument, a bare array too (a caller
    must not change an array's ``flags.writeable``, ``shape`` or ``dtype`` in place between calls:
    the entry would convert it as the type it had). A runner that passes the same packs and buffers
    run after run (:mod:`sdre_cli.study.simulate`, its own per thread) spares each call the key's
    Python, about 7 us of a kernel call beside the runs. The last call's arguments stay referenced,
    per thread, until its next call.
    """

    def __init__(self, dispatcher):
        self.dispatcher = dispatcher
        self._entries = {}
        self._last_packs = {}  # argument position -> (the pack last passed there, its key part)
        self._last_call = threading.local()  # .args, .entry: this thread's last call through an entry

    def _key_part(self, position: int, arg):
        """``arg``'s part of the key: its class and numba's fingerprint. A pack (a tuple) passed again
        at the same position, the very object (a runner's law, run after run), reuses its part: a
        tuple's fields cannot be replaced, and an array's dtype, dimensions and layout do not change
        (its writability is taken not to change either). An object that carries its numba type
        (``_numba_type_``, numba's own protocol: a structref, which numba cannot fingerprint) is keyed by
        it. Raises what ``compute_fingerprint`` raises."""
        numba_type = getattr(arg, "_numba_type_", None)
        if numba_type is not None:
            return type(arg), numba_type
        if not isinstance(arg, tuple):
            return type(arg), compute_fingerprint(arg)
        last = self._last_packs.get(position)
        if last is not None and last[0] is arg:
            return last[1]
        part = type(arg), compute_fingerprint(tuple(arg))  # a pack as a plain tuple
        self._last_packs[position] = (arg, part)
        return part

    def __call__(self, *args):
        # The very objects of this thread's last call (a runner's packs and buffers, reused run after
        # run: sdre_cli.study.simulate): the same signature, whose entry is called without a key, as
        # for a pack passed again (:meth:`_key_part`). The test is one C-level pass; building the key
        # in Python cost a kernel call about 7 us beside the runs (2.5 % of a metrics-only run).
        last = self._last_call
        previous = getattr(last, "args", None)
        if previous is not None and len(previous) == len(args) and all(map(is_, args, previous)):
            return last.entry(*args)
        if compute_fingerprint is None:
            return self.dispatcher(*args)
        try:
            key = tuple([self._key_part(i, a) for i, a in enumerate(args)])
        except (TypeError, ValueError, NotImplementedError):
            return self.dispatcher(*args)
        entry = self._entries.get(key)
        if entry is None:
            result = self.dispatcher(*args)  # compiles or loads the signature
            try:
                signature = tuple(self.dispatcher.typeof_pyval(a) for a in args)
                self._entries[key] = self.dispatcher.overloads[signature].entry_point
            except (AttributeError, KeyError, TypeError):  # another numba: the dispatcher, always
                self._entries[key] = self.dispatcher
            last.args, last.entry = args, self._entries[key]
            return result
        last.args, last.entry = args, entry
        return entry(*args)
