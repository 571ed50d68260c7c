"""The report's figures: one render job per (case, controller)'s nominal run, per scenario's Monte
Carlo runs and per case's controller overlay, run on all cores, each reading only the trajectories
it draws (memory stays bounded); and the count of figures written, told to the progress callback."""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable, Collection, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

from sdre_cli.report import figures as F
from sdre_cli.report.envelopes import Envelope, scenario_envelope
from sdre_cli.report.montecarlo import scenario_note
from sdre_cli.report.names import Names, distinct
from sdre_cli.report.nominal import nominal_source, steady_angle_deg
from sdre_cli.report.workers import PARALLEL_FROM, pool
from sdre_cli.storage.consistency import TrajectoryIndex
from sdre_cli.storage.results import read_trajectories
from sdre_cli.storage.schema import TRAJECTORY_COLUMNS
from sdre_cli.study.executors import make_executor, map_ordered, usable_cores

Stage = Callable[[str, int, int], None]
"""``progress(stage, figures done, figures planned)``: what the report is doing."""

GROUP = {"nominal": "nominal-run figures", "montecarlo": "Monte Carlo figures", "overlay": "controller overlays"}
"""The figure group of each render job's kind, as the progress names it."""

GROUPS = list(GROUP)
"""The render jobs' kinds in the order :func:`plan` lists them."""


PLANNED = ("case", "controller", "level", "run", "status", "reason", "settling_time_s")
"""The columns of ``runs.parquet`` that :func:`plan` reads."""


def no_progress(stage: str, done: int, total: int) -> None:
    return None


class Counter:
    """The report's PNG figures, planned and written, told to ``progress`` as they are written."""

    def __init__(self, progress: Stage):
        self.progress = progress
        self.done = 0
        self.total = 0
        self._lock = threading.Lock()  # figures are written by this process's threads too (:class:`Running`)

    def plan(self, n: int) -> None:
        self.total += n

    def stage(self, name: str) -> None:
        self.progress(name, self.done, self.total)

    def wrote(self, stage: str, n: int) -> None:
        """``n`` more figures are written; the report is now at ``stage``."""
        with self._lock:
            self.done += n
            self.progress(stage, self.done, self.total)


def png_count(job: dict) -> int:
    return sum(f.endswith(".png") for f in job["files"])


def plan(
    runs: pd.DataFrame,
    present: list,
    index: TrajectoryIndex,
    kept: int | None,
    gaps: dict,
    names: Names,
    compared: dict[str, list[str]],
    skip: Collection[tuple[str, str, str]] = (),
) -> list[dict]:
    """Every render job: the nominal runs, the Monte Carlo runs of the scenarios of ``present`` but
    those of ``skip`` ((case, controller, level); the levels a many-level study does not draw,
    :func:`sdre_cli.report.montecarlo.deciding_levels`), the overlays of the ``compared`` cases
    (case -> its controllers)."""
    # The columns the jobs' notes and settling times read: each scenario's rows are copied, not all of them.
    runs = runs[[c for c in PLANNED if c in runs.columns]]
    pairs = distinct(runs, ["case", "controller"])
    case_no = {c: k for k, c in enumerate(distinct(runs, "case"))}
    sources = {p: nominal_source(runs, present, index, *p, kept=kept) for p in pairs}
    jobs = []
    for case, ctrl in pairs:
        tag = names.tag(case, ctrl)
        level, note = sources[(case, ctrl)]
        jobs.append(
            {
                "kind": "nominal",
                "case": case,
                "controller": ctrl,
                "label": names.label(case, ctrl),
                "k": case_no[case],
                "level": level,
                "note": note,
                "settle_s": F.settling_s(runs, case, ctrl, level, run=0),
                "files": (f"fig_attitude_{tag}.png", f"fig_torque_{tag}.png"),
            }
        )
    for case, ctrl, level in present:
        if (case, ctrl, level) in skip:
            continue
        tag = names.tag(case, ctrl)
        jobs.append(
            {
                "kind": "montecarlo",
                "case": case,
                "controller": ctrl,
                "label": names.label(case, ctrl),
                "level": level,
                "note": scenario_note(runs, gaps, case, ctrl, level, kept),
                "settle_s": F.settling_s(runs, case, ctrl, level),
                "files": (f"fig_mc_attitude_{tag}_{level}.png", f"fig_mc_torque_{tag}_{level}.png"),
            }
        )
    for case, ctrls in compared.items():
        jobs.append(
            {
                "kind": "overlay",
                "case": case,
                "sources": [(c, *sources[(case, c)]) for c in ctrls],
                "files": (f"fig_compare_{case}.png",),
            }
        )
    return [{**j, "kept": kept} for j in jobs]


STAGE = {**GROUP, "distributions": "distribution figure", "sensitivity": "sensitivity", "sweep": "sweep figure"}
"""The progress stage of each kind of task (:func:`run_tasks`) that writes figures; the others (the margins,
the sensitivity rows of a scenario without a figure) write none."""

LONGEST_FIRST = (
    "distributions",
    "margins",
    "sensitivity-rows",
    "montecarlo",
    "nominal",
    "overlay",
    "sensitivity",
    "sweep",
)
"""The order in which the workers are handed the tasks, the longest kinds first, so that the last task to
start is a short one and both cores stay busy to the end. Measured on the sweep (8,844 runs, CPU per task):
the distributions figure 2.5 s; the margins 1.0-1.5 s (python-control's import, the kernel's load); a batch
of sensitivity rows up to 2.6 s (:mod:`sdre_cli.report.sensitivity`; the sweep's 0.6 s); a scenario's Monte
Carlo figures 0.5-1.2 s; a nominal run's 0.3-0.6 s; a case's tornado 0.2-0.4 s; the sweep figure 0.2 s."""


def run_task(kind: str, fn: Callable, *args) -> tuple[str, object]:
    """One task of :func:`run_tasks` (in a worker, or here): ``(kind, fn(*args))``."""
    return kind, fn(*args)


def _run_indexed(k: int, task: tuple) -> tuple[int, tuple[str, object]]:
    return k, run_task(*task)


class _Shared:
    """An iterator that several threads take items from, each item once (the workers' feeding thread and
    this process's own, :class:`Running`)."""

    def __init__(self, items: Iterable) -> None:
        self._it = iter(items)
        self._lock = threading.Lock()

    def __iter__(self) -> _Shared:
        return self

    def __next__(self):
        with self._lock:
            return next(self._it)


class Running:
    """The tasks of :func:`run_tasks` under way; :meth:`result` waits for them."""

    def __init__(self, n: int, queue: _Shared | None, future: Future, done: Callable) -> None:
        self._n, self._queue, self._future, self._done = n, queue, future, done

    def result(self) -> list[tuple[str, object]]:
        """The results ``(kind, fn(*args))`` in the order of the tasks. While the workers have tasks left to
        start, this process runs them too, the next in line each time (it is ready before its workers have
        booted, and otherwise idle until they are done)."""
        mine = []
        if self._queue is not None:
            for k, task in self._queue:
                mine.append(_run_indexed(k, task))
                self._done(mine[-1])
        results = dict(mine)
        results.update(self._future.result())
        return [results[k] for k in range(self._n)]


def run_tasks(tasks: list[tuple], counter: Counter, workers: Workers, pooled: bool, helps: bool = True) -> Running:
    """Run ``tasks``, each ``(kind, fn, *args)`` with ``kind`` one of :data:`LONGEST_FIRST`: when ``pooled``,
    in the background on ``workers``, longest kinds first, and in this process too when it waits for them
    (:meth:`Running.result`) if it ``helps``; else here and now, in the order given. Tell ``counter`` as each
    figure task finishes (a task of a figure kind returns a dict with its ``files``)."""
    group = [0]  # the figure jobs finish out of order: the stage is the latest group any finished job belongs to

    def task_done(done: tuple[int, tuple[str, object]]) -> None:
        kind, result = done[1]
        if kind in GROUP:
            group[0] = max(group[0], GROUPS.index(kind))
            counter.wrote(GROUP[GROUPS[group[0]]], png_count(result))
        elif kind in STAGE:
            counter.wrote(STAGE[kind], png_count(result))

    if not pooled:
        results = []
        for k, t in enumerate(tasks):
            if t[0] in STAGE:
                counter.stage(STAGE[t[0]])
            results.append(_run_indexed(k, t))
            task_done(results[-1])
        future: Future = Future()
        future.set_result(results)
        return Running(len(tasks), None, future, task_done)
    order = sorted(range(len(tasks)), key=lambda k: LONGEST_FIRST.index(tasks[k][0]))
    first = next((tasks[k][0] for k in order if tasks[k][0] in STAGE), None)
    if first is not None:
        counter.stage(STAGE[first])
    queue = _Shared((k, tasks[k]) for k in order)
    future = workers.submit(_run_indexed, queue, on_done=task_done, pooled=True)
    return Running(len(tasks), queue if helps else None, future, task_done)


def distributions_figure(out: Path, runs: pd.DataFrame, limits: F.Limits) -> dict:
    """Draw ``fig_distributions.png`` (and its SVG) into ``out`` (:func:`~sdre_cli.report.figures.distributions`;
    ``runs`` with at least its :func:`~sdre_cli.report.metric_figures.distribution_columns`)."""
    F.save(F.distributions(runs, limits), out / "fig_distributions.png", svg=True)
    return {"files": ("fig_distributions.png",)}


def sweep_figure(out: Path, table: pd.DataFrame, pass_fraction: float, failing: dict, marks) -> dict:
    """Draw ``fig_sweep.png`` (and its SVG) into ``out`` (:func:`~sdre_cli.report.figures.sweep`, its arguments)."""
    F.save(F.sweep(table, pass_fraction, failing, worst=marks), out / "fig_sweep.png", svg=True)
    return {"files": ("fig_sweep.png",)}


def _read(study_dir: Path, job: dict, case: str, level: str, runs: list[int] | None, ctrl: str) -> pd.DataFrame:
    """The trajectories a job draws; none (an empty frame) when the study keeps none."""
    if job.get("kept") == 0:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in TRAJECTORY_COLUMNS})
    return read_trajectories(study_dir, case, level, runs=runs, controller=ctrl)


def render_job(study_dir: Path, out: Path, limits: F.Limits, job: dict) -> dict:
    """Render the figures of one (case, controller)'s nominal run, of one scenario's Monte Carlo runs,
    or the overlay of one case's nominal runs under every controller.

    ``job["note"]`` (failed, missing or not-kept runs) is shown on the figures.
    Returns ``job`` with what was drawn (and, for a nominal run, its steady-state angle).
    """
    kind, case, files, kept = job["kind"], job["case"], job["files"], job.get("kept")
    if kind == "overlay":
        traj, notes = {}, {}
        for ctrl, level, note in job["sources"]:
            traj[ctrl] = _read(study_dir, job, case, level, [0], ctrl)
            if note:
                notes[ctrl] = note
        fig = F.controller_overlay(traj, case, limits.threshold_deg, limits.torque_Nm, notes, limits)
        F.save(fig, out / files[0], svg=True)
        return job
    ctrl, label, level, note = job["controller"], job["label"], job["level"], job["note"]
    a, b = files
    if kind == "nominal":
        run0 = _read(study_dir, job, case, level, [0], ctrl)
        k = job["k"]
        settle = job["settle_s"]
        F.save(F.nominal_attitude(run0, label, limits, settle, 2 * k + 1, note), out / a, svg=True)
        F.save(F.nominal_torque(run0, label, limits, settle, 2 * k + 2, note), out / b, svg=True)
        return {**job, "steady": steady_angle_deg(run0)}
    # One streaming pass over the scenario's trajectories: memory bounded whatever the runs kept.
    settle = job["settle_s"]
    zoom = None if settle is None else F.ZOOM_SETTLING_TIMES * settle
    env = Envelope(t=np.zeros(0)) if kept == 0 else scenario_envelope(study_dir, case, level, ctrl, zoom)
    F.save(F.montecarlo_attitude(env, label, level, limits, settle, 9, note), out / a)
    F.save(F.montecarlo_torque(env, label, level, limits, settle, 10, note), out / b)
    return job


class Workers:
    """The report's worker processes (:func:`sdre_cli.report.workers.pool`: one per core but one), shared by
    every parallel map of one render (:func:`parallel_map`): started once, before the report's imports
    (:func:`sdre_cli.report.workers.early_executor`, given here), by :meth:`start` (early, so that they
    boot while this process reads the study) or by the first map that needs them, and ended with the
    render. A worker's start costs 1.2-1.5 s of CPU (a spawned interpreter importing the report).

    :meth:`submit` runs a map in the background: one thread of this process hands its tasks to the
    workers and collects their results, the maps one after another in the order submitted, while this
    process goes on with its own work (the tables, the figures drawn here).
    """

    def __init__(self, executor=None) -> None:
        """``executor``: workers started already (:func:`sdre_cli.report.workers.early_executor`), or None."""
        self._executor = None
        self._thread: ThreadPoolExecutor | None = None
        if executor is not None:
            self._adopt(executor)

    def _adopt(self, executor) -> None:
        self._executor = executor
        # One task per worker at a time: the others wait where this process can take them (Running).
        self._executor.ahead = 1

    @property
    def started(self) -> bool:
        """Whether the workers are started (:meth:`start`, or given started)."""
        return self._executor is not None

    def start(self, helps: bool = True) -> None:
        """Start the workers now (their imports run while the caller goes on): one per core but one when this
        process ``helps`` with the tasks (:func:`run_tasks`), else one per core."""
        if self._executor is None:
            self._adopt(pool(usable_cores(), helps) if usable_cores() > 1 else make_executor(1))

    @staticmethod
    def pools(tasks: int) -> bool:
        """Whether a map of ``tasks`` tasks runs on the workers (:data:`PARALLEL_FROM` and more cores than one)."""
        return tasks >= PARALLEL_FROM and usable_cores() > 1

    def submit(self, fn, arg_list: list[tuple], on_done: Callable | None = None, pooled: bool | None = None) -> Future:
        """The map of :meth:`map`, its results ``future.result()``: in the background on the workers when
        ``pooled`` (by default: from :data:`PARALLEL_FROM` tasks on, :meth:`pools`; ``on_done`` is then called
        from the background thread), else done here and now."""
        call = functools.partial(_star, fn)
        if not (self.pools(len(arg_list)) if pooled is None else pooled and usable_cores() > 1):
            done: Future = Future()
            with make_executor(1) as serial:
                done.set_result(map_ordered(serial, call, arg_list, on_done=on_done))
            return done
        self.start()
        if self._thread is None:
            self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sdre-report-map")
        return self._thread.submit(map_ordered, self._executor, call, arg_list, on_done)

    def map(self, fn, arg_list: list[tuple], on_done: Callable | None = None) -> list:
        """``fn(*args)`` for each entry, in order (:func:`parallel_map`)."""
        return self.submit(fn, arg_list, on_done).result()

    def close(self) -> None:
        """End the workers (a map still running ends with an error) and the background thread."""
        if self._executor is not None:
            self._executor.close()
            self._executor = None
        if self._thread is not None:
            self._thread.shutdown(wait=True, cancel_futures=True)
            self._thread = None

    def __enter__(self) -> Workers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def parallel_map(fn, arg_list: list[tuple], on_done: Callable | None = None, workers: Workers | None = None) -> list:
    """``fn(*args)`` for each entry, in order, on all cores when there is enough work
    (:data:`PARALLEL_FROM` entries), on ``workers`` when given (else on a pool of its own);
    ``on_done(result)`` as each finishes."""
    if workers is not None:
        return workers.map(fn, arg_list, on_done)
    with Workers() as own:
        return own.map(fn, arg_list, on_done)


def _star(fn, args: tuple):
    return fn(*args)
