"""The forked executor: one worker process forked from this one, for a task whose cost is an import.

A spawned worker (loky's) is a new interpreter: it imports numpy, numba and sdre again, about 1 s of
CPU on the 2-core development machine before its warm-up even starts. A forked one begins with what
this process has imported, so its warm-up is only what it adds: python-control for the worst cases'
disk margins (about 0.8 s of CPU, :func:`sdre_cli.study.margins.warm_margins`), on the core that this
process leaves idle while it solves tables and imports scipy's optimiser. ``sdre worstcase`` uses it
when the search's runs take every core on this process's threads, beside which python-control cannot
load (its import would take the GIL from them).

Forking copies this process's locks as they are at that moment, so it is made **before this process
starts any thread** (the kernel loading, an executor's threads): ``sdre worstcase`` makes it first.
The worker ignores Ctrl-C (this process ends it) and exits when this process does (its end of the
pipe closes). The interface is :class:`sdre_cli.study.executors.Executor`'s.
"""

from __future__ import annotations

import contextlib
import functools
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from sdre_cli.study.executors import BackendError

NICENESS = 10
"""How much the worker's priority is lowered (``os.nice``): it warms up beside this process's runs,
which need every core, while its own result is wanted only after them."""


def can_fork() -> bool:
    """Whether this platform starts processes by forking (Linux does; Windows cannot)."""
    return "fork" in multiprocessing.get_all_start_methods()


def _serve(conn: Any, parent_end: Any, warm_up: Callable[[], Any] | None) -> None:
    """In the worker: ``warm_up()``, then ``fn(item)`` for each ``(fn, item)`` received, until the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with contextlib.suppress(OSError):  # its work is wanted last: the cores go to this process's runs first
        os.nice(NICENESS)
    parent_end.close()  # the fork's copy: else the pipe would not close when the parent is gone
    try:
        if warm_up is not None:
            warm_up()
        conn.send(("ready", None))
    except Exception as exc:  # sent back, raised where the first map waits for it
        conn.send(("error", exc))
    while True:
        try:
            fn, item = conn.recv()
        except (EOFError, OSError):  # this process has closed the pipe, or is gone
            return
        try:
            conn.send(("ok", fn(item)))
        except Exception as exc:
            conn.send(("error", exc))


class ForkedExecutor:
    """One worker process forked from this one.

    Parameters
    ----------
    warm_up : callable, optional
        Run once in the worker as soon as it starts (an import), while this process goes on.
    """

    jobs = 1
    shares_files = True  # its worker runs on this machine
    in_process = False

    def __init__(self, warm_up: Callable[[], Any] | None = None):
        ctx = multiprocessing.get_context("fork")
        # What this process has buffered would be written again by the worker when it exits.
        sys.stdout.flush()
        sys.stderr.flush()
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_serve, args=(child, self._conn, warm_up), name="sdre-forked", daemon=True)
        self._process.start()
        child.close()
        self._ready = False

    def __enter__(self) -> ForkedExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """End the worker now, also while it works; idempotent."""
        self._conn.close()
        if self._process.is_alive():
            self._process.terminate()
        self._process.join(timeout=5)

    def _receive(self) -> Any:
        try:
            kind, value = self._conn.recv()
        except (EOFError, OSError):
            self._process.join(timeout=1)
            code = self._process.exitcode
            raise BackendError(f"a worker process stopped before it answered (exit code {code})") from None
        if kind == "error":
            raise value
        return value

    def map_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        if not self._ready:  # the warm-up's error ends the map, as on the other executors
            self._receive()
            self._ready = True
        for item in items:
            self._conn.send((fn, item))
            yield self._receive()

    @contextlib.contextmanager
    def session(self, fn: Callable[[Any], Any]) -> Iterator[Callable[[Iterable[Any]], Iterator[Any]]]:
        yield functools.partial(self.map_unordered, fn)
