"""sdre's compiled functions loaded from numba's cache without numba's compiler registries.

Before it loads a cached function, numba refreshes its CPU target (``Cache.load_overload`` calls
``target_context.refresh()``): the first time in a process, that imports some 40 modules of numba's
own implementations (numba.np.arraymath, numba.typed, numba.np.random, ...) and installs every one of
them into its lowering and typing registries, about 0.35 to 0.45 s of CPU under the GIL on this
machine. A compile needs them; loading object code that was compiled before does not (numba's
compiler refreshes the target itself at every compile, so a compile later in the same process still
finds them). Every warm command paid it on its critical path before the first run: the paper study
started its runs about 0.3 s later, and each loky or Dask worker paid it at its start as well.

What a cached library does need at load is what its object code links against (72 symbols over
sdre's 64 cached functions): numba's runtime (NRT), whose functions numba compiles and registers with
LLVM at its first use (``rtsys.initialize``, which the refresh would have called first:
:func:`_load_overload` calls it), numba's C helpers (LAPACK's wrappers among them), the CPython API
and the math library, registered when numba's target is made, before any load. An unresolved symbol
would not fail the load: LLVM binds it to address 0, and the process dies where the code uses it; so
``tests/test_cached_load.py`` checks that every undefined symbol of every cached object resolves in a
process that has done no more than the shortcut does. What a function's code imports comes with its
load anyway: numba rebuilds the environment of every function linked into it, importing each one's
module (``numba.np.arraymath``, which binds BLAS and LAPACK, ``numba.cpython.hashing``, ...); the
function pointers of LAPACK are fetched at their first call (:mod:`sdre_cli.core.lapack`).

The shortcut is taken only for the compiled functions (numba's ``FunctionCache``, not the caches of
ufunc wrappers or cfuncs) of sdre's own modules, on the CPU target (another package's cached functions
in the same process load as numba loads them), and only under the numba versions it was verified
with (:data:`VERIFIED_NUMBA`: the whole test suite, whose command-line tests run in processes that
compile nothing, so that every one of their loads goes this way). Under another numba, or when the
internals it calls are not where it expects them, nothing changes.
"""

from __future__ import annotations

import numba

VERIFIED_NUMBA = ("0.68",)
"""The ``major.minor`` numba versions under which :func:`install` takes the shortcut."""

SHORTCUT_PACKAGE = "sdre_cli."
"""The modules whose compiled functions load without the registries' refresh."""

try:  # numba's private parts this uses; without any of them, numba's own load
    from numba.core.caching import Cache, FunctionCache
    from numba.core.cpu import CPUContext
    from numba.core.runtime import rtsys

    _NUMBA_LOAD = Cache.load_overload
    _PARTS = all(hasattr(Cache, name) for name in ("_guard_against_spurious_io_errors", "_load_overload"))
except (ImportError, AttributeError):  # pragma: no cover - another numba
    Cache = FunctionCache = CPUContext = rtsys = _NUMBA_LOAD = None
    _PARTS = False


def _ours(cache) -> bool:
    """Whether ``cache`` (a numba ``Cache``) is the ``FunctionCache`` of a compiled function of sdre's
    own modules."""
    if FunctionCache is None or not isinstance(cache, FunctionCache):
        return False
    module = getattr(getattr(cache, "_py_func", None), "__module__", None)
    return isinstance(module, str) and module.startswith(SHORTCUT_PACKAGE)


def _load_overload(self, sig, target_context):
    """``Cache.load_overload`` without ``target_context.refresh()`` for sdre's functions: the runtime
    initialised (as the refresh would have done first), then numba's own load of the cached object code
    (which returns None on a miss: the dispatcher then compiles, and its compiler refreshes the target)."""
    if not (_ours(self) and isinstance(target_context, CPUContext)):
        return _NUMBA_LOAD(self, sig, target_context)
    rtsys.initialize(target_context)
    with self._guard_against_spurious_io_errors():
        return self._load_overload(sig, target_context)


def applies(version: str = numba.__version__) -> bool:
    """Whether the shortcut is taken under numba ``version`` here (verified, and its parts found)."""
    return _PARTS and ".".join(version.split(".")[:2]) in VERIFIED_NUMBA


def install() -> bool:
    """Load sdre's cached functions without the registries' refresh from now on, in this process, when
    :func:`applies`; returns whether it does. Idempotent."""
    if not applies():
        return False
    Cache.load_overload = _load_overload
    return True


def uninstall() -> None:
    """numba's own load again (for comparisons: the tests load the kernel both ways)."""
    if _NUMBA_LOAD is not None:
        Cache.load_overload = _NUMBA_LOAD
