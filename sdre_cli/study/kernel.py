"""The compiled kernel on this machine: compiled by one process, loaded by every other.

A cold cache costs a compile of about 40 s per variant of the kernel (the paper's laws need the
``"plain"`` one only; the online SDRE and a sampled law the ``"full"`` one,
:func:`sdre_cli.core.controllers.kernel_variant`). When two worker processes of a study (or two
first runs at once, or the Dask workers of one machine) meet a cold cache, each would compile the
same kernel. :func:`ensure_kernel` makes exactly one of them compile, under an exclusive
``fcntl.flock`` on a lock file in the cache directory; the others wait for the lock and then load
what it wrote. The cache directory is per machine (and per core source and toolchain,
:mod:`sdre_cli.core`), so so is the compile. A marker file per variant, written under the lock
once the variant is compiled, tells which are cached: numba's cache holds every variant in the
same files. Every run asks for its variant first (:func:`ensure_variant`), so a variant no one
compiled beforehand is compiled under the lock too.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import threading
import time
from collections.abc import Iterable
from pathlib import Path

from sdre_cli import core as _core
from sdre_cli.core import cache_dir

COMPILE_LOCK = ".sdre-compile.lock"
LAST_COMPILE = ".sdre-compile-seconds-{}"
"""Where the last measured compile time of a variant (its name in the braces) is kept, beside the cache
directories, for the next estimate (:func:`compile_estimate_s`)."""
VARIANT_MARKER = ".sdre-kernel-{}"
"""The marker file of a compiled variant in the cache directory (the variant's name in the braces)."""
TYPICAL_COMPILE_S = 40.0
"""Measured cold compile of one kernel variant on a shared 2-core machine (README, Speed): the
estimate when this machine has measured none yet."""
DEFAULT_VARIANTS = ("plain",)
"""The variant compiled when nothing says which: the paper's laws'."""
LINEAR_PREFIX = "linear-"
"""A variant named ``linear-<kernel variant>`` is the per-run linearisation
(:func:`sdre_cli.core.linear_jit.linearise_loop`, ``analysis.poles: all``) for that variant's laws."""

__all__ = [
    "ensure_kernel",
    "ensure_variant",
    "load_in_background",
    "compile_estimate_s",
    "kernel_is_cached",
    "kernel_variants",
    "known_variants",
    "linear_variants",
]

MIN_MEASURED_COMPILE_S = 5.0
"""A shorter "compile" loaded the code another process had just written: it is no estimate."""

_LOADED: set[str] = set()
"""The variants this process has loaded (or compiled)."""


def kernel_variants(cfg) -> tuple[str, ...]:
    """The kernel variants the runs of the study config ``cfg`` need (:data:`KERNEL_VARIANTS
    <sdre_cli.core.controllers.KERNEL_VARIANTS>`): ``"full"`` for the online SDRE and for a sampled
    controller, ``"plain"`` for the others (what :func:`~sdre_cli.core.controllers.kernel_variant` says
    of the laws the runs build); with ``analysis.poles: all``, also ``"linear-"`` and each of those
    (:data:`LINEAR_PREFIX`: the per-run linearisation for the same laws)."""
    sampled = cfg.simulation.control_period_s is not None
    found = {"full" if sampled or spec.kind == "sdre-online" else "plain" for _, spec in cfg.scenario_pairs()}
    kernels = tuple(sorted(found, reverse=True))  # "plain" first: the common one
    if cfg.poles == "all":  # the per-run linearisation is compiled for the same law types, only when asked
        kernels += tuple(LINEAR_PREFIX + v for v in kernels)
    return kernels


def linear_variants(cfg) -> tuple[str, ...]:
    """The linearisation variants (:data:`LINEAR_PREFIX`) that the loops of the study config ``cfg``
    need for their margins (``sdre report``'s nominal ones, ``sdre worstcase``'s): one for each kernel
    variant of its runs (:func:`kernel_variants`)."""
    return tuple(dict.fromkeys(LINEAR_PREFIX + v.removeprefix(LINEAR_PREFIX) for v in kernel_variants(cfg)))


def _marker(variant: str) -> Path:
    return cache_dir() / VARIANT_MARKER.format(variant)


def known_variants() -> tuple[str, ...]:
    """Every variant :func:`ensure_kernel` can compile: each kernel variant
    (:data:`~sdre_cli.core.controllers.KERNEL_VARIANTS`), then its linearisation (:data:`LINEAR_PREFIX`)."""
    from sdre_cli.core.controllers import KERNEL_VARIANTS

    return KERNEL_VARIANTS + tuple(LINEAR_PREFIX + v for v in KERNEL_VARIANTS)


def _marked() -> tuple[str, ...]:
    return tuple(v for v in known_variants() if _marker(v).exists())


def _warm(variant: str) -> None:
    from sdre_cli.core.engine import warm_kernel
    from sdre_cli.core.linear_jit import warm_linearisation

    if variant.startswith(LINEAR_PREFIX):
        warm_linearisation(variant.removeprefix(LINEAR_PREFIX))
    else:
        warm_kernel(variant)


def kernel_is_cached(variants: Iterable[str] = DEFAULT_VARIANTS) -> bool:
    """Whether this machine's cache holds the compiled kernel (:func:`sdre_cli.core.kernel_is_cached`)
    in each of ``variants``."""
    return _core.kernel_is_cached() and all(_marker(v).exists() for v in variants)


def _lock_path() -> Path:
    return cache_dir() / COMPILE_LOCK


def compile_estimate_s(variants: Iterable[str] = DEFAULT_VARIANTS) -> float:
    """The expected wall time (s) of a cold compile here of ``variants``: for each, its last compile
    measured on this machine, else :data:`TYPICAL_COMPILE_S` (the kernel's variants and the
    linearisation's differ: 18 to 25 s and 28 to 34 s on the 2-core machine, README, Speed)."""
    total = 0.0
    for v in variants:
        try:
            total += float((cache_dir().parent / LAST_COMPILE.format(v)).read_text())
        except (OSError, ValueError):
            total += TYPICAL_COMPILE_S
    return total


def _record_compile(variant: str, seconds: float) -> None:
    """Keep ``seconds``, a compile of ``variant`` just measured, for :func:`compile_estimate_s`; written
    whole (a new file renamed over the old), since another thread or process may read it at once."""
    if seconds < MIN_MEASURED_COMPILE_S:
        return
    path = cache_dir().parent / LAST_COMPILE.format(variant)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    with contextlib.suppress(OSError):  # an unwritable place: the next estimate is the typical one
        tmp.write_text(f"{seconds:.1f}\n")
        os.replace(tmp, path)
    with contextlib.suppress(OSError):
        tmp.unlink(missing_ok=True)


def ensure_kernel(variants: Iterable[str] | None = None) -> float | None:
    """Load the compiled kernel's ``variants`` into this process, compiling first those the cache lacks.

    ``variants`` None: those the cache holds, else :data:`DEFAULT_VARIANTS`. Exactly one process
    compiles: the others block on the compile lock until it is done, then load the cached code.
    Returns the seconds this process spent compiling, or None when it loaded cached kernels.
    """
    wanted = tuple(variants) if variants is not None else (_marked() or DEFAULT_VARIANTS)
    if kernel_is_cached(wanted):
        for v in wanted:
            _warm(v)
        _LOADED.update(wanted)
        return None
    t0 = time.perf_counter()
    with _compile_lock():
        # Another process may have compiled some while we waited.
        cold = [v for v in wanted if not kernel_is_cached((v,))]
        for v in wanted:
            started = time.perf_counter()
            _warm(v)
            if v in cold:
                _record_compile(v, time.perf_counter() - started)
        for v in cold:
            with contextlib.suppress(OSError):  # an unwritable cache: the next command compiles again
                _marker(v).touch()
    _LOADED.update(wanted)
    return time.perf_counter() - t0 if cold else None


def load_in_background(variants: Iterable[str]) -> bool:
    """Start loading the cached kernel ``variants`` into this process on a thread of its own; whether
    it started (not on a cold cache, whose compile :func:`ensure_kernel` does with the command's status).

    For a command that runs the kernel in this process (``simulate``, a study on threads): about half
    of a warm load (0.15 to 0.25 s, the first compiled call's set-up included) is LLVM's, through ctypes,
    which releases the GIL, so it overlaps the command's own preparation (imports, config, tables)
    instead of following it. Its outcome is not waited for: every run asks :func:`ensure_variant`,
    which loads (and raises) where the load did not happen; numba's compiler lock orders the two."""
    variants = tuple(variants)
    if not kernel_is_cached(variants):
        return False
    # sdre's modules that the load imports, imported here first: the thread then imports only numba's own
    # (the modules the loaded functions' environments name, numba.np.arraymath and numba.np.linalg among
    # them; not its registries: sdre_cli.core.cached_load), which the command's thread does not, so that
    # no two threads import the same modules at once (two threads each part-way through importing
    # modules that import each other can deadlock).
    import sdre_cli.core.engine  # noqa: F401
    import sdre_cli.core.linear_jit  # noqa: F401

    def load() -> None:
        with contextlib.suppress(Exception):  # raised again where a run asks for the variant
            ensure_kernel(variants)

    threading.Thread(target=load, name="sdre-kernel-load", daemon=True).start()
    return True


def ensure_variant(variant: str) -> None:
    """:func:`ensure_kernel` of ``variant`` unless this process has it already (before every run)."""
    if variant not in _LOADED:
        ensure_kernel((variant,))


@contextlib.contextmanager
def _compile_lock():
    try:
        cache_dir().mkdir(parents=True, exist_ok=True)
        fd = os.open(_lock_path(), os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o600)
    except OSError:  # an unwritable cache compiles without coordination (core warns about it)
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)
