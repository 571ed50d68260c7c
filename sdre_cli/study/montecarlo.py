"""Monte Carlo studies: every case crossed with every uncertainty level.

Each (case, level) pair is a *scenario* of run 0 (nominal inertia) plus N
perturbed runs. The work is cut into :class:`Task` batches; a task carries
everything it needs (controller, scenario, seed) and is small and picklable, so
any executor (:mod:`sdre_cli.study.executors`) can run it. A task hands its trajectories to a *sink* (the
storage layer's writer) and returns only the per-run rows, so memory stays
bounded whatever the study's size.

Results never depend on worker count, batching or completion order: a run's
inertia depends only on (seed, level, run) (see :mod:`sdre_cli.study.dispersion`),
and rows are sorted before they are returned.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from sdre_cli.study.config import Case, Level, StudyConfig
from sdre_cli.study.dispersion import INERTIA_ENTRIES, sample_run
from sdre_cli.study.executors import Executor
from sdre_cli.study.simulate import Controller, RunResult, Scenario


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
    controller: Controller
    scenario: Scenario

    @property
    def n_runs(self) -> int:
        return self.stop - self.start


def count_runs(cfg: StudyConfig) -> int:
    """Runs of a study: every case x level, runs 0..``montecarlo.runs``."""
    assert cfg.montecarlo is not None
    return len(cfg.cases) * len(cfg.montecarlo.levels) * (cfg.montecarlo.runs + 1)


def plan_tasks(cfg: StudyConfig, controllers: dict[str, Controller]) -> Iterator[Task]:
    """Cut the study into tasks of at most ``montecarlo.batch_size`` runs (runs 0..runs per scenario), lazily."""
    assert cfg.montecarlo is not None
    runs, batch_size = cfg.montecarlo.runs, cfg.montecarlo.batch_size
    scenario = Scenario.from_config(cfg)
    for case in cfg.cases:
        for level in cfg.montecarlo.levels:
            for batch, start in enumerate(range(0, runs + 1, batch_size)):
                yield Task(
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


def run_task(task: Task, sink: TrajectorySink) -> list[dict[str, Any]]:
    """Run one task: draw each run's inertia, simulate, hand trajectories to ``sink``; return the rows."""
    rows = []
    results = []
    for run in range(task.start, task.stop):
        scenario = task.scenario
        I_t, redraws, sigma0, omega0 = sample_run(
            task.nominal_inertia, task.level, task.seed, run, scenario.sigma0, scenario.omega0_rad_s
        )
        if task.level.has_initial_dispersion and run > 0:
            scenario = dataclasses.replace(scenario, sigma0=sigma0, omega0_rad_s=omega0)
        res = task.controller.simulate(scenario, I_t)
        row = {
            "case": task.case.name,
            "controller": task.controller.name,
            "level": task.level.name,
            "run": run,
            "status": res.status,
            "reason": res.reason,
            "redraws": redraws,
        }
        row.update({name: float(I_t[i, j]) for name, (i, j) in INERTIA_ENTRIES})
        row.update(res.metrics)
        row.update(n_steps=res.n_steps, n_rejected=res.n_rejected)
        rows.append(row)
        results.append((run, res))
    sink.write(task.case.name, task.level.name, task.batch, results)
    return rows


def execute(
    cfg: StudyConfig,
    controllers: dict[str, Controller],
    sink: TrajectorySink,
    executor: Executor,
    progress: Callable[[int], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every task of the study on ``executor``; rows sorted by case, level, run (config order).

    ``progress`` is called with the number of runs of each finished task.
    """
    assert cfg.montecarlo is not None
    rows: list[dict[str, Any]] = []
    for task_rows in executor.map_unordered(functools.partial(run_task, sink=sink), plan_tasks(cfg, controllers)):
        rows.extend(task_rows)
        if progress is not None:
            progress(len(task_rows))
    order_case = {c.name: i for i, c in enumerate(cfg.cases)}
    order_level = {lv.name: i for i, lv in enumerate(cfg.montecarlo.levels)}
    rows.sort(key=lambda r: (order_case[r["case"]], order_level[r["level"]], r["run"]))
    return rows


def warm_up() -> int:
    """Load the compiled kernel in a worker (from numba's on-disk cache); returns the worker's PID."""
    from sdre_cli.core.engine import warm_kernel

    warm_kernel()
    return os.getpid()
