"""The report's figures: one render job per (case, controller)'s nominal run, per scenario's Monte
Carlo runs and per case's controller overlay, run on all cores, each reading only the trajectories
it draws (memory stays bounded); and the count of figures written, told to the progress callback."""

from __future__ import annotations

import functools
from collections.abc import Callable, Collection
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

from sdre_cli.report import figures as F
from sdre_cli.report.envelopes import Envelope, scenario_envelope
from sdre_cli.report.montecarlo import scenario_note
from sdre_cli.report.names import Names, distinct
from sdre_cli.report.nominal import nominal_source, steady_angle_deg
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

    def plan(self, n: int) -> None:
        self.total += n

    def stage(self, name: str) -> None:
        self.progress(name, self.done, self.total)

    def wrote(self, stage: str, n: int) -> None:
        """``n`` more figures are written; the report is now at ``stage``."""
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


def draw(
    study_dir: Path, out: Path, limits: F.Limits, jobs: list[dict], counter: Counter, workers: Workers | None = None
) -> Future:
    """Start the render jobs on all cores (in the background on ``workers`` when given); tell ``counter`` as
    each group of figures is written. Returns the future of the jobs' results (:func:`render_job`), in order."""
    group = [0]  # the jobs finish out of order: the stage is the latest group any finished job belongs to

    def job_done(d: dict) -> None:
        group[0] = max(group[0], GROUPS.index(d["kind"]))
        counter.wrote(GROUP[GROUPS[group[0]]], png_count(d))

    if jobs:
        counter.stage(GROUP[jobs[0]["kind"]])
    args = [(study_dir, out, limits, j) for j in jobs]
    if workers is not None:
        return workers.submit(render_job, args, on_done=job_done)
    done: Future = Future()
    done.set_result(parallel_map(render_job, args, on_done=job_done))
    return done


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


PARALLEL_FROM = 4
"""Tasks from which a map runs on all cores (fewer run in this process)."""


def _warm() -> None:
    """A worker's first task: unpickling it imports this module, and with it what the report's tasks use."""
    return None


class Workers:
    """The report's worker processes, shared by every parallel map of one render
    (:func:`parallel_map`): started once, by :meth:`start` (early, so that they boot while this process
    reads the study) or by the first map that needs them, and ended with the render. Each pool's start
    costs 1.5-3 s of wall time on the 2-core machine (spawned interpreters importing the report).

    :meth:`submit` runs a map in the background: one thread of this process hands its tasks to the
    workers and collects their results, the maps one after another in the order submitted, while this
    process goes on with its own work (the tables, the figures drawn here).
    """

    def __init__(self) -> None:
        self._executor = None
        self._thread: ThreadPoolExecutor | None = None

    def start(self) -> None:
        """Start the workers now (their imports run while the caller goes on)."""
        if self._executor is None:
            self._executor = make_executor(usable_cores(), warm_up=_warm)

    def submit(self, fn, arg_list: list[tuple], on_done: Callable | None = None) -> Future:
        """The map of :meth:`map`, its results ``future.result()``: in the background on the workers from
        :data:`PARALLEL_FROM` tasks on (``on_done`` is then called from the background thread), else done
        here and now."""
        call = functools.partial(_star, fn)
        if len(arg_list) < PARALLEL_FROM or usable_cores() == 1:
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
