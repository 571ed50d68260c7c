"""The threads executor: ``jobs`` threads of this process, for a study too small to pay back worker processes.

A loky worker costs its start-up before its first run: a Python process, the imports (numpy,
numba, sdre) and the kernel loaded from numba's cache, about 0.8 s of CPU each here (README, Speed).
The paper's 808 runs compute in about that. Threads need none of it: the kernel is loaded once,
in this process, while the gain tables are solved, and the runs share it. They run in parallel
where it matters: the kernel (:func:`~sdre_cli.core.engine.simulate_kernel`, three quarters of a
run) and the Parquet writes of the kept trajectories release the GIL; a run's Python (drawing its
inertia, packing its arguments, its row) holds it. Everything a run touches is its own or
read-only (the controllers' tables and law packs), and what is per thread is kept per thread (the
random generator, the scratch samples), so the results are those of every other executor, bit
for bit. The interface is :class:`sdre_cli.study.executors.Executor`'s; :func:`threads_instead` is
the rule by which ``sdre montecarlo`` picks it for a small study.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from typing import Any

WORKER_START_S = 0.8
"""CPU seconds a loky worker spends before its first run: a Python process, numpy, numba and sdre
imported, the kernel loaded from numba's cache (0.8 to 0.9 s measured on the 2-core development
machine, shared at a load of 4 to 6; a quiet machine's is lower)."""

THREADS_BELOW_S = 5.0
"""A study whose runs :func:`sdre_cli.console.one_job_s` estimates below this runs on threads of this
process (``--backend threads``) when ``--backend loky`` would start workers: at most about 2 s of real
run time there (the estimate is a loaded machine's), which the workers' start-up
(:data:`WORKER_START_S` each, on the same cores) would not pay back, while threads run the kernel
and the Parquet writes in parallel."""


def threads_instead(scheduler: str | None, jobs: int, cfg, one_job: float, address_limit: int | None) -> str | None:
    """With no ``--backend`` given, the line saying that the study ``cfg``'s runs, estimated at
    ``one_job`` seconds on one job (:func:`sdre_cli.console.one_job_s`), go on ``jobs`` threads of this
    process, not on loky workers whose start-up they would not pay back (:data:`THREADS_BELOW_S`);
    else None (loky). Not for ``analysis.margins: all``, whose runs call python-control, nor under an
    ``address_limit`` (``ulimit -v``, :func:`~sdre_cli.study.resources.address_space_limit`), which the
    resource checks model per process: there one process would hold every thread's task."""
    if scheduler is not None or jobs <= 1 or cfg.margins == "all" or one_job >= THREADS_BELOW_S:
        return None
    if address_limit is not None:
        return None
    return (
        f"note: about {one_job:.1f} s of runs on one job would not pay back starting {jobs} worker processes "
        f"(about {WORKER_START_S:g} s of CPU each): they run on {jobs} threads of this process (--backend threads)"
    )


def backend_for(
    chosen: str | None, scheduler: str | None, jobs: int, cfg, one_job: float, address_limit: int | None
) -> tuple[str, str | None]:
    """The backend of a command's runs, estimated at ``one_job`` seconds on one job: ``chosen``
    (``--backend``), else threads by :func:`threads_instead`, else loky; and the line that says so
    when it picked threads itself (else None)."""
    if chosen is not None:
        return chosen, None
    note = threads_instead(scheduler, jobs, cfg, one_job, address_limit)
    return ("threads" if note is not None else "loky"), note


class ThreadExecutor:
    """``jobs`` threads of this process.

    Parameters
    ----------
    jobs : int
        Threads.
    warm_up : callable, optional
        Run once, on one of the threads, as soon as the executor is made (loading the compiled
        kernel: the threads share it), so that it overlaps the caller's preparation of its tasks.
    """

    shares_files = True  # its tasks run in this process
    in_process = True

    def __init__(self, jobs: int, warm_up: Callable[[], Any] | None = None):
        self.jobs = jobs
        self._pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="sdre-run")
        self._warming = [self._pool.submit(warm_up)] if warm_up is not None else []

    def __enter__(self) -> ThreadExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Drop the tasks not started and wait for the running ones (a task is one batch of runs); idempotent."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def map_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        # The warm-up's error (a kernel that cannot load) ends the map, as on the other executors.
        for f in self._warming:
            f.result()
        self._warming = []
        it = iter(items)
        pending: set = set()
        try:
            while True:
                for item in it:  # a few tasks per thread in flight: a million items never sit in memory
                    pending.add(self._pool.submit(fn, item))
                    if len(pending) >= 2 * self.jobs:
                        break
                if not pending:
                    return
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    yield f.result()
        finally:
            for f in pending:
                f.cancel()

    @contextlib.contextmanager
    def session(self, fn: Callable[[Any], Any]) -> Iterator[Callable[[Iterable[Any]], Iterator[Any]]]:
        yield functools.partial(self.map_unordered, fn)


def import_in_background(module: str) -> threading.Thread:
    """Start importing ``module`` on a daemon thread of its own, and return it: for a command to overlap
    an import it needs later with work that leaves a core free (the runs of a study on threads, the
    workers of a search). Start it once the command's own imports are done (two threads each part-way
    through importing modules that import each other can deadlock). The later ``import`` waits for it;
    an import that fails here is done, and fails, again where the module is used."""

    def load() -> None:
        with contextlib.suppress(Exception):
            importlib.import_module(module)

    thread = threading.Thread(target=load, name=f"sdre-import-{module}", daemon=True)
    thread.start()
    return thread
