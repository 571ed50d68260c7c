"""Executors: where the tasks of a study (or the figures of a report) run.

One small interface, :class:`Executor`: a context manager with
``map_unordered(fn, items)``, which yields ``fn(item)`` for every item as each
finishes. Items are drawn lazily from ``items`` (at most a few per worker are in
flight), so a study of a million runs never builds its task list in memory.
Results must never depend on the executor: callers sort what they get.

- :class:`SerialExecutor` runs everything in this process.
- :class:`ThreadExecutor` runs on threads of this process (the kernel releases the GIL), in
  :mod:`sdre_cli.study.thread_pool`: for a study too small to pay back worker processes' start-up.
- :class:`LokyExecutor` runs on a pool of loky worker processes (joblib's
  process pool), in :mod:`sdre_cli.study.loky_pool`, where everything joblib-specific lives.
- :class:`DaskExecutor` runs on a ``dask.distributed`` cluster: one at a
  scheduler address, or a ``LocalCluster`` started for the study. ``fn`` (which
  may carry megabytes of shared context) goes to each worker once; only the
  small items travel per task. Everything Dask-specific lives here and in
  :mod:`sdre_cli.study.dask_checks` (what keeps a Dask study from hanging), and
  Dask is imported only when this executor is made (it is the optional extra
  ``sdre-cli[dask]``).

:func:`make_executor` picks one by backend name (``serial``, ``threads``, ``loky``, ``dask``).

Results are identical on every executor, bit for bit, given the same platform
and the same wheels (numpy, scipy, numba, llvmlite) wherever a task runs: a
worker on another CPU architecture or with other library builds may round
differently.

A new executor is one more class with the same four methods (:meth:`Executor.session` ships ``fn``
once for many maps: the generations of a worst-case search).
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
import os
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol

from sdre_cli.errors import SdreError
from sdre_cli.study.loky_pool import ONE_THREAD_ENV, LokyExecutor
from sdre_cli.study.quoting import short_repr
from sdre_cli.study.thread_pool import ThreadExecutor

BACKENDS = ("serial", "threads", "loky", "dask")
"""The executor backends :func:`make_executor` knows (``sdre montecarlo --backend``)."""

DASK_INSTALL = "pip install 'sdre-cli[dask]'"
"""How to install the optional Dask backend (named in the error when it is missing)."""

DASK_TASKS_PER_THREAD = 3
"""Dask tasks in flight per worker thread: enough to hide the scheduler's round trip, few enough that a
million items never sit in memory (client, scheduler or workers)."""

DASK_LIMIT_REFRESH_S = 5.0
"""How often (s) the Dask executor re-reads the cluster's thread count, so workers that join later get work."""


DASK_SCHEDULER_WAIT_S = 60.0
"""How long (s) a study waits for a first worker at a scheduler that has none, or for one to come back when
every worker has gone mid-study (``--scheduler-wait``)."""


class BackendError(SdreError):
    """An executor cannot be made: an unknown backend, Dask not installed, or a scheduler out of reach."""


Mapper = Callable[[Iterable[Any]], Iterator[Any]]
"""What an executor's :meth:`Executor.session` yields: ``run(items)``, the results in completion order."""


class Executor(Protocol):
    """Runs ``fn`` over items; the seam behind which serial, loky or cluster execution sits.

    Attributes
    ----------
    jobs : int
        Tasks it runs at once.
    shares_files : bool
        Whether its tasks run on this machine, so that a task may write its own files into the
        caller's staging directory (serial, loky) instead of sending its arrays back (Dask, whose
        workers may be elsewhere).
    in_process : bool
        Whether its tasks run in this process (serial, threads): then this process's own Python
        work (an import, say) takes the GIL from the runs, so it waits until they are done.
    """

    jobs: int
    shares_files: bool
    in_process: bool

    def __enter__(self) -> Executor: ...

    def __exit__(self, *exc: object) -> None: ...

    def close(self) -> None:
        """End the workers (idempotent)."""
        ...

    def map_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        """Yield ``fn(item)`` for each item, in completion order."""
        ...

    def session(self, fn: Callable[[Any], Any]) -> contextlib.AbstractContextManager[Mapper]:
        """``fn`` shipped to the workers once, for many maps: the context yields ``run(items)``,
        which is ``map_unordered(fn, items)`` without shipping ``fn`` again (a search's
        generations, :mod:`sdre_cli.study.worstcase`)."""
        ...


def usable_cores() -> int:
    """The number of cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


class SerialExecutor:
    """Everything in this process, in order."""

    jobs = 1
    shares_files = True
    in_process = True

    def __enter__(self) -> SerialExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def close(self) -> None:
        return None

    def map_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        for item in items:
            yield fn(item)

    @contextlib.contextmanager
    def session(self, fn: Callable[[Any], Any]) -> Iterator[Mapper]:
        yield functools.partial(self.map_unordered, fn)


def _import_distributed() -> Any:
    """The ``distributed`` module, or a one-line :class:`BackendError` saying how to install it."""
    try:
        import distributed
    except ImportError as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise BackendError(f"--backend dask: dask.distributed is not importable ({why}); {DASK_INSTALL}") from None
    return distributed


@functools.cache
def _shipped_fn_plugin() -> type:
    """The worker plugin class that holds one map's ``fn`` on every worker (made when Dask is first used).

    A plugin, not a scattered future: the scheduler keeps it and installs it on
    every worker that joins later (a restarted one too) before that worker takes
    a task, and no memory manager drops it between tasks. The class is local, so
    it is pickled by value and only ``fn`` itself needs ``sdre_cli`` on the worker.
    """
    from distributed import WorkerPlugin

    class ShippedFn(WorkerPlugin):
        def __init__(self, payload: bytes, warm_up: bytes | None = None):
            self.payload = payload  # fn, pickled once on the client
            self.warm_up = warm_up  # the executor's warm-up, pickled likewise (None: none)
            self.fn: Callable[[Any], Any] | None = None

        def setup(self, worker: Any) -> None:
            # Unpickled here, not as the plugin itself, so that a worker which cannot
            # import what fn needs reports the error to the client.
            import logging

            from distributed.protocol.pickle import loads

            self.fn = loads(self.payload)
            if self.warm_up is not None:
                # Before the worker takes a task: a worker that joined after the executor's warm-up
                # tasks loads (or compiles) the kernel here, so no task's time includes it.
                t0 = time.perf_counter()
                loads(self.warm_up)()
                logging.getLogger("distributed.worker").info(
                    "sdre: kernel ready on %s in %.1f s", worker.address, time.perf_counter() - t0
                )

    return ShippedFn


def _call_shipped(plugin_name: str, item: Any) -> Any:
    """A Dask task: ``fn(item)`` with the ``fn`` this worker's plugin ``plugin_name`` holds."""
    from distributed import get_worker

    return get_worker().plugins[plugin_name].fn(item)


def _killed_worker_error(exc: Exception) -> BackendError:
    """The one line for a ``KilledWorker``: a task whose workers died while running it, too often."""
    allowed = getattr(exc, "allowed_failures", None)
    last = getattr(getattr(exc, "last_worker", None), "address", None)
    if isinstance(allowed, int):
        deaths = f"{allowed + 1} worker{'s' if allowed else ''} died while running it (more than "
        deaths += f"distributed.scheduler.allowed-failures = {allowed})"
    else:
        deaths = "its workers died while running it"
    where = f", the last at {last}" if isinstance(last, str) else ""
    return BackendError(f"a Dask task failed: {deaths}{where}; see the worker logs")


def _worker_import_error(exc: ImportError) -> BackendError:
    first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return BackendError(f"a Dask worker cannot import what the tasks need ({first}); {DASK_INSTALL} on every worker")


class DaskExecutor:
    """Tasks on a ``dask.distributed`` cluster: the one at ``scheduler``, or a LocalCluster of ``jobs`` workers.

    ``fn`` of each :meth:`map_unordered` is pickled once and installed on every
    worker (also on one that joins or restarts later); each task carries only its
    item, and its result comes back to this process. A worker that dies has its
    tasks rerun elsewhere by the scheduler (up to Dask's
    ``distributed.scheduler.allowed-failures``, 3 by default, then the task fails
    with ``KilledWorker``); an exception raised by ``fn`` is not retried: it
    surfaces once, from :meth:`map_unordered`.

    Parameters
    ----------
    jobs : int
        Workers of the LocalCluster started when ``scheduler`` is None (one
        process, one thread each, on 127.0.0.1, no dashboard, one BLAS and one
        numba thread). Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler, for example ``tcp://host:8786``.
        That cluster is left running by :meth:`close`.
    warm_up : callable, optional
        Run once on each worker present at start (as a task, so the worker's
        event loop stays responsive), for example to load the compiled kernel;
        the first :meth:`map_unordered` waits for it.
    connect_timeout_s : float
        How long to try to reach ``scheduler`` and complete a Dask handshake with it (s).
    scheduler_wait_s : float
        How long to wait for a first worker when the scheduler has none, and how long a running
        map waits when every worker has gone (s; ``--scheduler-wait``): then a one-line error.

    Raises
    ------
    BackendError
        One line naming the address: ``dask.distributed`` is not installed,
        ``scheduler`` is not an address, no scheduler answers there within
        ``connect_timeout_s`` (nothing listens, something else does, or it never
        completes the handshake), or it has no worker after ``scheduler_wait_s``.
    """

    shares_files = False  # a worker may sit on another machine: its results come back here
    in_process = False

    def __init__(
        self,
        jobs: int,
        scheduler: str | None = None,
        warm_up: Callable[[], Any] | None = None,
        connect_timeout_s: float = 10.0,
        scheduler_wait_s: float = DASK_SCHEDULER_WAIT_S,
    ):
        distributed = _import_distributed()
        self.scheduler = scheduler
        self._wait_s = scheduler_wait_s
        self._cluster: Any = None
        self._closed = False
        self._outstanding: set = set()  # futures submitted and not yet handed back, cancelled by close()
        if scheduler is None:
            # One BLAS and one numba thread per worker. They must be in the environment before the worker
            # process starts: a spawned worker re-imports the parent's main module (and so numpy and numba)
            # before it applies its ``env``. Dask's nannies therefore set "pre-spawn" variables in this
            # process's environment before each spawn (they do so for the BLAS ones by default).
            import dask

            pre_spawn = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}), **ONE_THREAD_ENV}
            with dask.config.set({"distributed.nanny.pre-spawn-environ": pre_spawn}):
                self._cluster = distributed.LocalCluster(
                    n_workers=jobs,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address=None,
                    env=dict(ONE_THREAD_ENV),
                )
            try:
                self.client = distributed.Client(self._cluster, set_as_default=False)
            except BaseException:
                self._cluster.close()
                raise
        else:
            self.client = self._connect(distributed, scheduler, connect_timeout_s, scheduler_wait_s)
        self.jobs = max(1, sum(self.client.nthreads().values()))
        self._limit, self._limit_at = DASK_TASKS_PER_THREAD * self.jobs, time.monotonic()
        self._warming: list = []
        self._warm_up = warm_up  # also run by each map's worker plugin: a worker that joins later is warmed too
        if warm_up is not None:
            # One per worker, but not pinned hard: a worker that goes away must not leave its warm-up waiting.
            self._warming = [
                self.client.submit(
                    warm_up, key=f"sdre-warm-up-{k}-{uuid.uuid4().hex}", workers=[w], allow_other_workers=True
                )
                for k, w in enumerate(self.client.nthreads())
            ]

    @staticmethod
    def _connect(distributed: Any, address: str, timeout_s: float, wait_s: float) -> Any:
        """A client of the scheduler at ``address``, once it has a worker; else the one-line error.

        The probe (:func:`~sdre_cli.study.dask_checks.scheduler_identity`) comes first: it
        completes a Dask handshake within ``timeout_s`` whatever listens there, and a
        client whose connection fails would be left half-made (closing it when it is
        collected blocks and prints a traceback).
        """
        from sdre_cli.study.dask_checks import ProbeError, ProbeTimeout, scheduler_identity

        unreachable = f"cannot reach the Dask scheduler at {address} within {timeout_s:g} s"
        try:
            identity = scheduler_identity(address, timeout_s)
        except ProbeTimeout:
            raise BackendError(unreachable) from None
        except ProbeError as exc:
            raise BackendError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
        except (ValueError, TypeError) as exc:  # not an address at all
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise BackendError(f"--scheduler: not a Dask scheduler address, {short_repr(address)} ({first})") from None
        try:
            client = distributed.Client(address, timeout=timeout_s, set_as_default=False)
        except (OSError, TimeoutError):  # it went away since the probe
            raise BackendError(unreachable) from None
        try:
            if not identity["n_workers"]:
                if wait_s <= 0:  # distributed reads a timeout of 0 as none at all
                    raise TimeoutError
                client.wait_for_workers(1, timeout=wait_s)
        except (TimeoutError, OSError):
            client.close()
            raise BackendError(
                f"the Dask scheduler at {address} has no workers after {wait_s:g} s (--scheduler-wait)"
            ) from None
        except BaseException:
            client.close()
            raise
        return client

    def _in_flight_limit(self) -> int:
        """Tasks to keep submitted: a few per worker thread the cluster has now (at least one thread's worth)."""
        return DASK_TASKS_PER_THREAD * max(1, sum(self.client.nthreads().values()))

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Cancel every task still pending; close the client, and the LocalCluster if this started one; idempotent.

        A cluster at a ``scheduler`` address keeps running. A task already running
        there cannot be interrupted (Dask runs it in a thread): it finishes and its
        result is dropped.
        """
        if self._closed:
            return
        self._closed = True
        try:
            pending = [f for f in [*self._warming, *self._outstanding] if not f.done()]
            if pending:
                with contextlib.suppress(Exception):  # the connection may already be gone
                    self.client.cancel(pending)
            self._warming, self._outstanding = [], set()
            self.client.close()
        finally:
            if self._cluster is not None:
                self._cluster.close()

    def _cancelled_error(self, starved: bool) -> BackendError:
        """The one line for a task of a running map that the map did not cancel itself."""
        where = f"the Dask scheduler at {self.scheduler}" if self.scheduler else "the local Dask cluster"
        if starved:
            return BackendError(f"{where} has had no workers for {self._wait_s:g} s (--scheduler-wait)")
        return BackendError(f"{where} cancelled a task of the study (was it closed or restarted?)")

    def _finish_warm_up(self, warming: list, watch: Any) -> None:
        from concurrent.futures import CancelledError

        from distributed import KilledWorker

        try:
            self.client.gather(warming)
        except ImportError as exc:
            raise _worker_import_error(exc) from None
        except KilledWorker as exc:
            raise _killed_worker_error(exc) from None
        except CancelledError:  # by the watch (no worker left to run it), or by the cluster
            raise self._cancelled_error(watch.starved) from None

    def map_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        """Yield ``fn(item)`` for each item in completion order; at most a few tasks per worker thread in flight.

        Raises
        ------
        BackendError
            When a worker cannot import what ``fn`` needs, a task's workers died more often than
            ``distributed.scheduler.allowed-failures`` allows (``KilledWorker``), the cluster has had
            no worker for ``scheduler_wait_s``, or the cluster cancelled a task.
        Exception
            The first exception ``fn`` raised on a worker (the rest of the map is cancelled).
        """
        with self.session(fn) as run:
            yield from run(items)

    @contextlib.contextmanager
    def session(self, fn: Callable[[Any], Any]) -> Iterator[Mapper]:
        """``fn`` installed on every worker once (a worker plugin), for every map of the block;
        each task of them carries only its item. Raises as :meth:`map_unordered`."""
        distributed = _import_distributed()
        from distributed.protocol.pickle import dumps

        from sdre_cli.study.dask_checks import WorkerWatch

        client = self.client
        warming, self._warming = self._warming, []
        mine: set = set()
        # Watches the warm-up too: a worker that leaves before its warm-up ends leaves it waiting.
        # mine.copy() is one C call: safe beside the map's own changes to the set.
        watch = WorkerWatch(client, self._wait_s, lambda: client.cancel([*warming, *mine.copy()]))
        name = f"sdre-fn-{uuid.uuid4().hex}"
        registered = False
        try:
            self._finish_warm_up(warming, watch)
            try:
                warm = dumps(self._warm_up) if self._warm_up is not None else None
                client.register_plugin(_shipped_fn_plugin()(dumps(fn), warm), name=name)
                registered = True
            except ImportError as exc:
                raise _worker_import_error(exc) from None
            yield functools.partial(self._map, distributed, client, name, itertools.count(), mine, watch)
        finally:
            # Whether the maps ended, failed, or their caller stopped (Ctrl-C): nothing of them may keep running.
            with contextlib.suppress(Exception):
                if mine:
                    client.cancel(list(mine))
                if registered:
                    client.unregister_worker_plugin(name)
            self._outstanding -= mine
            watch.stop()

    def _map(
        self,
        distributed: Any,
        client: Any,
        name: str,
        counter: Iterator[int],
        mine: set,
        watch: Any,
        items: Iterable[Any],
    ) -> Iterator[Any]:
        """One map of a :meth:`session` under ``watch``; ``mine`` holds the session's futures not yet handed back."""
        it = iter(items)
        finished = distributed.as_completed(loop=client.loop, with_results=True, raise_errors=True)
        ours: set = set()

        def submit(n: int) -> None:
            for item in itertools.islice(it, n):
                f = client.submit(_call_shipped, name, item, key=f"{name}-{next(counter)}")
                mine.add(f)
                ours.add(f)
                self._outstanding.add(f)
                finished.add(f)

        def results() -> Iterator[tuple[Any, Any]]:
            try:
                yield from finished
            except ImportError as exc:  # a worker lacks a module a task needs
                raise _worker_import_error(exc) from None
            except distributed.KilledWorker as exc:  # the caller keeps what finished: a failed batch, not a crash
                raise _killed_worker_error(exc) from None

        try:
            submit(self._limit)
            for future, result in results():
                if future.status == "cancelled":  # not by this map: by the watch, or by the cluster
                    raise self._cancelled_error(watch.starved)
                mine.discard(future)
                ours.discard(future)
                self._outstanding.discard(future)
                del future  # the result is here: let the worker forget it
                if time.monotonic() - self._limit_at > DASK_LIMIT_REFRESH_S:
                    self._limit, self._limit_at = self._in_flight_limit(), time.monotonic()
                submit(max(0, self._limit - len(ours)))  # keep the workers busy while the caller takes the result
                yield result
        finally:
            # A map its caller left early (an error, Ctrl-C) leaves nothing running.
            with contextlib.suppress(Exception):
                if ours:
                    client.cancel(list(ours))
            mine.difference_update(ours)
            self._outstanding -= ours


def make_executor(
    jobs: int,
    warm_up: Callable[[], Any] | None = None,
    backend: str = "loky",
    scheduler: str | None = None,
    connect_timeout_s: float = 10.0,
    scheduler_wait_s: float = DASK_SCHEDULER_WAIT_S,
) -> Executor:
    """The executor for ``backend`` (``sdre montecarlo --backend``), started now so its workers boot early.

    - ``serial``: :class:`SerialExecutor` (``jobs`` is ignored).
    - ``threads``: a :class:`SerialExecutor` for one job, else a :class:`ThreadExecutor` of ``jobs``.
    - ``loky`` (default): a :class:`SerialExecutor` for one job, else a :class:`LokyExecutor` of ``jobs``.
    - ``dask``: a :class:`DaskExecutor` on the cluster at ``scheduler``, or, without one, on a
      LocalCluster of ``jobs`` workers (``jobs`` is ignored with ``scheduler``), trying
      ``connect_timeout_s`` (s) to reach ``scheduler`` and waiting up to ``scheduler_wait_s`` (s)
      for its first worker.

    Raises
    ------
    BackendError
        One line: ``backend`` is not one of :data:`BACKENDS`; ``scheduler`` is given with a backend
        other than ``dask``; or, for ``dask``, ``dask.distributed`` is not installed (the message says
        ``pip install 'sdre-cli[dask]'``), ``scheduler`` is not an address, or no scheduler answers
        there within ``connect_timeout_s`` ("cannot reach the Dask scheduler at ADDRESS ..."), or it has
        no worker after ``scheduler_wait_s``.
    """
    check_backend(backend)
    if not (math.isfinite(scheduler_wait_s) and scheduler_wait_s >= 0):
        raise BackendError(f"--scheduler-wait: must be a number of seconds >= 0, got {short_repr(scheduler_wait_s)}")
    if scheduler is not None and backend != "dask":
        raise BackendError(f"--scheduler: needs --backend dask, got --backend {backend}")
    if backend == "dask":
        return DaskExecutor(
            jobs,
            scheduler=scheduler,
            warm_up=warm_up,
            connect_timeout_s=connect_timeout_s,
            scheduler_wait_s=scheduler_wait_s,
        )
    if backend == "serial" or jobs <= 1:
        return SerialExecutor()
    if backend == "threads":
        return ThreadExecutor(jobs, warm_up)
    return LokyExecutor(jobs, warm_up)


def check_backend(backend: str) -> None:
    """Raise :class:`BackendError` for a backend not in :data:`BACKENDS` (before any work starts)."""
    if backend not in BACKENDS:
        raise BackendError(f"--backend: must be one of {', '.join(BACKENDS)}, got {short_repr(backend)}")


def _indexed(fn: Callable[[Any], Any], pair: tuple[int, Any]) -> tuple[int, Any]:
    return pair[0], fn(pair[1])


def map_ordered(
    executor: Executor,
    fn: Callable[[Any], Any],
    items: Iterable[Any],
    on_done: Callable[[Any], None] | None = None,
) -> list[Any]:
    """``[fn(item) for item in items]``, run on ``executor``; ``on_done(result)`` as each one finishes."""
    return ordered(functools.partial(executor.map_unordered, functools.partial(_indexed, fn)), items, on_done)


@contextlib.contextmanager
def ordered_session(executor: Executor, fn: Callable[[Any], Any]) -> Iterator[Callable[[Iterable[Any]], list[Any]]]:
    """An :meth:`Executor.session` of ``fn`` whose maps return ``[fn(item) for item in items]`` in order."""
    with executor.session(functools.partial(_indexed, fn)) as run:
        yield functools.partial(ordered, run)


def ordered(
    run: Callable[[Iterable[Any]], Iterator[Any]], items: Iterable[Any], on_done: Callable[[Any], None] | None = None
) -> list[Any]:
    """The results of ``run(enumerate(items))`` (pairs ``(i, result)``, any order) in item order."""
    done = {}
    for i, result in run(enumerate(items)):
        done[i] = result
        if on_done is not None:
            on_done(result)
    return [done[i] for i in range(len(done))]
