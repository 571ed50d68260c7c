"""Monte Carlo studies: every case crossed with every controller and every uncertainty level.

Each (case, controller, level) triple is a *scenario* of run 0 (nominal inertia)
plus N perturbed runs. The work is cut into :class:`Task` batches. A task is a
few names and a run range; everything heavy that every task shares (the
controllers with their gain tables, the scenario) is one :class:`StudyContext`,
which an executor ships to each worker once (:mod:`sdre_cli.study.executors`).
A task touches no file: it returns a :class:`TaskResult` (the per-run rows and
the kept trajectories as plain arrays), and the caller's writer stores it as it
arrives. So a worker needs neither the config file nor the results directory,
and may sit on another machine.

Results never depend on worker count, batching or completion order: a run's
inertia and initial state depend only on (seed, level, run) (see
:mod:`sdre_cli.study.dispersion`), so run k of a level meets the same spacecraft
under every case and controller (the runs are paired), and the writer sorts.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable, Container, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from sdre_cli.study.config import Level, StudyConfig
from sdre_cli.study.dispersion import (
    INERTIA_ENTRIES,
    inertia_from_parameters,
    initial_state_from_parameters,
    parameter_names,
    run_parameters,
    sample_run_parameters,
)
from sdre_cli.study.executors import Executor
from sdre_cli.study.kernel import ensure_kernel
from sdre_cli.study.simulate import Controller, RunResult, Scenario

TRAJECTORY_ARRAYS = (("sigma", "sigma"), ("omega", "omega_e"), ("tau", "tau"))
"""Trajectory column prefixes and the :class:`RunResult` arrays they come from (``<prefix>_1..3``)."""


@dataclass(frozen=True)
class Task:
    """A batch of runs ``[start, stop)`` of one scenario; small, so that it travels cheaply."""

    case: str
    controller: str
    level: str
    batch: int
    start: int
    stop: int

    @property
    def n_runs(self) -> int:
        return self.stop - self.start

    @property
    def key(self) -> tuple[str, str, str, int]:
        """(case, controller, level, batch): names the task's files."""
        return (self.case, self.controller, self.level, self.batch)


@dataclass(frozen=True)
class StudyContext:
    """What every task of a study shares; shipped to each worker once.

    Attributes
    ----------
    seed : int
        The master seed (``montecarlo.seed``).
    nominal_inertia : ndarray, shape (3, 3)
        kg m^2.
    scenario : Scenario
        Initial state, orbit, simulation settings.
    controllers : dict
        ``(case, controller name) -> Controller``.
    levels : dict
        ``level name -> Level``.
    kept_runs : int or None
        Runs ``0 .. kept_runs - 1`` of a scenario keep their trajectories; None: all.
    trajectory_stride : int
        Keep every ``trajectory_stride``-th output sample (``trajectory_step_s / output_step_s``).
    margins_all : bool
        ``analysis.margins: all``: every run's row gets its disk margins (:mod:`sdre_cli.study.margins`).
    """

    seed: int
    nominal_inertia: np.ndarray
    scenario: Scenario
    controllers: dict[tuple[str, str], Controller]
    levels: dict[str, Level]
    kept_runs: int | None = None
    trajectory_stride: int = 1
    margins_all: bool = False

    def keeps(self, run: int) -> bool:
        """Whether run ``run`` of a scenario keeps its trajectory."""
        return self.kept_runs is None or run < self.kept_runs


@dataclass
class TaskResult:
    """What a task returns: its rows (one dict per run, :data:`~sdre_cli.storage.schema.RUN_COLUMNS`)
    and the trajectory columns of its kept runs (None when none is kept)."""

    task: Task
    rows: list[dict[str, Any]]
    trajectories: dict[str, np.ndarray] | None


def make_context(cfg: StudyConfig, controllers: dict[tuple[str, str], Controller]) -> StudyContext:
    """The shared part of every task of ``cfg``'s study."""
    mc = cfg.montecarlo
    assert mc is not None
    stride = 1
    if mc.trajectory_step_s is not None:
        stride = int(round(mc.trajectory_step_s / cfg.simulation.output_step_s))
    return StudyContext(
        seed=mc.seed,
        nominal_inertia=cfg.inertia,
        scenario=Scenario.from_config(cfg),
        controllers=controllers,
        levels={lv.name: lv for lv in mc.levels},
        kept_runs=mc.trajectories,
        trajectory_stride=stride,
        margins_all=cfg.margins == "all",
    )


def count_runs(cfg: StudyConfig) -> int:
    """Runs of a study: every case x controller x level, runs 0..``montecarlo.runs``."""
    assert cfg.montecarlo is not None
    return len(cfg.scenario_pairs()) * len(cfg.montecarlo.levels) * (cfg.montecarlo.runs + 1)


def plan_tasks(cfg: StudyConfig, done: Container[tuple[str, str, str, int]] = ()) -> Iterator[Task]:
    """Cut the study into tasks of at most ``montecarlo.batch_size`` runs, lazily, in config order;
    tasks whose key is in ``done`` (finished batches of a resumed study) are left out."""
    assert cfg.montecarlo is not None
    runs, batch_size = cfg.montecarlo.runs, cfg.montecarlo.batch_size
    for case, spec in cfg.scenario_pairs():
        for level in cfg.montecarlo.levels:
            for batch, start in enumerate(range(0, runs + 1, batch_size)):
                task = Task(case.name, spec.name, level.name, batch, start, min(start + batch_size, runs + 1))
                if task.key not in done:
                    yield task


def run_one(
    context: StudyContext, case: str, controller: str, level: str, run: int, keep: bool | None = None
) -> tuple[dict, RunResult]:
    """One run of a scenario: draw its inertia (and initial state), simulate; its row (with the
    draw's ``disp_`` parameters) and result (with the trajectory only when the run keeps it,
    :meth:`StudyContext.keeps`, or ``keep``)."""
    lv = context.levels[level]
    scenario = context.scenario
    I_t, redraws, sigma0, omega0, params = sample_run_parameters(
        context.nominal_inertia, lv, context.seed, run, scenario.sigma0, scenario.omega0_rad_s
    )
    keep = context.keeps(run) if keep is None else keep
    return _simulate_row(context, case, controller, level, run, I_t, redraws, sigma0, omega0, params, keep)


def run_point(
    context: StudyContext, case: str, controller: str, level: str, params: Mapping[str, float], keep: bool = False
) -> tuple[dict, RunResult]:
    """One run at the point ``params`` (``disp_`` name -> value) of ``level``'s uncertainty set
    (:func:`~sdre_cli.study.dispersion.inertia_from_parameters`,
    :func:`~sdre_cli.study.dispersion.initial_state_from_parameters`), not a drawn one: the row
    (``run`` -1, ``redraws`` 0) and result of :func:`run_one`. Rebuilt from the same ``params``, a
    run is the same bit for bit (``sdre worstcase`` and ``sdre rerun``)."""
    lv = context.levels[level]
    scenario = context.scenario
    full = run_parameters(lv, {name: float(params[name]) for name in parameter_names(lv)})
    I_t = inertia_from_parameters(context.nominal_inertia, lv, full)
    sigma0, omega0 = initial_state_from_parameters(scenario.sigma0, scenario.omega0_rad_s, lv, full)
    return _simulate_row(context, case, controller, level, -1, I_t, 0, sigma0, omega0, full, keep, perturbed=True)


def _simulate_row(
    context: StudyContext,
    case: str,
    controller: str,
    level: str,
    run: int,
    I_t: np.ndarray,
    redraws: int,
    sigma0: np.ndarray,
    omega0: np.ndarray,
    params: dict[str, float],
    keep: bool,
    perturbed: bool = False,
) -> tuple[dict, RunResult]:
    scenario = context.scenario
    if context.levels[level].has_initial_dispersion and (run > 0 or perturbed):
        scenario = dataclasses.replace(scenario, sigma0=sigma0, omega0_rad_s=omega0)
    res = context.controllers[(case, controller)].simulate(scenario, I_t, keep_trajectory=keep)
    row = {
        "case": case,
        "controller": controller,
        "level": level,
        "run": run,
        "status": res.status,
        "reason": res.reason,
        "redraws": redraws,
    }
    entries = I_t.tolist()
    row.update({name: entries[i][j] for name, (i, j) in INERTIA_ENTRIES})
    row.update(res.metrics)
    row.update(res.linear)
    row.update(n_steps=res.n_steps, n_rejected=res.n_rejected)
    row.update(params)
    return row, res


def trajectory_columns(runs: list[tuple[int, RunResult]], stride: int = 1) -> dict[str, np.ndarray]:
    """The trajectory columns (:data:`~sdre_cli.storage.schema.TRAJECTORY_COLUMNS`) of ``runs``,
    every ``stride``-th output sample."""
    pick = slice(None, None, stride)
    n = len(runs[0][1].t[pick])
    cols = {
        "run": np.repeat(np.array([r for r, _ in runs], dtype=np.int32), n),
        "t": np.concatenate([res.t[pick] for _, res in runs]),
    }
    for name, attr in TRAJECTORY_ARRAYS:
        arrays = [getattr(res, attr)[pick] for _, res in runs]
        for i in range(3):  # each column gathered in one copy (not the rows' block, then its columns)
            cols[f"{name}_{i + 1}"] = np.concatenate([a[:, i] for a in arrays])
    return cols


def run_task(task: Task, context: StudyContext) -> TaskResult:
    """Run one task; returns its rows and its kept trajectories (writes nothing)."""
    rows, kept = [], []
    for run in range(task.start, task.stop):
        row, res = run_one(context, task.case, task.controller, task.level, run)
        if context.margins_all:
            from sdre_cli.study.margins import disk_margin_columns  # python-control only when asked for

            row.update(disk_margin_columns(context.controllers[(task.case, task.controller)], context.scenario, row))
        rows.append(row)
        if context.keeps(run):
            kept.append((run, res))
    return TaskResult(task, rows, trajectory_columns(kept, context.trajectory_stride) if kept else None)


def _run_then(task: Task, context: StudyContext, then: Callable[[TaskResult], Any]) -> Any:
    return then(run_task(task, context))


def execute(
    cfg: StudyConfig,
    context: StudyContext,
    executor: Executor,
    on_result: Callable[[Any], None],
    done: Container[tuple[str, str, str, int]] = (),
    then: Callable[[TaskResult], Any] | None = None,
) -> None:
    """Run every task of the study not in ``done`` on ``executor``; ``on_result`` gets each
    :class:`TaskResult` as it finishes (in completion order: the writer sorts), or, with ``then``,
    ``then(result)`` computed where the task ran (a worker that stores its own batch's files)."""
    fn = functools.partial(run_task, context=context)
    if then is not None:
        fn = functools.partial(_run_then, context=context, then=then)
    for result in executor.map_unordered(fn, plan_tasks(cfg, done)):
        on_result(result)


def warm_up(variants: tuple[str, ...] | None = None) -> int:
    """Load the compiled kernel's ``variants`` in a worker (from numba's on-disk cache; compiled there
    by one process only when the cache is cold, :func:`~sdre_cli.study.kernel.ensure_kernel`); returns
    the worker's PID."""
    ensure_kernel(variants)
    return os.getpid()
