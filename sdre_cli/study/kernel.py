"""The compiled kernel on this machine: compiled by one process, loaded by every other.

A cold cache costs a compile of about 70 s. When two worker processes of a study (or two
first runs at once, or the Dask workers of one machine) meet a cold cache, each would
compile the same kernel. :func:`ensure_kernel` makes exactly one of them compile, under an
exclusive ``fcntl.flock`` on a lock file in the cache directory; the others wait for the
lock and then load what it wrote. The cache directory is per machine (and per core source
and toolchain, :mod:`sdre_cli.core`), so so is the compile.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from pathlib import Path

from sdre_cli import core as _core
from sdre_cli.core import cache_dir

COMPILE_LOCK = ".sdre-compile.lock"
LAST_COMPILE = ".sdre-compile-seconds"
"""Where the last measured compile time is kept (beside the cache directories), for the next estimate."""
TYPICAL_COMPILE_S = 70.0
"""Measured cold compile of the kernel on a quiet 2-core machine (README, Speed): the estimate
when this machine has measured none yet."""

__all__ = ["ensure_kernel", "compile_estimate_s", "kernel_is_cached"]

MIN_MEASURED_COMPILE_S = 5.0
"""A shorter "compile" loaded the code another process had just written: it is no estimate."""


def kernel_is_cached() -> bool:
    """Whether this machine's cache holds the compiled kernel (:func:`sdre_cli.core.kernel_is_cached`)."""
    return _core.kernel_is_cached()


def _lock_path() -> Path:
    return cache_dir() / COMPILE_LOCK


def compile_estimate_s() -> float:
    """The expected wall time of a cold compile here (s): the last one measured, else :data:`TYPICAL_COMPILE_S`."""
    with contextlib.suppress(OSError, ValueError):
        return float((cache_dir().parent / LAST_COMPILE).read_text())
    return TYPICAL_COMPILE_S


def ensure_kernel() -> float | None:
    """Load the compiled kernel into this process, compiling it first when the cache lacks it.

    Exactly one process compiles: the others block on the compile lock until it is done,
    then load the cached code. Returns the seconds this process spent compiling, or None when
    it loaded a cached kernel.
    """
    from sdre_cli.core.engine import warm_kernel
    from sdre_cli.core.linear_jit import warm_linearisation  # every run's cl_ columns

    if kernel_is_cached():
        warm_kernel()
        warm_linearisation()
        return None
    t0 = time.perf_counter()
    with _compile_lock():
        cold = not kernel_is_cached()  # another process may have compiled it while we waited
        warm_kernel()
        warm_linearisation()
    if not cold:
        return None
    elapsed = time.perf_counter() - t0
    if elapsed >= MIN_MEASURED_COMPILE_S:
        with contextlib.suppress(OSError):
            (cache_dir().parent / LAST_COMPILE).write_text(f"{elapsed:.1f}\n")
    return elapsed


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
