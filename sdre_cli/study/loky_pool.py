"""The loky executor: a pool of local worker processes (joblib's), everything loky-specific.

Workers exit when their parent dies (:func:`_watch_parent`), ``fn`` is pickled once per map and
unpickled once per worker (:func:`_call_cached`), and loky's resource tracker keeps quiet about
a killed sdre's semaphores (:func:`_quiet_resource_tracker`). The interface is
:class:`sdre_cli.study.executors.Executor`'s.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import pickle
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, wait
from typing import Any

PARENT_POLL_S = 0.5
"""How often a worker checks that its parent is alive (s); it exits within about this after losing it."""

ONE_THREAD_ENV = {v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")}
"""The environment of every worker process (loky or Dask): one BLAS/OpenMP/numba thread each, since the
parallelism is the workers'."""


LOKY_TRACKER_QUIET = "ignore:resource_tracker:UserWarning:joblib.externals.loky.backend.resource_tracker"
"""The warnings filter (``-W``) that loky's resource tracker process gets (see :func:`_quiet_resource_tracker`)."""


def _quiet_resource_tracker() -> None:
    """Silence loky's resource tracker about the semaphores of a killed sdre, not the clean-up itself.

    Each loky pool's semaphores are named, registered with a tracker process that loky starts
    once per sdre process, and unregistered when the pool shuts down. When sdre is killed
    outright (SIGKILL), its tracker outlives it: once the workers have gone too (they exit
    within :data:`PARENT_POLL_S`, see :func:`_watch_parent`) it unlinks the semaphores, as it
    should, and warns "resource_tracker: There appear to be 8 leaked semlock objects to clean
    up at shutdown" on the stderr it inherited from the dead sdre: the user's terminal, where
    it lands under the next command. It is the killed process's own tracker speaking, about
    a clean-up it is doing; the next sdre has nothing to clean. The tracker is started with
    this process's ``-W`` options (``sys.warnoptions``), so the filter goes there before the
    first pool starts it. It is narrow: warnings that start with ``resource_tracker`` from
    that one module, in the tracker (sdre's own process is not filtered; the parent-side
    "resource_tracker: process died unexpectedly" is a warning of this process and still shows).
    """
    if LOKY_TRACKER_QUIET not in sys.warnoptions:
        sys.warnoptions.append(LOKY_TRACKER_QUIET)


def _watch_parent(parent_pid: int) -> None:
    """Worker initializer: exit as soon as the parent process is gone, and keep loky's leak guard off.

    A worker whose parent was killed outright (SIGKILL) would otherwise sit
    blocked reading its task queue forever, holding its memory.

    loky restarts a worker whose resident memory has grown 300 MB beyond its size after its
    first task, taking that for a leak, and warns "A worker stopped while some jobs were given
    to the executor". An sdre worker's growth is not a leak: a report job that draws one
    scenario's 201 kept runs leaves about 170 MB resident after it has freed them (the
    allocators, glibc's and Arrow's pool, keep the pages for the next job), and a worker that
    started on a lighter job crossed 300 MB in ``sdre report`` of a 200-run sweep. What a worker
    holds is bounded by design (one task's runs, one scenario's trajectories) and checked
    before a study starts (:mod:`sdre_cli.study.resources`); a restart only costs a fresh
    process (imports, the kernel loaded again) and the warning. Without the guard, loky
    collects garbage every second instead, as it does when psutil is not installed.
    """
    from joblib.externals.loky import process_executor

    if hasattr(process_executor, "_USE_PSUTIL"):  # read by the worker loop after every task
        process_executor._USE_PSUTIL = False

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(PARENT_POLL_S)

    threading.Thread(target=watch, name="sdre-parent-watch", daemon=True).start()


class LokyExecutor:
    """A pool of ``jobs`` loky worker processes, one BLAS thread each.

    Parameters
    ----------
    jobs : int
        Worker processes.
    warm_up : callable, optional
        Run once per worker as soon as the pool starts (for example, loading the
        compiled kernel), so that the workers boot while the caller prepares
        its tasks.

    Attributes
    ----------
    ahead : int
        Tasks of a map handed to the pool per worker at a time (default 2: one running, one queued, so
        that no worker waits for the next). The report sets 1: its own process takes the tasks the pool
        has not been handed yet (:class:`sdre_cli.report.jobs.Running`).
    """

    ahead = 2

    shares_files = True  # its workers run on this machine
    in_process = False

    def __init__(self, jobs: int, warm_up: Callable[[], Any] | None = None):
        from joblib.externals.loky import ProcessPoolExecutor

        _quiet_resource_tracker()
        self.jobs = jobs
        self._pool = ProcessPoolExecutor(
            max_workers=jobs, initializer=_watch_parent, initargs=(os.getpid(),), env=dict(ONE_THREAD_ENV)
        )
        self._warming = [self._pool.submit(warm_up) for _ in range(jobs)] if warm_up is not None else []

    def __enter__(self) -> LokyExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """End the workers now (also the ones still running a task); idempotent."""
        for f in self._warming:
            f.cancel()
        self._pool.shutdown(wait=True, kill_workers=True)

    def map_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        with self.session(fn) as run:
            yield from run(items)

    @contextlib.contextmanager
    def session(self, fn: Callable[[Any], Any]) -> Iterator[Callable[[Iterable[Any]], Iterator[Any]]]:
        # fn carries the study's shared context (gain tables: up to tens of MB): pickled once
        # here, and unpickled once per worker (_call_cached), not once per task.
        payload = pickle.dumps(fn, protocol=pickle.HIGHEST_PROTOCOL)
        yield functools.partial(self._map, hashlib.sha256(payload).hexdigest(), payload)

    def _map(self, digest: str, payload: bytes, items: Iterable[Any]) -> Iterator[Any]:
        it = iter(items)
        # The tasks queue behind the warm-ups at once (the pool hands out calls in order), so that
        # a worker that is warm starts its first task while another still loads the kernel; a
        # warm-up that fails still ends the map with its error.
        warming = set(self._warming)
        self._warming = []
        pending: set = set(warming)
        limit = self.ahead * self.jobs + len(warming)
        try:
            while True:
                for item in it:
                    pending.add(self._pool.submit(_call_cached, digest, payload, item))
                    if len(pending) >= limit:
                        break
                if not pending:
                    return
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    if f in warming:
                        f.result()
                        warming.discard(f)
                        limit -= 1
                    else:
                        yield f.result()
        finally:
            for f in pending:
                f.cancel()


_FN_CACHE: dict[str, Callable[[Any], Any]] = {}


def _call_cached(digest: str, payload: bytes, item: Any) -> Any:
    """In a worker: ``fn(item)``, with ``fn`` unpickled from ``payload`` only when new to this worker."""
    fn = _FN_CACHE.get(digest)
    if fn is None:
        _FN_CACHE.clear()
        fn = _FN_CACHE[digest] = pickle.loads(payload)
    return fn(item)
