"""Monte Carlo studies: every case crossed with every uncertainty level.

Each (case, level) pair is a *scenario* of run 0 (nominal inertia) plus N
perturbed runs. The work is cut into :class:`Task` batches; a task carries
everything it needs (controller, scenario, seed) and is small and picklable, so
any joblib backend can run it. A task hands its trajectories to a *sink* (the
storage layer's writer) and returns only the per-run rows, so memory stays
bounded whatever the study's size.

Results never depend on worker count, batching or completion order: a run's
inertia depends only on (seed, level, run) (see :mod:`sdre_cli.study.dispersion`),
and rows are sorted before they are returned.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from sdre_cli.core.metrics import METRIC_UNITS
from sdre_cli.study.config import Case, Level, StudyConfig
from sdre_cli.study.dispersion import sample_inertia
from sdre_cli.study.simulate import GainTableController, RunResult, Scenario

INERTIA_COLUMNS = ("Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz")
"""True-inertia entries (kg m^2), paper eq. 11 layout: ``Ixy`` is entry (1,2)."""
_INERTIA_INDEX = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))

RUN_COLUMNS = (
    "case",
    "level",
    "run",
    "status",
    "reason",
    "redraws",
    *INERTIA_COLUMNS,
    *METRIC_UNITS,
    "n_steps",
    "n_rejected",
)
"""Columns of ``runs.parquet``, in order."""


class TrajectorySink(Protocol):
    """Receives the trajectories of one finished task (implemented by the storage layer)."""

    def write(self, case: str, level: str, batch: int, runs: list[tuple[int, RunResult]]) -> None: ...


@dataclass(frozen=True)
class Task:
    """A batch of runs ``[start, stop)`` of one scenario."""

    case: Case
    level: Level
    batch: int
    start: int
    stop: int
    seed: int
    nominal_inertia: np.ndarray
    controller: GainTableController
    scenario: Scenario

    @property
    def n_runs(self) -> int:
        return self.stop - self.start


def plan_tasks(cfg: StudyConfig, controllers: dict[str, GainTableController], runs: int, batch_size: int) -> list[Task]:
    """Cut the study into tasks of at most ``batch_size`` runs (runs 0..runs per scenario)."""
    assert cfg.montecarlo is not None
    scenario = Scenario.from_config(cfg)
    tasks = []
    for case in cfg.cases:
        for level in cfg.montecarlo.levels:
            for batch, start in enumerate(range(0, runs + 1, batch_size)):
                tasks.append(
                    Task(
                        case,
                        level,
                        batch,
                        start,
                        min(start + batch_size, runs + 1),
                        cfg.montecarlo.seed,
                        cfg.inertia,
                        controllers[case.name],
                        scenario,
                    )
                )
    return tasks


def run_task(task: Task, sink: TrajectorySink) -> list[dict[str, Any]]:
    """Run one task: draw each run's inertia, simulate, hand trajectories to ``sink``; return the rows."""
    rows = []
    results = []
    for run in range(task.start, task.stop):
        I_t, redraws = sample_inertia(task.nominal_inertia, task.level, task.seed, run)
        res = task.controller.simulate(task.scenario, I_t)
        row = {
            "case": task.case.name,
            "level": task.level.name,
            "run": run,
            "status": res.status,
            "reason": res.reason,
            "redraws": redraws,
        }
        row.update({c: float(I_t[i, j]) for c, (i, j) in zip(INERTIA_COLUMNS, _INERTIA_INDEX)})
        row.update(res.metrics)
        row.update(n_steps=res.n_steps, n_rejected=res.n_rejected)
        rows.append(row)
        results.append((run, res))
    sink.write(task.case.name, task.level.name, task.batch, results)
    return rows


def execute(
    tasks: list[Task],
    sink: TrajectorySink,
    jobs: int,
    progress: Callable[[int], None] | None = None,
    workers=None,
) -> list[dict[str, Any]]:
    """Run every task on ``jobs`` workers (joblib, loky backend); rows sorted by case, level, run.

    ``progress`` is called with the number of runs of each finished task;
    ``workers`` is the handle of :func:`start_workers`, if it was called.
    """
    order_case = {}
    order_level = {}
    for t in tasks:
        order_case.setdefault(t.case.name, len(order_case))
        order_level.setdefault(t.level.name, len(order_level))
    rows: list[dict[str, Any]] = []
    for task_rows in _iterate(tasks, sink, jobs, workers):
        rows.extend(task_rows)
        if progress is not None:
            progress(len(task_rows))
    rows.sort(key=lambda r: (order_case[r["case"]], order_level[r["level"]], r["run"]))
    return rows


def _parallel_config():
    from joblib import parallel_config

    # One BLAS/OpenMP thread per worker: the workers themselves use every core.
    return parallel_config(backend="loky", inner_max_num_threads=1)


def _warm_up() -> int:
    """Load the compiled kernel in a worker (from numba's on-disk cache)."""
    from sdre_cli.core.engine import simulate_kernel
    from sdre_cli.core.gain_table import flatten_breakpoints

    bp, off = flatten_breakpoints((np.array([-1.0, 1.0]),) * 6)
    out = np.empty((2, 3))
    args = (np.zeros(3), np.zeros(3), np.eye(3), np.eye(3), 0.001, bp, off, np.zeros((64, 18)), np.ones(3))
    simulate_kernel(*args, np.array([0.0, 1.0]), 1e-6, 1e-9, 1e-11, 100, 10.0, out, out.copy(), out.copy())
    return os.getpid()


def start_workers(jobs: int):
    """Start the worker pool in the background, so that it boots while the caller
    prepares the study; :func:`execute` with the same ``jobs`` reuses it.

    Returns a handle to pass to :func:`execute`, or None when ``jobs == 1``.
    """
    if jobs == 1:
        return None
    from joblib import Parallel, delayed

    with _parallel_config():
        return Parallel(n_jobs=jobs, return_as="generator_unordered", max_nbytes=None)(
            delayed(_warm_up)() for _ in range(jobs)
        )


def _iterate(tasks: list[Task], sink: TrajectorySink, jobs: int, workers=None) -> Iterator[list[dict[str, Any]]]:
    if jobs == 1:
        for t in tasks:
            yield run_task(t, sink)
        return
    from joblib import Parallel, delayed

    if workers is not None:
        for _ in workers:  # the warm-up must finish before the pool takes new work
            pass
    try:
        with _parallel_config():
            # max_nbytes=None: tasks are small, and no memmapping folder is left to clean up.
            parallel = Parallel(
                n_jobs=jobs, return_as="generator_unordered", batch_size=1, pre_dispatch="2*n_jobs", max_nbytes=None
            )
            yield from parallel(delayed(run_task)(t, sink) for t in tasks)
    finally:
        stop_workers()


def discard_workers(workers) -> None:
    """Abandon a pool from :func:`start_workers` that will not be used (the study failed early)."""
    import warnings

    if workers is None:
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # joblib warns that the warm-up tasks were cancelled
        workers.close()
        stop_workers()


def stop_workers() -> None:
    """End the worker pool now (joblib keeps loky workers alive for reuse otherwise)."""
    from joblib.externals.loky import reusable_executor

    executor = getattr(reusable_executor, "_executor", None)
    if executor is not None:
        executor.shutdown(wait=True, kill_workers=True)


def default_jobs() -> int:
    """All cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1
